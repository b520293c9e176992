"""The whole evaluation of an estimated trajectory: associate, align, measure; and its JSON-ready result."""

from __future__ import annotations

import logging
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from vslam.errors import InputError
from vslam.trajectory.align import Alignment, AlignMethod, align
from vslam.trajectory.associate import DEFAULT_MAX_DT, Association, associate
from vslam.trajectory.early_map import EarlyMapResult, early_map
from vslam.trajectory.io import Format, Trajectory, read_trajectory
from vslam.trajectory.metrics import (
    AteResult,
    KittiResult,
    RpeResult,
    RpeUnit,
    ate,
    kitti_metric,
    rpe,
    tracked_fraction,
)

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class EvalOptions:
    """How to evaluate.

    Attributes:
        align: ``sim3`` (monocular: scale unknown), ``se3`` or ``none``.
        max_dt: largest timestamp difference of an associated pair, seconds.
        interpolate: interpolate the ground truth at the estimated timestamps instead of taking the nearest
            pose.
        one_to_one: a ground-truth pose serves at most one estimated pose.
        align_first: estimate the alignment from the first N associated poses only (``None``: all).
        rpe_delta: distance of RPE pose pairs, in ``rpe_unit``.
        rpe_unit: ``frames`` or ``m``.
        rpe_all_pairs: every pose starts an RPE pair (otherwise consecutive, non-overlapping pairs).
        kitti: also compute the KITTI odometry metric.
        frames: number of frames of the sequence, for the tracked fraction (``None``: not reported).
    """

    align: AlignMethod = "sim3"
    max_dt: float = DEFAULT_MAX_DT
    interpolate: bool = False
    one_to_one: bool = False
    align_first: int | None = None
    rpe_delta: float = 1.0
    rpe_unit: RpeUnit = "frames"
    rpe_all_pairs: bool = False
    kitti: bool = False
    frames: int | None = None


@dataclass(frozen=True, eq=False)
class Evaluation:
    """The result of :func:`evaluate`.

    Attributes:
        options: the options used.
        association: the matched pose pairs (ground truth and raw estimate).
        alignment: the similarity applied to the estimate.
        aligned: the matched estimated poses after alignment, in the ground truth's world frame.
        ate: absolute trajectory error.
        rpe: relative pose error.
        kitti: the KITTI odometry metric (``None`` when not asked for or the ground truth is too short).
        tracked_fraction: estimated poses / ``options.frames`` (``None`` without ``frames``).
        early: the first 200 matched poses (half of them when fewer than 400) against the rest, each part
            aligned on its own (:mod:`vslam.trajectory.early_map`); ``None`` when a part is too short.
        sources: file names of the ground truth and the estimate, when read from files.
    """

    options: EvalOptions
    association: Association
    alignment: Alignment
    aligned: Trajectory
    ate: AteResult
    rpe: RpeResult
    kitti: KittiResult | None
    tracked_fraction: float | None
    early: EarlyMapResult | None = None
    sources: dict[str, str] = field(default_factory=dict)

    def to_json(self) -> dict[str, Any]:
        """A JSON-serializable dict: flat headline keys plus the full statistics."""
        a, r = self.ate.stats, self.rpe
        out: dict[str, Any] = {
            "ate_rmse_m": a.rmse,
            "ate_mean_m": a.mean,
            "ate_median_m": a.median,
            "ate_std_m": a.std,
            "ate_min_m": a.min,
            "ate_max_m": a.max,
            "rpe_trans_rmse_m": r.translation.rmse,
            "rpe_trans_mean_m": r.translation.mean,
            "rpe_trans_median_m": r.translation.median,
            "rpe_trans_max_m": r.translation.max,
            "rpe_rot_rmse_deg": r.rotation.rmse,
            "rpe_rot_mean_deg": r.rotation.mean,
            "rpe_rot_median_deg": r.rotation.median,
            "rpe_rot_max_deg": r.rotation.max,
            "rpe_delta": r.delta,
            "rpe_unit": r.unit,
            "rpe_all_pairs": r.all_pairs,
            "rpe_pairs": r.translation.count,
            "scale": self.alignment.scale,
            "align": self.alignment.method,
            "align_pairs": self.alignment.pairs,
            "matched": self.association.matched,
            "estimate_poses": self.association.estimate_poses,
            "reference_poses": self.association.reference_poses,
            "reference_path_m": self.association.reference.path_length(),
            "unmatched_estimate_poses": self.association.unmatched_estimate,
            "max_dt_s": self.association.max_dt,
            "interpolated": self.association.interpolated,
            "alignment_matrix": self.alignment.matrix.tolist(),
            "ate": a.to_json(),
            "rpe_trans": r.translation.to_json(),
            "rpe_rot_deg": r.rotation.to_json(),
        }
        if self.kitti is not None:
            out["kitti_t_err_pct"] = self.kitti.translation_pct
            out["kitti_r_err_deg_per_100m"] = self.kitti.rotation_deg_per_100m
            out["kitti"] = self.kitti.to_json()
        if self.tracked_fraction is not None:
            out["frames"] = self.options.frames
            out["tracked_fraction"] = self.tracked_fraction
        if self.early is not None:
            e = self.early
            out["early_scale_ratio"] = e.scale_ratio
            out["early_error_ratio"] = e.error_ratio
            out["early_map"] = {"early_poses": e.early_poses, "rest_poses": e.rest_poses,
                                "early_scale": e.early_scale, "rest_scale": e.rest_scale,
                                "early_ate_rmse_m": e.early_rmse_m, "rest_ate_rmse_m": e.rest_rmse_m}
        if self.sources:
            out["sources"] = dict(self.sources)
        return out

    def summary_lines(self) -> list[str]:
        """Human-readable lines for the terminal."""
        a, r, asc = self.ate.stats, self.rpe, self.association
        lines = [
            f"matched {asc.matched} of {asc.estimate_poses} estimated poses "
            f"({asc.unmatched_estimate} without ground truth; ground truth has {asc.reference_poses})",
            f"alignment {self.alignment.method} from {self.alignment.pairs} pairs, "
            f"scale {self.alignment.scale:.6f}",
            f"ATE  rmse {a.rmse:.6f} m  mean {a.mean:.6f}  median {a.median:.6f}  std {a.std:.6f}  "
            f"max {a.max:.6f}",
            f"RPE  ({r.delta:g} {r.unit}, {r.translation.count} pairs)  "
            f"trans rmse {r.translation.rmse:.6f} m  rot rmse {r.rotation.rmse:.6f} deg",
        ]
        if self.kitti is not None:
            lines.append(
                f"KITTI  t_err {self.kitti.translation_pct:.4f} %  "
                f"r_err {self.kitti.rotation_deg_per_100m:.4f} deg/100m  ({self.kitti.segments} segments)"
            )
        if self.early is not None:
            e = self.early
            lines.append(
                f"early map  first {e.early_poses} poses / the {e.rest_poses} after, each aligned alone: "
                f"scale ratio {e.scale_ratio:.3f}, ATE {e.early_rmse_m:.6f} / {e.rest_rmse_m:.6f} m "
                f"(ratio {e.error_ratio:.2f})"
            )
        if self.tracked_fraction is not None:
            lines.append(f"tracked {100.0 * self.tracked_fraction:.1f} % of {self.options.frames} frames")
        return lines


def evaluate(
    reference: Trajectory,
    estimate: Trajectory,
    options: EvalOptions | None = None,
    names: tuple[str, str] = ("ground truth", "estimate"),
) -> Evaluation:
    """Associate ``estimate`` with ``reference`` (the ground truth), align it and compute the metrics.

    Raises :class:`InputError` when either trajectory has fewer than two poses or too few poses match.
    """
    opts = options or EvalOptions()
    for traj, name in zip((reference, estimate), names, strict=True):
        if len(traj) < 2:
            raise InputError(f"has only {len(traj)} pose: at least 2 are needed to evaluate", path=name)
    asc = associate(reference, estimate, opts.max_dt, opts.interpolate, one_to_one=opts.one_to_one)
    if asc.matched < 2:
        raise InputError(
            f"only {asc.matched} estimated pose matches the ground truth within {opts.max_dt} s "
            f"({names[1]} vs {names[0]}): at least 2 are needed"
        )
    alignment = align(asc.reference, asc.estimate, opts.align, opts.align_first)
    aligned = alignment.apply(asc.estimate)
    kitti = kitti_metric(asc.reference, aligned) if opts.kitti else None
    if opts.kitti and kitti is None:
        log.warning("the ground truth is shorter than 100 m: no KITTI metric")
    tracked = None if opts.frames is None else tracked_fraction(asc.estimate_poses, opts.frames)
    return Evaluation(
        options=opts,
        association=asc,
        alignment=alignment,
        aligned=aligned,
        ate=ate(asc.reference, aligned),
        rpe=rpe(asc.reference, aligned, opts.rpe_delta, opts.rpe_unit, opts.rpe_all_pairs),
        kitti=kitti,
        tracked_fraction=tracked,
        early=early_map(asc.reference, asc.estimate, opts.align),
    )


def evaluate_files(
    reference_path: str | Path,
    estimate_path: str | Path,
    options: EvalOptions | None = None,
    reference_format: Format | None = None,
    estimate_format: Format | None = None,
    reference_times: str | Path | None = None,
    estimate_times: str | Path | None = None,
    allow_duplicates: bool = False,
) -> Evaluation:
    """Read both files and :func:`evaluate` them."""
    ref = read_trajectory(reference_path, reference_format, reference_times, allow_duplicates)
    est = read_trajectory(estimate_path, estimate_format, estimate_times, allow_duplicates)
    names = (str(reference_path), str(estimate_path))
    result = evaluate(ref, est, options, names)
    return Evaluation(**{**result.__dict__, "sources": {"ground_truth": names[0], "estimate": names[1]}})
