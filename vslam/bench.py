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
import shutil
import signal
import subprocess
import sys
import time
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

import numpy as np

from vslam.bench_suite import DEFAULT_SUITE, REPO_ROOT, SuiteEntry, load_suite
from vslam.errors import InputError
from vslam.trajectory.evaluate import EvalOptions, evaluate_files
from vslam.trajectory.io import detect_format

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
        tracked_after_init_pct: median of frames_tracked_after_init / (frames - initialized_at_frame), percent
            (frames from the one that completed initialization on).
        ate_m: ``[median, min, max]`` of the ATE RMSE, metres.
        rpe_trans_m: median of the RPE translation RMSE, metres.
        rpe_rot_deg: median of the RPE rotation RMSE, degrees.
        scale: median Sim3 scale.
        track_ms_median: median over runs of the per-frame tracking time median, ms.
        track_ms_p95: median over runs of the per-frame tracking time 95th percentile, ms.
        peak_rss_mb: largest peak resident memory over runs, MB.
        errors: distinct failure messages.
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


# --------------------------------------------------------------------------------------------- peer (ORB-SLAM3)

#: the name of the peer's rows in the table
PEER_NAME = "ORB-SLAM3 (peer)"
#: default ``--peer-script``: the peer's runner beside the project (``../shared/peer``)
DEFAULT_PEER_SCRIPT = REPO_ROOT.parent / "shared" / "peer" / "run_peer.py"
#: the sequences that ``run_peer.py --sequence`` knows: folder under its ``../data`` -> (name, modes)
PEER_SEQUENCES: dict[str, tuple[str, tuple[str, ...]]] = {
    "tum_fr3_teddy": ("tum_fr3_teddy", ("mono", "rgbd")),
    "kitti_07/sequences/07": ("kitti_07", ("mono",)),
}
#: seconds added to ``RUN_TIMEOUT_S`` (given to ``run_peer.py --timeout``) before the peer is stopped
PEER_TIMEOUT_MARGIN_S = 300.0


@dataclass(frozen=True)
class PeerConfig:
    """How to run the peer.

    Attributes:
        python: the python of the peer's own virtual environment.
        script: ``run_peer.py``.
        realtime: feed the peer at the dataset rate (``run_peer.py`` without ``--no-realtime``); by default it
            is fed flat out, as ``vslam run`` is.
        vocab: ``run_peer.py --vocab`` (``None``: its default, the vocabulary of ``train_vocab.py``).
    """

    python: Path
    script: Path = DEFAULT_PEER_SCRIPT
    realtime: bool = False
    vocab: Path | None = None

    @property
    def data(self) -> Path:
        """The data folder that ``run_peer.py`` reads its named sequences from (``../data`` beside it)."""
        return self.script.resolve().parent.parent / "data"

    @property
    def pacing(self) -> str:
        """How the peer is fed, for the table."""
        return "paced" if self.realtime else "unpaced"


def peer_sequence(entry: SuiteEntry, peer: PeerConfig) -> str | None:
    """The ``run_peer.py --sequence`` name of an entry, or ``None`` when the peer does not know the entry's
    sequence and mode (or the entry is estimate-only)."""
    if entry.estimate_only or entry.path is None:
        return None
    try:
        rel = entry.path.resolve().relative_to(peer.data.resolve()).as_posix()
    except ValueError:
        return None
    known = PEER_SEQUENCES.get(rel)
    if known is None or entry.mode not in known[1]:
        return None
    return known[0]


def peer_command(entry: SuiteEntry, sequence: str, out_dir: Path, peer: PeerConfig) -> list[str]:
    """The ``run_peer.py`` command line of one peer run (one run, written under ``out_dir``)."""
    cmd = [
        str(peer.python),
        str(peer.script),
        "--sequence",
        sequence,
        "--mode",
        entry.mode,
        "--runs",
        "1",
        "--out",
        str(out_dir.resolve()),
        "--timeout",
        f"{RUN_TIMEOUT_S:.0f}",
    ]
    if not peer.realtime:
        cmd.append("--no-realtime")
    if entry.max_frames is not None:
        cmd += ["--max-frames", str(entry.max_frames)]
    if peer.vocab is not None:
        cmd += ["--vocab", str(peer.vocab)]
    return cmd


def _run_measured(cmd: list[str], log_path: Path, timeout_s: float) -> tuple[int | None, float, float | None]:
    """Run ``cmd`` (output to ``log_path``) in its own process group; ``(exit code or None on timeout, wall
    seconds, peak resident MB of the process and the children it waited for)``."""
    start = time.perf_counter()
    with log_path.open("w", encoding="utf-8") as logf:
        proc = subprocess.Popen(
            cmd, stdout=logf, stderr=subprocess.STDOUT, stdin=subprocess.DEVNULL, cwd=REPO_ROOT,
            start_new_session=True,
        )
        try:
            while True:
                pid, status, usage = os.wait4(proc.pid, os.WNOHANG)
                if pid:
                    break
                if time.perf_counter() - start > timeout_s:
                    os.killpg(proc.pid, signal.SIGKILL)
                    proc.wait()
                    return None, time.perf_counter() - start, None
                time.sleep(0.05)
        except BaseException:  # Ctrl-C: stop the peer's whole process group too
            if proc.returncode is None:
                try:
                    os.killpg(proc.pid, signal.SIGKILL)
                except ProcessLookupError:
                    pass
                proc.wait()
            raise
    proc.returncode = os.waitstatus_to_exitcode(status)
    return proc.returncode, time.perf_counter() - start, usage.ru_maxrss / 1024.0  # Linux: kB


def _last_line(path: Path) -> str | None:
    try:
        lines = [ln.strip() for ln in path.read_text(encoding="utf-8", errors="replace").splitlines()]
    except OSError:
        return None
    lines = [ln for ln in lines if ln]
    return lines[-1] if lines else None


def _read_json(path: Path) -> dict[str, Any]:
    data = json.loads(path.read_text(encoding="utf-8"))
    if not isinstance(data, dict):
        raise ValueError("not a JSON object")
    return data


def _fed_stamps(config_dir: Path) -> np.ndarray:
    """Timestamps of the frames the peer was fed (``frames_fed.tsv``: ``idx src_frame t image depth``)."""
    lines = (config_dir / "frames_fed.tsv").read_text(encoding="utf-8").splitlines()
    header = lines[0].split("\t") if lines else []
    if "t" not in header:
        raise ValueError(f"{config_dir / 'frames_fed.tsv'}: no 't' column")
    col = header.index("t")
    return np.array([float(ln.split("\t")[col]) for ln in lines[1:] if ln.strip()])


def peer_reference(entry: SuiteEntry, config_dir: Path, run_dir: Path) -> Path:
    """The ground truth to evaluate a peer run against: the entry's ``groundtruth``, or else the dataset's own
    ground truth over the span of the frames the peer was fed, read with our readers (as ``vslam run`` writes
    its ``groundtruth.tum``) and written to ``run_dir/groundtruth.tum``. Raises :class:`InputError` without
    one."""
    if entry.groundtruth is not None:
        return entry.groundtruth
    from vslam.camera import Camera
    from vslam.outputs import groundtruth_span
    from vslam.sources import open_sequence
    from vslam.trajectory.io import write_trajectory

    assert entry.path is not None
    sequence = open_sequence(
        entry.path, None if entry.camera is None else Camera.load(entry.camera), None, entry.max_frames
    )
    if sequence.groundtruth is None:
        raise InputError("no ground truth (neither groundtruth: nor one in the dataset)", path=entry.path)
    stamps = _fed_stamps(config_dir)
    if len(stamps) == 0:
        raise InputError("the peer was fed no frame", path=config_dir / "frames_fed.tsv")
    path = run_dir / "groundtruth.tum"
    write_trajectory(path, groundtruth_span(sequence.groundtruth, float(stamps.min()), float(stamps.max())), "tum")
    return path


def collect_peer_run(
    entry: SuiteEntry,
    run: int,
    out_dir: Path,
    wall_s: float | None = None,
    peak_rss_mb: float | None = None,
) -> RunRecord:
    """Read one finished ``run_peer.py --runs 1 --out OUT_DIR`` and evaluate its full trajectory with our
    evaluator.

    ``OUT_DIR/<config>/`` holds ``frames_fed.tsv``, ``summary.json`` (with ``pyorbslam3``, ``realtime``,
    ``vocab_md5`` and the runs' ``log_counts``) and ``run1/`` with ``summary.json`` (``frames``, ``frames_ok``,
    ``init_frame``, ``track_ms_median``, ``track_ms_p95``, ...), ``traj_full_tum.txt`` and ``ate.json`` (the
    peer's own evo figures, kept for reference). The record's summary uses our keys (``frames_tracked`` =
    frames in state OK, ``initialized_at_frame`` = the first OK frame) so that :func:`aggregate` applies."""

    def failed(error: str, summary: dict[str, Any] | None = None) -> RunRecord:
        return RunRecord(
            entry.name, run, False, error, summary=summary or {}, wall_s=wall_s, out_dir=str(out_dir)
        )

    configs = sorted(d for d in out_dir.glob("*") if (d / "frames_fed.tsv").is_file()) if out_dir.is_dir() else []
    if len(configs) != 1:
        reason = _last_line(out_dir / "run_peer.log")
        what = "no configuration folder" if not configs else f"{len(configs)} configuration folders"
        return failed(f"peer: {what} in {out_dir}" + (f" ({reason})" if reason else ""))
    config_dir = configs[0]
    run_dir = config_dir / "run1"
    try:
        raw = _read_json(run_dir / "summary.json")
        frames, ok = int(raw["frames"]), int(raw["frames_ok"])
    except FileNotFoundError:
        reason = _last_line(run_dir / "log.txt")
        return failed("peer run failed: no run1/summary.json" + (f" ({reason})" if reason else ""))
    except (KeyError, TypeError, ValueError) as exc:
        return failed(f"peer: {run_dir / 'summary.json'}: {exc}")
    summary: dict[str, Any] = {
        "frames": frames,
        "frames_tracked": ok,
        "initialized_at_frame": raw.get("init_frame"),
        "frames_lost": raw.get("frames_lost"),
        "track_ms_median": raw.get("track_ms_median"),
        "track_ms_p95": raw.get("track_ms_p95"),
        "peak_rss_mb": peak_rss_mb,
    }
    try:
        config = _read_json(config_dir / "summary.json")
        summary.update({k: config[k] for k in ("pyorbslam3", "realtime", "vocab_md5") if k in config})
        counts = (config.get("runs") or [{}])[0].get("log_counts") or {}
        summary.update({k: counts[k] for k in ("relocalized", "map_resets") if k in counts})
    except (OSError, ValueError, AttributeError, IndexError):
        pass
    try:
        evo = _read_json(run_dir / "ate.json").get("full") or {}
        if isinstance(evo.get("rmse"), (int, float)):
            summary["peer_evo_ate_rmse_m"] = float(evo["rmse"])
    except (OSError, ValueError):
        pass
    trajectory = run_dir / "traj_full_tum.txt"
    if not trajectory.is_file():
        return failed(f"peer: no trajectory ({ok} of {frames} frames tracked)", summary)
    try:
        reference = peer_reference(entry, config_dir, run_dir)
        result = evaluate_files(
            reference,
            trajectory,
            _options(entry, frames if frames > 0 else None),
            reference_times=reference_times(entry, reference),
            allow_duplicates=entry.allow_duplicates,
        )
    except (InputError, OSError, ValueError) as exc:
        return failed(f"peer: {exc}", summary)
    return RunRecord(
        entry.name, run, True, metrics=_headline(result.to_json()), summary=summary, wall_s=wall_s,
        out_dir=str(out_dir),
    )


def execute_peer_run(entry: SuiteEntry, run: int, out_root: Path, peer: PeerConfig) -> RunRecord:
    """Run the peer once on an entry (``out_root/<entry>/peer/run<k>/``) and evaluate it; any failure gives a
    failed record."""
    out_dir = out_root / entry.name / "peer" / f"run{run}"
    sequence = peer_sequence(entry, peer)
    if sequence is None:
        return RunRecord(entry.name, run, False, "the peer does not know this sequence", out_dir=str(out_dir))
    try:
        if out_dir.exists():
            shutil.rmtree(out_dir)  # an old run must not pass for this one
        out_dir.mkdir(parents=True)
        cmd = peer_command(entry, sequence, out_dir, peer)
        log.info("peer run %d of %s: %s", run, entry.name, " ".join(cmd))
        rc, wall, peak = _run_measured(cmd, out_dir / "run_peer.log", RUN_TIMEOUT_S + PEER_TIMEOUT_MARGIN_S)
    except OSError as exc:
        return RunRecord(entry.name, run, False, f"peer could not run: {exc}", out_dir=str(out_dir))
    if rc is None:
        return RunRecord(
            entry.name, run, False, f"peer timed out after {RUN_TIMEOUT_S + PEER_TIMEOUT_MARGIN_S:.0f} s",
            wall_s=wall, out_dir=str(out_dir),
        )
    if rc != 0:
        reason = _last_line(out_dir / "run_peer.log") or f"exit code {rc}"
        return RunRecord(
            entry.name, run, False, f"run_peer.py failed ({rc}): {reason}", wall_s=wall, out_dir=str(out_dir)
        )
    try:
        return collect_peer_run(entry, run, out_dir, wall, peak)
    except Exception as exc:  # noqa: BLE001 - whatever the peer left, the bench goes on
        return RunRecord(
            entry.name, run, False, f"peer: {type(exc).__name__}: {exc}", wall_s=wall, out_dir=str(out_dir)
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


def aggregate_peer(entry: SuiteEntry, records: list[RunRecord], peer: PeerConfig) -> BenchRow:
    """The peer's row of an entry: :func:`aggregate` of its runs, named ``ORB-SLAM3 (peer)``."""
    versions = sorted({str(r.summary["pyorbslam3"]) for r in records if r.summary.get("pyorbslam3")})
    return replace(
        aggregate(entry, records),
        name=PEER_NAME,
        mode=f"{entry.mode}, {peer.pacing}",
        system="peer",
        peer_of=entry.name,
        version="pyorbslam3 " + "/".join(versions) if versions else "ORB-SLAM3",
    )


def ratios(ours: BenchRow, peer: BenchRow) -> dict[str, float | None]:
    """Our / the peer's median ATE and median track ms (``None`` where either is missing or zero)."""

    def ratio(a: float | None, b: float | None) -> float | None:
        return a / b if a is not None and b else None

    return {
        "ate": ratio(ours.ate_m[0] if ours.ate_m else None, peer.ate_m[0] if peer.ate_m else None),
        "track_ms": ratio(ours.track_ms_median, peer.track_ms_median),
    }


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
            f"| {_f(r.track_ms_median, 1)} | {_f(r.track_ms_p95, 1)} | {_f(r.peak_rss_mb, 0)} "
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
        "run's median and p95); peak MB: largest peak resident memory. Mode `eval`: a given estimate, "
        "evaluated only.",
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
