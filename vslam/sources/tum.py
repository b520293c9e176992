"""TUM RGB-D folders: ``rgb.txt`` + ``rgb/``, optionally ``depth.txt`` + ``depth/`` and ``groundtruth.txt``.

``rgb.txt`` / ``depth.txt`` lines are ``timestamp filename`` (seconds, path relative to the folder), ``#``
lines are comments. The camera is the project's ``calib/tum_frN.yaml``, N taken from the ``freiburgN`` name in
the header comment of ``rgb.txt`` (``# file: 'rgbd_dataset_freiburg3_teddy.bag'``) or from the folder name.
Depth images are associated with colour images as TUM's ``associate.py`` does: greedily by smallest time
difference, each depth image used at most once, at most 20 ms apart.
"""

from __future__ import annotations

import logging
import re
import sys
from pathlib import Path

import numpy as np

from vslam.camera import Camera
from vslam.errors import InputError
from vslam.sources.base import (
    FileSequence,
    FrameRef,
    SequenceInfo,
    check_increasing,
    check_size,
    data_lines,
    first_readable,
)

log = logging.getLogger(__name__)

#: largest time difference between an associated colour and depth image, seconds (associate.py's default)
MAX_DEPTH_DIFFERENCE = 0.02


def is_tum(path: Path) -> bool:
    """Whether ``path`` is a TUM RGB-D folder (``rgb.txt`` and ``rgb/``)."""
    return (path / "rgb.txt").is_file() and (path / "rgb").is_dir()


def calib_dir() -> Path:
    """The project's ``calib/`` folder of camera files: beside the ``vslam`` package in a checkout or an
    editable install, else ``<prefix>/share/vslam/calib`` where a wheel installs it."""
    checkout = Path(__file__).resolve().parents[2] / "calib"
    if checkout.is_dir():
        return checkout
    return Path(sys.prefix) / "share" / "vslam" / "calib"


def read_list(path: Path) -> tuple[np.ndarray, list[Path], list[int]]:
    """A ``timestamp filename`` list file: ``(N,)`` seconds, the files (absolute), the line numbers."""
    stamps: list[float] = []
    files: list[Path] = []
    numbers: list[int] = []
    for number, line in data_lines(path, "file list"):
        parts = line.split()
        if len(parts) < 2:
            raise InputError("expected 'timestamp filename'", path=path, line=number)
        try:
            t = float(parts[0])
        except ValueError:
            raise InputError(f"not a timestamp: '{parts[0]}'", path=path, line=number) from None
        if not np.isfinite(t):
            raise InputError(f"not a finite timestamp: '{parts[0]}'", path=path, line=number)
        stamps.append(t)
        files.append(path.parent / parts[1])
        numbers.append(number)
    if not stamps:
        raise InputError("lists no images", path=path)
    check_increasing(stamps, path, numbers)
    return np.asarray(stamps), files, numbers


def associate(
    first: np.ndarray, second: np.ndarray, max_difference: float = MAX_DEPTH_DIFFERENCE
) -> np.ndarray:
    """For each time of ``first (N,)`` the index into ``second (M,)`` (sorted) matched to it, or -1.

    TUM ``associate.py``: all pairs closer than ``max_difference`` seconds, taken greedily from the closest,
    each element used at most once. Returns ``(N,)`` int.
    """
    pairs: list[tuple[float, int, int]] = []
    lo = np.searchsorted(second, first - max_difference, side="left")
    hi = np.searchsorted(second, first + max_difference, side="right")
    for i in range(len(first)):
        for j in range(int(lo[i]), int(hi[i])):
            d = abs(float(first[i]) - float(second[j]))
            if d < max_difference:
                pairs.append((d, i, j))
    pairs.sort()
    match = np.full(len(first), -1, dtype=int)
    used = np.zeros(len(second), dtype=bool)
    for _, i, j in pairs:
        if match[i] < 0 and not used[j]:
            match[i] = j
            used[j] = True
    return match


def tum_camera(path: Path) -> Camera:
    """The camera of a TUM folder from the ``freiburgN`` name in ``rgb.txt``'s header or the folder name."""
    header = " ".join(
        line
        for line in (path / "rgb.txt").read_text(encoding="utf-8", errors="replace").splitlines()[:10]
        if line.startswith("#")
    )
    found = re.search(r"freiburg(\d)", header) or re.search(r"freiburg(\d)", path.name)
    if found is None:
        raise InputError(
            "cannot tell which TUM camera (no 'freiburgN' in the rgb.txt header or the folder "
            "name): pass --camera FILE (calib/tum_fr1.yaml, tum_fr2.yaml or tum_fr3.yaml)",
            path=path,
        )
    file = calib_dir() / f"tum_fr{found.group(1)}.yaml"
    if not file.is_file():
        raise InputError(
            f"no camera file for TUM freiburg{found.group(1)} ({file} not found): pass --camera FILE",
            path=path,
        )
    return Camera.load(file)


def open_tum(
    path: Path, camera: Camera | None, fps: float | None, max_frames: int | None, with_depth: bool = False
) -> FileSequence:
    """A TUM RGB-D folder with its camera (``calib/tum_frN.yaml`` unless given), depth and ground truth."""
    if fps is not None:
        log.warning("%s: ignoring fps=%g, the TUM dataset has its own timestamps", path, fps)
    stamps, files, _ = read_list(path / "rgb.txt")
    if max_frames is not None:
        stamps, files = stamps[:max_frames], files[:max_frames]
    depth_files: list[Path | None] = [None] * len(files)
    has_depth = (path / "depth.txt").is_file()
    if has_depth:
        d_stamps, d_files, _ = read_list(path / "depth.txt")
        match = associate(stamps, d_stamps)
        depth_files = [d_files[j] if j >= 0 else None for j in match]
        missing = int(np.sum(match < 0))
        if missing:
            log.info(
                "%s: %d of %d colour images have no depth image within %g ms",
                path,
                missing,
                len(files),
                MAX_DEPTH_DIFFERENCE * 1000,
            )
    if camera is None:
        camera = tum_camera(path)
    refs = [
        FrameRef(k, float(t), f, d)
        for k, (t, f, d) in enumerate(zip(stamps, files, depth_files, strict=True))
    ]
    first_ref, first = first_readable(refs, path)
    check_size(camera, first.shape[1], first.shape[0], first_ref.path)
    groundtruth = None
    gt_file = path / "groundtruth.txt"
    if gt_file.is_file():
        from vslam.trajectory.io import read_trajectory

        groundtruth = read_trajectory(gt_file, fmt="tum")
    info = SequenceInfo(path.name, "tum", path, camera, len(refs), has_depth, groundtruth)
    return FileSequence(info, refs, with_depth)
