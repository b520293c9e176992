"""ORB features spread over the image.

OpenCV's ORB detects FAST corners on a scale pyramid and ranks them by a corner score; left alone it crowds them
onto the strongest texture. Here one ``detectAndCompute`` call per frame (one pyramid) detects with the low FAST
threshold (``fast_threshold_min``), keeps more candidates than needed (``OrbExtractor.candidate_factor`` times
``n_features``) ranked by FAST score, and describes them all. A grid then keeps the best candidates of each cell
and the descriptors of the kept ones are picked from that call's output. A candidate whose FAST score reaches the
normal threshold (``fast_threshold``) is exactly a corner that a detection with that threshold would find
("strong"); the others ("weak") are taken only in cells where the strong corners are too few. The budget per
pyramid level follows a geometric series, as in the ORB-SLAM paper (Mur-Artal et al., 2015), so that coarse
levels are not starved.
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
    """Candidates asked of OpenCV per feature kept: OpenCV keeps this many times each level's budget, by FAST
    score, before the grid chooses. More spreads the features over more cells and costs descriptor time; with 2
    teddy's ATE varied more with the seed (8.3-10.9 mm over seeds 0-4, 6.8-8.5 mm with 3)."""

    def __init__(self, camera: Camera, config: SlamConfig) -> None:
        self.camera = camera
        self.config = config
        n = config.n_features
        self._orb = cv2.ORB_create(
            nfeatures=int(round(n * self.candidate_factor)), scaleFactor=config.scale_factor,
            nlevels=config.n_levels, edgeThreshold=19, patchSize=31, fastThreshold=config.fast_threshold_min,
            scoreType=cv2.ORB_FAST_SCORE,
        )
        f = 1.0 / config.scale_factor
        level_share = f ** np.arange(config.n_levels)
        budgets = np.maximum(1, np.round(n * level_share / level_share.sum())).astype(int)
        budgets[-1] = max(1, n - int(budgets[:-1].sum()))  # the coarsest level takes the rounding: n in all
        self.levels: list[LevelGrid] = []
        """The grid of each pyramid level, coarser levels with larger cells."""
        for lv, budget in enumerate(budgets):
            cell = config.grid_cell_px * config.scale_factor**lv
            cols = max(1, int(np.ceil(camera.width / cell)))
            rows = max(1, int(np.ceil(camera.height / cell)))
            per_cell = max(1, int(np.ceil(budget / (cols * rows))))
            self.levels.append(LevelGrid(int(budget), float(cell), cols, rows, per_cell))

    def __call__(self, image: np.ndarray) -> Features:
        """Features ``(N <= n_features, fewer where the image has too few corners)`` of a ``(H, W)`` uint8 image."""
        keypoints, desc = self._orb.detectAndCompute(image, None)
        if desc is None or not keypoints:
            empty = np.zeros((0, 2))
            return Features(empty, empty, np.zeros(0, int), np.zeros(0, np.float32), np.zeros((0, 32), np.uint8))
        count = len(keypoints)
        pts = cv2.KeyPoint_convert(keypoints).reshape(-1, 2).astype(np.float64)
        score = np.fromiter((k.response for k in keypoints), np.float64, count)
        octaves = np.fromiter((k.octave for k in keypoints), np.int64, count) & 0xFF
        keep = self.distribute(pts, score, octaves)
        angles = np.array([keypoints[i].angle for i in keep], dtype=np.float32)
        pixels = pts[keep]
        undistorted = self.camera.undistort_pixels(pixels) if self.camera.is_distorted else pixels.copy()
        return Features(pixels, undistorted, octaves[keep].astype(int), angles, desc[keep])

    def distribute(self, pts: np.ndarray, score: np.ndarray, octaves: np.ndarray) -> np.ndarray:
        """Indices ``(K,)`` into the ``N`` candidates of the keypoints kept, level by level.

        ``pts`` ``(N, 2)`` level-0 pixels, ``score`` ``(N,)`` FAST scores, ``octaves`` ``(N,)`` pyramid levels.
        On each level the candidates are taken by decreasing score (strong ones, score at least
        ``fast_threshold``, hence first; ties in candidate order) while their cell has room (``per_cell``); the
        budget is then trimmed by score, or topped up with the best strong candidates that found their cell full.
        Weak candidates thus only fill cells that have too few strong ones.
        """
        strong = score >= self.config.fast_threshold
        chosen: list[np.ndarray] = []
        for lv, grid in enumerate(self.levels):
            on_level = np.flatnonzero(octaves == lv)
            if on_level.size == 0:
                continue
            seq = on_level[np.argsort(-score[on_level], kind="stable")]  # strong first: their scores are higher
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


def scale_sigma2(config: SlamConfig, octaves: np.ndarray) -> np.ndarray:
    """Measurement variance ``(N,)`` in pixels^2 of keypoints at the given pyramid levels."""
    return config.scale_factor ** (2.0 * np.asarray(octaves, dtype=float))
