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
        """Per level, keep the best strong keypoints per grid cell, filling weak cells from the weak pass."""
        cfg = self.config
        h, w = self.camera.height, self.camera.width
        chosen: list[cv2.KeyPoint] = []
        by_level: dict[int, list[list[cv2.KeyPoint]]] = {}
        for tag, kps in ((0, strong), (1, weak)):
            for k in kps:
                by_level.setdefault(k.octave, [[], []])[tag].append(k)
        for level, (lv_strong, lv_weak) in sorted(by_level.items()):
            if level >= len(self._level_budget):
                continue
            budget = int(self._level_budget[level])
            cell = cfg.grid_cell_px * cfg.scale_factor**level
            ncx, ncy = max(1, int(np.ceil(w / cell))), max(1, int(np.ceil(h / cell)))
            per_cell = max(1, int(np.ceil(budget / (ncx * ncy))))
            picked: list[cv2.KeyPoint] = []
            counts = np.zeros(ncx * ncy, dtype=int)
            leftovers: list[cv2.KeyPoint] = []
            seen: set[tuple[int, int]] = set()
            for source in (lv_strong, lv_weak):
                source.sort(key=lambda k: -k.response)
                for k in source:
                    key = (int(k.pt[0] * 4), int(k.pt[1] * 4))
                    if source is lv_strong:
                        seen.add(key)
                    elif key in seen:
                        continue  # the weak pass finds the strong corners again
                    c = min(int(k.pt[1] / cell), ncy - 1) * ncx + min(int(k.pt[0] / cell), ncx - 1)
                    if counts[c] < per_cell:
                        counts[c] += 1
                        picked.append(k)
                    elif source is lv_strong:
                        leftovers.append(k)
            if len(picked) > budget:
                picked.sort(key=lambda k: -k.response)
                picked = picked[:budget]
            elif len(picked) < budget:
                # textured cells may give more than their share when other cells are empty
                leftovers.sort(key=lambda k: -k.response)
                picked += leftovers[: budget - len(picked)]
            chosen += picked
        return chosen


def scale_sigma2(config: SlamConfig, octaves: np.ndarray) -> np.ndarray:
    """Measurement variance ``(N,)`` in pixels^2 of keypoints at the given pyramid levels."""
    return config.scale_factor ** (2.0 * np.asarray(octaves, dtype=float))
