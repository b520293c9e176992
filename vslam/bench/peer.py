"""The ORB-SLAM3 peer of ``vslam bench``: run ``../shared/peer/run_peer.py`` as a command (it is GPL and never
imported), collect and evaluate its output with our evaluator, and make its table row."""

from __future__ import annotations

import json
import logging
import os
import shutil
import signal
import subprocess
import time
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any

import numpy as np

from vslam.bench.records import RUN_TIMEOUT_S, BenchRow, RunRecord, _headline, _options, aggregate, reference_times
from vslam.bench.suite import SuiteEntry
from vslam.errors import InputError
from vslam.trajectory.evaluate import evaluate_files

log = logging.getLogger(__name__)

# --------------------------------------------------------------------------------------------- peer (ORB-SLAM3)

#: the name of the peer's rows in the table
PEER_NAME = "ORB-SLAM3 (peer)"
#: default ``--peer-script``, relative to the root (the repository checkout the bench runs from): the peer's
#: runner beside the project (``../shared/peer``)
DEFAULT_PEER_SCRIPT = Path("..") / "shared" / "peer" / "run_peer.py"
#: the sequences that ``run_peer.py --sequence`` knows: folder under its ``../data`` -> (name, modes)
PEER_SEQUENCES: dict[str, tuple[str, tuple[str, ...]]] = {
    "tum_fr3_teddy": ("tum_fr3_teddy", ("mono", "rgbd")),
    "kitti_07/sequences/07": ("kitti_07", ("mono",)),
}
#: largest difference between a timestamp the peer was fed and the same frame's in our edit of the sequence (the peer
#: writes them with 6 decimals)
FED_STAMP_TOL_S = 1e-4
#: seconds added to ``RUN_TIMEOUT_S`` (given to ``run_peer.py --timeout``) before the peer is stopped
PEER_TIMEOUT_MARGIN_S = 300.0


@dataclass(frozen=True)
class PeerConfig:
    """How to run the peer.

    Attributes:
        python: the python of the peer's own virtual environment.
        script: ``run_peer.py`` (the command line resolves it against the root; a relative path here is taken
            from the working directory).
        realtime: feed the peer at the dataset rate (``run_peer.py`` without ``--no-realtime``: after each
            frame it waits for the next frame's time, it never drops one); by default it is fed flat out.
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


def peer_edit_arguments(entry: SuiteEntry) -> list[str] | None:
    """The ``run_peer.py`` options that make the entry's sequence edit, or ``None`` when it has none that feeds the
    same frames: only ``palindrome`` (``--palindrome``, the same order and timestamps). Its ``--jump-back N`` is
    another edit (the whole sequence, then frames ``0 .. N-1`` again), and it has no reverse or blackout."""
    edit = entry.edit
    if edit is None or edit.is_identity:
        return []
    if edit.palindrome and edit.blackout is None:
        return ["--palindrome"]
    return None


def peer_sequence(entry: SuiteEntry, peer: PeerConfig) -> str | None:
    """The ``run_peer.py --sequence`` name of an entry, or ``None`` when the peer does not know the entry's
    sequence and mode or cannot make its edit (:func:`peer_edit_arguments`), or the entry is estimate-only."""
    if entry.estimate_only or entry.path is None or peer_edit_arguments(entry) is None:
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
    cmd += peer_edit_arguments(entry) or []
    if peer.vocab is not None:
        cmd += ["--vocab", str(peer.vocab)]
    return cmd


def _run_measured(cmd: list[str], log_path: Path, timeout_s: float) -> tuple[int | None, float, float | None]:
    """Run ``cmd`` (output to ``log_path``) in its own process group; ``(exit code or None on timeout, wall
    seconds, peak resident MB of the process and the children it waited for)``."""
    start = time.perf_counter()
    with log_path.open("w", encoding="utf-8") as logf:
        proc = subprocess.Popen(
            cmd, stdout=logf, stderr=subprocess.STDOUT, stdin=subprocess.DEVNULL, start_new_session=True,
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
    its ``groundtruth.tum``) and written to ``run_dir/groundtruth.tum``; for an entry with an edit, the edited
    ground truth that ``vslam run`` evaluates against, after checking that the peer was fed the same timestamps.
    Raises :class:`InputError` without one, or when the peer's frames are not the edit's."""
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
    stamps = _fed_stamps(config_dir)
    if len(stamps) == 0:
        raise InputError("the peer was fed no frame", path=config_dir / "frames_fed.tsv")
    if entry.edit is not None:
        from vslam.sources.edit import EditedSequence, edit_sequence

        sequence = edit_sequence(sequence, entry.edit)
        ours = sequence.timestamps if isinstance(sequence, EditedSequence) else None
        if ours is not None and (len(ours) != len(stamps) or float(np.max(np.abs(ours - stamps))) > FED_STAMP_TOL_S):
            raise InputError(f"the peer was fed {len(stamps)} frames that are not those of the edit "
                             f"{entry.edit.describe()} ({len(ours)} frames)", path=config_dir / "frames_fed.tsv")
    if sequence.groundtruth is None:
        raise InputError("no ground truth (neither groundtruth: nor one in the dataset)", path=entry.path)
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
    frames in state OK, ``initialized_at_frame`` = the first OK frame, ``feed_s`` = ``wall_s_loop``, its frame
    loop) so that :func:`aggregate` applies."""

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
        "frame_ms_max": raw.get("track_ms_max"),  # its tracking thread's time per frame is the track call
        "peak_rss_mb": peak_rss_mb,
    }
    loop_s = raw.get("wall_s_loop")  # its frame loop, image reading included, shutdown excluded
    if isinstance(loop_s, (int, float)) and loop_s > 0:
        summary["feed_s"] = float(loop_s)
        summary["feed_fps"] = frames / float(loop_s)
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
