"""Training a vocabulary tree: hierarchical k-majority clustering of ORB descriptors under Hamming distance.

The tree is grown level by level, every node of a level at once (one vectorized pass per iteration over all the
descriptors, not one per node). At a node holding more than ``k`` distinct descriptors, ``k`` centres are seeded
by k-means++ (each next centre drawn with probability proportional to the squared Hamming distance to the nearest
centre so far, from a seeded ``numpy.random.Generator``), then descriptors are assigned to the nearest centre and
each centre becomes the per-bit majority of its descriptors (a bit is 1 when at least half of them have it),
until no assignment changes or ``max_iterations``. Each non-empty cluster is a child; children are split again
down to ``depth``. A node with 2..k distinct descriptors gets one leaf per distinct descriptor, as DBoW2 does; a
node with one distinct descriptor is a leaf. The words are the leaves; a word's IDF weight is
``log(N_images / images with a feature on the word)``, found by :meth:`Vocabulary.transform` of each training
image's features (as they will be looked up at run time); a word no training image reaches gets ``log(N_images)``.

The same descriptors, image ids and seed give the same tree.
"""

from __future__ import annotations

import logging
from collections.abc import Iterable, Iterator
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from vslam.bow.vocabulary import DESCRIPTOR_BYTES, Vocabulary

logger = logging.getLogger(__name__)

_CHUNK = 32768
"""Descriptors per block of the assignment step (bounds the ``(chunk, k, 4)`` temporary)."""
_FAR = np.uint32(1 << 20)
"""Distance to an unused centre slot."""


@dataclass(frozen=True)
class TrainingStats:
    """What one level of training did."""

    level: int
    """Depth of the children made (1 for the root's)."""
    clustered: int
    """Nodes split by k-majority."""
    small: int
    """Nodes split into one leaf per distinct descriptor (2..k of them)."""
    children: int
    """Nodes made on this level."""
    iterations: int
    """k-majority iterations run (the last one changed no assignment unless it is ``max_iterations``)."""


def _hamming(x: np.ndarray, c: np.ndarray) -> np.ndarray:
    """Hamming distances ``(n,)`` between rows of ``(n, 4)`` uint64 ``x`` and ``c`` (same shape)."""
    return np.bitwise_count(x ^ c).sum(axis=1, dtype=np.int64)


def _seed_centres(x: np.ndarray, grp: np.ndarray, start: np.ndarray, size: np.ndarray, k: int,
                  rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
    """k-means++ seeds of every group at once.

    ``x`` ``(m, 4)`` uint64 descriptors sorted by group, ``grp`` ``(m,)`` group of each, ``start`` / ``size``
    ``(G,)`` each group's first row and row count. Returns centres ``(G, k, 4)`` uint64 and ``(G, k)`` bool valid
    (a slot stays invalid when all of a group's descriptors already equal a centre).
    """
    g = len(start)
    centres = np.zeros((g, k, 4), np.uint64)
    valid = np.zeros((g, k), bool)
    first = start + np.minimum((rng.random(g) * size).astype(np.int64), size - 1)
    centres[:, 0] = x[first]
    valid[:, 0] = True
    near = _hamming(x, centres[grp, 0]).astype(np.float64)
    for c in range(1, k):
        w = near * near
        cs = np.cumsum(w)
        before = np.where(start > 0, cs[start - 1], 0.0)
        total = cs[start + size - 1] - before
        ok = total > 0
        target = before + rng.random(g) * total
        pick = np.searchsorted(cs, target, side="right")
        pick = np.clip(pick, start, start + size - 1)
        centres[ok, c] = x[pick[ok]]
        valid[ok, c] = True
        d = _hamming(x, centres[grp, c]).astype(np.float64)
        near = np.where(ok[grp], np.minimum(near, d), near)
    return centres, valid


def _assign(x: np.ndarray, grp: np.ndarray, centres: np.ndarray, valid: np.ndarray) -> np.ndarray:
    """Index ``(n,)`` of the nearest valid centre of its group for each row of ``x`` ``(n, 4)`` uint64."""
    out = np.empty(len(x), np.int64)
    for a in range(0, len(x), _CHUNK):
        b = min(len(x), a + _CHUNK)
        g = grp[a:b]
        dist = np.bitwise_count(x[a:b, None, :] ^ centres[g]).sum(axis=2, dtype=np.uint32)
        dist[~valid[g]] = _FAR
        out[a:b] = np.argmin(dist, axis=1)
    return out


def _majority(x8: np.ndarray, label: np.ndarray, n_labels: int) -> tuple[np.ndarray, np.ndarray]:
    """Per-bit majority ``(n_labels, 4)`` uint64 of the ``(n, 32)`` uint8 rows of each label, and the label
    sizes ``(n_labels,)``; a bit is set when at least half of the rows have it."""
    sizes = np.bincount(label, minlength=n_labels)
    bits = np.unpackbits(np.ascontiguousarray(x8.T), axis=0)  # (256, n), bit order of np.packbits
    major = np.empty((n_labels, 8 * DESCRIPTOR_BYTES), bool)
    for j in range(8 * DESCRIPTOR_BYTES):
        major[:, j] = 2 * np.bincount(label, weights=bits[j], minlength=n_labels) >= sizes
    return np.packbits(major, axis=1).view(np.uint64), sizes


def _k_majority(x8: np.ndarray, grp: np.ndarray, start: np.ndarray, size: np.ndarray, k: int,
                rng: np.random.Generator, max_iterations: int) -> tuple[np.ndarray, np.ndarray, int]:
    """k-majority of every group at once: ``(labels (m,), centres (G, k, 4) uint64, iterations)``; rows sorted
    by group. Only groups whose assignments still change are recomputed."""
    x = x8.view(np.uint64)
    centres, valid = _seed_centres(x, grp, start, size, k, rng)
    labels = np.full(len(x), -1, np.int64)
    active = np.ones(len(start), bool)
    iterations = 0
    while iterations < max_iterations:
        iterations += 1
        rows = np.flatnonzero(active[grp])
        new = _assign(x[rows], grp[rows], centres, valid)
        changed = np.zeros(len(start), bool)
        changed[grp[rows[new != labels[rows]]]] = True
        labels[rows] = new
        if not changed.any():
            break
        rows = np.flatnonzero(changed[grp])
        glob = grp[rows] * k + labels[rows]
        major, sizes = _majority(x8[rows], glob, len(start) * k)
        update = sizes > 0  # an emptied centre keeps its value (it is dropped if still empty at the end)
        flat = centres.reshape(-1, 4)
        flat[update] = major[update]
        active = changed
    return labels, centres, iterations


def _distinct(x8: np.ndarray, grp: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Rows of each group sorted by descriptor: ``(order (m,), first (m,) bool)`` where ``first`` marks the first
    row of each distinct descriptor of each group (``x8[order]``)."""
    x = x8.view(np.uint64)
    order = np.lexsort((x[:, 3], x[:, 2], x[:, 1], x[:, 0], grp))
    xs, gs = x[order], grp[order]
    first = np.ones(len(order), bool)
    first[1:] = (gs[1:] != gs[:-1]) | np.any(xs[1:] != xs[:-1], axis=1)
    return order, first


def build_tree(descriptors: np.ndarray, k: int = 10, depth: int = 6, seed: int = 0,
               max_iterations: int = 10) -> tuple[np.ndarray, np.ndarray, list[TrainingStats]]:
    """The tree of ``(n, 32)`` uint8 training descriptors: ``(node descriptors (N, 32) uint8, parents (N,)
    int32 in breadth-first order, stats per level)``."""
    if k < 2 or depth < 1:
        raise ValueError(f"k must be >= 2 and depth >= 1, got k={k} depth={depth}")
    x8 = np.ascontiguousarray(descriptors, np.uint8)
    if x8.ndim != 2 or x8.shape[1] != DESCRIPTOR_BYTES or len(x8) < 2:
        raise ValueError(f"training needs at least 2 descriptors of shape (n, 32), got {x8.shape}")
    rng = np.random.default_rng(seed)
    node_desc: list[np.ndarray] = [np.zeros((1, DESCRIPTOR_BYTES), np.uint8)]
    node_parent: list[np.ndarray] = [np.array([-1], np.int32)]
    n_nodes = 1
    members = np.arange(len(x8))  # training rows of the current level's groups, sorted by group
    grp = np.zeros(len(x8), np.int64)
    gnode = np.array([0], np.int64)  # node id of each group
    stats: list[TrainingStats] = []
    for level in range(1, depth + 1):
        g = len(gnode)
        xg = x8[members]
        order, first = _distinct(xg, grp)
        n_distinct = np.bincount(grp[order], weights=first, minlength=g).astype(np.int64)
        cluster = n_distinct > k
        small = (n_distinct >= 2) & ~cluster
        # groups split by k-majority
        sel = np.flatnonzero(cluster[grp])
        cgroups = np.flatnonzero(cluster)
        remap = np.full(g, -1, np.int64)
        remap[cgroups] = np.arange(len(cgroups))
        iterations = 0
        rec_group, rec_slot, rec_desc = [], [], []
        label_c = np.zeros(0, np.int64)
        if len(cgroups):
            cg = remap[grp[sel]]
            cstart = np.searchsorted(cg, np.arange(len(cgroups)))
            csize = np.bincount(cg, minlength=len(cgroups))
            label_c, centres, iterations = _k_majority(np.ascontiguousarray(xg[sel]), cg, cstart, csize, k, rng,
                                                       max_iterations)
            sizes = np.bincount(cg * k + label_c, minlength=len(cgroups) * k).reshape(-1, k)
            gi, slot = np.nonzero(sizes > 0)
            rec_group.append(cgroups[gi])
            rec_slot.append(slot)
            rec_desc.append(centres[gi, slot].view(np.uint8).reshape(-1, DESCRIPTOR_BYTES))
        # groups of 2..k distinct descriptors: one leaf each
        pick = order[first & small[grp[order]]]
        if len(pick):
            pg = grp[pick]
            rec_group.append(pg)
            rec_slot.append(np.arange(len(pick)) - np.searchsorted(pg, pg, side="left"))
            rec_desc.append(xg[pick])
        if not rec_group:
            break
        r_group, r_slot = np.concatenate(rec_group), np.concatenate(rec_slot)
        r_desc = np.concatenate(rec_desc)
        rank = np.lexsort((r_slot, r_group))  # node order: by parent, then slot
        node_desc.append(r_desc[rank])
        node_parent.append(gnode[r_group[rank]].astype(np.int32))
        base = n_nodes
        child_id = np.empty(len(rank), np.int64)  # node id of each record
        child_id[rank] = base + np.arange(len(rank))
        n_nodes += len(rank)
        stats.append(TrainingStats(level, len(cgroups), int(small.sum()), len(rank), iterations))
        logger.info("level %d: %d nodes clustered, %d split into leaves, %d children, %d iterations", level,
                    len(cgroups), int(small.sum()), len(rank), iterations)
        if level == depth or not len(cgroups):
            break
        # the k-majority children (the first records) with 2 or more rows are the next level's groups
        lookup = np.full((len(cgroups), k), -1, np.int64)
        lookup[gi, slot] = child_id[: len(gi)]
        child = lookup[remap[grp[sel]], label_c]
        counts = np.bincount(child - base, minlength=len(rank))
        keep = counts[child - base] >= 2
        rows, child = sel[keep], child[keep]
        by_child = np.argsort(child, kind="stable")
        gnode, grp = np.unique(child[by_child], return_inverse=True)
        members = members[rows[by_child]]
        grp = grp.astype(np.int64)
    return np.concatenate(node_desc), np.concatenate(node_parent), stats


def idf_weights(vocab_tree: Vocabulary, descriptors: np.ndarray, image_ids: np.ndarray) -> np.ndarray:
    """``(W,)`` IDF weights ``log(N_images / n_i)`` of the words of ``vocab_tree`` from training descriptors
    ``(n, 32)`` and the image of each ``(n,)``; words no image reaches get ``log(N_images)``."""
    words, _ = vocab_tree.transform(descriptors)
    images, img = np.unique(np.asarray(image_ids), return_inverse=True)
    pairs = np.unique(img.astype(np.int64) * vocab_tree.n_words + words)
    n_i = np.bincount(pairs % vocab_tree.n_words, minlength=vocab_tree.n_words)
    return np.log(len(images) / np.maximum(n_i, 1))


def train_vocabulary(descriptors: np.ndarray, image_ids: np.ndarray, k: int = 10, depth: int = 6, seed: int = 0,
                     max_iterations: int = 10, provenance: str = "") -> Vocabulary:
    """A :class:`Vocabulary` trained on ``(n, 32)`` uint8 descriptors; ``image_ids`` ``(n,)`` says which
    training image each comes from (the documents of the IDF)."""
    desc, parents, stats = build_tree(descriptors, k, depth, seed, max_iterations)
    tree = Vocabulary.from_tree(k, depth, desc, parents, np.ones(int(np.sum(_leaves(parents)))), provenance)
    idf = idf_weights(tree, descriptors, image_ids)
    return Vocabulary.from_tree(k, depth, desc, parents, idf, provenance)


def _leaves(parents: np.ndarray) -> np.ndarray:
    """``(N,)`` bool: nodes without children."""
    has = np.zeros(len(parents), bool)
    has[parents[1:]] = True
    return ~has


def extract_descriptors(paths: Iterable[Path], n_features: int | None = None) -> Iterator[np.ndarray | None]:
    """The ORB descriptors ``(n, 32)`` uint8 of each image, as the SLAM extracts them (``OrbExtractor`` with
    ``SlamConfig.for_image`` of the image's size, ``n_features`` overriding its feature count); None for an
    image that cannot be read."""
    import cv2

    from vslam.camera import Camera
    from vslam.slam.config import SlamConfig
    from vslam.slam.features import OrbExtractor

    extractors: dict[tuple[int, int], OrbExtractor] = {}
    for path in paths:
        image = cv2.imread(str(path), cv2.IMREAD_GRAYSCALE)
        if image is None or image.size == 0:
            yield None
            continue
        h, w = image.shape
        if (w, h) not in extractors:
            extra = {} if n_features is None else {"n_features": n_features}
            config = SlamConfig.for_image(w, h, **extra)
            camera = Camera(w, h, float(w), float(w), w / 2.0, h / 2.0)  # intrinsics unused (no distortion)
            extractors[(w, h)] = OrbExtractor(camera, config)
        yield extractors[(w, h)](image).descriptors
