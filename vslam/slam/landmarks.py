"""Landmark attributes as a structure of arrays, and the vectorized per-landmark rules over their observations
(representative descriptor, ray span)."""

from __future__ import annotations

import numpy as np

from vslam.slam.matching import words

_FIELDS: tuple[tuple[str, tuple[int, ...], type], ...] = (
    ("positions", (3,), np.float64),
    ("descriptors", (32,), np.uint8),
    ("normals", (3,), np.float64),
    ("min_distance", (), np.float64),
    ("max_distance", (), np.float64),
    ("alive", (), np.bool_),
    ("visible", (), np.int64),
    ("found", (), np.int64),
    ("first_kf", (), np.int64),
    ("colors", (3,), np.uint8),
    ("ray_span", (), np.float64),
)


class LandmarkArrays:
    """Growable arrays indexed by landmark id; ids are never reused (a dead id keeps its row)."""

    positions: np.ndarray
    """``(capacity, 3)`` positions in the world frame."""
    descriptors: np.ndarray
    """``(capacity, 32)`` uint8 representative descriptor."""
    normals: np.ndarray
    """``(capacity, 3)`` mean unit viewing direction (from the cameras to the landmark)."""
    min_distance: np.ndarray
    """``(capacity,)`` smallest distance at which the descriptor stays valid (scale invariance)."""
    max_distance: np.ndarray
    """``(capacity,)`` largest such distance."""
    alive: np.ndarray
    """``(capacity,)`` bool: the id is a live landmark."""
    visible: np.ndarray
    """``(capacity,)`` frames in which the landmark was predicted visible."""
    found: np.ndarray
    """``(capacity,)`` frames in which it was matched."""
    first_kf: np.ndarray
    """``(capacity,)`` id of the keyframe that created it."""
    colors: np.ndarray
    """``(capacity, 3)`` uint8 RGB colour."""
    ray_span: np.ndarray
    """``(capacity,)`` the largest angle between the rays from its observing keyframes, radians (the parallax
    its position rests on; 0 with one observer), as of its last :meth:`~vslam.slam.map.Map.update_landmarks`."""

    def __init__(self, capacity: int = 4096) -> None:
        for name, shape, dtype in _FIELDS:
            setattr(self, name, np.zeros((capacity,) + shape, dtype=dtype))
        self.size = 0
        """Ids handed out so far (``[0, size)``)."""

    @property
    def n_alive(self) -> int:
        """Number of live landmarks."""
        return int(self.alive[: self.size].sum())

    def live_ids(self) -> np.ndarray:
        """Ids ``(P,)`` of the live landmarks, increasing."""
        return np.flatnonzero(self.alive[: self.size])

    def add(self, positions: np.ndarray, descriptors: np.ndarray, first_kf: int,
            colors: np.ndarray | None = None) -> np.ndarray:
        """New live landmarks; returns their ids ``(P,)``."""
        n = len(positions)
        need = self.size + n
        if need > len(self.alive):
            cap = max(need, 2 * len(self.alive))
            for name, _, _ in _FIELDS:
                old = getattr(self, name)
                new = np.zeros((cap,) + old.shape[1:], dtype=old.dtype)
                new[: len(old)] = old
                setattr(self, name, new)
        ids = np.arange(self.size, need, dtype=np.int64)
        self.size = need
        self.positions[ids] = positions
        self.descriptors[ids] = descriptors
        self.alive[ids] = True
        self.visible[ids] = 1
        self.found[ids] = 1
        self.first_kf[ids] = first_kf
        self.normals[ids] = 0.0
        self.colors[ids] = 0 if colors is None else colors
        return ids

    def append(self, other: LandmarkArrays, rows: np.ndarray) -> np.ndarray:
        """New landmarks copying every attribute of ``other``'s landmarks ``rows`` ``(P,)`` (another map's, moved
        into this one by a merge); returns their ids ``(P,)`` here."""
        rows = np.asarray(rows, dtype=np.int64)
        ids = self.add(other.positions[rows], other.descriptors[rows], 0)
        for name, _, _ in _FIELDS:
            getattr(self, name)[ids] = getattr(other, name)[rows]
        return ids


def representative_descriptors(descs: np.ndarray, starts: np.ndarray, counts: np.ndarray) -> np.ndarray:
    """The representative descriptor ``(P, 32)`` of each of ``P`` landmarks.

    ``descs`` ``(M, 32)`` holds the landmarks' observed descriptors, landmark ``i``'s at rows ``starts[i]`` to
    ``starts[i] + counts[i] - 1``. With more than two, the one with the smallest median Hamming distance to all of
    them (itself included; ties: the first) is chosen, else the first.
    """
    out = descs[starts].copy()
    all_words = words(descs)
    assert all_words is not None, "descriptors of 32 bytes"
    for c in np.unique(counts[counts > 2]).tolist():
        rows = np.flatnonzero(counts == c)
        idx = starts[rows, None] + np.arange(c)[None, :]  # (R, c)
        w = all_words[idx]  # (R, c, 4)
        a, b = w[:, :, None, :], w[:, None, :, :]
        d = np.bitwise_count(a[..., 0] ^ b[..., 0]).astype(np.int32)  # (R, c, c), word by word: no short-axis sum
        for j in range(1, w.shape[2]):
            d += np.bitwise_count(a[..., j] ^ b[..., j])
        best = np.argmin(_median_last(d), axis=1)
        out[rows] = descs[idx[np.arange(len(rows)), best]]
    return out


def ray_spans(units: np.ndarray, starts: np.ndarray, counts: np.ndarray) -> np.ndarray:
    """``(P,)`` the largest angle, radians, between the unit rays of each of ``P`` landmarks: ``units`` ``(M, 3)``
    holds landmark ``i``'s at rows ``starts[i]`` to ``starts[i] + counts[i] - 1`` (0 for a landmark with one)."""
    spans = np.zeros(len(counts))
    for c in np.unique(counts[counts > 1]).tolist():
        group = np.flatnonzero(counts == c)
        u = units[starts[group, None] + np.arange(c)[None, :]]  # (G, c, 3)
        min_cos = np.einsum("gij,gkj->gik", u, u).reshape(len(group), -1).min(axis=1)
        spans[group] = np.arccos(np.clip(min_cos, -1.0, 1.0))
    return spans


def _median_last(d: np.ndarray) -> np.ndarray:
    """``np.median(d, axis=-1)`` by a partial sort (the same values, faster for the small integer arrays here)."""
    c = d.shape[-1]
    if c % 2:
        return np.partition(d, c // 2, axis=-1)[..., c // 2].astype(np.float64)
    part = np.partition(d, (c // 2 - 1, c // 2), axis=-1)
    return 0.5 * (part[..., c // 2 - 1].astype(np.float64) + part[..., c // 2])
