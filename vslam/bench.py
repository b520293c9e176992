"""``vslam bench [SUITE]``: run ``vslam run`` on each sequence of a suite N times, evaluate, print a table.

Each run is its own process (``python -m vslam run PATH --out DIR --no-viewer --seed K ...``); runs are
interleaved across the sequences (run 1 of every sequence, then run 2, ...) so that machine-load drift affects
all alike. A run writes ``trajectory.tum``, ``summary.json`` and, when the dataset has one,
``groundtruth.tum`` into its folder; the bench evaluates ``trajectory.tum`` against the entry's
``groundtruth`` (or that ``groundtruth.tum``) with the entry's alignment. Entries with ``estimate:`` are
evaluated only. Cells over several runs are ``median [min-max]``. The table, with the commit, its dirty flag
and the date, is written to ``docs/benchmarks.md``.
"""

from __future__ import annotations

import argparse
import datetime as dt
import json
import logging
import subprocess
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from vslam.bench_suite import DEFAULT_SUITE, REPO_ROOT, SuiteEntry, load_suite
from vslam.errors import InputError
from vslam.trajectory.evaluate import EvalOptions, evaluate_files

log = logging.getLogger(__name__)

DEFAULT_RUNS = 3
DEFAULT_TABLE = REPO_ROOT / "docs" / "benchmarks.md"
DEFAULT_OUT = Path("out") / "bench"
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
        tracked_after_init_pct: median of frames_tracked / (frames - initialized_at_frame), percent.
        ate_m: ``[median, min, max]`` of the ATE RMSE, metres.
        rpe_trans_m: median of the RPE translation RMSE, metres.
        rpe_rot_deg: median of the RPE rotation RMSE, degrees.
        scale: median Sim3 scale.
        track_ms_median: median over runs of the per-frame tracking time median, ms.
        track_ms_p95: median over runs of the per-frame tracking time 95th percentile, ms.
        peak_rss_mb: largest peak resident memory over runs, MB.
        errors: distinct failure messages.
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


# --------------------------------------------------------------------------------------------- evaluation


def _options(entry: SuiteEntry, frames: int | None) -> EvalOptions:
    return EvalOptions(align=entry.align, max_dt=entry.max_dt, kitti=entry.kitti, frames=frames)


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
        "kitti_t_err_pct",
        "kitti_r_err_deg_per_100m",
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


def run_command(entry: SuiteEntry, run: int, out_dir: Path) -> list[str]:
    """The ``vslam run`` command line of one run."""
    assert entry.path is not None
    cmd = [
        sys.executable,
        "-m",
        "vslam",
        "run",
        str(entry.path),
        "--out",
        str(out_dir),
        "--no-viewer",
        "--seed",
        str(run - 1),
        "--mode",
        entry.mode,
    ]
    if entry.camera is not None:
        cmd += ["--camera", str(entry.camera)]
    if entry.max_frames is not None:
        cmd += ["--max-frames", str(entry.max_frames)]
    return cmd + list(entry.extra_args)


def execute_run(entry: SuiteEntry, run: int, out_root: Path) -> RunRecord:
    """Run ``vslam run`` once in its own process and evaluate its output."""
    out_dir = out_root / entry.name / f"run{run}"
    out_dir.mkdir(parents=True, exist_ok=True)
    cmd = run_command(entry, run, out_dir)
    log.info("run %d of %s: %s", run, entry.name, " ".join(cmd))
    start = time.perf_counter()
    try:
        proc = subprocess.run(cmd, capture_output=True, text=True, timeout=RUN_TIMEOUT_S, cwd=REPO_ROOT)
    except subprocess.TimeoutExpired:
        return RunRecord(
            entry.name, run, False, f"timed out after {RUN_TIMEOUT_S:.0f} s", out_dir=str(out_dir)
        )
    wall = time.perf_counter() - start
    (out_dir / "run.log").write_text(proc.stdout + proc.stderr, encoding="utf-8")
    if proc.returncode != 0:
        lines = [ln for ln in proc.stderr.strip().splitlines() if ln.strip()]
        reason = lines[-1] if lines else f"exit code {proc.returncode}"
        return RunRecord(
            entry.name,
            run,
            False,
            f"vslam run failed ({proc.returncode}): {reason}",
            wall_s=wall,
            out_dir=str(out_dir),
        )
    return collect_run(entry, run, out_dir, wall)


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
        return 100.0 * d["frames_tracked"] / (d["frames"] - d["initialized_at_frame"])

    return BenchRow(
        name=entry.name,
        mode="eval" if entry.estimate_only else entry.mode,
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
    )


# --------------------------------------------------------------------------------------------- table


def _f(value: float | None, digits: int) -> str:
    return "-" if value is None else f"{value:.{digits}f}"


def _range(values: list[float] | None, digits: int) -> str:
    if values is None:
        return "-"
    med, lo, hi = values
    if lo == hi:
        return f"{med:.{digits}f}"
    return f"{med:.{digits}f} [{lo:.{digits}f}-{hi:.{digits}f}]"


TABLE_HEADER = (
    "| sequence | mode | align | frames | tracked % (after init) | ATE rmse m, median [min-max] "
    "| RPE trans m / rot deg | track ms median | track ms p95 | peak MB | runs (failed) | commit |"
)


def markdown_table(rows: list[BenchRow], commit: str) -> str:
    """The Markdown table of the rows."""
    lines = [TABLE_HEADER, "|" + "---|" * TABLE_HEADER.count(" | ") + "---|"]
    for r in rows:
        tracked = _range(r.tracked_pct, 1)
        if r.tracked_after_init_pct is not None:
            tracked += f" ({r.tracked_after_init_pct:.1f})"
        rpe = "-" if r.rpe_trans_m is None else f"{r.rpe_trans_m:.4f} / {_f(r.rpe_rot_deg, 3)}"
        frames = "-" if r.frames is None else f"{r.frames:.0f}"
        lines.append(
            f"| {r.name} | {r.mode} | {r.align} | {frames} | {tracked} | {_range(r.ate_m, 4)} | {rpe} "
            f"| {_f(r.track_ms_median, 1)} | {_f(r.track_ms_p95, 1)} | {_f(r.peak_rss_mb, 0)} "
            f"| {r.runs} ({r.failed}) | {commit} |"
        )
    return "\n".join(lines)


def git_commit(repo: Path = REPO_ROOT) -> str:
    """``git rev-parse --short HEAD`` plus ``-dirty`` when tracked files have changes; ``unknown`` without
    git."""
    try:
        head = subprocess.run(
            ["git", "rev-parse", "--short", "HEAD"],
            cwd=repo,
            capture_output=True,
            text=True,
            timeout=10,
            check=True,
        ).stdout.strip()
        status = subprocess.run(
            ["git", "status", "--porcelain", "--untracked-files=no"],
            cwd=repo,
            capture_output=True,
            text=True,
            timeout=10,
            check=True,
        ).stdout
    except (OSError, subprocess.SubprocessError):
        return "unknown"
    return head + ("-dirty" if status.strip() else "")


def benchmarks_markdown(table: str, commit: str, suite: Path, rows: list[BenchRow]) -> str:
    """The content of ``docs/benchmarks.md``."""
    date = dt.datetime.now(dt.UTC).strftime("%Y-%m-%d %H:%M UTC")
    notes = [f"- {r.name}: {e}" for r in rows for e in r.errors]
    try:
        suite_name = suite.resolve().relative_to(REPO_ROOT)
    except ValueError:
        suite_name = suite
    text = [
        "# Benchmarks",
        "",
        f"Generated by `vslam bench {suite_name}` on {date}, commit `{commit}`"
        + (" (uncommitted changes)." if commit.endswith("-dirty") else "."),
        "",
        "ATE: RMSE of the translation error after the listed Umeyama alignment, median [min-max] over runs; "
        "RPE: RMSE over consecutive frames (median over runs); tracked %: frames tracked / frames "
        "(in parentheses: after initialization); track ms: per-frame tracking time (median over runs of each "
        "run's median and p95); peak MB: largest peak resident memory. Mode `eval`: a given estimate, "
        "evaluated only.",
        "",
        table,
        "",
    ]
    if notes:
        text += ["Failures:", "", *notes, ""]
    return "\n".join(text)


# --------------------------------------------------------------------------------------------- command line


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Options of ``vslam bench``."""
    parser.add_argument(
        "suite", nargs="?", default=str(DEFAULT_SUITE), help="suite YAML (default: %(default)s)"
    )
    parser.add_argument(
        "--runs", type=int, help=f"runs per sequence (default: the entry's runs or {DEFAULT_RUNS})"
    )
    parser.add_argument(
        "--out", default=str(DEFAULT_OUT), help="output folder of the runs (default: %(default)s)"
    )
    parser.add_argument(
        "--table", default=str(DEFAULT_TABLE), help="Markdown file to write (default: %(default)s)"
    )
    parser.add_argument("--no-table", action="store_true", help="only print the table")
    parser.add_argument("--only", nargs="+", metavar="NAME", help="only these entries")


def select(entries: list[SuiteEntry], only: list[str] | None) -> list[SuiteEntry]:
    """The entries to run: ``only`` names (all must exist), without the ones whose inputs are missing."""
    if only:
        names = {e.name for e in entries}
        unknown = [n for n in only if n not in names]
        if unknown:
            raise InputError(
                f"unknown suite entries: {', '.join(unknown)} (have: {', '.join(sorted(names))})"
            )
        entries = [e for e in entries if e.name in only]
    kept = []
    for e in entries:
        missing = e.missing()
        if missing:
            log.warning("skipping %s: %s does not exist", e.name, missing[0])
        else:
            kept.append(e)
    return kept


def run_suite(entries: list[SuiteEntry], runs: int | None, out_root: Path) -> dict[str, list[RunRecord]]:
    """All runs of all entries, interleaved; estimate-only entries are evaluated once."""
    records: dict[str, list[RunRecord]] = {e.name: [] for e in entries}
    for e in entries:
        if e.estimate_only:
            records[e.name].append(evaluate_estimate(e))
    to_run = [e for e in entries if not e.estimate_only]
    most = max((runs or e.runs or DEFAULT_RUNS for e in to_run), default=0)
    for k in range(1, most + 1):
        for e in to_run:
            if k <= (runs or e.runs or DEFAULT_RUNS):
                rec = execute_run(e, k, out_root)
                if not rec.ok:
                    log.warning("%s run %d: %s", e.name, k, rec.error)
                records[e.name].append(rec)
    return records


def main(args: argparse.Namespace) -> int:
    """Run ``vslam bench``; prints the table; returns 0 (1 when every run failed)."""
    if args.runs is not None and args.runs < 1:
        raise InputError(f"--runs must be at least 1, got {args.runs}")
    suite = Path(args.suite)
    entries = select(load_suite(suite), args.only)
    if not entries:
        raise InputError("no suite entry has its inputs present: nothing to benchmark", path=suite)
    out_root = Path(args.out)
    records = run_suite(entries, args.runs, out_root)
    rows = [aggregate(e, records[e.name]) for e in entries]
    commit = git_commit()
    table = markdown_table(rows, commit)
    print(table)
    out_root.mkdir(parents=True, exist_ok=True)
    results = {
        "commit": commit,
        "suite": str(suite),
        "rows": [r.__dict__ for r in rows],
        "runs": {name: [r.__dict__ for r in recs] for name, recs in records.items()},
    }
    (out_root / "results.json").write_text(json.dumps(results, indent=2) + "\n", encoding="utf-8")
    if not args.no_table:
        path = Path(args.table)
        path.parent.mkdir(parents=True, exist_ok=True)
        path.write_text(benchmarks_markdown(table, commit, suite, rows), encoding="utf-8")
        print(f"wrote {path}")
    all_failed = all(r.failed == r.runs for r in rows)
    return 1 if all_failed else 0
