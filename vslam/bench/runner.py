"""The runs of ``vslam bench``: one ``vslam run`` process per run, interleaved over the entries (and the values
of a sweep) and with the peer's runs; entry selection. :mod:`vslam.bench.ray_runner` runs the same runs as Ray
tasks."""

from __future__ import annotations

import logging
import os
import signal
import subprocess
import sys
import time
from dataclasses import dataclass, replace
from pathlib import Path

from vslam.bench.peer import PeerConfig, execute_peer_run, peer_sequence
from vslam.bench.records import RUN_TIMEOUT_S, RunRecord, collect_run, evaluate_estimate
from vslam.bench.suite import SuiteEntry
from vslam.bench.sweep import Setting, Sweep
from vslam.errors import InputError

log = logging.getLogger(__name__)

DEFAULT_RUNS = 3


@dataclass(frozen=True)
class RunSpec:
    """One run of a bench: an entry, the run's number and, in a sweep, the setting it runs with."""

    entry: SuiteEntry
    """The suite entry (one that runs ``vslam run``, not an estimate-only one)."""
    run: int
    """1-based run number; the run's seed is ``run - 1``."""
    setting: Setting | None = None
    """The swept :class:`SlamConfig` field value of the run, or ``None`` outside a sweep."""

    @property
    def row(self) -> str:
        """The name of the run's table row (and of its records in ``results.json``)."""
        return row_name(self.entry, self.setting)


def row_name(entry: SuiteEntry, setting: Setting | None = None) -> str:
    """``name``, or ``name [KEY=VALUE]`` for a setting of a sweep."""
    return entry.name if setting is None else f"{entry.name} [{setting.label}]"


def run_dir(out_root: Path, entry: SuiteEntry, run: int, setting: Setting | None = None) -> Path:
    """The output folder of a run: ``OUT/<entry>/run<k>``, or ``OUT/<entry>/<KEY>=<VALUE>/run<k>`` in a sweep."""
    base = out_root / entry.name
    if setting is not None:
        base = base / setting.folder
    return (base / f"run{run}").resolve()


def runs_of(entry: SuiteEntry, runs: int | None) -> int:
    """How many times an entry runs: ``runs`` (``--runs``), else its own ``runs:``, else :data:`DEFAULT_RUNS`."""
    return runs or entry.runs or DEFAULT_RUNS


def plan(entries: list[SuiteEntry], runs: int | None, sweep: Sweep | None = None) -> list[RunSpec]:
    """The runs of the entries that run ``vslam run``, in the bench's order: run 1 of every entry (each entry's
    settings in the sweep's order), then run 2, ..."""
    to_run = [e for e in entries if not e.estimate_only]
    settings: tuple[Setting | None, ...] = (None,) if sweep is None else sweep.settings
    most = max((runs_of(e, runs) for e in to_run), default=0)
    return [RunSpec(e, k, s) for k in range(1, most + 1) for e in to_run if k <= runs_of(e, runs) for s in settings]


def run_command(
    entry: SuiteEntry,
    run: int,
    out_dir: Path,
    realtime: bool = False,
    setting: Setting | None = None,
    parent_pid: int | None = None,
) -> list[str]:
    """The ``vslam run`` command line of one run (``realtime``: with ``--realtime``, the live-camera mode). With a
    ``setting`` or a ``parent_pid`` it goes through :mod:`vslam.bench.launch` (``--set KEY=VALUE``, ``--parent-pid
    PID``)."""
    assert entry.path is not None
    launch: list[str] = ["-m", "vslam"]
    if setting is not None or parent_pid is not None:
        launch = ["-m", "vslam.bench.launch"]
        if setting is not None:
            launch += ["--set", setting.argument]
        if parent_pid is not None:
            launch += ["--parent-pid", str(parent_pid)]
    cmd = [
        sys.executable,
        *launch,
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
    if entry.edit is not None:
        cmd += entry.edit.arguments()
    return cmd + list(entry.extra_args)


def _run_env() -> dict[str, str]:
    """The environment of a run: this one, with the folder that holds the running ``vslam`` package added to
    ``PYTHONPATH``, so that ``python -m vslam`` finds the package even when it is not installed (a checkout in
    the run's working directory still comes first)."""
    here = str(Path(__file__).resolve().parents[2])
    old = os.environ.get("PYTHONPATH")
    return {**os.environ, "PYTHONPATH": here if not old else here + os.pathsep + old}


def _run_process(cmd: list[str], cwd: Path | None, isolate: bool) -> subprocess.CompletedProcess[str]:
    """Run ``cmd`` with its output captured (:class:`subprocess.TimeoutExpired` after :data:`RUN_TIMEOUT_S`).
    ``isolate``: as the leader of a new process group, which is killed as a whole when the run times out or the
    wait is interrupted (a Ray task being cancelled), back-end worker included."""
    if not isolate:
        return subprocess.run(cmd, capture_output=True, text=True, timeout=RUN_TIMEOUT_S, cwd=cwd, env=_run_env())
    with subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, cwd=cwd,
                          env=_run_env(), process_group=0) as proc:
        try:
            out, err = proc.communicate(timeout=RUN_TIMEOUT_S)
        except BaseException:
            try:
                os.killpg(proc.pid, signal.SIGKILL)
            except ProcessLookupError:
                pass
            proc.wait()
            raise
        return subprocess.CompletedProcess(cmd, proc.returncode, out, err)


def execute_run(
    entry: SuiteEntry,
    run: int,
    out_root: Path,
    cwd: Path | None = None,
    realtime: bool = False,
    setting: Setting | None = None,
    isolate: bool = False,
) -> RunRecord:
    """Run ``vslam run`` once in its own process (in ``cwd``, default the working directory; ``realtime``: in
    live-camera mode; ``setting``: with that :class:`SlamConfig` field value) and evaluate its output. ``isolate``
    (a Ray task): the run ends with this process, in its own process group (see :mod:`vslam.bench.launch`)."""
    out_dir = run_dir(out_root, entry, run, setting)
    out_dir.mkdir(parents=True, exist_ok=True)
    cmd = run_command(entry, run, out_dir, realtime, setting, os.getpid() if isolate else None)
    if setting is not None:
        entry = replace(entry, name=row_name(entry, setting))
    log.info("run %d of %s: %s", run, entry.name, " ".join(cmd))
    start = time.perf_counter()
    try:
        proc = _run_process(cmd, cwd, isolate)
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


def row_names(entries: list[SuiteEntry], sweep: Sweep | None = None) -> list[str]:
    """The names of the table rows of our runs, in table order: each entry's, or in a sweep each entry's for every
    setting (estimate-only entries: one row, without a setting)."""
    if sweep is None:
        return [e.name for e in entries]
    return [e.name if e.estimate_only else row_name(e, s) for e in entries
            for s in ((None,) if e.estimate_only else sweep.settings)]


def run_suite(
    entries: list[SuiteEntry],
    runs: int | None,
    out_root: Path,
    peer: PeerConfig | None = None,
    peer_records: dict[str, list[RunRecord]] | None = None,
    cwd: Path | None = None,
    realtime: bool = False,
    sweep: Sweep | None = None,
) -> dict[str, list[RunRecord]]:
    """All runs of all entries, interleaved (:func:`plan`), by row name (:func:`row_names`); estimate-only entries
    are evaluated once. With ``peer``, the entries that the peer knows also run the peer right after each of our
    runs (its records go to ``peer_records``, by entry name). Our runs run in ``cwd`` (default: the working
    directory), with ``vslam run --realtime`` when ``realtime``, over the settings of ``sweep``."""
    if peer is not None and sweep is not None:
        raise InputError("--sweep does not run the ORB-SLAM3 peer (it has no SlamConfig): drop --peer-python")
    records: dict[str, list[RunRecord]] = {name: [] for name in row_names(entries, sweep)}
    with_peer = [] if peer is None else [e for e in entries if peer_sequence(e, peer) is not None]
    if peer_records is not None:
        peer_records.update({e.name: [] for e in with_peer})
    for e in entries:
        if e.estimate_only:
            records[e.name].append(evaluate_estimate(e))
    for spec in plan(entries, runs, sweep):
        e, k = spec.entry, spec.run
        if spec.setting is None:
            rec = execute_run(e, k, out_root, cwd=cwd, realtime=realtime)
        else:
            rec = execute_run(e, k, out_root, cwd=cwd, realtime=realtime, setting=spec.setting)
        if not rec.ok:
            log.warning("%s run %d: %s", spec.row, k, rec.error)
        records[spec.row].append(rec)
        if peer is not None and e in with_peer:
            prec = execute_peer_run(e, k, out_root, peer)
            if not prec.ok:
                log.warning("%s peer run %d: %s", e.name, k, prec.error)
            if peer_records is not None:
                peer_records[e.name].append(prec)
    return records
