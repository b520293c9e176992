"""``vslam bench --ray``: the runs of a suite as Ray tasks on a local Ray instance (127.0.0.1 only), the same
files as a serial bench, a killed task retried, Ctrl-C, and the install hint without Ray."""

from __future__ import annotations

import importlib.util
import json
import logging
import os
import re
import shutil
import signal
import socket
import subprocess
import sys
import tempfile
import threading
import time
from collections.abc import Callable, Iterator
from pathlib import Path
from types import ModuleType
from typing import Any

import numpy as np
import pytest

from vslam.bench import RunSpec, SuiteEntry, bench, load_suite, parse_sweep
from vslam.bench.ray_runner import import_ray, run_task, task_input
from vslam.bench.table import TABLE_HEADER
from vslam.cli import main
from vslam.trajectory.io import Trajectory, write_trajectory

pytestmark = pytest.mark.xdist_group("servers")
"""These tests start servers and process trees (viser, a local Ray instance): they run one after another on one
xdist worker (``--dist loadgroup``), not beside each other, where each slowed the other past its timeouts."""

def _interruptible() -> None:
    """In the child before it runs: Ctrl-C (SIGINT) acts, even when this test process was started with it
    ignored (a background job of a non-interactive shell), which the child would inherit."""
    signal.signal(signal.SIGINT, signal.SIG_DFL)


REPO_ROOT = Path(__file__).resolve().parents[1]
SAMPLE = REPO_ROOT / "datasets" / "tum_fr3_teddy_sample"
CAMERA = REPO_ROOT / "calib" / "tum_fr3.yaml"

needs_ray = pytest.mark.skipif(importlib.util.find_spec("ray") is None, reason="ray is not installed")
#: the fault tests find the runs' processes in /proc
needs_proc = pytest.mark.skipif(not Path("/proc/self/stat").is_file(), reason="no /proc (not Linux)")

#: keys of summary.json / results.json whose values are timings or memory, different in every run
TIMING = re.compile(r"(_s|fps|_ms_\w+|_ms|_mb)$")
#: columns of the Markdown table that hold timings or memory (0-based, after the leading '|'), by their headers
TIMING_COLUMNS = tuple(i for i, c in enumerate(TABLE_HEADER.strip().strip("|").split("|")) if c.strip() in (
    "track ms median", "track ms p95", "frame ms median / p95", "feed fps", "finish s", "peak MB"))


# ------------------------------------------------------------------------------------------------ helpers


def _window(dst: Path, start: int, n: int) -> Path:
    """A TUM folder with the sample's frames ``start .. start + n - 1`` (images linked) and its ground truth."""
    lines = (SAMPLE / "rgb.txt").read_text().splitlines()
    header = [ln for ln in lines if ln.startswith("#")]
    data = [ln for ln in lines if ln.strip() and not ln.startswith("#")][start:start + n]
    (dst / "rgb").mkdir(parents=True)
    for ln in data:
        name = ln.split()[1]
        (dst / name).symlink_to(SAMPLE / name)
    (dst / "rgb.txt").write_text("\n".join(header + data) + "\n")
    shutil.copyfile(SAMPLE / "groundtruth.txt", dst / "groundtruth.txt")
    return dst


@pytest.fixture(scope="module")
def sequences(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Path]:
    """Three short sequences: 20-frame windows of the sample."""
    base = tmp_path_factory.mktemp("sequences")
    return {name: _window(base / name, start, 20) for name, start in (("w0", 0), ("w35", 35), ("w70", 70))}


def _suite(path: Path, entries: dict[str, Path], extra: tuple[str, ...] = ("--sync",)) -> Path:
    text = "".join(f"- name: {name}\n  path: {seq}\n  camera: {CAMERA}\n  extra_args: {json.dumps(list(extra))}\n"
                   for name, seq in entries.items())
    path.write_text(text)
    return path


def _processes() -> dict[int, tuple[int, int, list[str]]]:
    """pid -> (parent pid, session id, argv) of the processes of this machine (none without /proc)."""
    out: dict[int, tuple[int, int, list[str]]] = {}
    if not Path("/proc/self/stat").is_file():
        return out
    for d in Path("/proc").iterdir():
        if not d.name.isdigit():
            continue
        try:
            stat = (d / "stat").read_text()
            argv = (d / "cmdline").read_bytes().split(b"\0")
        except OSError:
            continue
        fields = stat[stat.rindex(")") + 2:].split()
        out[int(d.name)] = (int(fields[1]), int(fields[3]), [a.decode(errors="replace") for a in argv if a])
    return out


def _runs_of(sequence: Path) -> dict[int, int]:
    """launch pid -> parent pid of the bench runs (``python -m vslam.bench.launch ... run SEQUENCE``) of a
    sequence."""
    return {pid: ppid for pid, (ppid, _, argv) in _processes().items()
            if "vslam.bench.launch" in argv and str(sequence) in argv}


def _wait_until(condition: Callable[[], bool], timeout: float, step: float = 0.1) -> bool:
    end = time.monotonic() + timeout
    while time.monotonic() < end:
        if condition():
            return True
        time.sleep(step)
    return condition()


def _descendants(roots: set[int]) -> set[int]:
    procs = _processes()
    found, frontier = set(), set(roots)
    while frontier:
        found |= frontier
        frontier = {pid for pid, (ppid, _, _) in procs.items() if ppid in frontier} - found
    return found


@pytest.fixture(scope="module")
def local_ray() -> Iterator[ModuleType]:
    """A local Ray instance for the module: 2 CPUs, listening on 127.0.0.1 only, no dashboard, its files in a
    temporary folder; shut down at the end, and none of its processes left."""
    if importlib.util.find_spec("ray") is None:
        pytest.skip("ray is not installed")
    ray = import_ray(local=True)  # 127.0.0.1 only
    temp = Path(tempfile.mkdtemp(prefix="ray", dir="/tmp"))  # short: Ray's socket paths must fit 107 bytes
    ray.init(num_cpus=2, include_dashboard=False, _temp_dir=str(temp), log_to_driver=False,
             logging_level=logging.WARNING)
    try:
        nodes = [n for n in ray.nodes() if n["Alive"]]
        assert [n["NodeManagerAddress"] for n in nodes] == ["127.0.0.1"]
        ours = {pid for pid, (_, _, argv) in _processes().items() if any(str(temp) in a for a in argv)}
        yield ray
    finally:
        started = _descendants(ours)
        ray.shutdown()
        if not _wait_until(lambda: not (started & set(_processes())), 30):
            left = started & set(_processes())
            for pid in left:
                os.kill(pid, signal.SIGKILL)
            raise AssertionError(f"Ray processes left after ray.shutdown(): {sorted(left)}")
        shutil.rmtree(temp, ignore_errors=True)


def _normalized(value: Any, out_root: Path) -> Any:
    """A JSON value without its timing keys, with ``out_root`` written as ``OUT``."""
    if isinstance(value, dict):
        return {k: _normalized(v, out_root) for k, v in value.items() if not TIMING.search(k)}
    if isinstance(value, list):
        return [_normalized(v, out_root) for v in value]
    if isinstance(value, str):
        return value.replace(str(out_root.resolve()), "OUT")
    return value


def _masked_log(text: str, out_root: Path) -> str:
    return re.sub(r"\d+\.\d+|\d+ MB", "#", text.replace(str(out_root.resolve()), "OUT"))


def _table_rows(markdown: str) -> list[list[str]]:
    """The rows of the first table (the runs' medians; the worst-run table under it is left out), without the
    timing columns."""
    rows: list[list[str]] = []
    for line in markdown.splitlines():
        if line.startswith("| ") and not line.startswith("| sequence"):
            cells = [c.strip() for c in line.strip().strip("|").split("|")]
            rows.append([c for i, c in enumerate(cells) if i not in TIMING_COLUMNS])
        elif rows and not line.startswith("|"):
            break
    return rows


def _assert_same_outputs(serial: Path, ray_out: Path) -> None:
    files = sorted(p.relative_to(serial) for p in serial.rglob("*") if p.is_file())
    assert files == sorted(p.relative_to(ray_out) for p in ray_out.rglob("*") if p.is_file())
    assert Path("w0/run1/trajectory.tum") in files and Path("w70/run1/map/landmarks.npz") in files
    for rel in files:
        a, b = serial / rel, ray_out / rel
        if rel.suffix == ".json":
            assert _normalized(json.loads(a.read_text()), serial) == _normalized(json.loads(b.read_text()), ray_out), \
                rel
        elif rel.name == "run.log":
            assert _masked_log(a.read_text(), serial) == _masked_log(b.read_text(), ray_out), rel
        else:
            assert a.read_bytes() == b.read_bytes(), rel


# ------------------------------------------------------------------------------------------------ tests


@needs_ray
def test_ray_bench_writes_the_files_of_a_serial_bench(
    local_ray: ModuleType, sequences: dict[str, Path], tmp_path: Path
) -> None:
    """Three short sequences, synchronous runs: serially and as Ray tasks, the same run folders, results.json
    and table (timings aside)."""
    suite = _suite(tmp_path / "suite.yaml", sequences)
    serial = bench(suite, root=REPO_ROOT, runs=1, out=tmp_path / "serial", table=tmp_path / "serial.md",
                   progress=False)
    on_ray = bench(suite, root=REPO_ROOT, runs=1, out=tmp_path / "ray", table=tmp_path / "ray.md", ray=True,
                   progress=False)
    assert [(r.name, r.runs, r.failed) for r in on_ray.rows] == [("w0", 1, 0), ("w35", 1, 0), ("w70", 1, 0)]
    assert all(r.ate_m is not None and r.ate_m[0] < 0.05 for r in on_ray.rows)
    _assert_same_outputs(tmp_path / "serial", tmp_path / "ray")
    assert _table_rows(serial.table) == _table_rows(on_ray.table) and len(_table_rows(on_ray.table)) == 3
    md_serial, md_ray = (tmp_path / "serial.md").read_text(), (tmp_path / "ray.md").read_text()
    assert _table_rows(md_serial) == _table_rows(md_ray) and "Failures" not in md_ray
    assert serial.exit_code == on_ray.exit_code == 0


def test_a_task_needs_only_the_sequence_on_its_node(
    sequences: dict[str, Path], tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """A task (called here without Ray) runs in a folder of its own, removed afterwards, and returns the run's
    files; the camera and ground-truth files travel with it, and its folder is named as the driver's. Here the
    run is one of a sweep: the setting reaches the SLAM."""
    camera = tmp_path / "elsewhere" / "camera.yaml"
    camera.parent.mkdir()
    shutil.copyfile(CAMERA, camera)
    gt = tmp_path / "elsewhere" / "gt.txt"
    shutil.copyfile(SAMPLE / "groundtruth.txt", gt)
    entry = SuiteEntry(name="w0", path=sequences["w0"], camera=camera, groundtruth=gt, extra_args=("--sync",))
    setting = parse_sweep("n_features=400").settings[0]
    task = task_input(RunSpec(entry, 1, setting), tmp_path / "driver", root=REPO_ROOT)
    shutil.rmtree(camera.parent)  # not on "this node" any more: the task uses the copies it carries
    node_tmp = tmp_path / "node_tmp"
    node_tmp.mkdir()
    monkeypatch.setattr(tempfile, "tempdir", str(node_tmp))  # where the task makes its folder
    out = run_task(task)
    assert list(node_tmp.iterdir()) == []  # the task's folder is gone
    assert out.record.ok, out.record.error
    assert out.record.out_dir == str((tmp_path / "driver" / "w0" / "n_features=400" / "run1").resolve())
    assert out.record.entry == "w0 [n_features=400]"
    files = dict(out.files)
    assert {"trajectory.tum", "summary.json", "map/map.json", "run.log"} <= set(files)
    assert json.loads(files["map/config.json"])["n_features"] == 400
    assert not (tmp_path / "driver").exists()  # nothing written on the driver's side by the task
    log = files["run.log"].decode()
    assert f"wrote {out.record.out_dir}:" in log and "vslam-bench-" not in log
    assert out.record.metrics["ate_rmse_m"] < 0.05 and out.record.summary["frames"] == 20


@needs_ray
@needs_proc
def test_a_killed_task_is_retried_and_one_killed_twice_is_a_failure(
    local_ray: ModuleType, sequences: dict[str, Path], tmp_path: Path
) -> None:
    """The Ray worker of a run is killed (SIGKILL) mid-run: the task runs again and the table is complete; a run
    whose retry is killed too is a failed run, listed under Failures. The orphaned runs end with their worker."""
    suite = _suite(tmp_path / "suite.yaml", {"retried": sequences["w0"], "dies": sequences["w35"]})
    entries = {e.name: e for e in load_suite(suite)}
    kills = {"retried": 1, "dies": 2}
    killed: list[tuple[str, int, list[str]]] = []  # entry, orphaned run's pid, its worker's argv
    stop = threading.Event()

    def killer() -> None:
        seen: dict[int, float] = {}
        done: set[int] = set()
        while not stop.is_set():
            for name, entry in entries.items():
                for pid, ppid in _runs_of(entry.path).items():
                    first = seen.setdefault(pid, time.monotonic())
                    if pid in done or not kills[name] or time.monotonic() - first < 0.5:  # mid-run
                        continue
                    done.add(pid)
                    argv = _processes().get(ppid, (0, 0, []))[2]
                    killed.append((name, pid, argv))
                    if argv and argv[0].startswith("ray::"):  # only ever a Ray worker of this test's instance
                        os.kill(ppid, signal.SIGKILL)
                        kills[name] -= 1
            time.sleep(0.05)

    thread = threading.Thread(target=killer, daemon=True)
    thread.start()
    try:
        result = bench(suite, root=REPO_ROOT, runs=1, out=tmp_path / "out", table=tmp_path / "b.md", ray=True,
                       progress=False)
    finally:
        stop.set()
        thread.join()
    assert kills == {"retried": 0, "dies": 0}
    assert all(argv and argv[0].startswith("ray::") for _, _, argv in killed), killed  # Ray workers were killed
    rows = {r.name: r for r in result.rows}
    assert (rows["retried"].runs, rows["retried"].failed) == (1, 0)
    assert rows["retried"].ate_m is not None and rows["retried"].frames == 20
    assert (tmp_path / "out" / "retried" / "run1" / "trajectory.tum").is_file()
    assert (rows["dies"].runs, rows["dies"].failed) == (1, 1)
    assert rows["dies"].errors and "worker died" in rows["dies"].errors[0]
    doc = (tmp_path / "b.md").read_text()
    assert "Failures:" in doc and f"- dies: {rows['dies'].errors[0]}" in doc
    orphans = [pid for _, pid, _ in killed]
    assert _wait_until(lambda: not set(orphans) & set(_processes()), 10), "a killed worker's run is still running"
    assert result.exit_code == 0


@needs_ray
@needs_proc
def test_ctrl_c_cancels_the_runs_left_and_tables_the_finished(sequences: dict[str, Path], tmp_path: Path) -> None:
    """``vslam bench --ray`` (its own local Ray) gets Ctrl-C (SIGINT to its process group, as from a terminal)
    while the second run goes on: that run is killed, the third never starts, the table has the first; exit
    130, nothing left running."""
    long = _window(tmp_path / "long", 0, 100)  # the whole sample, at a path of this test's own
    suite = _suite(tmp_path / "suite.yaml", {"first": sequences["w0"], "second": long, "third": sequences["w70"]})
    out, table = tmp_path / "out", tmp_path / "b.md"
    env = {k: v for k, v in os.environ.items() if k != "RAY_ADDRESS"}
    env["PYTHONPATH"] = str(REPO_ROOT)
    with (tmp_path / "stdout").open("w") as so, (tmp_path / "stderr").open("w") as se:
        proc = subprocess.Popen([sys.executable, "-m", "vslam", "bench", str(suite), "--ray", "--runs", "1", "--out",
                                 str(out), "--table", str(table)], cwd=REPO_ROOT, env=env, start_new_session=True,
                                stdout=so, stderr=se, preexec_fn=_interruptible)
    try:
        assert _wait_until(lambda: (out / "first" / "run1" / "summary.json").is_file(), 90, 0.2)
        assert _wait_until(lambda: bool(_runs_of(long)), 30, 0.05)
        running = set(_runs_of(long))
        time.sleep(0.5)
        os.killpg(proc.pid, signal.SIGINT)
        proc.wait(timeout=60)
    finally:
        if proc.poll() is None:
            os.killpg(proc.pid, signal.SIGKILL)
            proc.wait()
    stdout, stderr = (tmp_path / "stdout").read_text(), (tmp_path / "stderr").read_text()
    assert proc.returncode == 130, stderr
    assert "interrupted" in stderr and "Traceback" not in stderr
    names = [r[0] for r in _table_rows(stdout)]
    assert names == ["first"]
    assert [r[0] for r in _table_rows(table.read_text())] == ["first"]
    results = json.loads((out / "results.json").read_text())
    assert results["interrupted"] is True and results["runs"]["second"] == [] and results["runs"]["third"] == []
    assert results["runs"]["first"][0]["ok"]
    assert not (out / "third").exists()
    assert _wait_until(lambda: not running & set(_processes()), 10), "the cancelled run is still running"
    assert _wait_until(lambda: not [p for p, (_, sid, _) in _processes().items() if sid == proc.pid], 30), \
        "processes of the bench's Ray instance are left"


def test_without_ray_the_option_says_how_to_install_it(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str]
) -> None:
    monkeypatch.setitem(sys.modules, "ray", None)  # `import ray` fails as when it is not installed
    suite = _suite(tmp_path / "suite.yaml", {"a": SAMPLE})
    assert main(["bench", str(suite), "--ray", "--no-table", "--out", str(tmp_path / "o")]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "Traceback" not in err
    assert err.startswith("vslam bench: error: --ray needs Ray") and "pip install 'vslam[ray]'" in err
    assert not (tmp_path / "o").exists()  # stopped before running anything


def test_ray_and_the_peer_do_not_combine(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    suite = _suite(tmp_path / "suite.yaml", {"a": SAMPLE})
    rc = main(["bench", str(suite), "--ray", "--peer-python", sys.executable, "--peer-script", str(suite),
               "--no-table", "--out", str(tmp_path / "o")])
    err = capsys.readouterr().err
    assert rc == 2 and err.count("\n") == 1 and "--ray does not run the ORB-SLAM3 peer" in err


@needs_ray
def test_an_address_where_nothing_answers_is_a_one_line_error(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    suite = _suite(tmp_path / "suite.yaml", {"a": SAMPLE})
    with socket.socket() as s:  # a port of this machine that nothing listens on
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    start = time.monotonic()
    assert main(["bench", str(suite), "--ray", f"127.0.0.1:{port}", "--no-table", "--out", str(tmp_path / "o")]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and f"--ray 127.0.0.1:{port}: no Ray cluster answers there" in err
    assert time.monotonic() - start < 30 and not (tmp_path / "o").exists()


@needs_ray
def test_ray_before_the_suite_takes_it_as_the_suite(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    """`vslam bench --ray SUITE.yaml`: the YAML file is the suite, not a Ray address (here an estimate-only suite:
    nothing to run, so no Ray instance is started)."""
    stamps = np.arange(40) * 0.1
    poses = np.tile(np.eye(4), (40, 1, 1))
    poses[:, 0, 3] = stamps
    write_trajectory(tmp_path / "gt.tum", Trajectory(stamps, poses), "tum")
    write_trajectory(tmp_path / "est.tum", Trajectory(stamps, poses), "tum")
    suite = tmp_path / "suite.yaml"
    suite.write_text("- {name: est, groundtruth: gt.tum, estimate: est.tum, align: se3}\n")
    assert main(["bench", "--ray", str(suite), "--no-table", "--out", str(tmp_path / "o")]) == 0
    assert "| est | eval | se3 |" in capsys.readouterr().out
    assert json.loads((tmp_path / "o" / "results.json").read_text())["suite"] == str(suite)
