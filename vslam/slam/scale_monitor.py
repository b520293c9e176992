"""Watching a monocular map's scale while it is built: a scale collapse is logged when it happens.

A monocular map has no metric scale, and its scale can drift; at worst it collapses: the estimated camera slows
down and stops while the real one keeps moving, every frame still "tracked". It shows in each new keyframe. The
landmarks a keyframe tracks were made earlier, at the map's scale then; the landmarks triangulated from it are
made now, from its baselines to its neighbours, at the map's scale now. A new landmark seen next to a tracked one
in the keyframe's image lies at nearly the same depth (the scene's depth is smooth almost everywhere), so the
median ratio of their depths stays near 1 whichever way the camera moves and whatever the scene's layout (the
depths of the two sets as a whole differ: new landmarks appear on the near ground of a walk, tracked ones stay on
the far buildings); when the estimated motion shrinks, the new landmarks come out closer by the same factor. A
collapse is reported when that ratio stays under :attr:`ScaleMonitor.collapse_ratio` for
:attr:`ScaleMonitor.window` keyframes in a row (a sudden one), or when its median over the last
:attr:`ScaleMonitor.drift_window` keyframes is under :attr:`ScaleMonitor.drift_ratio` (a steady one: a few per
cent per keyframe, which over a few dozen keyframes shrinks the map a hundredfold; seen on the stress suite's room
circled twice when the mapper lagged far behind tracking on a busy machine).
"""

from __future__ import annotations

import logging
from collections import deque

import numpy as np

from vslam.slam.geometry import project
from vslam.slam.matching import PixelGrid

log = logging.getLogger(__name__)

MIN_LANDMARKS = 20
"""Fewest landmarks of each kind (tracked, new) for a keyframe's ratio to count."""


NEIGHBOUR_PX = 20.0
"""A new landmark is compared with the tracked landmark nearest to it in the keyframe's image, within this."""


def depth_ratio(K: np.ndarray, cam_from_world: np.ndarray, tracked_w: np.ndarray, tracked_uv: np.ndarray,  # noqa: N803
                new_w: np.ndarray, new_uv: np.ndarray) -> float | None:
    """Median, over the new landmarks ``new_w`` ``(Q, 3)`` (world points, seen at keypoints ``new_uv`` ``(Q, 2)``
    of a keyframe whose pose is ``cam_from_world`` ``(4, 4)``), of the ratio of its depth to that of the tracked
    landmark ``tracked_w`` ``(P, 3)`` seen nearest to it in the image (``tracked_uv`` ``(P, 2)``, within
    :data:`NEIGHBOUR_PX`): the scene's depth is smooth almost everywhere, so neighbours in the image lie at
    nearly the same depth whatever the scene's layout. None when fewer than :data:`MIN_LANDMARKS` pairs."""
    if len(tracked_w) == 0 or len(new_w) == 0:
        return None
    z_tracked = project(K, cam_from_world, tracked_w)[1]
    z_new = project(K, cam_from_world, new_w)[1]
    front_t, front_n = z_tracked > 0, z_new > 0
    if front_t.sum() == 0:
        return None
    z_new, z_tracked = z_new[front_n], z_tracked[front_t]
    new_uv, tracked_uv = new_uv[front_n], tracked_uv[front_t]
    # the pairs within the radius, from a grid (all pairs cost 1.5 ms a keyframe on the tracking thread)
    qi, pi = PixelGrid(tracked_uv, NEIGHBOUR_PX).pairs_within(new_uv, NEIGHBOUR_PX)
    d2 = ((new_uv[qi] - tracked_uv[pi]) ** 2).sum(1)
    order = np.lexsort((pi, d2, qi))  # per new landmark, the nearest first (ties: the first tracked one)
    qi, pi = qi[order], pi[order]
    first = np.unique(qi, return_index=True)[1]
    if len(first) < MIN_LANDMARKS:
        return None
    return float(np.median(z_new[qi[first]] / z_tracked[pi[first]]))


class ScaleMonitor:
    """The depth ratios of a run's new keyframes, and the scale collapses they show."""

    def __init__(self, collapse_ratio: float = 0.8, window: int = 3, drift_ratio: float = 0.95,
                 drift_window: int = 10) -> None:
        self.collapse_ratio = collapse_ratio
        """A keyframe whose new landmarks lie at less than this share of their tracked neighbours' depth is
        shrinking. On runs without a collapse (teddy, KITTI 07, the stress suite) no keyframe's ratio fell under
        0.92 (median 1.0): newly triangulated landmarks come out a little closer, the parallax gate's bias, which
        later bundle adjustments remove; a gradual drift of under 20 % per keyframe is not reported."""
        self.window = window
        """Shrinking keyframes in a row that make a collapse."""
        self.drift_ratio = drift_ratio
        """A median ratio under this over :attr:`drift_window` keyframes is a steady collapse: at least 5 % per
        keyframe, 40 % over the window. Runs without a collapse keep the median at 0.98-1.02 (the room circled
        twice, 74 keyframes: every ratio 0.98-1.02 but one 0.92)."""
        self.drift_window = drift_window
        """Keyframes whose median ratio tells a steady collapse."""
        self.collapses = 0
        """Collapses seen (a run of shrinking keyframes counts once)."""
        self._ratios: deque[float] = deque(maxlen=max(window, drift_window))
        """The latest keyframes' ratios, oldest first."""
        self._in_collapse = False

    def observe(self, kf_id: int, frame_index: int, ratio: float | None) -> bool:
        """Take a keyframe's :func:`depth_ratio`; returns whether a collapse starts with it (then logged)."""
        if ratio is None:
            return False
        self._ratios.append(ratio)
        ratios = list(self._ratios)
        recent, drift = ratios[-self.window:], ratios[-self.drift_window:]
        sudden = len(recent) == self.window and max(recent) < self.collapse_ratio
        steady = len(drift) == self.drift_window and float(np.median(drift)) < self.drift_ratio
        shrinking = sudden or steady
        started = shrinking and not self._in_collapse
        if started:
            self.collapses += 1
            if sudden:
                log.warning("scale collapse at frame %d (keyframe %d): the last %d keyframes triangulated "
                            "landmarks at %s of the depth of those they track; the monocular map is shrinking",
                            frame_index, kf_id, self.window, "/".join(f"{r:.2f}" for r in recent))
            else:
                log.warning("scale collapse at frame %d (keyframe %d): the last %d keyframes triangulated "
                            "landmarks at a median %.2f of the depth of those they track; the monocular map is "
                            "shrinking steadily", frame_index, kf_id, self.drift_window,
                            float(np.median(drift)))
        self._in_collapse = shrinking
        return started

    def forget(self) -> None:
        """A new map starts: the ratios of the old one do not carry over."""
        self._ratios.clear()
        self._in_collapse = False
