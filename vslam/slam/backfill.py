"""Poses for the frames that came while a monocular map was being initialized.

Two-view initialization takes a reference frame and waits until a later frame gives enough parallax; the frames in
between are not tracked when they arrive (there is no map yet). Once the initial map exists they lie between its
two keyframes, so each is tracked against it: its pose predicted by interpolating the two keyframes' poses at its
time, the initial landmarks searched by projection around it (the wider, relocalization-like radius: the motion
between the keyframes need not be uniform) and the pose optimized on the matches. A frame that matches fewer than
``min_tracked`` landmarks stays untracked. The trajectory then covers the sequence from the reference frame on,
as it would had the map existed from the start.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass

import numpy as np

from vslam.slam.features import Features
from vslam.slam.map import KeyFrame, Map
from vslam.slam.matching import PixelGrid
from vslam.slam.tracking import GRID_CELL_PX, FrameTracker, TrackResult
from vslam.transforms import interpolate_poses

log = logging.getLogger(__name__)

SEARCH_RADIUS_SCALE = 2.5
"""Search radius around the interpolated pose, in units of the local-map search radius."""

@dataclass(frozen=True, eq=False)
class Backfilled:
    """A frame between the initial keyframes, tracked against the initial map."""

    index: int
    """Frame index."""
    timestamp: float
    """Its time, seconds."""
    features: Features
    """Its features."""
    result: TrackResult
    """Its pose and landmark matches."""


def track_between(stages: FrameTracker, the_map: Map, first: KeyFrame, second: KeyFrame,
                  frames: list[tuple[int, float, Features]], min_tracked: int) -> list[Backfilled]:
    """Track each of ``frames`` (``(index, timestamp, features)`` with timestamps between the two keyframes')
    against the landmarks of ``first`` and ``second``; returns those with at least ``min_tracked`` inliers."""
    span = second.timestamp - first.timestamp
    out = []
    for index, timestamp, features in frames:
        alpha = np.clip((timestamp - first.timestamp) / span, 0.0, 1.0) if span > 0 else 0.5
        predicted = interpolate_poses(first.cam_from_world, second.cam_from_world, alpha)
        start = TrackResult(predicted, np.full(len(features), -1, np.int64), 0)
        grid = PixelGrid(features.undistorted, GRID_CELL_PX, features.octaves)
        result, _ = stages.track_local_map(the_map, features, grid, start, [first.id, second.id],
                                           radius_scale=SEARCH_RADIUS_SCALE)
        if result.n_inliers >= min_tracked:  # a second pass from the optimized pose finds what the first missed
            result, _ = stages.track_local_map(the_map, features, grid, result, [first.id, second.id])
        if result.n_inliers < min_tracked:
            log.debug("frame %d before initialization: %d inliers, left untracked", index, result.n_inliers)
            continue
        out.append(Backfilled(index, timestamp, features, result))
    log.info("tracked %d of the %d frames between the initial keyframes", len(out), len(frames))
    return out
