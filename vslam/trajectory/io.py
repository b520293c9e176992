"""The :class:`Trajectory` type and its file formats: TUM, KITTI odometry and EuRoC ground-truth csv.

Formats (one pose a line, ``#`` comment lines and blank lines are ignored):

* ``tum``: ``timestamp tx ty tz qx qy qz qw``; timestamp in seconds, quaternion in x y z w order (Sturm et al.
  2012).
* ``kitti``: 12 numbers, the first three rows of the 4x4 ``world_from_cam`` matrix in row-major order. The
  file has no timestamps: they come from a ``times.txt`` (one time in seconds a line) when one is given,
  otherwise the trajectory has frame indices as timestamps and :attr:`Trajectory.has_timestamps` is false.
* ``euroc``: comma-separated ``timestamp[ns], px, py, pz, qw, qx, qy, qz[, anything else]`` (the
  ``state_groundtruth_estimate0/data.csv`` layout; quaternion in w x y z order).

The format is found from the extension (``.csv`` is EuRoC) and the content (8 columns: TUM, 12: KITTI); an
explicit ``fmt`` overrides both. Every problem in a file raises :class:`vslam.errors.InputError` naming the
file and the line: a wrong column count, a value that is not a finite number, a zero quaternion, a rotation
that is not one, a timestamp before the previous one, a duplicate timestamp (unless allowed), a file without
poses.
"""

from __future__ import annotations

import logging
import math
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Literal

import numpy as np

from vslam.errors import InputError
from vslam.transforms import make_pose, matrix_to_quat_xyzw, quat_xyzw_to_matrix, wxyz_to_xyzw, xyzw_to_wxyz

log = logging.getLogger(__name__)

Format = Literal["tum", "kitti", "euroc"]
FORMATS: tuple[Format, ...] = ("tum", "kitti", "euroc")

_TUM_COLUMNS = 8
_KITTI_COLUMNS = 12
_EUROC_MIN_COLUMNS = 8
#: largest allowed deviation of a KITTI rotation block from orthonormality (max abs entry of R^T R - I)
_ROTATION_TOLERANCE = 1e-3


@dataclass(frozen=True, eq=False)
class Trajectory:
    """A sequence of timed camera poses.

    Attributes:
        timestamps: ``(N,)`` float64, seconds, increasing (non-decreasing when a file with duplicate
        timestamps
            was read with ``allow_duplicates``). Frame indices ``0, 1, ...`` when the source
            had no timestamps (see ``has_timestamps``).
        poses: ``(N, 4, 4)`` float64 ``world_from_cam`` rigid transforms: column 3 is the camera centre in the
            world frame, the upper-left block rotates camera-frame vectors into the world frame.
        has_timestamps: false when ``timestamps`` are frame indices (a KITTI file read without ``times.txt``);
            such trajectories are associated by index.
    """

    timestamps: np.ndarray
    poses: np.ndarray
    has_timestamps: bool = True

    def __post_init__(self) -> None:
        ts = np.asarray(self.timestamps, dtype=float).reshape(-1)
        poses = np.asarray(self.poses, dtype=float)
        if poses.shape != (ts.shape[0], 4, 4):
            raise ValueError(f"poses must be ({ts.shape[0]}, 4, 4), got {poses.shape}")
        object.__setattr__(self, "timestamps", ts)
        object.__setattr__(self, "poses", poses)

    def __len__(self) -> int:
        return int(self.timestamps.shape[0])

    @property
    def positions(self) -> np.ndarray:
        """``(N, 3)`` camera centres in the world frame (metres, or the estimate's arbitrary unit)."""
        return self.poses[:, :3, 3]

    @property
    def rotations(self) -> np.ndarray:
        """``(N, 3, 3)`` ``world_from_cam`` rotations."""
        return self.poses[:, :3, :3]

    def subset(self, indices: np.ndarray | Sequence[int]) -> Trajectory:
        """The poses at ``indices`` (an integer array), in that order."""
        idx = np.asarray(indices, dtype=int)
        return Trajectory(self.timestamps[idx], self.poses[idx], self.has_timestamps)

    def path_length(self) -> float:
        """Total length of the polyline through the camera centres."""
        if len(self) < 2:
            return 0.0
        return float(np.linalg.norm(np.diff(self.positions, axis=0), axis=1).sum())


# ----------------------------------------------------------------------------------------------- reading


def _data_lines(path: Path) -> list[tuple[int, str]]:
    """(1-based line number, stripped text) of every non-blank, non-comment line."""
    try:
        text = path.read_text(encoding="utf-8", errors="replace")
    except FileNotFoundError:
        raise InputError("no such file", path=path) from None
    except IsADirectoryError:
        raise InputError("is a directory, expected a trajectory file", path=path) from None
    except OSError as exc:
        raise InputError(f"cannot read: {exc.strerror}", path=path) from None
    out = []
    for number, raw in enumerate(text.splitlines(), start=1):
        line = raw.strip()
        if line and not line.startswith("#"):
            out.append((number, line))
    return out


def _split(line: str) -> list[str]:
    return line.replace(",", " ").split()


def detect_format(path: str | Path) -> Format:
    """The format of a trajectory file from its extension and its first data line."""
    path = Path(path)
    lines = _data_lines(path)
    if path.suffix.lower() == ".csv":
        return "euroc"
    if not lines:
        raise InputError("no poses in file (empty or only comments)", path=path)
    number, first = lines[0]
    n = len(_split(first))
    if "," in first and n >= _EUROC_MIN_COLUMNS:
        return "euroc"
    if n == _TUM_COLUMNS:
        return "tum"
    if n == _KITTI_COLUMNS:
        return "kitti"
    raise InputError(
        f"cannot tell the trajectory format from {n} columns (TUM has 8, KITTI 12, EuRoC csv 8 or more "
        "comma-separated); pass --format",
        path=path,
        line=number,
    )


def _parse_rows(path: Path, lines: list[tuple[int, str]], columns: int, what: str, at_least: bool = False):
    """``(M, columns)`` float array of the lines, with per-line errors."""
    rows = np.empty((len(lines), columns))
    for i, (number, line) in enumerate(lines):
        tokens = _split(line)
        if len(tokens) != columns and not (at_least and len(tokens) > columns):
            expect = f"{columns} or more" if at_least else str(columns)
            raise InputError(
                f"expected {expect} columns ({what}), found {len(tokens)}", path=path, line=number
            )
        for j in range(columns):
            try:
                value = float(tokens[j])
            except ValueError:
                raise InputError(f"not a number: '{tokens[j]}'", path=path, line=number) from None
            if not math.isfinite(value):
                raise InputError(f"value '{tokens[j]}' is not a finite number", path=path, line=number)
            rows[i, j] = value
    return rows


def _check_timestamps(
    path: Path, stamps: np.ndarray, numbers: Sequence[int], allow_duplicates: bool = False
) -> None:
    steps = np.diff(stamps)
    back = np.nonzero(steps < 0.0)[0]
    if back.size:
        i = int(back[0]) + 1
        raise InputError(
            f"timestamp goes backwards: {float(stamps[i])!r} after {float(stamps[i - 1])!r} "
            f"(line {numbers[i - 1]})",
            path=path,
            line=numbers[i],
        )
    dup = np.nonzero(steps == 0.0)[0]
    if dup.size and not allow_duplicates:
        i = int(dup[0]) + 1
        raise InputError(
            f"duplicate timestamp {float(stamps[i])!r} (also on line {numbers[i - 1]}); "
            "pass --allow-duplicates to keep such poses",
            path=path,
            line=numbers[i],
        )
    if dup.size:
        log.warning(
            "%s: %d duplicate timestamps (kept), the first on line %d", path, dup.size, numbers[dup[0] + 1]
        )


def _quat_rotations(path: Path, quat_xyzw: np.ndarray, numbers: Sequence[int]) -> np.ndarray:
    norms = np.linalg.norm(quat_xyzw, axis=1)
    bad = np.nonzero(norms < 1e-6)[0]
    if bad.size:
        raise InputError("zero quaternion", path=path, line=numbers[int(bad[0])])
    return quat_xyzw_to_matrix(quat_xyzw)


def _read_times(path: Path, expected: int, poses_path: Path) -> np.ndarray:
    lines = _data_lines(path)
    rows = _parse_rows(path, lines, 1, "one time in seconds a line", at_least=False)
    stamps = rows[:, 0]
    if stamps.shape[0] != expected:
        raise InputError(f"has {stamps.shape[0]} times but {poses_path} has {expected} poses", path=path)
    _check_timestamps(path, stamps, [n for n, _ in lines])
    return stamps


def read_trajectory(
    path: str | Path,
    fmt: Format | None = None,
    times: str | Path | None = None,
    allow_duplicates: bool = False,
) -> Trajectory:
    """Read a trajectory file; ``fmt`` overrides the detection, ``times`` gives a KITTI file its timestamps.

    Timestamps must increase; ``allow_duplicates`` keeps poses that repeat the previous timestamp (some
    official ground-truth files have a few, rounded to 0.1 ms), with a warning.
    """
    path = Path(path)
    fmt = fmt or detect_format(path)
    if fmt not in FORMATS:
        raise InputError(f"unknown trajectory format '{fmt}' (choose from {', '.join(FORMATS)})")
    lines = _data_lines(path)
    if not lines:
        raise InputError("no poses in file (empty or only comments)", path=path)
    numbers = [n for n, _ in lines]
    if fmt == "tum":
        rows = _parse_rows(path, lines, _TUM_COLUMNS, "timestamp tx ty tz qx qy qz qw")
        stamps = rows[:, 0]
        rotations = _quat_rotations(path, rows[:, 4:8], numbers)
        poses = make_pose(rotations, rows[:, 1:4])
        has_stamps = True
    elif fmt == "euroc":
        rows = _parse_rows(path, lines, _EUROC_MIN_COLUMNS, "timestamp[ns], px, py, pz, qw, qx, qy, qz", True)
        stamps = rows[:, 0] * 1e-9
        rotations = _quat_rotations(path, wxyz_to_xyzw(rows[:, 4:8]), numbers)
        poses = make_pose(rotations, rows[:, 1:4])
        has_stamps = True
    else:
        rows = _parse_rows(path, lines, _KITTI_COLUMNS, "3x4 pose matrix, row-major")
        poses = np.tile(np.eye(4), (rows.shape[0], 1, 1))
        poses[:, :3, :] = rows.reshape(-1, 3, 4)
        r = poses[:, :3, :3]
        dev = np.abs(np.einsum("nji,njk->nik", r, r) - np.eye(3)).max(axis=(1, 2))
        bad = np.nonzero((dev > _ROTATION_TOLERANCE) | (np.linalg.det(r) < 0))[0]
        if bad.size:
            raise InputError("the 3x3 block is not a rotation matrix", path=path, line=numbers[int(bad[0])])
        if times is not None:
            stamps = _read_times(Path(times), rows.shape[0], path)
            has_stamps = True
        else:
            stamps = np.arange(rows.shape[0], dtype=float)
            has_stamps = False
    _check_timestamps(path, stamps, numbers, allow_duplicates)
    log.debug("read %d poses (%s) from %s", len(stamps), fmt, path)
    return Trajectory(stamps, poses, has_stamps)


# ----------------------------------------------------------------------------------------------- writing


def _fmt(value: float) -> str:
    """Shortest text that reads back to the same float64."""
    return repr(float(value))


def write_trajectory(
    path: str | Path, trajectory: Trajectory, fmt: Format = "tum", times: str | Path | None = None
) -> None:
    """Write ``trajectory`` in ``fmt`` with full float64 precision.

    For ``kitti`` the timestamps go to ``times`` when it is given (they are lost otherwise). For ``euroc``
    they are rounded to integer nanoseconds.
    """
    path = Path(path)
    if fmt not in FORMATS:
        raise InputError(f"unknown trajectory format '{fmt}' (choose from {', '.join(FORMATS)})")
    t = trajectory.positions
    lines: list[str] = []
    if fmt == "kitti":
        rows = trajectory.poses[:, :3, :].reshape(-1, 12)
        lines = [" ".join(_fmt(v) for v in row) for row in rows]
        if times is not None:
            Path(times).write_text("".join(_fmt(s) + "\n" for s in trajectory.timestamps), encoding="utf-8")
    else:
        q = matrix_to_quat_xyzw(trajectory.rotations) if len(trajectory) else np.empty((0, 4))
        if fmt == "tum":
            lines = ["# timestamp tx ty tz qx qy qz qw"]
            for s, p, qq in zip(trajectory.timestamps, t, q, strict=True):
                lines.append(" ".join(_fmt(v) for v in (s, *p, *qq)))
        else:
            lines = [
                "#timestamp [ns], p_RS_R_x [m], p_RS_R_y [m], p_RS_R_z [m], q_RS_w [], q_RS_x [], q_RS_y [], "
                "q_RS_z []"
            ]
            for s, p, qq in zip(trajectory.timestamps, t, xyzw_to_wxyz(q), strict=True):
                ns = int(round(float(s) * 1e9))
                lines.append(",".join([str(ns)] + [_fmt(v) for v in (*p, *qq)]))
    path.write_text("\n".join(lines) + "\n", encoding="utf-8")
    log.debug("wrote %d poses (%s) to %s", len(trajectory), fmt, path)
