"""The Markdown table of ``vslam bench`` and the ``docs/benchmarks.md`` page around it."""

from __future__ import annotations

import datetime as dt
import subprocess
from pathlib import Path

from vslam.bench.peer import PEER_NAME, ratios
from vslam.bench.records import BenchRow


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
    "| RPE trans m / rot deg | early map: scale / ATE ratio | track ms median | track ms p95 "
    "| frame ms median / p95 | feed fps | dropped % "
    "| finish s | peak MB | runs (failed) | commit |"
)


#: the column added before ``commit`` when the table has peer rows
PEER_COLUMN = "ours / peer: ATE, track ms"


def _ratio_cell(rows: list[BenchRow], i: int) -> str:
    """The ratio cell of row ``i``: on a peer row, our row of the same entry divided by it."""
    r = rows[i]
    if r.system != "peer":
        return ""
    ours = next((o for o in rows if o.system != "peer" and o.name == r.peer_of), None)
    if ours is None:
        return "-"
    q = ratios(ours, r)
    return f"{_f(q['ate'], 2)}, {_f(q['track_ms'], 2)}"


def _frame_ms(r: BenchRow) -> str:
    if r.system == "peer":  # its mapping runs in other threads: the track call is the tracking thread's time
        return f"{_f(r.track_ms_median, 1)} / {_f(r.track_ms_p95, 1)}"
    return f"{_f(r.frame_ms_median, 1)} / {_f(r.frame_ms_p95, 1)}"


def _early(r: BenchRow) -> str:
    if r.early_scale is None or r.early_error is None:
        return "-"
    return f"{_range(r.early_scale, 2)} / {_range(r.early_error, 2)}"


def markdown_table(rows: list[BenchRow], commit: str) -> str:
    """The Markdown table of the rows; with peer rows, it has the ``ours / peer`` column."""
    with_peer = any(r.system == "peer" for r in rows)
    header = TABLE_HEADER.replace(" | commit |", f" | {PEER_COLUMN} | commit |") if with_peer else TABLE_HEADER
    lines = [header, "|" + "---|" * header.count(" | ") + "---|"]
    for i, r in enumerate(rows):
        tracked = _range(r.tracked_pct, 1)
        if r.tracked_after_init_pct is not None:
            tracked += f" ({r.tracked_after_init_pct:.1f})"
        rpe = "-" if r.rpe_trans_m is None else f"{r.rpe_trans_m:.4f} / {_f(r.rpe_rot_deg, 3)}"
        frames = "-" if r.frames is None else f"{r.frames:.0f}"
        lines.append(
            f"| {r.name} | {r.mode} | {r.align} | {frames} | {tracked} | {_range(r.ate_m, 4)} | {rpe} | {_early(r)} "
            f"| {_f(r.track_ms_median, 1)} | {_f(r.track_ms_p95, 1)} | {_frame_ms(r)} | {_f(r.feed_fps, 1)} "
            f"| {_f(r.dropped_pct, 1)} | {_f(r.finish_s, 1)} | {_f(r.peak_rss_mb, 0)} "
            f"| {r.runs} ({r.failed}) |{f' {_ratio_cell(rows, i)} |' if with_peer else ''} "
            f"{r.version if r.system == 'peer' and r.version else commit} |"
        )
    return "\n".join(lines)


def _row_label(r: BenchRow) -> str:
    """A row's name outside the main table: ``<entry>, ORB-SLAM3 (peer)`` for a peer row."""
    return f"{r.peer_of}, {PEER_NAME}" if r.system == "peer" else r.name


WORST_CASE_HEADER = (
    "| sequence | runs | initialized by frame (latest) | ATE % of path, median [min-max] "
    "| track ms p95 / median (largest) | costliest frame ms |"
)


def worst_case_table(rows: list[BenchRow]) -> str:
    """The Markdown table of each row's worst run: the latest initialization, the ATE against the path
    length, the largest tracking p95 / median ratio and the costliest frame (the stress suite's acceptance,
    issue 10)."""
    lines = [WORST_CASE_HEADER, "|" + "---|" * WORST_CASE_HEADER.count(" | ") + "---|"]
    for r in rows:
        init = "-" if r.init_frame_max is None else str(r.init_frame_max)
        lines.append(
            f"| {_row_label(r)} | {r.runs} ({r.failed}) | {init} | {_range(r.ate_path_pct, 2)} "
            f"| {_f(r.track_ms_p95_ratio_max, 2)} | {_f(r.frame_ms_max, 0)} |"
        )
    return "\n".join(lines)


def git_commit(repo: Path | None = None) -> str:
    """``git rev-parse --short HEAD`` of ``repo`` (default: the working directory) plus ``-dirty`` when tracked
    files have changes; ``unknown`` without git."""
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


def benchmarks_markdown(
    table: str, commit: str, suite: Path, rows: list[BenchRow], root: Path | None = None
) -> str:
    """The content of ``docs/benchmarks.md``; the suite is named relative to ``root`` (default: the working
    directory) when it lies under it."""
    date = dt.datetime.now(dt.UTC).strftime("%Y-%m-%d %H:%M UTC")
    notes = [f"- {_row_label(r)}: {e}" for r in rows for e in r.errors]
    try:
        suite_name = suite.resolve().relative_to((Path.cwd() if root is None else root).resolve())
    except ValueError:
        suite_name = suite
    text = [
        "# Benchmarks",
        "",
        f"Generated by `vslam bench {suite_name}` on {date}, commit `{commit}`"
        + (" (uncommitted changes)." if commit.endswith("-dirty") else "."),
        "",
        "ATE: RMSE of the translation error after the listed Umeyama alignment, median [min-max] over runs; "
        "RPE: RMSE over consecutive frames (median over runs); early map: the first 200 matched poses (half of "
        "them when fewer than 400) and the poses after them, each part aligned on its own: its alignment scale "
        "over the rest's, and its ATE over the rest's, median [min-max] over runs (1 and 1: the early map holds; "
        "`vslam.trajectory.early_map`); tracked %: frames tracked / frames "
        "(in parentheses: after initialization); track ms: per-frame tracking time (median over runs of each "
        "run's median and p95); frame ms: tracking plus the mapping work done in line on the tracking thread "
        "(keyframe insertion, applying the back end's results, waiting for the mapper; triangulation, fusion "
        "and bundle adjustment run in a worker process), i.e. the "
        "time the tracking thread spends per frame; feed fps: frames fed / feed time, the wall time from the "
        "first frame fed to the return of the last track call (image reading included, the final refinement "
        "excluded; median over runs); dropped %: frames dropped / frames arrived in paced mode (`vslam run "
        "--realtime`: frames arrive at the dataset rate and the tracker takes the newest one when it is free), "
        "`-` where not measured; finish s: the final refinement (bundle adjustment after the last frame), "
        "median over runs; peak MB: largest peak resident memory. Mode `eval`: a given estimate, evaluated "
        "only; `paced`: `vslam bench --realtime`, fed at the dataset rate; otherwise `vslam run` as it feeds a "
        "file: each frame as soon as the tracker is free, after waiting for the keyframe being mapped at most "
        "as long as a camera at the dataset rate would leave (`--flat-out` in an entry's `extra_args`: never).",
        "",
    ]
    peer_rows = [r for r in rows if r.system == "peer"]
    if peer_rows:
        text += [
            f"{PEER_NAME}: ORB-SLAM3 ({peer_rows[0].version}, run by `../shared/peer/run_peer.py` in its own "
            "environment, never imported) on the same frames, each run interleaved with ours; its full "
            "trajectory is evaluated by our evaluator with the same ground truth, alignment and association. "
            "Mode `unpaced`: frames fed as fast as possible (`--no-realtime`); `paced`: at the dataset rate "
            "(after each frame it waits for the next frame's time; it never drops a frame, so its dropped % is "
            "`-`). Tracked: frames in ORB-SLAM3's state OK; "
            "track ms: its track call (ORB extraction included, image decoding not); feed fps: frames / the wall "
            "time of its frame loop (image reading included, shutdown excluded); peak MB: the peer's process "
            "tree. "
            f"`{PEER_COLUMN}`: our median ATE and median track ms divided by the peer's (below 1: ours is "
            "better / faster). Timings vary by about 30 % between runs.",
            "",
        ]
    text += [
        table,
        "",
    ]
    if notes:
        text += ["Failures:", "", *notes, ""]
    return "\n".join(text)
