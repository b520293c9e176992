"""Train the default vocabulary shipped in the package (``vslam/bow/data/default.npz``), reproducibly.

Usage (from the repository root)::

    nice -n 19 .venv/bin/python tools/train_default_vocabulary.py            # train, write, check retrieval
    nice -n 19 .venv/bin/python tools/train_default_vocabulary.py --check-only   # the checks of the shipped file

Training images: only images we may redistribute. The TUM RGB-D fr3/teddy frames of ``../shared/data``
(CC BY 4.0, Sturm et al. 2012), the even-numbered frames (0, 2, ..., 198) and their left-right mirror images
(ORB descriptors of a mirrored patch are new binary strings: more variety than one scene gives). The odd frames
are held out for the retrieval check: each held-out frame queries a database of the other held-out frames, frames
within +-2 of it excluded, and counts as found when the best candidate lies within +-5 frames of it.

Also measured: transform of 2000 descriptors (k=10, depth 6), load time of the ``.npz``, and the DBoW2 text load
of ``~/.cache/vslam-peer/ORBvoc_peer.txt`` when it exists.
"""

from __future__ import annotations

import argparse
import logging
import sys
import time
from pathlib import Path

import cv2
import numpy as np

ROOT = Path(__file__).resolve().parent.parent
if str(ROOT) not in sys.path:
    sys.path.insert(0, str(ROOT))

from vslam.bow.database import KeyframeDatabase  # noqa: E402
from vslam.bow.train import extract_descriptors, train_vocabulary  # noqa: E402
from vslam.bow.vocabulary import Vocabulary  # noqa: E402

OUT = ROOT / "vslam" / "bow" / "data" / "default.npz"
TEDDY = ROOT.parent / "shared" / "data" / "tum_fr3_teddy" / "rgb"
PEER = Path.home() / ".cache" / "vslam-peer" / "ORBvoc_peer.txt"


def _mirrored(paths: list[Path]) -> list[np.ndarray]:
    """Left-right mirror images of the gray images at ``paths``."""
    return [cv2.flip(cv2.imread(str(p), cv2.IMREAD_GRAYSCALE), 1) for p in paths]


def train(frames: list[Path], args: argparse.Namespace) -> Vocabulary:
    """Train on the even frames and their mirror images."""
    from vslam.camera import Camera
    from vslam.slam.config import SlamConfig
    from vslam.slam.features import OrbExtractor

    used = frames[::2]
    desc = list(extract_descriptors(used))
    first = cv2.imread(str(used[0]), cv2.IMREAD_GRAYSCALE)
    h, w = first.shape
    extractor = OrbExtractor(Camera(w, h, float(w), float(w), w / 2, h / 2), SlamConfig.for_image(w, h))
    desc += [extractor(img).descriptors for img in _mirrored(used)] if args.mirror else []
    ids = np.concatenate([np.full(len(d), i) for i, d in enumerate(desc)])
    all_desc = np.concatenate(desc)
    provenance = (f"TUM RGB-D fr3/teddy (CC BY 4.0, Sturm et al. 2012): frames {used[0].name}..{used[-1].name}, "
                  f"every 2nd of the first 200 ({len(used)} images"
                  + (f" and their {len(used)} left-right mirror images" if args.mirror else "")
                  + f"), {len(all_desc)} ORB descriptors (OrbExtractor, SlamConfig.for_image defaults); "
                  f"k={args.k} depth={args.depth} seed={args.seed} max_iterations={args.max_iterations}; "
                  "tools/train_default_vocabulary.py")
    t = time.perf_counter()
    vocab = train_vocabulary(all_desc, ids, k=args.k, depth=args.depth, seed=args.seed,
                             max_iterations=args.max_iterations, provenance=provenance)
    print(f"trained on {len(desc)} images, {len(all_desc)} descriptors in {time.perf_counter() - t:.1f} s: "
          f"{vocab.n_nodes} nodes, {vocab.n_words} words")
    return vocab


def retrieval(vocab: Vocabulary, frames: list[Path]) -> None:
    """Top-1 retrieval on the held-out (odd) frames."""
    held = frames[1::2]
    numbers = np.arange(1, len(frames), 2)
    db = KeyframeDatabase()
    bows = [vocab.bow_vector(d) for d in extract_descriptors(held)]
    for n, bow in zip(numbers.tolist(), bows, strict=True):
        db.add(n, bow)
    hits = hits3 = 0
    times = []
    for n, bow in zip(numbers.tolist(), bows, strict=True):
        t = time.perf_counter()
        result = db.query(bow, exclude={m for m in numbers.tolist() if abs(m - n) <= 2})
        times.append(time.perf_counter() - t)
        hits += bool(result) and abs(result[0][0] - n) <= 5
        hits3 += any(abs(kf - n) <= 5 for kf, _ in result[:3])
    print(f"retrieval on {len(held)} held-out frames: top-1 within +-5 frames (+-2 excluded) "
          f"{100 * hits / len(held):.0f} %, among the top 3 {100 * hits3 / len(held):.0f} %; "
          f"query median {1e3 * np.median(times):.2f} ms")


def timings(path: Path, frames: list[Path]) -> None:
    """Load and transform timings."""
    t = time.perf_counter()
    vocab = Vocabulary.load(path)
    print(f"load {path.name} ({path.stat().st_size / 1e6:.1f} MB): {time.perf_counter() - t:.3f} s")
    d = next(iter(extract_descriptors(frames[1:2], n_features=2000)))
    d = np.concatenate([d, d])[:2000]
    for n in (1000, 2000):
        vocab.transform(d[:n])
        runs = [_time(lambda n=n: vocab.transform(d[:n])) for _ in range(50)]
        print(f"transform of {n} descriptors: best {1e3 * min(runs):.2f} ms, median {1e3 * np.median(runs):.2f} ms "
              "(50 runs)")
    if PEER.exists():
        t = time.perf_counter()
        peer = Vocabulary.load_dbow2_text(PEER)
        print(f"DBoW2 text {PEER.name} ({PEER.stat().st_size / 1e6:.0f} MB, {peer.n_nodes} nodes): "
              f"{time.perf_counter() - t:.2f} s")
        runs = [_time(lambda: peer.transform(d)) for _ in range(50)]
        print(f"transform of {len(d)} descriptors with it: best {1e3 * min(runs):.2f} ms, "
              f"median {1e3 * np.median(runs):.2f} ms")


def _time(f) -> float:  # noqa: ANN001 - a tiny helper
    t = time.perf_counter()
    f()
    return time.perf_counter() - t


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--out", type=Path, default=OUT)
    parser.add_argument("--k", type=int, default=10)
    parser.add_argument("--depth", type=int, default=6)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--max-iterations", type=int, default=10)
    parser.add_argument("--no-mirror", dest="mirror", action="store_false", help="the frames only")
    parser.add_argument("--check-only", action="store_true", help="only the checks of an existing --out")
    args = parser.parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(levelname)s %(name)s: %(message)s")
    frames = sorted(TEDDY.glob("*.png"))[:200]
    if len(frames) < 200:
        print(f"expected 200 TUM teddy frames in {TEDDY}, found {len(frames)}", file=sys.stderr)
        return 2
    if not args.check_only:
        vocab = train(frames, args)
        args.out.parent.mkdir(parents=True, exist_ok=True)
        vocab.save(args.out)
        print(f"wrote {args.out} ({args.out.stat().st_size / 1e6:.1f} MB)")
    timings(args.out, frames)
    retrieval(Vocabulary.load(args.out), frames)
    return 0


if __name__ == "__main__":
    sys.exit(main())
