"""ORB features spread over the image.

OpenCV's ORB detects FAST corners on a scale pyramid and ranks them by a corner score; left alone it crowds them
onto the strongest texture. Here the pyramid is built once per frame (each level resized from the one above,
as OpenCV's ORB does), and on each level a one-level OpenCV ORB detects FAST corners with the low threshold
(``fast_threshold_min``), keeping ``OrbExtractor.candidate_factor`` times the level's budget by FAST score, with
their orientations. A grid then keeps the best candidates of each cell, and only the kept ones are described
(the same one-level ORB, on the same level image). A candidate whose FAST score reaches the normal threshold
(``fast_threshold``) is exactly a corner that a detection with that threshold would find ("strong"); the others
("weak") are taken only in cells where the strong corners are too few. The budget per pyramid level follows a
geometric series, as in the ORB-SLAM paper (Mur-Artal et al., 2015), so that coarse levels are not starved.

Describing only the kept candidates is what makes this cheaper than one multi-level ``detectAndCompute`` that
describes every candidate (``docs/benchmarks_extraction.md``); the descriptors are the same as OpenCV's ORB
computes for those keypoints on the full image (tests/test_slam_features.py).
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from vslam.camera import Camera
from vslam.slam.config import SlamConfig


@dataclass(frozen=True)
class Features:
    """The ORB features of one image."""

    pixels: np.ndarray
    """``(N, 2)`` float64 keypoint positions in the distorted image, pixels."""
    undistorted: np.ndarray
    """``(N, 2)`` float64 positions in the ideal pinhole image with the camera's K, pixels."""
    octaves: np.ndarray
    """``(N,)`` int pyramid level of each keypoint."""
    angles: np.ndarray
    """``(N,)`` float32 orientation of each keypoint, degrees."""
    descriptors: np.ndarray
    """``(N, 32)`` uint8 ORB descriptors."""
    depth: np.ndarray | None = None
    """``(N,)`` float64 depth of each keypoint in metres from a registered depth image (RGB-D) or a stereo match
    (:mod:`vslam.slam.stereo`), 0 where there is none; ``None`` for a monocular frame (see
    :mod:`vslam.slam.depth`)."""

    def __len__(self) -> int:
        return len(self.pixels)


@dataclass(frozen=True)
class LevelGrid:
    """The grid of one pyramid level, in level-0 pixels."""

    budget: int
    """Keypoints kept on the level."""
    cell: float
    """Cell side, pixels of the full-resolution image."""
    cols: int
    """Cells across."""
    rows: int
    """Cells down."""
    per_cell: int
    """Keypoints a cell takes before the leftovers of full cells top up the budget."""


class OrbExtractor:
    """Extracts :class:`Features` from gray images with a fixed configuration."""

    candidate_factor: float = 3.0
    """Candidates detected per feature kept, on each level: the grid chooses among this many times the level's
    budget, the best by FAST score. More spreads the features over more cells (describing costs nothing extra:
    only the kept ones are described); with 2 teddy's ATE varied more with the seed (8.3-10.9 mm over seeds 0-4,
    6.8-8.5 mm with 3)."""

    edge_px: int = 19
    """Border of each level image where no corner is detected: the 31-pixel descriptor patch, rotated, fits."""

    def __init__(self, camera: Camera, config: SlamConfig) -> None:
        self.camera = camera
        self.config = config
        n = config.n_features
        f = 1.0 / config.scale_factor
        level_share = f ** np.arange(config.n_levels)
        budgets = np.maximum(1, np.round(n * level_share / level_share.sum())).astype(int)
        budgets[-1] = max(1, n - int(budgets[:-1].sum()))  # the coarsest level takes the rounding: n in all
        self.levels: list[LevelGrid] = []
        """The grid of each pyramid level, coarser levels with larger cells."""
        self._orbs: list[cv2.ORB] = []
        """One single-level ORB per pyramid level: detects that level's candidates and describes its kept ones."""
        self._strong_orbs: list[cv2.ORB] = []
        """The same with the ``fast_threshold`` of strong corners: a level with enough of them has the same
        candidates (:meth:`candidates`), found for less."""
        self._sizes: list[tuple[int, int]] = []
        """``(width, height)`` of each level image."""
        self._wanted: list[int] = []
        """Candidates detected on each level (the ORBs' ``nfeatures``)."""
        for lv, budget in enumerate(budgets):
            cell = config.grid_cell_px * config.scale_factor**lv
            cols = max(1, int(np.ceil(camera.width / cell)))
            rows = max(1, int(np.ceil(camera.height / cell)))
            per_cell = max(1, int(np.ceil(budget / (cols * rows))))
            self.levels.append(LevelGrid(int(budget), float(cell), cols, rows, per_cell))
            self._wanted.append(int(round(budget * self.candidate_factor)))
            for orbs, threshold in ((self._orbs, config.fast_threshold_min),
                                    (self._strong_orbs, config.fast_threshold)):
                orbs.append(cv2.ORB_create(
                    nfeatures=self._wanted[-1], nlevels=1, edgeThreshold=self.edge_px, patchSize=31,
                    fastThreshold=threshold, scoreType=cv2.ORB_FAST_SCORE))
            scale = config.scale_factor**lv
            self._sizes.append((int(round(camera.width / scale)), int(round(camera.height / scale))))
        self._strong_enough = [True] * config.n_levels
        """Per level: whether the last image had enough strong corners (:meth:`_detect`)."""

    def pyramid(self, image: np.ndarray) -> list[np.ndarray]:
        """The level images of a ``(H, W)`` uint8 image, finest first; each resized from the one above (bilinear,
        OpenCV's exact variant), down to the last level with room for a corner inside the border."""
        out = [image]
        for size in self._sizes[1:]:
            if min(size) <= 2 * self.edge_px:
                break
            out.append(cv2.resize(out[-1], size, interpolation=cv2.INTER_LINEAR_EXACT))
        return out

    def candidates(self, levels: list[np.ndarray]) -> tuple[list[list[cv2.KeyPoint]], np.ndarray, np.ndarray,
                                                            np.ndarray, np.ndarray]:
        """The candidates of each level image: ``(keypoints per level, in level pixels, with their orientations;
        positions (N, 2) in level-0 pixels, FAST scores (N,), levels (N,), positions (N, 2) in their level's
        pixels)``, levels in turn."""
        detected = [self._detect(lv, img) for lv, img in enumerate(levels)]
        keypoints = [kps for kps, _ in detected]
        pts, score, octaves, on_level = [], [], [], []
        for lv, (kps, responses) in enumerate(detected):
            if kps:
                # scaled in single precision, as OpenCV's multi-level ORB reports its keypoints
                level_px = cv2.KeyPoint_convert(kps).reshape(-1, 2)
                scale = np.float32(float(np.float32(self.config.scale_factor)) ** lv)
                pts.append((level_px * scale).astype(np.float64))
                score.append(responses)
                octaves.append(np.full(len(kps), lv, np.int64))
                on_level.append(level_px)
        if not pts:
            return keypoints, np.zeros((0, 2)), np.zeros(0), np.zeros(0, np.int64), np.zeros((0, 2))
        return (keypoints, np.concatenate(pts), np.concatenate(score), np.concatenate(octaves),
                np.concatenate(on_level).astype(np.float64))

    def _detect(self, level: int, image: np.ndarray) -> tuple[list[cv2.KeyPoint], np.ndarray]:
        """The level's candidates: FAST corners down to ``fast_threshold_min``, the best ``candidate_factor`` x
        its budget by score, with orientations. A FAST corner's score does not depend on the detection threshold,
        nor does the non-maximum suppression among corners of at least a threshold, so when the level has that
        many corners of ``fast_threshold`` they are the candidates, and the weak corners need not be looked for.
        Whether to look for the strong ones first is learnt from the previous image's level (a guess: the
        candidates are the same either way, only their order in the list differs, which :meth:`distribute` does
        not depend on)."""
        wanted = self._wanted[level]
        if self._strong_enough[level]:  # the level had enough strong corners in the previous image: try them
            strong = self._strong_orbs[level].detect(image, None)
            if len(strong) >= wanted:
                return strong, _responses(strong)
        found = self._orbs[level].detect(image, None)
        responses = _responses(found)
        self._strong_enough[level] = int((responses >= self.config.fast_threshold).sum()) >= wanted
        return found, responses

    def __call__(self, image: np.ndarray) -> Features:
        """Features ``(N <= n_features, fewer where the image has too few corners)`` of a ``(H, W)`` uint8 image."""
        return self.extract(image)[0]

    def extract(self, image: np.ndarray) -> tuple[Features, list[np.ndarray]]:
        """:meth:`__call__` and the pyramid the features were found on (:meth:`pyramid`, finest first)."""
        levels = self.pyramid(image)
        keypoints, pts, score, octaves, level_px = self.candidates(levels)
        keep = self.distribute(pts, score, octaves, level_px)
        first = np.cumsum([0] + [len(k) for k in keypoints])
        angles = np.zeros(len(keep), np.float32)
        desc = np.zeros((len(keep), 32), np.uint8)
        described = np.zeros(len(keep), bool)
        for lv, kps in enumerate(keypoints):
            at = np.flatnonzero(octaves[keep] == lv)
            if len(at) == 0:
                continue
            chosen = [kps[i] for i in (keep[at] - first[lv]).tolist()]
            out, d = self._orbs[lv].compute(levels[lv], chosen)
            if d is None or not out:
                continue
            rows = at
            if len(out) != len(chosen):  # not expected (detected clear of the border); then say which is which
                for j, k in zip(at.tolist(), chosen, strict=True):
                    k.class_id = j
                out, d = self._orbs[lv].compute(levels[lv], chosen)
                rows = np.fromiter((k.class_id for k in out), np.int64, len(out))
            desc[rows] = d
            angles[rows] = np.fromiter((k.angle for k in out), np.float32, len(out))
            described[rows] = True
        keep = keep[described]  # none is dropped (detection kept clear of the border), but never trust a row
        pixels = pts[keep]
        undistorted = self.camera.undistort_pixels(pixels) if self.camera.is_distorted else pixels.copy()
        return Features(pixels, undistorted, octaves[keep].astype(int), angles[described], desc[described]), levels

    def distribute(self, pts: np.ndarray, score: np.ndarray, octaves: np.ndarray,
                   level_px: np.ndarray | None = None) -> np.ndarray:
        """Indices ``(K,)`` into the ``N`` candidates of the keypoints kept, level by level.

        ``pts`` ``(N, 2)`` level-0 pixels, ``score`` ``(N,)`` FAST scores, ``octaves`` ``(N,)`` pyramid levels;
        ``level_px`` ``(N, 2)``, when given, the same positions in their level's pixels (their order on a level is
        that of ``pts``: one scale per level).
        On each level the candidates are taken by decreasing score (strong ones, score at least
        ``fast_threshold``, hence first; ties by row, then column) while their cell has room (``per_cell``); the
        budget is then trimmed by score, or topped up with the best strong candidates that found their cell full.
        Weak candidates thus only fill cells that have too few strong ones.
        """
        strong = score >= self.config.fast_threshold
        key = _order_key(score, level_px)
        chosen: list[np.ndarray] = []
        for lv, grid in enumerate(self.levels):
            on_level = np.flatnonzero(octaves == lv)
            if on_level.size == 0:
                continue
            # by decreasing score (strong first: their scores are higher), ties by position: the same order
            # whatever the order of the candidates
            if key is None:
                seq = on_level[np.lexsort((pts[on_level, 0], pts[on_level, 1], -score[on_level]))]
            else:
                seq = on_level[np.argsort(key[on_level], kind="stable")]
            cx = np.minimum((pts[seq, 0] / grid.cell).astype(np.int64), grid.cols - 1)
            cy = np.minimum((pts[seq, 1] / grid.cell).astype(np.int64), grid.rows - 1)
            c = cy * grid.cols + cx
            by_cell = np.argsort(c, kind="stable")
            c_sorted = c[by_cell]
            rank = np.empty(len(seq), dtype=np.int64)  # rank of each candidate within its cell, by score
            rank[by_cell] = np.arange(len(seq)) - np.searchsorted(c_sorted, c_sorted, side="left")
            take = rank < grid.per_cell
            picked = seq[take][: grid.budget]  # still by decreasing score
            if len(picked) < grid.budget:
                leftovers = seq[~take & strong[seq]]
                picked = np.concatenate([picked, leftovers[: grid.budget - len(picked)]])
            chosen.append(picked)
        return np.concatenate(chosen) if chosen else np.zeros(0, dtype=np.int64)


def _order_key(score: np.ndarray, level_px: np.ndarray | None) -> np.ndarray | None:
    """One int64 key ``(N,)`` per candidate ordering by decreasing score, then row, then column, when the
    scores and the level pixels are whole numbers (FAST scores of corners at pixel positions, as OpenCV finds
    them): one stable argsort instead of a three-key ``np.lexsort``, the same order. ``None`` otherwise."""
    if level_px is None or len(score) == 0:
        return None
    px = level_px.astype(np.int64)
    s = score.astype(np.int64)
    if (px != level_px).any() or (s != score).any() or px.min() < 0 or s.min() < 0:
        return None
    width, height, top = int(px[:, 0].max()) + 1, int(px[:, 1].max()) + 1, int(s.max())
    return ((top - s) * height + px[:, 1]) * width + px[:, 0]


def _responses(keypoints: list[cv2.KeyPoint]) -> np.ndarray:
    """``(N,)`` float64 corner scores of OpenCV keypoints."""
    return np.fromiter((k.response for k in keypoints), np.float64, len(keypoints))


def scale_sigma2(config: SlamConfig, octaves: np.ndarray) -> np.ndarray:
    """Measurement variance ``(N,)`` in pixels^2 of keypoints at the given pyramid levels."""
    return config.scale_factor ** (2.0 * np.asarray(octaves, dtype=float))
