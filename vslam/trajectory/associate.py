"""Matching estimated poses to ground-truth poses by timestamp.

Each estimated pose is paired with the ground-truth pose nearest in time when the difference is at most
``max_dt`` seconds (default 20 ms: TUM ground truth is 100 Hz, the cameras 30 Hz); optionally the pairing is
made one-to-one (when two estimated poses have the same nearest ground-truth pose, the closer one keeps it).
Optionally the ground truth is instead *interpolated* at each estimated timestamp (linear position, slerp
rotation) between the two ground-truth poses that bracket it, when both are at most ``max_dt`` away.

Trajectories without timestamps (KITTI files read without ``times.txt``) are paired by index.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass

import numpy as np

from vslam.errors import InputError
from vslam.trajectory.io import Trajectory
from vslam.transforms import interpolate_poses

log = logging.getLogger(__name__)

DEFAULT_MAX_DT = 0.02


@dataclass(frozen=True, eq=False)
class Association:
    """Matched pairs of poses.

    Attributes:
        reference: ``M`` ground-truth poses, one per matched estimated pose (interpolated ones when
            ``interpolated``), with the estimate's timestamps when interpolated, otherwise their own.
        estimate: the ``M`` matched estimated poses, in time order.
        estimate_indices: ``(M,)`` int, index of each matched pose in the full estimate.
        reference_indices: ``(M,)`` int, index of the matched ground-truth pose (the earlier bracketing pose
        when
            interpolated).
        estimate_poses: number of poses in the full estimate.
        reference_poses: number of poses in the full ground truth.
        max_dt: the largest allowed time difference, seconds.
        interpolated: whether the ground truth was interpolated at the estimated timestamps.
    """

    reference: Trajectory
    estimate: Trajectory
    estimate_indices: np.ndarray
    reference_indices: np.ndarray
    estimate_poses: int
    reference_poses: int
    max_dt: float
    interpolated: bool

    @property
    def matched(self) -> int:
        """Number of matched pairs."""
        return int(self.estimate_indices.shape[0])

    @property
    def unmatched_estimate(self) -> int:
        """Estimated poses that had no ground truth."""
        return self.estimate_poses - self.matched


def _nearest(
    reference: np.ndarray, query: np.ndarray, max_dt: float, one_to_one: bool
) -> tuple[np.ndarray, np.ndarray]:
    """Nearest-timestamp pairs ``(query_idx, reference_idx)`` with ``|dt| <= max_dt`` (the earlier on a tie).

    With ``one_to_one`` a reference pose nearest to several queries is kept only by the closest of them.
    """
    right = np.clip(np.searchsorted(reference, query), 0, reference.shape[0] - 1)
    left = np.clip(right - 1, 0, reference.shape[0] - 1)
    use_left = np.abs(reference[left] - query) <= np.abs(reference[right] - query)
    ref_idx = np.where(use_left, left, right)
    dt = np.abs(reference[ref_idx] - query)
    ok = dt <= max_dt
    q_idx = np.nonzero(ok)[0]
    ref_idx, dt = ref_idx[ok], dt[ok]
    if not one_to_one:
        return q_idx, ref_idx
    order = np.lexsort((q_idx, dt, ref_idx))
    first = np.ones(order.shape[0], dtype=bool)
    first[1:] = ref_idx[order][1:] != ref_idx[order][:-1]
    keep = np.sort(order[first])
    return q_idx[keep], ref_idx[keep]


def _interpolate(
    reference: Trajectory, estimate: Trajectory, max_dt: float
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """``(est_idx, ref_lower_idx, interpolated poses)`` for estimated stamps bracketed closely enough."""
    rt, et = reference.timestamps, estimate.timestamps
    hi = np.searchsorted(rt, et, side="left")
    exact = (hi < rt.shape[0]) & (rt[np.clip(hi, 0, rt.shape[0] - 1)] == et)
    lo = np.where(exact, hi, hi - 1)
    inside = (lo >= 0) & (hi < rt.shape[0])
    lo_c = np.clip(lo, 0, rt.shape[0] - 1)
    hi_c = np.clip(hi, 0, rt.shape[0] - 1)
    close = (et - rt[lo_c] <= max_dt) & (rt[hi_c] - et <= max_dt)
    est_idx = np.nonzero(inside & close)[0]
    lo_i, hi_i = lo_c[est_idx], hi_c[est_idx]
    span = rt[hi_i] - rt[lo_i]
    alpha = np.where(span > 0, (et[est_idx] - rt[lo_i]) / np.where(span > 0, span, 1.0), 0.0)
    poses = interpolate_poses(reference.poses[lo_i], reference.poses[hi_i], alpha)
    return est_idx, lo_i, poses


def associate(
    reference: Trajectory,
    estimate: Trajectory,
    max_dt: float = DEFAULT_MAX_DT,
    interpolate: bool = False,
    offset: float = 0.0,
    one_to_one: bool = False,
) -> Association:
    """Pair ``estimate`` with ``reference`` (the ground truth); ``offset`` (s) is added to the estimated
    stamps.

    Every estimated pose gets the nearest ground-truth pose within ``max_dt``; with ``one_to_one`` a
    ground-truth pose serves only the closest of the estimated poses that have it as their nearest.

    Raises :class:`InputError` when nothing matches. Trajectories without timestamps are paired by index.
    """
    if max_dt < 0:
        raise InputError(f"--max-dt must not be negative, got {max_dt}")
    if not (reference.has_timestamps and estimate.has_timestamps):
        n = min(len(reference), len(estimate))
        if len(reference) != len(estimate):
            log.warning(
                "no timestamps: pairing by index, but the ground truth has %d poses and the estimate %d; "
                "using the first %d",
                len(reference),
                len(estimate),
                n,
            )
        idx = np.arange(n)
        return Association(
            reference.subset(idx),
            estimate.subset(idx),
            idx,
            idx,
            len(estimate),
            len(reference),
            max_dt,
            False,
        )
    stamps = estimate.timestamps + offset
    if interpolate:
        shifted = Trajectory(stamps, estimate.poses)
        est_idx, ref_idx, poses = _interpolate(reference, shifted, max_dt)
        ref = Trajectory(stamps[est_idx], poses)
    else:
        est_idx, ref_idx = _nearest(reference.timestamps, stamps, max_dt, one_to_one)
        ref = reference.subset(ref_idx)
    if est_idx.size == 0:
        raise InputError(
            f"no estimated pose is within {max_dt} s of a ground-truth pose (estimate "
            f"{estimate.timestamps[0]:.3f}..{estimate.timestamps[-1]:.3f} s, ground truth "
            f"{reference.timestamps[0]:.3f}..{reference.timestamps[-1]:.3f} s): no overlap in time"
        )
    result = Association(
        ref, estimate.subset(est_idx), est_idx, ref_idx, len(estimate), len(reference), max_dt, interpolate
    )
    log.info(
        "associated %d of %d estimated poses (%d without ground truth, max dt %.3f s%s)",
        result.matched,
        result.estimate_poses,
        result.unmatched_estimate,
        max_dt,
        ", interpolated" if interpolate else "",
    )
    return result
