"""``vslam bench [SUITE]``: run ``vslam run`` on each sequence of a suite N times, evaluate, print a table.

Each run is its own process (``python -m vslam run PATH --out DIR --no-viewer --seed K ...``); runs are
interleaved across the sequences (run 1 of every sequence, then run 2, ...) so that machine-load drift affects
all alike. A run writes ``trajectory.tum``, ``summary.json`` and, when the dataset has one,
``groundtruth.tum`` into its folder; the bench evaluates ``trajectory.tum`` against the entry's
``groundtruth`` (or that ``groundtruth.tum``) with the entry's alignment. Entries with ``estimate:`` are
evaluated only. Cells over several runs are ``median [min-max]``. The table, with the commit, its dirty flag
and the date, is written to ``docs/benchmarks.md``.

Peer comparison (``--peer-python PY``): entries whose sequence the ORB-SLAM3 peer script knows
(``run_peer.py`` in ``../shared/peer``: TUM fr3/teddy mono or RGB-D, KITTI 07 mono, from its ``../data``) also
run the peer, as its own process ``PY run_peer.py --sequence S --mode M --runs 1 --no-realtime --out DIR``,
the same number of times, interleaved with our runs (ours run k, peer run k, next entry, ...). The peer is a
separate GPL tool: it is only ever run as a command, never imported. Its full trajectory
(``traj_full_tum.txt``) is evaluated with our evaluator, against the entry's ground truth (or the dataset's
ground truth over the fed frames, read by our own readers), with the entry's alignment and association window,
like our runs (a KITTI poses file as ``groundtruth`` gets the timestamps of the sequence's ``times.txt``, for
ours and the peer alike); its row in the table is ``ORB-SLAM3 (peer)`` under ours, with the our/peer ratios of
the ATE median and the track ms median. Frames are fed flat out to both by default (``vslam run`` does not
pace); ``--peer-realtime`` paces the peer at the dataset rate instead. A peer run that fails is counted in its
row's failures and never stops the bench.
"""

from __future__ import annotations

import argparse
import datetime as dt
import json
import logging
import os
import subprocess
import sys
import time
from pathlib import Path

from vslam.bench_peer import (
    DEFAULT_PEER_SCRIPT,
    PEER_NAME,
    PEER_SEQUENCES,
    PeerConfig,
    aggregate_peer,
    execute_peer_run,
    peer_sequence,
    ratios,
)
from vslam.bench_records import RUN_TIMEOUT_S, BenchRow, RunRecord, aggregate, collect_run, evaluate_estimate
from vslam.bench_suite import DEFAULT_SUITE, REPO_ROOT, SuiteEntry, load_suite
from vslam.errors import InputError

log = logging.getLogger(__name__)

DEFAULT_RUNS = 3
DEFAULT_TABLE = REPO_ROOT / "docs" / "benchmarks.md"
DEFAULT_OUT = Path("out") / "bench"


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
    "| RPE trans m / rot deg | track ms median | track ms p95 | frame ms median / p95 | fps | peak MB "
    "| runs (failed) | commit |"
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
            f"| {r.name} | {r.mode} | {r.align} | {frames} | {tracked} | {_range(r.ate_m, 4)} | {rpe} "
            f"| {_f(r.track_ms_median, 1)} | {_f(r.track_ms_p95, 1)} | {_frame_ms(r)} | {_f(r.fps, 1)} "
            f"| {_f(r.peak_rss_mb, 0)} "
            f"| {r.runs} ({r.failed}) |{f' {_ratio_cell(rows, i)} |' if with_peer else ''} "
            f"{r.version if r.system == 'peer' and r.version else commit} |"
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
    notes = [f"- {f'{r.peer_of}, {PEER_NAME}' if r.system == 'peer' else r.name}: {e}" for r in rows for e in r.errors]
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
        "run's median and p95); frame ms: tracking plus the mapping work done in line on the tracking thread "
        "(keyframe insertion, triangulation, fusion; bundle adjustment runs in a worker process), i.e. the "
        "time the tracking thread spends per frame; fps: frames / wall time of the whole run (median over "
        "runs); peak MB: largest peak resident memory. Mode `eval`: a given estimate, evaluated only.",
        "",
    ]
    peer_rows = [r for r in rows if r.system == "peer"]
    if peer_rows:
        text += [
            f"{PEER_NAME}: ORB-SLAM3 ({peer_rows[0].version}, run by `../shared/peer/run_peer.py` in its own "
            "environment, never imported) on the same frames, each run interleaved with ours; its full "
            "trajectory is evaluated by our evaluator with the same ground truth, alignment and association. "
            f"Mode `unpaced`: frames fed as fast as possible, as `vslam run` does (`--no-realtime`); `paced`: at "
            "the dataset rate. Tracked: frames in ORB-SLAM3's state OK; track ms: its track call (ORB extraction "
            "included, image decoding not); peak MB: the peer's process tree. "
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
    peer = parser.add_argument_group("ORB-SLAM3 peer comparison (a separate tool, run as a command)")
    peer.add_argument(
        "--peer-python",
        metavar="PATH",
        help="python of the peer's venv (e.g. ~/venvs/vslam-peer/bin/python): also run ORB-SLAM3 on the entries "
        "that run_peer.py knows, interleaved with our runs",
    )
    peer.add_argument(
        "--peer-script",
        default=str(DEFAULT_PEER_SCRIPT),
        metavar="PATH",
        help="the peer's run_peer.py (default: ../shared/peer/run_peer.py beside the repository)",
    )
    peer.add_argument(
        "--peer-realtime",
        action="store_true",
        help="feed the peer at the dataset rate (default: flat out, --no-realtime, as vslam run is fed)",
    )
    peer.add_argument("--peer-vocab", metavar="FILE", help="run_peer.py --vocab (default: its own default)")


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


def run_suite(
    entries: list[SuiteEntry],
    runs: int | None,
    out_root: Path,
    peer: PeerConfig | None = None,
    peer_records: dict[str, list[RunRecord]] | None = None,
) -> dict[str, list[RunRecord]]:
    """All runs of all entries, interleaved; estimate-only entries are evaluated once. With ``peer``, the
    entries that the peer knows also run the peer right after each of our runs (its records go to
    ``peer_records``, by entry name)."""
    records: dict[str, list[RunRecord]] = {e.name: [] for e in entries}
    with_peer = [] if peer is None else [e for e in entries if peer_sequence(e, peer) is not None]
    if peer_records is not None:
        peer_records.update({e.name: [] for e in with_peer})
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
                if peer is not None and e in with_peer:
                    prec = execute_peer_run(e, k, out_root, peer)
                    if not prec.ok:
                        log.warning("%s peer run %d: %s", e.name, k, prec.error)
                    if peer_records is not None:
                        peer_records[e.name].append(prec)
    return records


def peer_config(args: argparse.Namespace) -> PeerConfig | None:
    """The peer options, checked (``None`` without ``--peer-python``)."""
    if not args.peer_python:
        return None
    python = Path(args.peer_python).expanduser()
    script = Path(args.peer_script).expanduser()
    if not script.is_absolute() and not script.exists():
        script = REPO_ROOT / script
    if not (python.is_file() and os.access(python, os.X_OK)):
        raise InputError("--peer-python is not an executable file", path=python)
    if not script.is_file():
        raise InputError("--peer-script: no such file", path=script)
    vocab = None if args.peer_vocab is None else Path(args.peer_vocab).expanduser().resolve()
    return PeerConfig(python=python, script=script.resolve(), realtime=args.peer_realtime, vocab=vocab)


def main(args: argparse.Namespace) -> int:
    """Run ``vslam bench``; prints the table; returns 0 (1 when every run failed)."""
    if args.runs is not None and args.runs < 1:
        raise InputError(f"--runs must be at least 1, got {args.runs}")
    suite = Path(args.suite)
    entries = select(load_suite(suite), args.only)
    if not entries:
        raise InputError("no suite entry has its inputs present: nothing to benchmark", path=suite)
    out_root = Path(args.out)
    peer = peer_config(args)
    if peer is not None:
        unknown = [e.name for e in entries if peer_sequence(e, peer) is None]
        if unknown:
            log.warning("no peer run for %s: run_peer.py does not know the sequence (it knows %s under %s)",
                        ", ".join(unknown), ", ".join(PEER_SEQUENCES), peer.data)
    peer_records: dict[str, list[RunRecord]] = {}
    records = run_suite(entries, args.runs, out_root, peer, peer_records)
    rows = []
    for e in entries:
        rows.append(aggregate(e, records[e.name]))
        if peer is not None and e.name in peer_records:
            rows.append(aggregate_peer(e, peer_records[e.name], peer))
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
    if peer is not None:
        ours = {r.name: r for r in rows if r.system != "peer"}
        results["peer"] = {
            "python": str(peer.python),
            "script": str(peer.script),
            "realtime": peer.realtime,
            "runs": {name: [r.__dict__ for r in recs] for name, recs in peer_records.items()},
            "ratios": {r.peer_of: ratios(ours[r.peer_of], r) for r in rows if r.system == "peer"},
        }
    (out_root / "results.json").write_text(json.dumps(results, indent=2) + "\n", encoding="utf-8")
    if not args.no_table:
        path = Path(args.table)
        path.parent.mkdir(parents=True, exist_ok=True)
        path.write_text(benchmarks_markdown(table, commit, suite, rows), encoding="utf-8")
        print(f"wrote {path}")
    all_failed = all(r.failed == r.runs for r in rows if r.system != "peer")
    return 1 if all_failed else 0
