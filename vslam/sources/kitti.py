"""KITTI odometry sequences: ``sequences/XX/{image_0/, times.txt, calib.txt}``, ground truth ``poses/XX.txt``.

The left gray camera (``image_0``, cam0) is read, and with ``stereo`` (``--mode stereo``) the right one
(``image_1``, the same file names; :mod:`vslam.sources.stereo`: KITTI's pairs are rectified, the baseline is
``-P1[0, 3] / P1[0, 0]``). ``calib.txt`` lines are ``P0: 12 numbers`` (3x4
row-major projection matrices of the rectified cameras): ``P0`` gives fx, fy, cx, cy (no distortion), ``P1``
the stereo extrinsics ``cam1_from_cam0`` (translation ``inverse(K1) @ P1[:, 3]``, no rotation). The image size
is that of the first image. The ground truth ``../../poses/XX.txt`` (relative to ``sequences/XX``) holds
``world_from_cam0`` poses, one per line of ``times.txt``. Without ``times.txt`` the frames are taken at
KITTI's 10 Hz (or ``fps``), with a warning, and pose k belongs to frame k.
"""

from __future__ import annotations

import logging
from dataclasses import replace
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
    natural_key,
)
from vslam.sources.stereo import (
    StereoRig,
    already_rectified,
    check_right_images,
    kitti_baseline,
    rectified_camera,
    with_baseline,
)

log = logging.getLogger(__name__)

#: nominal KITTI frame rate (the real one is about 9.65 Hz; ``times.txt`` gives the actual times)
KITTI_FPS = 10.0


def is_kitti(path: Path) -> bool:
    """Whether ``path`` looks like a KITTI odometry sequence folder (``image_0/``)."""
    return (path / "image_0").is_dir()


def read_calib(path: Path) -> dict[str, np.ndarray]:
    """``calib.txt``: each ``NAME: 12 numbers`` line as a ``(3, 4)`` matrix."""
    out: dict[str, np.ndarray] = {}
    for number, line in data_lines(path, "calibration"):
        name, sep, rest = line.partition(":")
        if not sep:
            raise InputError("expected 'P0: 12 numbers'", path=path, line=number)
        try:
            values = np.array([float(v) for v in rest.split()])
        except ValueError:
            raise InputError(f"not numbers after '{name}:'", path=path, line=number) from None
        if values.size != 12:
            raise InputError(
                f"'{name}' has {values.size} numbers, expected 12 (3x4 row-major)", path=path, line=number
            )
        out[name.strip()] = values.reshape(3, 4)
    return out


def kitti_camera(calib: Path, width: int, height: int) -> Camera:
    """The cam0 camera of a ``calib.txt`` for images of ``width x height``."""
    mats = read_calib(calib)
    if "P0" not in mats:
        raise InputError("no 'P0:' line (the left gray camera's projection matrix)", path=calib)
    p0 = mats["P0"]
    k0 = p0[:, :3]
    if k0[0, 0] <= 0 or k0[1, 1] <= 0:
        raise InputError("P0 has a non-positive focal length", path=calib)
    cam1_from_cam0 = None
    if "P1" in mats:
        p1 = mats["P1"]
        pose = np.eye(4)
        pose[:3, 3] = np.linalg.solve(p1[:, :3], p1[:, 3]) - np.linalg.solve(k0, p0[:, 3])
        cam1_from_cam0 = tuple(float(v) for v in pose.ravel())
    return Camera(
        width=width,
        height=height,
        fx=float(k0[0, 0]),
        fy=float(k0[1, 1]),
        cx=float(k0[0, 2]),
        cy=float(k0[1, 2]),
        fps=KITTI_FPS,
        cam1_from_cam0=cam1_from_cam0,
    )


def is_kitti_stereo(path: Path) -> bool:
    """Whether a KITTI sequence folder has the right gray camera's images (``image_1/``)."""
    return (path / "image_1").is_dir()


def kitti_stereo(path: Path, camera: Camera, refs: list[FrameRef]) -> tuple[StereoRig, list[FrameRef]]:
    """The stereo rig of a KITTI sequence and its frames with their ``image_1`` files; InputError for a folder
    without ``image_1/``, or a ``calib.txt`` whose ``P1`` is not the rectified right camera of ``P0``."""
    right = path / "image_1"
    if not right.is_dir():
        raise InputError("--mode stereo needs the right camera's images: no image_1/ folder", path=path)
    calib = path / "calib.txt"
    if camera.stereo_baseline is None:
        mats = read_calib(calib)
        if "P0" not in mats or "P1" not in mats:
            raise InputError("--mode stereo needs the 'P0:' and 'P1:' lines (the stereo baseline)", path=calib)
        camera = with_baseline(camera, kitti_baseline(mats["P0"], mats["P1"], calib))
    camera = rectified_camera(camera, calib)
    refs = [replace(r, right_path=right / r.path.name) for r in refs]
    check_right_images(refs, camera.size, right)
    return already_rectified(camera, calib), refs


def read_times(path: Path) -> tuple[np.ndarray, list[int]]:
    """``times.txt``: ``(N,)`` seconds and the line numbers; must increase."""
    stamps: list[float] = []
    numbers: list[int] = []
    for number, line in data_lines(path, "timestamps"):
        try:
            stamps.append(float(line.split()[0]))
        except ValueError:
            raise InputError(f"not a time in seconds: '{line}'", path=path, line=number) from None
        numbers.append(number)
    check_increasing(stamps, path, numbers)
    return np.asarray(stamps), numbers


def open_kitti(
    path: Path, camera: Camera | None, fps: float | None, max_frames: int | None, with_depth: bool = False,
    stereo: bool = False,
) -> FileSequence:
    """A KITTI odometry sequence folder ``sequences/XX``: cam0 images, calib.txt camera, ground truth; with
    ``stereo`` the ``image_1`` images too (:func:`kitti_stereo`)."""
    if not (path / "calib.txt").is_file():
        raise InputError("KITTI sequence folder without calib.txt (image_0/ is there)", path=path)
    has_times = (path / "times.txt").is_file()
    rate = fps if fps is not None else KITTI_FPS
    if not has_times:
        log.warning("%s: no times.txt; frames are taken %g s apart (%g Hz%s)", path, 1.0 / rate, rate,
                    "" if fps is not None else ", KITTI's rate; --fps sets another")
    elif fps is not None:
        log.warning("%s: ignoring fps=%g, KITTI has its own timestamps (times.txt)", path, fps)
    images = sorted(
        (p for p in (path / "image_0").iterdir() if p.suffix.lower() == ".png"),
        key=lambda p: natural_key(p.name),
    )
    if not images:
        raise InputError("no PNG images in image_0/", path=path / "image_0")
    stamps = read_times(path / "times.txt")[0] if has_times else np.arange(len(images)) / rate
    if len(stamps) != len(images):
        raise InputError(
            f"has {len(stamps)} times but image_0/ has {len(images)} images", path=path / "times.txt"
        )
    if max_frames is not None:
        stamps, images = stamps[:max_frames], images[:max_frames]
    refs = [FrameRef(k, float(t), f) for k, (t, f) in enumerate(zip(stamps, images, strict=True))]
    first_ref, first = first_readable(refs, path / "image_0")
    if camera is None:
        camera = kitti_camera(path / "calib.txt", first.shape[1], first.shape[0])
    check_size(camera, first.shape[1], first.shape[0], first_ref.path)
    rig = None
    if stereo:
        rig, refs = kitti_stereo(path, camera, refs)
        camera = rig.camera
    groundtruth = None
    poses = path.parent.parent / "poses" / f"{path.name}.txt"
    if poses.is_file():
        from vslam.trajectory.io import Trajectory, read_trajectory

        if has_times:
            groundtruth = read_trajectory(poses, fmt="kitti", times=path / "times.txt")
        else:  # pose k belongs to frame k, taken at the same rate as the frames
            by_index = read_trajectory(poses, fmt="kitti")
            groundtruth = Trajectory(by_index.timestamps / rate, by_index.poses)
    else:
        log.info("%s: no ground truth (%s not found)", path, poses)
    name = f"kitti_{path.name}" if path.parent.name == "sequences" else path.name
    info = SequenceInfo(name, "kitti", path, camera, len(refs), False, groundtruth, rig)
    return FileSequence(info, refs, with_depth)
