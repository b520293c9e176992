"""Records of benchmark runs: one run's evaluation (:class:`RunRecord`) and a table row over runs
(:class:`BenchRow`), shared by ``vslam bench`` and its ORB-SLAM3 peer runs."""

from __future__ import annotations

import json
import logging
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from vslam.bench.suite import SuiteEntry
from vslam.errors import InputError
from vslam.trajectory.evaluate import EvalOptions, evaluate_files
from vslam.trajectory.io import detect_format

log = logging.getLogger(__name__)

#: one run may take at most this long (seconds) before it is stopped and counted as failed
RUN_TIMEOUT_S = 3600.0


@dataclass(frozen=True)
class RunRecord:
    """One run (or one evaluation of a given estimate) of a suite entry.

    Attributes:
        entry: the entry's name.
        run: 1-based run number.
        ok: whether the run finished and was evaluated.
        error: one-line reason when not ``ok``.
        metrics: ``Evaluation.to_json()`` headline values (``ate_rmse_m``, ``rpe_trans_rmse_m``, ...).
        summary: the run's ``summary.json`` (empty for estimate-only entries).
        wall_s: wall-clock seconds of the ``vslam run`` process (``None`` for estimate-only entries).
        out_dir: the run's output folder (``None`` for estimate-only entries).
    """

    entry: str
    run: int
    ok: bool
    error: str | None = None
    metrics: dict[str, Any] = field(default_factory=dict)
    summary: dict[str, Any] = field(default_factory=dict)
    wall_s: float | None = None
    out_dir: str | None = None


@dataclass(frozen=True)
class BenchRow:
    """An entry's runs aggregated: one table row. ``None`` values are shown as ``-``.

    Attributes:
        name: sequence (entry) name.
        mode: run mode.
        align: evaluation alignment.
        runs: runs attempted; failed: runs that failed.
        frames: frames of the sequence (median over runs).
        tracked_pct: ``[median, min, max]`` of frames_tracked / frames, percent.
        tracked_after_init_pct: median of frames_tracked_after_init / (frames - initialized_at_frame), percent
            (frames from the one that completed initialization on).
        ate_m: ``[median, min, max]`` of the ATE RMSE, metres.
        rpe_trans_m: median of the RPE translation RMSE, metres.
        rpe_rot_deg: median of the RPE rotation RMSE, degrees.
        scale: median Sim3 scale.
        early_scale: ``[median, min, max]`` over runs of the early map's scale ratio (the first 200 poses, or
            half of a shorter run, against the rest, each aligned on its own: :mod:`vslam.trajectory.early_map`).
        early_error: ``[median, min, max]`` of its ATE ratio.
        track_ms_median: median over runs of the per-frame tracking time median, ms.
        track_ms_p95: median over runs of the per-frame tracking time 95th percentile, ms.
        frame_ms_median: median over runs of the per-frame median of tracking plus the mapping work done in
            line (keyframe insertion, applying the back end's results, waiting for the mapper): the time the
            tracking thread spends on a frame, ms.
        frame_ms_p95: the same for the 95th percentile, ms.
        fps: median over runs of frames / wall time of the whole run.
        feed_fps: median over runs of frames / feed time (first frame fed to the return of the last track
            call: the final refinement excluded).
        dropped_pct: median over runs of frames_dropped / frames_arrived in live-camera mode (``vslam run
            --realtime``), percent; ``None`` for runs that do not report dropped frames (the peer).
        finish_s: median over runs of the final refinement's time (``Slam.finish``), seconds.
        peak_rss_mb: largest peak resident memory over runs, MB.
        errors: distinct failure messages.
        init_frame_max: the latest frame (0-based) at which a run completed initialization, over runs.
        ate_path_pct: ``[median, min, max]`` of the ATE RMSE over the length of the ground-truth path of the
            matched poses, percent.
        frame_ms_max: the costliest frame of any run (tracking plus the mapping work done in line), ms.
        track_ms_p95_ratio_max: the largest per-run ratio of the tracking time's 95th percentile to its median.
        system: ``vslam`` (ours) or ``peer`` (ORB-SLAM3).
        peer_of: for a peer row, the name of the entry it was run on.
        version: for a peer row, what ran (``pyorbslam3 0.1.1``), shown instead of the commit.
    """

    name: str
    mode: str
    align: str
    runs: int
    failed: int
    frames: float | None
    tracked_pct: list[float] | None
    tracked_after_init_pct: float | None
    ate_m: list[float] | None
    rpe_trans_m: float | None
    rpe_rot_deg: float | None
    scale: float | None
    track_ms_median: float | None
    track_ms_p95: float | None
    peak_rss_mb: float | None
    errors: list[str]
    frame_ms_median: float | None = None
    frame_ms_p95: float | None = None
    fps: float | None = None
    feed_fps: float | None = None
    dropped_pct: float | None = None
    finish_s: float | None = None
    early_scale: list[float] | None = None
    early_error: list[float] | None = None
    init_frame_max: int | None = None
    ate_path_pct: list[float] | None = None
    frame_ms_max: float | None = None
    track_ms_p95_ratio_max: float | None = None
    system: str = "vslam"
    peer_of: str | None = None
    version: str | None = None


# --------------------------------------------------------------------------------------------- evaluation


def _options(entry: SuiteEntry, frames: int | None) -> EvalOptions:
    return EvalOptions(align=entry.align, max_dt=entry.max_dt, kitti=entry.kitti, frames=frames)


def reference_times(entry: SuiteEntry, reference: Path) -> Path | None:
    """``times.txt`` of the entry's KITTI sequence when ``reference`` is a KITTI poses file (which has no
    timestamps: without them the poses would be paired by index, wrong as soon as the first frames are not
    tracked); otherwise ``None``."""
    if entry.path is None or not (entry.path / "times.txt").is_file():
        return None
    try:
        return entry.path / "times.txt" if detect_format(reference) == "kitti" else None
    except (InputError, OSError):
        return None


def _headline(evaluation: dict[str, Any]) -> dict[str, Any]:
    keys = (
        "ate_rmse_m",
        "ate_median_m",
        "ate_max_m",
        "rpe_trans_rmse_m",
        "rpe_rot_rmse_deg",
        "scale",
        "matched",
        "estimate_poses",
        "reference_poses",
        "reference_path_m",
        "kitti_t_err_pct",
        "kitti_r_err_deg_per_100m",
        "early_scale_ratio",
        "early_error_ratio",
    )
    return {k: evaluation[k] for k in keys if k in evaluation}


def evaluate_estimate(entry: SuiteEntry) -> RunRecord:
    """Evaluate an estimate-only entry."""
    assert entry.estimate is not None and entry.groundtruth is not None
    try:
        result = evaluate_files(
            entry.groundtruth,
            entry.estimate,
            _options(entry, entry.frames),
            allow_duplicates=entry.allow_duplicates,
        )
    except InputError as exc:
        return RunRecord(entry.name, 1, False, error=str(exc))
    summary: dict[str, Any] = {}
    if entry.frames is not None:
        summary = {"frames": entry.frames, "frames_tracked": result.association.estimate_poses}
    return RunRecord(entry.name, 1, True, metrics=_headline(result.to_json()), summary=summary)


def collect_run(entry: SuiteEntry, run: int, out_dir: Path, wall_s: float | None = None) -> RunRecord:
    """Read a finished run's folder (``summary.json``, ``trajectory.tum``, ground truth) and evaluate it."""
    summary_path = out_dir / "summary.json"
    summary: dict[str, Any] = {}
    try:
        summary = json.loads(summary_path.read_text(encoding="utf-8"))
        if not isinstance(summary, dict):
            raise ValueError("not a JSON object")
    except FileNotFoundError:
        return RunRecord(
            entry.name, run, False, f"{summary_path}: missing", wall_s=wall_s, out_dir=str(out_dir)
        )
    except ValueError as exc:
        return RunRecord(
            entry.name, run, False, f"{summary_path}: {exc}", wall_s=wall_s, out_dir=str(out_dir)
        )
    gt = entry.groundtruth or out_dir / "groundtruth.tum"
    if not gt.exists():
        return RunRecord(
            entry.name,
            run,
            False,
            "no ground truth (neither groundtruth: nor groundtruth.tum)",
            summary=summary,
            wall_s=wall_s,
            out_dir=str(out_dir),
        )
    frames = summary.get("frames")
    try:
        result = evaluate_files(
            gt,
            out_dir / "trajectory.tum",
            _options(entry, frames if isinstance(frames, int) and frames > 0 else None),
            reference_times=reference_times(entry, gt),
            allow_duplicates=entry.allow_duplicates,
        )
    except InputError as exc:
        return RunRecord(
            entry.name, run, False, str(exc), summary=summary, wall_s=wall_s, out_dir=str(out_dir)
        )
    return RunRecord(
        entry.name,
        run,
        True,
        metrics=_headline(result.to_json()),
        summary=summary,
        wall_s=wall_s,
        out_dir=str(out_dir),
    )


# --------------------------------------------------------------------------------------------- aggregation


def _values(records: list[RunRecord], get) -> list[float]:
    out = []
    for r in records:
        try:
            v = get(r)
        except (KeyError, TypeError, ZeroDivisionError):
            continue
        if v is not None and np.isfinite(v):
            out.append(float(v))
    return out


def _med(values: list[float]) -> float | None:
    return float(np.median(values)) if values else None


def _spread(values: list[float]) -> list[float] | None:
    return [float(np.median(values)), min(values), max(values)] if values else None


def aggregate(entry: SuiteEntry, records: list[RunRecord]) -> BenchRow:
    """One table row from an entry's runs (failed runs count in ``failed`` only)."""
    ok = [r for r in records if r.ok]

    def tracked(r: RunRecord) -> float:
        return 100.0 * r.summary["frames_tracked"] / r.summary["frames"]

    def tracked_after_init(r: RunRecord) -> float:
        d = r.summary
        after = d.get("frames_tracked_after_init", d["frames_tracked"])  # older summaries lack the key
        return 100.0 * after / (d["frames"] - d["initialized_at_frame"])

    def dropped(r: RunRecord) -> float | None:
        d = r.summary
        if d.get("frames_dropped") is None:
            return None
        arrived = d.get("frames_arrived", d["frames"] + d["frames_dropped"])
        return 100.0 * d["frames_dropped"] / arrived

    def ate_path(r: RunRecord) -> float:
        return 100.0 * r.metrics["ate_rmse_m"] / r.metrics["reference_path_m"]

    def p95_over_median(r: RunRecord) -> float:
        return r.summary["track_ms_p95"] / r.summary["track_ms_median"]

    init_frames = _values(ok, lambda r: r.summary["initialized_at_frame"])
    mode = "eval" if entry.estimate_only else entry.mode
    if any(r.summary.get("realtime") for r in ok):
        mode += ", paced"
    return BenchRow(
        name=entry.name,
        mode=mode,
        align=entry.align,
        runs=len(records),
        failed=len(records) - len(ok),
        frames=_med(_values(ok, lambda r: r.summary["frames"])),
        tracked_pct=_spread(_values(ok, tracked)),
        tracked_after_init_pct=_med(_values(ok, tracked_after_init)),
        ate_m=_spread(_values(ok, lambda r: r.metrics["ate_rmse_m"])),
        rpe_trans_m=_med(_values(ok, lambda r: r.metrics["rpe_trans_rmse_m"])),
        rpe_rot_deg=_med(_values(ok, lambda r: r.metrics["rpe_rot_rmse_deg"])),
        scale=_med(_values(ok, lambda r: r.metrics["scale"])),
        track_ms_median=_med(_values(ok, lambda r: r.summary["track_ms_median"])),
        track_ms_p95=_med(_values(ok, lambda r: r.summary["track_ms_p95"])),
        peak_rss_mb=max(_values(ok, lambda r: r.summary["peak_rss_mb"]), default=None),
        errors=sorted({r.error for r in records if r.error}),
        frame_ms_median=_med(_values(ok, lambda r: r.summary.get("frame_ms_median"))),
        frame_ms_p95=_med(_values(ok, lambda r: r.summary.get("frame_ms_p95"))),
        fps=_med(_values(ok, lambda r: r.summary.get("fps"))),
        feed_fps=_med(_values(ok, lambda r: r.summary.get("feed_fps"))),
        dropped_pct=_med(_values(ok, dropped)),
        finish_s=_med(_values(ok, lambda r: r.summary.get("finish_s"))),
        early_scale=_spread(_values(ok, lambda r: r.metrics["early_scale_ratio"])),
        early_error=_spread(_values(ok, lambda r: r.metrics["early_error_ratio"])),
        init_frame_max=int(max(init_frames)) if init_frames else None,
        ate_path_pct=_spread(_values(ok, ate_path)),
        frame_ms_max=max(_values(ok, lambda r: r.summary.get("frame_ms_max")), default=None),
        track_ms_p95_ratio_max=max(_values(ok, p95_over_median), default=None),
    )
