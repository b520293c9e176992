"""``vslam vocab``: train a bag-of-words vocabulary from images, or describe a vocabulary file.

``vslam vocab train IMAGES... --out FILE`` extracts ORB features as the SLAM does and trains a vocabulary tree
(``vslam/bow/train.py``); ``vslam vocab info FILE`` prints k, depth, nodes, words and provenance of a ``.npz``
written by ``train`` or of a DBoW2 text file (ORB-SLAM's ``ORBvoc.txt``).
"""

from __future__ import annotations

import argparse
import glob
import logging
import os
import shlex
import sys
import time
from pathlib import Path

import numpy as np

from vslam.errors import InputError

logger = logging.getLogger(__name__)

IMAGE_SUFFIXES = {".png", ".jpg", ".jpeg", ".bmp", ".tif", ".tiff", ".pgm", ".ppm", ".webp"}
"""Files taken from a folder or a glob."""


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Register ``train`` and ``info`` on the ``vslam vocab`` parser."""
    sub = parser.add_subparsers(dest="vocab_command", metavar="SUBCOMMAND", required=True)
    tr = sub.add_parser("train", help="train a vocabulary from images",
                        description="Train a vocabulary tree (hierarchical k-majority, TF-IDF) on the ORB "
                                    "features of images, extracted as the SLAM extracts them.")
    tr.add_argument("images", nargs="+", metavar="IMAGES", help="image files, folders or globs")
    tr.add_argument("--out", type=Path, required=True, metavar="FILE", help="output vocabulary (.npz)")
    tr.add_argument("--k", type=int, default=10, help="branching factor (default 10)")
    tr.add_argument("--depth", type=int, default=6, help="depth of the tree (default 6)")
    tr.add_argument("--features", type=int, default=None, metavar="N",
                    help="ORB features per image (default: the SLAM's, 1000 up to 0.4 MP, 2000 above)")
    tr.add_argument("--every", type=int, default=1, metavar="N", help="use every N-th image (default 1)")
    tr.add_argument("--seed", type=int, default=0, help="seed of the k-means++ seeding (default 0)")
    tr.add_argument("--max-iterations", type=int, default=10, metavar="N",
                    help="k-majority iterations per level at most (default 10)")
    info = sub.add_parser("info", help="describe a vocabulary file (.npz or DBoW2 text)")
    info.add_argument("file", type=Path, metavar="FILE")


def collect_images(items: list[str]) -> list[Path]:
    """Image files named by ``items`` (files, folders, globs), folders and globs sorted; duplicates dropped."""
    out: list[Path] = []
    for item in items:
        p = Path(item)
        if p.is_dir():
            found = sorted(q for q in p.iterdir() if q.suffix.lower() in IMAGE_SUFFIXES and q.is_file())
        elif p.is_file():
            found = [p]
        elif glob.has_magic(item):
            found = sorted(Path(q) for q in glob.glob(item) if Path(q).suffix.lower() in IMAGE_SUFFIXES)
        else:
            raise InputError("no such file or folder", path=item)
        out += found
    seen: set[Path] = set()
    return [p for p in out if not (p in seen or seen.add(p))]


def _check_writable(path: Path) -> None:
    """One-line error now rather than after training when ``path`` cannot be written."""
    parent = path.parent if str(path.parent) else Path(".")
    if path.is_dir():
        raise InputError("is a folder, expected a file", path=path)
    if not parent.is_dir():
        raise InputError("folder does not exist", path=parent)
    if not os.access(parent, os.W_OK) or (path.exists() and not os.access(path, os.W_OK)):
        raise InputError("cannot write here", path=path)


def _train(args: argparse.Namespace) -> int:
    from tqdm import tqdm

    from vslam.bow.train import extract_descriptors, train_vocabulary

    for name in ("k", "depth", "every"):
        if getattr(args, name) < (2 if name == "k" else 1):
            raise InputError(f"--{name} must be at least {2 if name == 'k' else 1}, got {getattr(args, name)}")
    if args.features is not None and args.features < 1:
        raise InputError(f"--features must be at least 1, got {args.features}")
    _check_writable(args.out)
    paths = collect_images(args.images)[:: args.every]
    if not paths:
        raise InputError(f"no images in {' '.join(args.images)}")
    t0 = time.perf_counter()
    descs, ids, skipped = [], [], []
    bar = tqdm(zip(paths, extract_descriptors(paths, args.features), strict=True), total=len(paths),
               unit="image", desc="features", disable=None)
    for i, (path, d) in enumerate(bar):
        if d is None:
            skipped.append(path)
            logger.warning("skipped unreadable image %s", path)
            continue
        descs.append(d)
        ids.append(np.full(len(d), i, np.int64))
    if skipped:
        print(f"skipped {len(skipped)} unreadable image(s), first {skipped[0]}", file=sys.stderr)
    n_desc = sum(len(d) for d in descs)
    if n_desc < 2:
        raise InputError(f"no features in the {len(paths) - len(skipped)} readable image(s)")
    provenance = (f"{len(descs)} images ({paths[0]} ... {paths[-1]}), {n_desc} ORB descriptors; k={args.k} "
                  f"depth={args.depth} seed={args.seed} max_iterations={args.max_iterations}; "
                  f"vslam vocab train {' '.join(shlex.quote(a) for a in args.images)}"
                  + (f" --features {args.features}" if args.features else "")
                  + (f" --every {args.every}" if args.every > 1 else ""))
    print(f"training on {n_desc} descriptors of {len(descs)} images ...", file=sys.stderr)
    vocab = train_vocabulary(np.concatenate(descs), np.concatenate(ids), k=args.k, depth=args.depth,
                             seed=args.seed, max_iterations=args.max_iterations, provenance=provenance)
    try:
        vocab.save(args.out)
    except OSError as exc:
        raise InputError(f"cannot write: {exc.strerror}", path=args.out) from None
    print(f"vocabulary  k={vocab.k} depth={vocab.depth}, {vocab.n_nodes} nodes, {vocab.n_words} words")
    print(f"time        {time.perf_counter() - t0:.1f} s")
    print(f"wrote       {args.out}")
    return 0


def _info(args: argparse.Namespace) -> int:
    from vslam.bow.vocabulary import load_any

    t = time.perf_counter()
    vocab = load_any(args.file)
    dt = time.perf_counter() - t
    depth_counts = np.bincount(vocab.node_depth[vocab.word_node], minlength=vocab.depth + 1)
    print(f"file        {args.file}")
    print(f"k           {vocab.k}")
    print(f"depth       {vocab.depth}")
    print(f"nodes       {vocab.n_nodes} (root included)")
    print(f"words       {vocab.n_words} (by depth: "
          + ", ".join(f"{d}: {c}" for d, c in enumerate(depth_counts.tolist()) if c) + ")")
    print(f"idf         {vocab.idf.min():.3f} .. {vocab.idf.max():.3f}")
    print(f"provenance  {vocab.provenance or '(none)'}")
    print(f"loaded in   {dt:.2f} s")
    return 0


def main(args: argparse.Namespace) -> int:
    """Run ``vslam vocab train`` or ``vslam vocab info``; returns the exit code."""
    if args.vocab_command == "train":
        return _train(args)
    return _info(args)
