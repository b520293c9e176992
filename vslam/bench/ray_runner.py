"""``vslam bench --ray [ADDRESS]``: the runs of a suite as Ray tasks, on this machine or on a cluster.

Every run (an entry's run ``k``, under a setting in a sweep) is one task that declares :data:`RUN_CPUS` CPUs
(tracking, plus the mapping worker process beside it). A task runs exactly the command a serial bench runs
(:func:`vslam.bench.runner.execute_run`), in a temporary folder of the node it lands on, evaluates it there, and
returns the run's record and the content of every file of its output folder; the driver (the process running
``vslam bench``) writes those files into ``OUT/<entry>/run<k>``. No file system is shared: a task reads its
sequence from the path the suite names (on a cluster, every node needs it at that path), and the camera and
ground-truth files, small, travel with the task when the node does not have them. Paths of the task's folder in
``run.log`` and in error messages are written as the driver's. The records, ``results.json``, the table and the
run folders are the same as a serial bench's (timings aside).

Ray is an optional dependency (``pip install 'vslam[ray]'``). Without an address (and without ``RAY_ADDRESS``
in the environment) a local Ray instance is started (``ray.init()``, listening on 127.0.0.1 only, no
dashboard) and stopped at the end; with one (``HOST:PORT`` of ``ray start --head``, ``auto``, or
``ray://HOST:10001`` for Ray Client) the driver connects to that cluster. When this process has already called
``ray.init()``, that instance is used and left running.

Faults: a task whose worker process dies (killed, out of memory, node lost) is retried once by Ray; when the
retry dies too, the run is a failed record (``Failures`` under the table). A run's ``vslam run`` process ends
with the task's worker (:mod:`vslam.bench.launch`). Ctrl-C cancels the tasks not finished (their runs are
killed) and the bench goes on with the runs that finished.
"""

from __future__ import annotations

import logging
import os
import re
import shutil
import socket
import sys
import tempfile
from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import dataclass, replace
from pathlib import Path
from types import ModuleType
from typing import Any

from vslam.bench.records import RunRecord
from vslam.bench.runner import RunSpec, execute_run, run_dir
from vslam.errors import InputError

log = logging.getLogger(__name__)

#: CPUs a run's task declares: the tracking process and its mapping worker process
RUN_CPUS = 2
#: how many times Ray starts a task again after its worker process died
MAX_RETRIES = 1
#: what to install for ``--ray``
INSTALL_HINT = "pip install 'vslam[ray]'"
#: set (unless already) before Ray is imported for a local instance, so that its servers listen on 127.0.0.1
LOCAL_ONLY_ENV = "RAY_ENABLE_WINDOWS_OR_OSX_CLUSTER"


@dataclass(frozen=True)
class InputFile:
    """A small input file of a run (camera, ground truth), sent along with the task."""

    path: str
    """The path the suite names (used when the node has it)."""
    content: bytes
    """The file's bytes (written into the task's folder when the node does not have the path)."""


@dataclass(frozen=True)
class TaskInput:
    """What a task needs to make one run."""

    spec: RunSpec
    """The run."""
    out_dir: str
    """The run's folder on the driver: the task's own folder is named so in ``run.log`` and error messages."""
    realtime: bool
    """``vslam run --realtime``."""
    root: str | None
    """The driver's root: the run's working folder where the node has it (else the task's folder)."""
    camera: InputFile | None = None
    """The entry's camera file."""
    groundtruth: InputFile | None = None
    """The entry's ground-truth file."""


@dataclass(frozen=True)
class TaskOutput:
    """What a task returns."""

    record: RunRecord
    """The run's record, with the driver's folder as ``out_dir``."""
    files: tuple[tuple[str, bytes], ...]
    """Every file of the run's folder: its path relative to the folder (``/``-separated) and its content."""
    node: str
    """Host name of the node that ran the task."""


def import_ray(local: bool = False) -> ModuleType:
    """The ``ray`` module; :class:`InputError` saying how to install it when it is missing. ``local``: a local
    instance is to be started: unless ``RAY_ADDRESS`` names a cluster, its servers are made to listen on
    127.0.0.1 only (Ray otherwise advertises and listens on the machine's network address)."""
    if local and "ray" not in sys.modules and not os.environ.get("RAY_ADDRESS"):
        os.environ.setdefault(LOCAL_ONLY_ENV, "0")
    try:
        import ray
    except ImportError:
        raise InputError(f"--ray needs Ray, which is not installed: {INSTALL_HINT}") from None
    return ray


_HOST_PORT = re.compile(r"^(?:ray://)?(\[[0-9A-Fa-f:]+\]|[\w.-]+):(\d+)$")


def check_address(address: str, timeout_s: float = 5.0) -> None:
    """For ``HOST:PORT`` or ``ray://HOST:PORT``: :class:`InputError` in one line when nothing accepts a
    connection there (Ray itself would wait minutes); other forms (``auto``) are left to Ray."""
    match = _HOST_PORT.match(address.strip())
    if match is None:
        return
    host, port = match.group(1).strip("[]"), int(match.group(2))
    try:
        socket.create_connection((host, port), timeout=timeout_s).close()
    except OSError as exc:
        raise InputError(f"--ray {address}: no Ray cluster answers there ({exc.strerror or exc})") from None


def _largest_node_cpus(ray: ModuleType) -> float:
    return max((n.get("Resources", {}).get("CPU", 0.0) for n in ray.nodes() if n.get("Alive")), default=0.0)


@contextmanager
def ray_session(address: str | None) -> Iterator[ModuleType]:
    """Ray, initialized for the block: this process's instance when it has one (left running), else a connection
    to the cluster at ``address`` (``None``: at ``RAY_ADDRESS`` when that is set) or a new local instance, shut
    down at the end. A local instance has a CPU for each of this machine's (at least :data:`RUN_CPUS`), no
    dashboard, and listens on 127.0.0.1 only (:func:`import_ray`); it never attaches to a ``ray start`` instance
    of this machine (``auto`` does)."""
    if address is None:
        address = os.environ.get("RAY_ADDRESS") or None
    ray = import_ray(local=address is None)
    if address is not None:
        check_address(address)
    if ray.is_initialized():
        yield ray
        return
    kwargs: dict[str, Any] = {"log_to_driver": False, "logging_level": logging.WARNING}
    if address is None:
        kwargs |= {"address": "local", "num_cpus": max(os.cpu_count() or 1, RUN_CPUS), "include_dashboard": False}
    else:
        kwargs["address"] = address
    try:
        ray.init(**kwargs)
    except (ConnectionError, RuntimeError, ValueError) as exc:
        what = "start a local Ray instance" if address is None else f"connect to the Ray cluster at {address}"
        first = str(exc).strip().splitlines()[0] if str(exc).strip() else type(exc).__name__
        raise InputError(f"--ray: cannot {what}: {first}") from None
    try:
        cpus = _largest_node_cpus(ray)
        if cpus < RUN_CPUS:
            log.warning("no node of the Ray cluster has %d CPUs (the largest has %g): the runs wait for one",
                        RUN_CPUS, cpus)
        yield ray
    finally:
        ray.shutdown()


# ------------------------------------------------------------------------------------------------ the task


def _input_file(path: Path | None) -> InputFile | None:
    return None if path is None or not path.is_file() else InputFile(str(path), path.read_bytes())


def task_input(spec: RunSpec, out_root: Path, realtime: bool = False, root: Path | None = None) -> TaskInput:
    """The task of a run whose folder on the driver is under ``out_root`` (made in ``root``)."""
    return TaskInput(
        spec=spec,
        out_dir=str(run_dir(out_root, spec.entry, spec.run, spec.setting)),
        realtime=realtime,
        root=None if root is None else str(root.resolve()),
        camera=_input_file(spec.entry.camera),
        groundtruth=_input_file(spec.entry.groundtruth),
    )


def _local(file: InputFile | None, folder: Path) -> tuple[Path | None, str | None]:
    """The path a run uses for a sent file: the suite's, when this node has it, else a copy in ``folder``;
    and the copy's path (``None`` when none was made)."""
    if file is None:
        return None, None
    if Path(file.path).is_file():
        return Path(file.path), None
    folder.mkdir(parents=True)
    copy = folder / Path(file.path).name
    copy.write_bytes(file.content)
    return copy, str(copy)


def run_task(task: TaskInput) -> TaskOutput:
    """Make one run on this node (the body of a Ray task; a plain function, callable without Ray)."""
    spec, node = task.spec, socket.gethostname()
    work = Path(tempfile.mkdtemp(prefix="vslam-bench-"))
    try:
        camera, camera_copy = _local(task.camera, work / "inputs" / "camera")
        gt, gt_copy = _local(task.groundtruth, work / "inputs" / "groundtruth")
        entry = replace(spec.entry, camera=camera or spec.entry.camera, groundtruth=gt or spec.entry.groundtruth)
        if entry.path is None or not entry.path.exists():
            error = f"{spec.entry.path}: not on the Ray node {node} (a task reads the sequence the suite names)"
            return TaskOutput(RunRecord(spec.row, spec.run, False, error, out_dir=task.out_dir), (), node)
        cwd = Path(task.root) if task.root is not None and Path(task.root).is_dir() else work
        record = execute_run(entry, spec.run, work / "out", cwd=cwd, realtime=task.realtime, setting=spec.setting,
                             isolate=True)
        here = run_dir(work / "out", entry, spec.run, spec.setting)
        renames = [(str(here), task.out_dir)]
        renames += [(copy, original.path) for copy, original in ((camera_copy, task.camera),
                                                                 (gt_copy, task.groundtruth))
                    if copy is not None and original is not None]

        def rename(text: str) -> str:
            for old, new in renames:
                text = text.replace(old, new)
            return text

        files = []
        for p in sorted(here.rglob("*")):
            if p.is_file():
                rel = p.relative_to(here).as_posix()
                data = p.read_bytes()
                if rel == "run.log":
                    data = rename(data.decode("utf-8", errors="replace")).encode("utf-8")
                files.append((rel, data))
        record = replace(record, out_dir=task.out_dir, error=None if record.error is None else rename(record.error))
        return TaskOutput(record, tuple(files), node)
    finally:
        shutil.rmtree(work, ignore_errors=True)


# ---------------------------------------------------------------------------------------------- the driver


def write_outputs(out_dir: Path, files: tuple[tuple[str, bytes], ...]) -> None:
    """Write a task's files into the run's folder (a path that would leave it is refused)."""
    base = out_dir.resolve()
    base.mkdir(parents=True, exist_ok=True)
    for rel, data in files:
        target = (base / rel).resolve()
        if not target.is_relative_to(base) or target == base:
            raise ValueError(f"a Ray task returned the file '{rel}', outside its run folder {base}")
        target.parent.mkdir(parents=True, exist_ok=True)
        target.write_bytes(data)


def _failure(ray: ModuleType, exc: Exception) -> str:
    """The one-line reason of a task that did not return."""
    if isinstance(exc, ray.exceptions.RayTaskError):
        cause = exc.cause if isinstance(getattr(exc, "cause", None), BaseException) else exc
        return f"the Ray task raised {type(cause).__name__}: {str(cause).strip().splitlines()[0] if str(cause) else ''}"
    text = str(exc).strip().splitlines()
    return f"the Ray task's worker died, and again when retried ({type(exc).__name__}: {text[0] if text else ''})"


@dataclass(frozen=True)
class RayOutcome:
    """What :func:`run_on_ray` returns."""

    records: tuple[RunRecord | None, ...]
    """One per run, in the order of the runs given; ``None`` for the runs cancelled by Ctrl-C."""
    interrupted: bool
    """Whether Ctrl-C stopped the bench before every run had finished."""


def run_on_ray(
    specs: list[RunSpec],
    out_root: Path,
    address: str | None = None,
    realtime: bool = False,
    root: Path | None = None,
    progress: bool = True,
) -> RayOutcome:
    """Run every spec as a Ray task (see the module docstring) and write the runs' folders under ``out_root``;
    ``progress``: a bar over the runs finished (on stderr, when it is a terminal)."""
    from tqdm import tqdm

    if not specs:
        return RayOutcome((), False)
    with ray_session(address) as ray:
        remote = ray.remote(num_cpus=RUN_CPUS, max_retries=MAX_RETRIES, retry_exceptions=False)(run_task)
        index = {remote.remote(task_input(s, out_root, realtime, root)): i for i, s in enumerate(specs)}
        records: list[RunRecord | None] = [None] * len(specs)
        pending = list(index)
        bar = tqdm(total=len(specs), unit="run", desc="bench on Ray", disable=None if progress else True,
                   file=sys.stderr)
        interrupted = False
        try:
            while pending:
                done, pending = ray.wait(pending, num_returns=1, timeout=1.0)
                for ref in done:
                    spec = specs[index[ref]]
                    folder = run_dir(out_root, spec.entry, spec.run, spec.setting)
                    try:
                        out: TaskOutput = ray.get(ref)
                    except ray.exceptions.RayError as exc:
                        folder.mkdir(parents=True, exist_ok=True)
                        rec = RunRecord(spec.row, spec.run, False, _failure(ray, exc), out_dir=str(folder))
                    else:
                        write_outputs(folder, out.files)
                        rec = replace(out.record, out_dir=str(folder))
                    if not rec.ok:
                        log.warning("%s run %d: %s", spec.row, spec.run, rec.error)
                    records[index[ref]] = rec
                    bar.update(1)
        except KeyboardInterrupt:
            interrupted = True
            log.warning("interrupted: cancelling the %d runs not finished", len(pending))
            for ref in pending:
                ray.cancel(ref, force=True)
        finally:
            bar.close()
    return RayOutcome(tuple(records), interrupted)
