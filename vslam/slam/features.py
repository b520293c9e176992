"""ORB features spread over the image.

OpenCV's ORB detects FAST corners on a scale pyramid and ranks them by Harris score; left alone it crowds them
onto the strongest texture. Here detection runs twice per frame, once with the normal FAST threshold and once with
a low one, and a grid keeps the best corners of each cell, taking the low-threshold corners only in cells where the
normal pass found too few. The budget per pyramid level follows a geometric series, as in the ORB-SLAM paper
(Mur-Artal et al., 2015), so that coarse levels are not starved.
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


class OrbExtractor:
    """Extracts :class:`Features` from gray images with a fixed configuration."""

    def __init__(self, camera: Camera, config: SlamConfig) -> None:
        self.camera = camera
        self.config = config
        n = config.n_features
        common = dict(scaleFactor=config.scale_factor, nlevels=config.n_levels, edgeThreshold=19, patchSize=31)
        self._orb = cv2.ORB_create(nfeatures=int(n * 1.5), fastThreshold=config.fast_threshold, **common)
        self._orb_low = cv2.ORB_create(nfeatures=int(n * 1.5), fastThreshold=config.fast_threshold_min, **common)
        self._describer = cv2.ORB_create(nfeatures=n, **common)
        f = 1.0 / config.scale_factor
        level_share = f ** np.arange(config.n_levels)
        self._level_budget = np.maximum(1, np.round(n * level_share / level_share.sum())).astype(int)

    def __call__(self, image: np.ndarray) -> Features:
        """Features ``(N <= n_features)`` of a ``(H, W)`` uint8 image."""
        strong = self._orb.detect(image, None)
        weak = self._orb_low.detect(image, None)
        keypoints = self._distribute(strong, weak)
        keypoints, desc = self._describer.compute(image, keypoints)
        if desc is None or not keypoints:
            empty = np.zeros((0, 2))
            return Features(empty, empty, np.zeros(0, int), np.zeros(0, np.float32), np.zeros((0, 32), np.uint8))
        pixels = np.array([k.pt for k in keypoints], dtype=np.float64)
        octaves = np.array([k.octave & 0xFF for k in keypoints], dtype=int)
        angles = np.array([k.angle for k in keypoints], dtype=np.float32)
        undistorted = self.camera.undistort_pixels(pixels) if self.camera.is_distorted else pixels.copy()
        return Features(pixels, undistorted, octaves, angles, desc)

    def _distribute(self, strong: list[cv2.KeyPoint], weak: list[cv2.KeyPoint]) -> list[cv2.KeyPoint]:
        """Per level, keep the best strong keypoints per grid cell, filling weak cells from the weak pass.

        On each level the strong keypoints, then the weak ones that the strong pass did not find (same quarter
        pixel), are taken by decreasing response while their cell has room (``per_cell``); the budget is then
        trimmed by response, or topped up with the best strong keypoints that found their cell full.
        """
        cfg = self.config
        h, w = self.camera.height, self.camera.width
        kps = list(strong) + list(weak)
        if not kps:
            return []
        pts = cv2.KeyPoint_convert(kps).reshape(-1, 2).astype(np.float64)
        response = np.array([k.response for k in kps], dtype=np.float64)
        level = np.array([k.octave for k in kps], dtype=np.int64)
        is_strong = np.arange(len(kps)) < len(strong)
        quarter = (pts * 4).astype(np.int64)
        chosen: list[np.ndarray] = []
        for lv in np.unique(level):
            if lv >= len(self._level_budget) or lv < 0:
                continue
            budget = int(self._level_budget[lv])
            cell = cfg.grid_cell_px * cfg.scale_factor**lv
            ncx, ncy = max(1, int(np.ceil(w / cell))), max(1, int(np.ceil(h / cell)))
            per_cell = max(1, int(np.ceil(budget / (ncx * ncy))))
            on_level = level == lv
            s_idx = np.flatnonzero(on_level & is_strong)
            s_idx = s_idx[np.argsort(-response[s_idx], kind="stable")]
            w_idx = np.flatnonzero(on_level & ~is_strong)
            w_idx = w_idx[np.argsort(-response[w_idx], kind="stable")]
            # the weak pass finds the strong corners again
            s_keys = quarter[s_idx, 0] * (1 << 32) + quarter[s_idx, 1]
            w_idx = w_idx[~np.isin(quarter[w_idx, 0] * (1 << 32) + quarter[w_idx, 1], s_keys)]
            seq = np.concatenate([s_idx, w_idx])
            cx = np.minimum((pts[seq, 0] / cell).astype(np.int64), ncx - 1)
            cy = np.minimum((pts[seq, 1] / cell).astype(np.int64), ncy - 1)
            c = cy * ncx + cx
            by_cell = np.argsort(c, kind="stable")
            c_sorted = c[by_cell]
            rank = np.empty(len(seq), dtype=np.int64)
            rank[by_cell] = np.arange(len(seq)) - np.searchsorted(c_sorted, c_sorted, side="left")
            take = rank < per_cell
            picked = seq[take]
            if len(picked) > budget:
                picked = picked[np.argsort(-response[picked], kind="stable")[:budget]]
            elif len(picked) < budget:
                leftovers = seq[: len(s_idx)][~take[: len(s_idx)]]  # already by decreasing response
                picked = np.concatenate([picked, leftovers[: budget - len(picked)]])
            chosen.append(picked)
        return [kps[i] for i in np.concatenate(chosen)] if chosen else []


def scale_sigma2(config: SlamConfig, octaves: np.ndarray) -> np.ndarray:
    """Measurement variance ``(N,)`` in pixels^2 of keypoints at the given pyramid levels."""
    return config.scale_factor ** (2.0 * np.asarray(octaves, dtype=float))
