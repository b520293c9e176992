"""The files of a ``vslam run`` output folder.

* ``trajectory.tum``: every tracked frame, final (refined) ``world_from_cam`` poses, TUM format.
* ``keyframes.tum``: the keyframes' final poses, TUM format.
* ``points.ply``: the live landmarks, binary little-endian PLY (``x y z`` float32, optional ``red green
  blue`` uchar).
* ``summary.json``: the run's numbers (see :mod:`vslam.pipeline`).
* ``groundtruth.tum``: the sequence's ground truth over the time span of the frames fed (±1 s), when the
  dataset has one.

Every write problem (a folder that cannot be created, a full disk) raises :class:`vslam.errors.InputError`
naming the file.
"""

from __future__ import annotations

import contextlib
import json
import logging
import math
import os
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import numpy as np

from vslam.errors import InputError
from vslam.trajectory.io import Trajectory, write_trajectory

log = logging.getLogger(__name__)

TRAJECTORY_FILE = "trajectory.tum"
MAPS_DIR = "maps"
"""Folder of the per-map trajectories of a run with several maps (``maps/<k>/trajectory.tum``)."""
KEYFRAMES_FILE = "keyframes.tum"
POINTS_FILE = "points.ply"
SUMMARY_FILE = "summary.json"
GROUNDTRUTH_FILE = "groundtruth.tum"
#: ground truth is kept this far (seconds) before the first and after the last frame fed
GROUNDTRUTH_MARGIN_S = 1.0


def make_out_dir(path: str | Path) -> Path:
    """Create the output folder (and its parents); InputError if it cannot be made or is a file."""
    out = Path(path)
    if out.exists() and not out.is_dir():
        raise InputError("--out exists and is not a folder", path=out)
    try:
        out.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise InputError(f"cannot create the output folder: {exc.strerror}", path=out) from None
    return out


LOCK_NAME = ".vslam-run.lock"
"""The file in an output folder by which a run holds the folder while it runs (removed when it ends)."""


@contextlib.contextmanager
def claim_out_dir(path: str | Path) -> Iterator[Path]:
    """:func:`make_out_dir`, then hold the folder for the run (an advisory lock on :data:`LOCK_NAME`, released
    when the block ends or the process dies): a second run given the same folder meanwhile stops at once with a
    one-line :class:`InputError`, instead of running to the end and then writing over the first run's files or
    failing to write its own. Where file locks do not exist (not POSIX, some network file systems) the
    folder is only made."""
    out = make_out_dir(path)
    try:
        import fcntl
    except ImportError:
        yield out
        return
    lock_path = out / LOCK_NAME
    try:
        handle = open(lock_path, "a+", encoding="utf-8")  # noqa: SIM115 - held for the whole run
    except OSError as exc:
        raise InputError(f"cannot write in the output folder: {exc.strerror}", path=out) from None
    try:
        try:
            fcntl.flock(handle, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            handle.seek(0)
            other = handle.read().strip()
            raise InputError("--out is in use by another run" + (f" (process {other})" if other else ""),
                             path=out) from None
        except OSError as exc:  # a file system without locks (some network ones): the folder is only made
            log.debug("%s: the output folder is not locked (%s)", out, exc.strerror)
        handle.seek(0)
        handle.truncate()
        handle.write(f"{os.getpid()}\n")
        handle.flush()
        try:
            yield out
        finally:
            with contextlib.suppress(OSError):  # removed while still held: no lock file stays with the outputs
                lock_path.unlink()
    finally:
        handle.close()


def write_tum(path: Path, trajectory: Trajectory) -> None:
    """A trajectory as a TUM file (full float64 precision)."""
    try:
        write_trajectory(path, trajectory, fmt="tum")
    except OSError as exc:
        raise InputError(f"cannot write: {exc.strerror}", path=path) from None


def write_text(path: Path, text: str) -> None:
    """A UTF-8 text file, its folder created; a one-line :class:`InputError` naming the file when it cannot be
    written."""
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        path.write_text(text, encoding="utf-8")
    except OSError as exc:
        raise InputError(f"cannot write: {exc.strerror}", path=path) from None


def write_ply(path: Path, points: np.ndarray, colors: np.ndarray | None = None) -> None:
    """Points ``(P, 3)`` (and colours ``(P, 3)`` uint8, RGB) as a binary little-endian PLY file."""
    xyz = np.asarray(points, dtype=float).reshape(-1, 3)
    fields = [("x", "<f4"), ("y", "<f4"), ("z", "<f4")]
    props = ["property float x", "property float y", "property float z"]
    if colors is not None:
        rgb = np.asarray(colors).reshape(-1, 3)
        if rgb.shape[0] != xyz.shape[0]:
            raise ValueError(f"{xyz.shape[0]} points but {rgb.shape[0]} colours")
        fields += [("red", "u1"), ("green", "u1"), ("blue", "u1")]
        props += ["property uchar red", "property uchar green", "property uchar blue"]
    vertices = np.zeros(xyz.shape[0], dtype=np.dtype(fields))
    vertices["x"], vertices["y"], vertices["z"] = xyz[:, 0], xyz[:, 1], xyz[:, 2]
    if colors is not None:
        rgb = np.clip(np.asarray(colors).reshape(-1, 3), 0, 255).astype(np.uint8)
        vertices["red"], vertices["green"], vertices["blue"] = rgb[:, 0], rgb[:, 1], rgb[:, 2]
    header = "\n".join(
        ["ply", "format binary_little_endian 1.0", "comment vslam landmarks (world frame)",
         f"element vertex {xyz.shape[0]}", *props, "end_header"]
    ) + "\n"
    try:
        with path.open("wb") as f:
            f.write(header.encode("ascii"))
            f.write(vertices.tobytes())
    except OSError as exc:
        raise InputError(f"cannot write: {exc.strerror}", path=path) from None


def read_ply_points(path: str | Path) -> np.ndarray:
    """The ``(P, 3)`` float64 positions of a PLY file written by :func:`write_ply` (for tests and tools)."""
    data = Path(path).read_bytes()
    end = data.index(b"end_header\n") + len(b"end_header\n")
    header = data[:end].decode("ascii").splitlines()
    n = next(int(line.split()[2]) for line in header if line.startswith("element vertex"))
    names = [line.split()[2] for line in header if line.startswith("property")]
    types = {"float": "<f4", "uchar": "u1", "double": "<f8"}
    kinds = [types[line.split()[1]] for line in header if line.startswith("property")]
    vertices = np.frombuffer(data, dtype=np.dtype(list(zip(names, kinds, strict=True))), count=n, offset=end)
    return np.stack([vertices["x"], vertices["y"], vertices["z"]], axis=1).astype(float)


def _json_safe(value: Any) -> Any:
    """``value`` with numpy scalars as Python numbers and non-finite floats as ``None`` (valid JSON)."""
    if isinstance(value, dict):
        return {str(k): _json_safe(v) for k, v in value.items()}
    if isinstance(value, list | tuple):
        return [_json_safe(v) for v in value]
    if isinstance(value, np.generic):
        value = value.item()
    if isinstance(value, float) and not math.isfinite(value):
        return None
    return value


def write_summary(path: Path, summary: dict[str, Any]) -> None:
    """``summary`` as indented JSON (non-finite numbers become ``null``)."""
    try:
        path.write_text(json.dumps(_json_safe(summary), indent=2) + "\n", encoding="utf-8")
    except OSError as exc:
        raise InputError(f"cannot write: {exc.strerror}", path=path) from None


def groundtruth_span(groundtruth: Trajectory, start: float, end: float,
                     margin: float = GROUNDTRUTH_MARGIN_S) -> Trajectory:
    """The ground-truth poses with timestamps in ``[start - margin, end + margin]``."""
    ts = groundtruth.timestamps
    keep = np.flatnonzero((ts >= start - margin) & (ts <= end + margin))
    return groundtruth.subset(keep)


def write_outputs(
    out: Path,
    trajectory: Trajectory,
    keyframes: Trajectory,
    points: np.ndarray,
    summary: dict[str, Any],
    groundtruth: Trajectory | None = None,
    map_trajectories: list[Trajectory] | None = None,
) -> list[Path]:
    """Write every file of the output folder ``out`` (created if needed); returns the paths written.
    ``map_trajectories``: the trajectory of each map of a run with several, written as ``maps/<k>/trajectory.tum``
    (those of an earlier run in the folder are removed)."""
    out = make_out_dir(out)
    for old in sorted(out.glob(f"{MAPS_DIR}/*/{TRAJECTORY_FILE}")):
        old.unlink()
        with contextlib.suppress(OSError):  # the folder holds something else too: kept
            old.parent.rmdir()
    with contextlib.suppress(OSError):
        (out / MAPS_DIR).rmdir()
    written = [out / TRAJECTORY_FILE, out / KEYFRAMES_FILE, out / POINTS_FILE]
    write_tum(written[0], trajectory)
    write_tum(written[1], keyframes)
    write_ply(written[2], points)
    if groundtruth is not None and len(groundtruth):
        written.append(out / GROUNDTRUTH_FILE)
        write_tum(written[-1], groundtruth)
    elif (out / GROUNDTRUTH_FILE).is_file():
        (out / GROUNDTRUTH_FILE).unlink()  # a previous run's: it would be taken for this sequence's
    for k, traj in enumerate(map_trajectories or []):
        path = out / MAPS_DIR / str(k) / TRAJECTORY_FILE
        path.parent.mkdir(parents=True, exist_ok=True)
        write_tum(path, traj)
        written.append(path)
    written.append(out / SUMMARY_FILE)
    write_summary(written[-1], summary)
    log.info("wrote %s", ", ".join(str(p) for p in written))
    return written
