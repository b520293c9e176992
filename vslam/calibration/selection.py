"""View selection for sequences: one view per held position, then a greedy choice that covers the image and
the board poses.

* **Held positions.** Two detections show the same position when no common corner moved by more than
  ``still_px`` between them (a chessboard's corners are compared in both of their possible orders). The
  sharp frames are walked in order; a run of consecutive frames within ``still_px`` of the run's first frame
  is one held position, represented by its sharpest frame (narrowest edges, then the earliest). A
  representative within ``still_px`` of one already kept (the board brought back to a place it was held
  before) is dropped too. So no two kept views are of the same held position.
* **Poses.** A rough camera (``cv2.initCameraMatrix2D``: Zhang's closed form from the board homographies,
  principal point at the centre, no distortion) and one PnP per view give each view's tilt (angle between
  the board normal and the optical axis), tilt direction and distance. A view's pose bin is its tilt band
  (0-15, 15-30, 30-45, 45-90 degrees), its tilt direction (4 sectors, only above 15 degrees) and its distance
  band (``log2(d / median d)`` in steps of 0.5, i.e. factors of sqrt 2).
* **Greedy choice.** The value of a set of views is
  ``sum over image cells log(1 + corners in the cell) + POSE_WEIGHT * sum over pose bins log(1 + views in it)``;
  the logarithm makes a cell's (a bin's) first corners (views) worth more than its next ones. Views are added
  one at a time, each time the one that raises the value most (ties: the sharper, then the earlier), up to
  ``max_views``. ``POSE_WEIGHT = 3`` makes a view in a pose bin of its own worth about as much as one that
  puts 10 corners in an empty cell (``3 log 2 ~ log 11 - log 1 ~ 2.1-2.4``).
"""

from __future__ import annotations

import logging
from collections.abc import Sequence
from dataclasses import dataclass

import cv2
import numpy as np

from vslam.calibration.detect import Detection

log = logging.getLogger(__name__)

POSE_WEIGHT = 3.0
TILT_BANDS_DEG = (15.0, 30.0, 45.0)


@dataclass(frozen=True)
class ViewPose:
    """The rough board pose of a view, as the selection bins it."""

    tilt_deg: float
    """Angle between the board normal and the optical axis, degrees."""
    direction: int
    """Tilt direction sector 0-3 (which way the board normal leans; 0 below the first tilt band)."""
    distance: float
    """Distance of the board centre from the camera, in the board's unit."""
    bin: tuple[int, int, int]
    """(tilt band, direction, distance band)."""


def displacement(a: Detection, b: Detection, flippable: bool) -> float:
    """Largest pixel distance between the common corners of two detections (inf when none are common).

    ``flippable``: the corners may also match in reverse order (a chessboard seen turned by half a turn).
    """
    common, ia, ib = np.intersect1d(a.ids, b.ids, return_indices=True)
    if len(common) == 0:
        return float("inf")
    d = float(np.linalg.norm(a.image_points[ia] - b.image_points[ib], axis=1).max())
    if flippable and len(a.ids) == len(b.ids):
        d = min(d, float(np.linalg.norm(a.image_points - b.image_points[::-1], axis=1).max()))
    return d


def held_positions(views: Sequence[Detection], widths: Sequence[float], still_px: float, flippable: bool
                   ) -> tuple[list[int], dict[int, int]]:
    """Indices (into ``views``, frame order) of one view per held position, and for every other view the
    index of the kept view of its position."""
    runs: list[list[int]] = []
    for i, v in enumerate(views):
        if runs and displacement(views[runs[-1][0]], v, flippable) <= still_px:
            runs[-1].append(i)
        else:
            runs.append([i])
    kept: list[int] = []
    same: dict[int, int] = {}
    for run in runs:
        best = min(run, key=lambda i: (widths[i], i))
        earlier = next((k for k in kept if displacement(views[k], views[best], flippable) <= still_px), None)
        rep = best if earlier is None else earlier
        if earlier is None:
            kept.append(best)
        for i in run:
            if i != rep:
                same[i] = rep
    return sorted(kept), same


def rough_poses(views: Sequence[Detection], image_size: tuple[int, int]) -> list[ViewPose]:
    """Tilt, direction and distance of every view under a closed-form rough camera (see the module doc)."""
    if not views:
        return []
    obj = [v.object_points.astype(np.float32) for v in views]
    img = [v.image_points.astype(np.float32) for v in views]
    try:
        k = cv2.initCameraMatrix2D(obj, img, image_size)
    except cv2.error:
        k = None
    if k is None or not np.all(np.isfinite(k)) or k[0, 0] <= 0:
        f = float(max(image_size))
        k = np.array([[f, 0, (image_size[0] - 1) / 2], [0, f, (image_size[1] - 1) / 2], [0, 0, 1.0]])
    out: list[tuple[float, int, float]] = []
    for v in views:
        ok, rvec, tvec = cv2.solvePnP(v.object_points, v.image_points, k, None, flags=cv2.SOLVEPNP_IPPE)
        if not ok:
            out.append((0.0, 0, float("nan")))
            continue
        rot = cv2.Rodrigues(rvec)[0]
        normal = rot[:, 2]
        tilt = float(np.degrees(np.arccos(min(abs(normal[2]), 1.0))))
        n = normal if normal[2] < 0 else -normal  # the normal facing the camera
        sector = int(((np.degrees(np.arctan2(n[1], n[0])) + 45.0) % 360.0) // 90.0)
        centre = rot @ v.object_points.mean(axis=0) + tvec.ravel()
        out.append((tilt, sector, float(np.linalg.norm(centre))))
    dists = np.array([d for *_, d in out])
    med = float(np.nanmedian(dists)) if np.isfinite(dists).any() else 1.0
    poses = []
    for tilt, sector, dist in out:
        band = int(np.searchsorted(TILT_BANDS_DEG, tilt, side="right"))
        dband = int(np.floor(np.log2(dist / med) / 0.5)) if np.isfinite(dist) and dist > 0 else 0
        poses.append(ViewPose(tilt, sector if band > 0 else 0, dist, (band, sector if band > 0 else 0, dband)))
    return poses


def cell_grid(image_size: tuple[int, int], cells: int = 8) -> tuple[int, int]:
    """``(columns, rows)`` of the coverage grid: ``cells`` columns, rows in the image's aspect ratio."""
    w, h = image_size
    return cells, max(2, int(round(cells * h / w)))


def cell_counts(points: np.ndarray, image_size: tuple[int, int], grid: tuple[int, int]) -> np.ndarray:
    """Corners per cell ``(rows * columns,)`` of pixel points ``(N, 2)``."""
    w, h = image_size
    nx, ny = grid
    ix = np.clip((points[:, 0] + 0.5) / w * nx, 0, nx - 1).astype(int)
    iy = np.clip((points[:, 1] + 0.5) / h * ny, 0, ny - 1).astype(int)
    return np.bincount(iy * nx + ix, minlength=nx * ny).astype(float)


def greedy_select(views: Sequence[Detection], widths: Sequence[float], image_size: tuple[int, int],
                  max_views: int, cells: int = 8) -> tuple[list[int], list[ViewPose]]:
    """Indices (into ``views``) of the chosen views in the order they were chosen, and every view's pose."""
    poses = rough_poses(views, image_size)
    if not views:
        return [], poses
    grid = cell_grid(image_size, cells)
    counts = np.stack([cell_counts(v.image_points, image_size, grid) for v in views])
    bins = {b: i for i, b in enumerate(sorted({p.bin for p in poses}))}
    bin_of = np.array([bins[p.bin] for p in poses])
    cell_total = np.zeros(counts.shape[1])
    bin_total = np.zeros(len(bins))
    left = np.ones(len(views), bool)
    order = np.lexsort((np.arange(len(views)), np.asarray(widths, float)))  # sharper, then earlier
    chosen: list[int] = []
    while left.any() and len(chosen) < max_views:
        gain = np.log1p(cell_total + counts).sum(axis=1) - np.log1p(cell_total).sum()
        gain += POSE_WEIGHT * (np.log1p(bin_total[bin_of] + 1) - np.log1p(bin_total[bin_of]))
        gain[~left] = -np.inf
        best = max(order, key=lambda i: gain[i])  # first maximum in (sharpness, frame) order
        chosen.append(int(best))
        left[best] = False
        cell_total += counts[best]
        bin_total[bin_of[best]] += 1
    return chosen, poses
