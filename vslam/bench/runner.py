"""The runs of ``vslam bench``: one ``vslam run`` process per run, interleaved over the entries and with the
peer's runs; entry selection."""

from __future__ import annotations

import logging
import os
import subprocess
import sys
import time
from pathlib import Path

from vslam.bench.peer import PeerConfig, execute_peer_run, peer_sequence
from vslam.bench.records import RUN_TIMEOUT_S, RunRecord, collect_run, evaluate_estimate
from vslam.bench.suite import SuiteEntry
from vslam.errors import InputError

log = logging.getLogger(__name__)

DEFAULT_RUNS = 3


def run_command(entry: SuiteEntry, run: int, out_dir: Path, realtime: bool = False) -> list[str]:
    """The ``vslam run`` command line of one run (``realtime``: with ``--realtime``, the live-camera mode)."""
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
    if realtime:
        cmd.append("--realtime")
    return cmd + list(entry.extra_args)


def _run_env() -> dict[str, str]:
    """The environment of a run: this one, with the folder that holds the running ``vslam`` package added to
    ``PYTHONPATH``, so that ``python -m vslam`` finds the package even when it is not installed (a checkout in
    the run's working directory still comes first)."""
    here = str(Path(__file__).resolve().parents[2])
    old = os.environ.get("PYTHONPATH")
    return {**os.environ, "PYTHONPATH": here if not old else here + os.pathsep + old}


def execute_run(
    entry: SuiteEntry, run: int, out_root: Path, cwd: Path | None = None, realtime: bool = False
) -> RunRecord:
    """Run ``vslam run`` once in its own process (in ``cwd``, default the working directory; ``realtime``: in
    live-camera mode) and evaluate its output."""
    out_dir = (out_root / entry.name / f"run{run}").resolve()
    out_dir.mkdir(parents=True, exist_ok=True)
    cmd = run_command(entry, run, out_dir, realtime)
    log.info("run %d of %s: %s", run, entry.name, " ".join(cmd))
    start = time.perf_counter()
    try:
        proc = subprocess.run(
            cmd, capture_output=True, text=True, timeout=RUN_TIMEOUT_S, cwd=cwd, env=_run_env()
        )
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
    cwd: Path | None = None,
    realtime: bool = False,
) -> dict[str, list[RunRecord]]:
    """All runs of all entries, interleaved; estimate-only entries are evaluated once. With ``peer``, the
    entries that the peer knows also run the peer right after each of our runs (its records go to
    ``peer_records``, by entry name). Our runs run in ``cwd`` (default: the working directory), with
    ``vslam run --realtime`` when ``realtime``."""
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
                rec = execute_run(e, k, out_root, cwd=cwd, realtime=realtime)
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
