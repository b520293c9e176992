"""Does the early map hold? The first poses of a trajectory against the rest, each part aligned on its own.

A monocular map whose first frames were built at another scale than the rest (a fragile initialization, early
bundle adjustments that had too little to hold on to) can still give a fair ATE over a long run, because one
similarity aligns the whole of it. Aligned on their own, the first ``early`` associated poses and the poses after
them each get their own alignment scale and their own ATE:

* ``scale_ratio = s_early / s_rest``: 1 when both parts of the map have the same scale (``s`` maps the
  estimate's units onto the ground truth's);
* ``error_ratio = ATE_early / ATE_rest``: how much worse the early part fits the ground truth, its scale left
  aside.

The issue "Tracking that holds on sequences it was never tuned on" asks for a scale ratio within 10 % of 1 and an
error ratio <= 1.5 over the first 200 frames. A trajectory shorter than twice that is split in half instead
(the rest is then as long as the early part, and the two alignments are equally well determined).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from vslam.errors import InputError
from vslam.trajectory.align import AlignMethod, align
from vslam.trajectory.io import Trajectory
from vslam.trajectory.metrics import ate

EARLY_POSES = 200
"""Associated poses of the early part (the issue's first 200 frames)."""
MIN_PART_POSES = 10
"""Fewest poses of either part for the comparison to be made."""


@dataclass(frozen=True)
class EarlyMapResult:
    """The early part of a trajectory against the rest.

    Attributes:
        early_poses: associated poses of the early part (the first ones in time).
        rest_poses: associated poses after them.
        early_scale: the early part's own alignment scale (1 for ``se3``).
        rest_scale: the rest's.
        early_rmse_m: ATE RMSE of the early part aligned on its own, metres.
        rest_rmse_m: the rest's.
    """

    early_poses: int
    rest_poses: int
    early_scale: float
    rest_scale: float
    early_rmse_m: float
    rest_rmse_m: float

    @property
    def scale_ratio(self) -> float:
        """``early_scale / rest_scale``."""
        return self.early_scale / self.rest_scale

    @property
    def error_ratio(self) -> float:
        """``early_rmse_m / rest_rmse_m`` (infinite when the rest fits exactly and the early part does not)."""
        if self.rest_rmse_m > 0:
            return self.early_rmse_m / self.rest_rmse_m
        return 1.0 if self.early_rmse_m == 0 else float("inf")


def split_point(poses: int, early: int = EARLY_POSES) -> int:
    """Poses of the early part: ``early``, or half of ``poses`` when there are fewer than ``2 * early``."""
    return min(early, poses // 2)


def early_map(reference: Trajectory, estimate: Trajectory, method: AlignMethod,
              early: int = EARLY_POSES) -> EarlyMapResult | None:
    """Compare the early part of an associated estimate (matched pose for pose with ``reference``, time order)
    with the rest, each aligned on its own by ``method`` (``sim3`` or ``se3``; ``none`` compares the raw poses).
    ``None`` when either part would have fewer than :data:`MIN_PART_POSES` poses or cannot be aligned (all its
    estimated positions the same)."""
    n = len(estimate)
    k = split_point(n, early)
    if k < MIN_PART_POSES or n - k < MIN_PART_POSES:
        return None
    parts = []
    for idx in (np.arange(k), np.arange(k, n)):
        ref, est = reference.subset(idx), estimate.subset(idx)
        try:
            alignment = align(ref, est, method)
        except InputError:  # its estimated positions all the same
            return None
        parts.append((alignment.scale, float(ate(ref, alignment.apply(est)).stats.rmse)))
    (s_early, e_early), (s_rest, e_rest) = parts
    return EarlyMapResult(k, n - k, float(s_early), float(s_rest), e_early, e_rest)
