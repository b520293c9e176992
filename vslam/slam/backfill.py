"""Poses for the frames that came while a monocular map was being initialized.

Two-view initialization takes a reference frame and waits until a later frame gives enough parallax; the frames in
between are not tracked when they arrive (there is no map yet). Once the initial map exists they lie between its
two keyframes, so each is tracked against it: its pose predicted by interpolating the two keyframes' poses at its
time, the initial landmarks searched by projection around it (the wider, relocalization-like radius: the motion
between the keyframes need not be uniform) and the pose optimized on the matches. A frame that matches too few
there is tried again from the pose of its nearest neighbour in time that was tracked (a keyframe, or a frame
tracked before it), until no more are gained: a camera that speeds up or turns between keyframes far apart is far
from the interpolation in the middle (KITTI 07 initialized from frames 0 and 13: frames 4-9 unmatched). A frame
that matches fewer than ``min_tracked`` landmarks from either stays untracked. The trajectory then covers the
sequence from the reference frame on, as it would had the map existed from the start.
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
    """Track each of ``frames`` (``(index, timestamp, features)`` in time order, with timestamps between the two
    keyframes') against the landmarks of ``first`` and ``second``; returns those with at least ``min_tracked``
    inliers, in order."""
    span = second.timestamp - first.timestamp
    grids = [PixelGrid(f.undistorted, GRID_CELL_PX, f.octaves) for _, _, f in frames]

    def track(i: int, predicted: np.ndarray) -> TrackResult | None:
        features = frames[i][2]
        start = TrackResult(predicted, np.full(len(features), -1, np.int64), 0)
        result, _ = stages.track_local_map(the_map, features, grids[i], start, [first.id, second.id],
                                           radius_scale=SEARCH_RADIUS_SCALE)
        if result.n_inliers >= min_tracked:  # a second pass from the optimized pose finds what the first missed
            result, _ = stages.track_local_map(the_map, features, grids[i], result, [first.id, second.id])
        return result if result.n_inliers >= min_tracked else None

    done: dict[int, TrackResult] = {}
    for i, (_, timestamp, _) in enumerate(frames):
        alpha = np.clip((timestamp - first.timestamp) / span, 0.0, 1.0) if span > 0 else 0.5
        result = track(i, interpolate_poses(first.cam_from_world, second.cam_from_world, alpha))
        if result is not None:
            done[i] = result
    anchors = {-1: first.cam_from_world, len(frames): second.cam_from_world}
    tried: set[tuple[int, int]] = set()  # (frame, neighbour whose pose it started from): a pose never changes
    gained = True
    while gained and len(done) < len(frames):  # the rest from their tracked neighbours' poses
        gained = False
        for i in range(len(frames)):
            for j in (i - 1, i + 1):
                if i in done or (i, j) in tried or (j not in done and j not in anchors):
                    continue
                tried.add((i, j))
                result = track(i, done[j].cam_from_world if j in done else anchors[j])
                if result is not None:
                    done[i] = result
                    gained = True
    for i in sorted(set(range(len(frames))) - set(done)):
        log.debug("frame %d before initialization: too few inliers, left untracked", frames[i][0])
    log.info("tracked %d of the %d frames between the initial keyframes", len(done), len(frames))
    return [Backfilled(*frames[i], done[i]) for i in sorted(done)]
