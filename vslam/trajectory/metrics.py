"""Trajectory accuracy metrics on associated (and aligned) pose pairs.

* ATE, the absolute trajectory error (Sturm et al., "A benchmark for the evaluation of RGB-D SLAM systems",
  IROS 2012): the distance between each ground-truth position and the aligned estimated position.
* RPE, the relative pose error (same paper): for pose pairs ``(i, j)`` ``delta`` apart (in frames or in metres
  of ground-truth path), ``E_ij = (Q_i^-1 Q_j)^-1 (P_i^-1 P_j)`` with ``Q`` the ground truth and ``P`` the
  estimate; its translation norm and its rotation angle.
* The KITTI odometry metric (Geiger et al., "Are we ready for autonomous driving? The KITTI vision benchmark
  suite", CVPR 2012, and its devkit description): for every 10th frame as a start and each segment length of
  100, 200, ..., 800 m of ground-truth path, the relative pose error over the segment divided by its length,
  averaged over all segments: translation in %, rotation in degrees per 100 m.
* The tracked fraction: tracked frames / frames of the sequence.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal

import numpy as np

from vslam.errors import InputError
from vslam.trajectory.io import Trajectory
from vslam.transforms import invert_pose, rotation_angle

RpeUnit = Literal["frames", "m"]
KITTI_LENGTHS: tuple[float, ...] = (100.0, 200.0, 300.0, 400.0, 500.0, 600.0, 700.0, 800.0)
KITTI_STEP_FRAMES = 10
#: relative tolerance of the path distance of RPE pairs in metres with ``all_pairs``
DEFAULT_REL_TOL = 0.1


@dataclass(frozen=True)
class ErrorStats:
    """Summary statistics of a set of non-negative errors (population ``std``, ``sse`` the sum of squares)."""

    rmse: float
    mean: float
    median: float
    std: float
    min: float
    max: float
    sse: float
    count: int

    @staticmethod
    def of(errors: np.ndarray) -> ErrorStats:
        """Statistics of ``errors (K,)``; ``K >= 1``."""
        e = np.asarray(errors, dtype=float)
        if e.size == 0:
            raise ValueError("no errors to summarize")
        sse = float(np.sum(e * e))
        return ErrorStats(
            rmse=float(np.sqrt(sse / e.size)),
            mean=float(np.mean(e)),
            median=float(np.median(e)),
            std=float(np.std(e)),
            min=float(np.min(e)),
            max=float(np.max(e)),
            sse=sse,
            count=int(e.size),
        )

    def to_json(self) -> dict[str, float | int]:
        """A plain dict of the fields."""
        return dict(self.__dict__)


@dataclass(frozen=True, eq=False)
class AteResult:
    """Absolute trajectory error.

    Attributes:
        stats: statistics of ``errors``, metres (ground-truth units).
        errors: ``(M,)`` distance between each ground-truth position and the aligned estimated one.
        timestamps: ``(M,)`` seconds, the estimated poses' timestamps.
    """

    stats: ErrorStats
    errors: np.ndarray
    timestamps: np.ndarray


@dataclass(frozen=True, eq=False)
class RpeResult:
    """Relative pose error over pose pairs ``delta`` apart.

    Attributes:
        translation: statistics of ``translation_errors``, metres.
        rotation: statistics of ``rotation_errors``, degrees.
        translation_errors: ``(K,)`` translation norm of each relative error ``E_ij``.
        rotation_errors: ``(K,)`` rotation angle of each ``E_ij``, degrees.
        pairs: ``(K, 2)`` int indices ``(i, j)`` into the associated trajectories.
        delta: the pair distance, in ``unit``.
        unit: ``frames`` or ``m`` (metres of ground-truth path).
        all_pairs: whether every pose started a pair (otherwise pairs are consecutive and do not overlap).
    """

    translation: ErrorStats
    rotation: ErrorStats
    translation_errors: np.ndarray
    rotation_errors: np.ndarray
    pairs: np.ndarray
    delta: float
    unit: RpeUnit
    all_pairs: bool


@dataclass(frozen=True)
class KittiResult:
    """The KITTI odometry metric.

    Attributes:
        translation_pct: mean translation error over all segments, percent of the segment length.
        rotation_deg_per_100m: mean rotation error over all segments, degrees per 100 m.
        segments: number of segments averaged.
        per_length: for each segment length (metres) with segments, ``(translation %, rotation deg/100 m,
            segment count)``.
    """

    translation_pct: float
    rotation_deg_per_100m: float
    segments: int
    per_length: dict[float, tuple[float, float, int]]

    def to_json(self) -> dict[str, object]:
        """A plain dict; per-length entries keyed by the length in metres as a string."""
        return {
            "translation_pct": self.translation_pct,
            "rotation_deg_per_100m": self.rotation_deg_per_100m,
            "segments": self.segments,
            "per_length": {
                f"{length:g}": {"translation_pct": t, "rotation_deg_per_100m": r, "segments": n}
                for length, (t, r, n) in self.per_length.items()
            },
        }


def _check_pairs(reference: Trajectory, estimate: Trajectory) -> None:
    if len(reference) != len(estimate):
        raise ValueError(f"trajectories must be associated: {len(reference)} vs {len(estimate)} poses")


def ate(reference: Trajectory, aligned_estimate: Trajectory) -> AteResult:
    """ATE of an associated, aligned estimate (translation part)."""
    _check_pairs(reference, aligned_estimate)
    if len(reference) == 0:
        raise InputError("no matched poses: cannot compute the ATE")
    errors = np.linalg.norm(reference.positions - aligned_estimate.positions, axis=1)
    return AteResult(ErrorStats.of(errors), errors, aligned_estimate.timestamps)


def path_distances(trajectory: Trajectory) -> np.ndarray:
    """``(N,)`` cumulative path length from the first pose to each pose."""
    if len(trajectory) == 0:
        return np.zeros(0)
    steps = np.linalg.norm(np.diff(trajectory.positions, axis=0), axis=1)
    return np.concatenate([[0.0], np.cumsum(steps)])


def rpe_pairs(
    reference: Trajectory, delta: float, unit: RpeUnit, all_pairs: bool, rel_tol: float = DEFAULT_REL_TOL
) -> np.ndarray:
    """``(K, 2)`` index pairs ``(i, j)``, ``i < j``, ``delta`` apart in frames or in metres of ground-truth
    path.

    Without ``all_pairs`` the pairs are consecutive: each starts where the previous ended, and in metres it
    ends at the first pose at least ``delta`` along the path. With ``all_pairs`` every pose starts a pair; in
    metres its end is the pose whose path distance is nearest to ``delta`` (the earlier on a tie), kept when
    within ``rel_tol * delta`` of it.
    """
    n = len(reference)
    if delta <= 0:
        raise InputError(f"the RPE delta must be positive, got {delta}")
    if unit == "frames":
        d = int(delta)
        if d != delta:
            raise InputError(f"a delta in frames must be a whole number, got {delta}")
        starts = np.arange(0, n - d) if all_pairs else np.arange(0, n - d, d)
        return np.stack([starts, starts + d], axis=1).astype(int).reshape(-1, 2)
    if unit != "m":
        raise InputError(f"unknown RPE unit '{unit}' (frames or m)")
    dist = path_distances(reference)
    target = dist + delta
    upper = np.searchsorted(dist, target, side="left")  # first j with dist[j] >= dist[i] + delta
    if not all_pairs:
        pairs = []
        i = 0
        while i < n and upper[i] < n:
            pairs.append((i, int(upper[i])))
            i = int(upper[i])
        return np.asarray(pairs, dtype=int).reshape(-1, 2)
    idx = np.arange(n)
    # the last pose before the target, moved back to the first pose at that same distance, but after i
    lower = np.searchsorted(dist, dist[np.clip(upper - 1, 0, n - 1)], side="left")
    lower = np.maximum(lower, idx + 1)
    has_lower = upper - 1 > idx
    has_upper = upper < n
    err_lower = np.where(has_lower, np.abs(dist[np.clip(lower, 0, n - 1)] - target), np.inf)
    err_upper = np.where(has_upper, np.abs(dist[np.clip(upper, 0, n - 1)] - target), np.inf)
    end = np.where(err_lower <= err_upper, lower, upper)
    ok = np.minimum(err_lower, err_upper) <= rel_tol * delta
    return np.stack([idx[ok], end[ok]], axis=1).astype(int).reshape(-1, 2)


def relative_errors(reference: Trajectory, estimate: Trajectory, pairs: np.ndarray) -> np.ndarray:
    """``(K, 4, 4)`` relative pose errors ``E_ij = (Q_i^-1 Q_j)^-1 (P_i^-1 P_j)`` for the index ``pairs``."""
    i, j = pairs[:, 0], pairs[:, 1]
    q = reference.poses
    p = estimate.poses
    delta_ref = invert_pose(q[i]) @ q[j]
    delta_est = invert_pose(p[i]) @ p[j]
    return invert_pose(delta_ref) @ delta_est


def rpe(
    reference: Trajectory,
    aligned_estimate: Trajectory,
    delta: float = 1,
    unit: RpeUnit = "frames",
    all_pairs: bool = False,
    rel_tol: float = DEFAULT_REL_TOL,
) -> RpeResult:
    """RPE of an associated estimate (aligned, so that a Sim3 scale is applied) over pairs ``delta`` apart."""
    _check_pairs(reference, aligned_estimate)
    pairs = rpe_pairs(reference, delta, unit, all_pairs, rel_tol)
    if pairs.shape[0] == 0:
        raise InputError(
            f"no pose pairs {delta:g} {unit} apart among the {len(reference)} matched poses: "
            "cannot compute the RPE"
        )
    e = relative_errors(reference, aligned_estimate, pairs)
    trans = np.linalg.norm(e[:, :3, 3], axis=1)
    rot = np.degrees(rotation_angle(e[:, :3, :3]))
    return RpeResult(
        ErrorStats.of(trans), ErrorStats.of(rot), trans, rot, pairs, float(delta), unit, all_pairs
    )


def kitti_metric(
    reference: Trajectory,
    estimate: Trajectory,
    lengths: tuple[float, ...] = KITTI_LENGTHS,
    step: int = KITTI_STEP_FRAMES,
) -> KittiResult | None:
    """The KITTI odometry metric of an associated estimate; ``None`` when the ground truth is too short for
    the shortest segment length.

    For each start frame ``f`` (every ``step``-th) and each length ``L``, the segment ends at the first frame
    ``l`` whose ground-truth path distance exceeds that of ``f`` by more than ``L``; the segment's error is
    ``(P_f^-1 P_l)^-1 (Q_f^-1 Q_l)``, its translation norm and rotation angle divided by ``L``.
    """
    _check_pairs(reference, estimate)
    n = len(reference)
    dist = path_distances(reference)
    per_length: dict[float, tuple[float, float, int]] = {}
    all_t: list[np.ndarray] = []
    all_r: list[np.ndarray] = []
    starts = np.arange(0, n, step)
    for length in lengths:
        last = np.searchsorted(dist, dist[starts] + length, side="right")  # first l with dist[l] > d_f + L
        ok = last < n
        if not np.any(ok):
            continue
        f, lst = starts[ok], last[ok]
        delta_ref = invert_pose(reference.poses[f]) @ reference.poses[lst]
        delta_est = invert_pose(estimate.poses[f]) @ estimate.poses[lst]
        err = invert_pose(delta_est) @ delta_ref
        t_err = np.linalg.norm(err[:, :3, 3], axis=1) / length
        r_err = rotation_angle(err[:, :3, :3]) / length
        per_length[float(length)] = (
            float(np.mean(t_err) * 100.0),
            float(np.degrees(np.mean(r_err)) * 100.0),
            int(t_err.size),
        )
        all_t.append(t_err)
        all_r.append(r_err)
    if not all_t:
        return None
    t_all = np.concatenate(all_t)
    r_all = np.concatenate(all_r)
    return KittiResult(
        translation_pct=float(np.mean(t_all) * 100.0),
        rotation_deg_per_100m=float(np.degrees(np.mean(r_all)) * 100.0),
        segments=int(t_all.size),
        per_length=per_length,
    )


def tracked_fraction(tracked: int, frames: int) -> float:
    """Tracked frames over the sequence's frames, in [0, 1]."""
    if frames <= 0:
        raise InputError(f"the number of frames must be positive, got {frames}")
    return min(1.0, tracked / frames)
