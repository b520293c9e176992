"""EuRoC MAV folders (ASL format): ``mav0/cam0/{data.csv, data/, sensor.yaml}``.

``data.csv`` lines are ``timestamp [ns],filename``. The camera comes from ``cam0/sensor.yaml`` (``intrinsics``
fu fv cu cv, ``resolution``, ``distortion_model`` radial-tangential or equidistant,
``distortion_coefficients``, ``rate_hz``; ``T_BS`` is ``body_from_cam``). When ``cam1/sensor.yaml`` exists the
camera also gets ``cam1_from_cam0 = inverse(T_BS cam1) @ T_BS cam0``. Ground truth is
``state_groundtruth_estimate0/data.csv`` (``world_from_body``), moved into the camera frame: ``world_from_cam0
= world_from_body @ body_from_cam0``. With ``stereo`` (``--mode stereo``) cam0 and cam1 are rectified into a
stereo pair (:mod:`vslam.sources.stereo`); cam1's image of a frame is the one with cam0's timestamp.
"""

from __future__ import annotations

import logging
from dataclasses import replace
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np
import yaml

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
from vslam.sources.stereo import (
    StereoRig,
    already_rectified,
    check_right_images,
    rectified_camera,
    rectify_pinhole_pair,
)

if TYPE_CHECKING:
    from vslam.trajectory.io import Trajectory

log = logging.getLogger(__name__)

_DISTORTION_MODELS = {"radial-tangential": "pinhole", "radtan": "pinhole", "equidistant": "fisheye"}


def euroc_root(path: Path) -> Path | None:
    """The ``mav0`` folder when ``path`` is one or contains one, else ``None``."""
    if path.name == "mav0" and path.is_dir():
        return path
    if (path / "mav0").is_dir():
        return path / "mav0"
    return None


def read_sensor_yaml(path: Path) -> dict[str, Any]:
    """An EuRoC ``sensor.yaml`` (its ``%YAML:1.0`` directive is OpenCV's; PyYAML refuses it) as a dict."""
    if not path.is_file():
        raise InputError("camera calibration not found", path=path)
    text = path.read_text(encoding="utf-8", errors="replace")
    if text.startswith("%YAML"):
        text = text.split("\n", 1)[1] if "\n" in text else ""
    try:
        data = yaml.safe_load(text)
    except yaml.YAMLError as exc:
        raise InputError(f"not valid YAML ({str(exc).splitlines()[0]})", path=path) from None
    if not isinstance(data, dict):
        raise InputError("not a YAML mapping", path=path)
    return data


def _matrix(data: dict[str, Any], key: str, source: Path) -> np.ndarray:
    """A 4x4 ``{rows, cols, data}`` entry of a sensor.yaml."""
    try:
        return np.asarray(data[key]["data"], dtype=float).reshape(4, 4)
    except KeyError:
        raise InputError(f"missing key '{key}'", path=source) from None
    except (TypeError, ValueError):
        raise InputError(f"'{key}' is not a 4x4 matrix", path=source) from None


def euroc_camera(mav0: Path, cam: str = "cam0") -> tuple[Camera, np.ndarray]:
    """The camera of ``mav0/<cam>/sensor.yaml`` and its ``body_from_cam`` ``(4, 4)`` (``T_BS``)."""
    source = mav0 / cam / "sensor.yaml"
    data = read_sensor_yaml(source)
    missing = [k for k in ("intrinsics", "resolution", "T_BS") if k not in data]
    if missing:
        raise InputError(f"missing key(s): {', '.join(missing)}", path=source)
    body_from_cam = _matrix(data, "T_BS", source)
    dist_model = str(data.get("distortion_model", "radial-tangential"))
    if dist_model not in _DISTORTION_MODELS:
        raise InputError(
            f"unsupported distortion_model '{dist_model}' (radial-tangential or equidistant)", path=source
        )
    cam1_from_cam0 = None
    other = mav0 / "cam1" / "sensor.yaml"
    if cam == "cam0" and other.is_file():
        cam1_from_cam0 = np.linalg.inv(_matrix(read_sensor_yaml(other), "T_BS", other)) @ body_from_cam
    try:
        fu, fv, cu, cv = (float(v) for v in data["intrinsics"])
        width, height = (int(v) for v in data["resolution"])
        camera = Camera(
            width=width,
            height=height,
            fx=fu,
            fy=fv,
            cx=cu,
            cy=cv,
            distortion=tuple(float(v) for v in data.get("distortion_coefficients") or ()),
            model=_DISTORTION_MODELS[dist_model],
            fps=None if data.get("rate_hz") is None else float(data["rate_hz"]),
            cam1_from_cam0=None
            if cam1_from_cam0 is None
            else tuple(float(v) for v in cam1_from_cam0.ravel()),
            extra={"body_from_cam": [float(v) for v in body_from_cam.ravel()]},
        )
    except (TypeError, ValueError) as exc:
        raise InputError(f"bad camera calibration: {exc}", path=source) from None
    return camera, body_from_cam


def read_data_csv(path: Path) -> tuple[np.ndarray, list[Path], list[int]]:
    """``cam0/data.csv``: ``(N,)`` timestamps in seconds, the image files, the line numbers."""
    ns: list[int] = []
    files: list[Path] = []
    numbers: list[int] = []
    for number, line in data_lines(path, "image list"):
        parts = [p.strip() for p in line.split(",")]
        if len(parts) < 2:
            raise InputError("expected 'timestamp [ns],filename'", path=path, line=number)
        try:
            ns.append(int(parts[0]))
        except ValueError:
            raise InputError(
                f"not a timestamp in nanoseconds: '{parts[0]}'", path=path, line=number
            ) from None
        files.append(path.parent / "data" / parts[1])
        numbers.append(number)
    if not ns:
        raise InputError("lists no images", path=path)
    check_increasing(ns, path, numbers)
    return np.asarray(ns, dtype=np.int64) * 1e-9, files, numbers


def euroc_groundtruth(mav0: Path, body_from_cam: np.ndarray) -> Trajectory | None:
    """``state_groundtruth_estimate0/data.csv`` as ``world_from_cam`` poses, or ``None`` when absent."""
    folder = mav0 / "state_groundtruth_estimate0"
    file = folder / "data.csv"
    if not file.is_file():
        if folder.is_dir():
            log.info("%s: no data.csv, so no ground truth (other files there are not read)", folder)
        return None
    from vslam.trajectory.io import Trajectory, read_trajectory  # noqa: F811 - the runtime import

    gt = read_trajectory(file, fmt="euroc")
    world_from_sensor = gt.poses
    sensor_yaml = folder / "sensor.yaml"
    if sensor_yaml.is_file():  # the estimate's T_BS (identity in EuRoC): body_from_sensor
        world_from_sensor = world_from_sensor @ np.linalg.inv(
            _matrix(read_sensor_yaml(sensor_yaml), "T_BS", sensor_yaml)
        )
    return Trajectory(gt.timestamps, world_from_sensor @ body_from_cam)


def is_euroc_stereo(mav0: Path) -> bool:
    """Whether an EuRoC ``mav0`` folder has both cameras (``cam0/`` and ``cam1/``)."""
    return (mav0 / "cam0").is_dir() and (mav0 / "cam1").is_dir()


def euroc_stereo(mav0: Path, camera: Camera | None, refs: list[FrameRef]) -> tuple[StereoRig, list[FrameRef]]:
    """The rectified stereo rig of cam0 and cam1 and the frames with their cam1 images (by timestamp; a cam0
    image without a cam1 one at its time has none). An explicit ``camera`` must be rectified already (the
    images are then used as they are). InputError for a missing cam1 or a pair that cannot be rectified."""
    cam1_dir = mav0 / "cam1"
    if not cam1_dir.is_dir():
        raise InputError("--mode stereo needs the right camera: no cam1/ folder", path=mav0)
    stamps, files, _ = read_data_csv(cam1_dir / "data.csv")
    by_time = dict(zip(stamps.tolist(), files, strict=True))
    refs = [replace(r, right_path=by_time.get(r.timestamp)) for r in refs]
    if camera is not None:
        rig = already_rectified(rectified_camera(camera, mav0 / "cam0" / "sensor.yaml"))
    else:
        cam0, body_from_cam0 = euroc_camera(mav0, "cam0")
        cam1, body_from_cam1 = euroc_camera(mav0, "cam1")
        rig = rectify_pinhole_pair(cam0, cam1, np.linalg.inv(body_from_cam1) @ body_from_cam0,
                                   cam1_dir / "sensor.yaml")
    missing = sum(r.right_path is None for r in refs)
    if missing:
        log.warning("%s: %d of %d cam0 images have no cam1 image at their time", mav0, missing, len(refs))
    check_right_images(refs, rig.camera.size, cam1_dir)
    return rig, refs


def open_euroc(
    path: Path, camera: Camera | None, fps: float | None, max_frames: int | None, with_depth: bool = False,
    stereo: bool = False,
) -> FileSequence:
    """An EuRoC ``mav0`` folder (or its parent): cam0 images, cam0 calibration, ground truth if present; with
    ``stereo`` the rectified pair of cam0 and cam1 (:func:`euroc_stereo`)."""
    mav0 = euroc_root(path)
    if mav0 is None:
        raise InputError("not an EuRoC folder (no mav0/)", path=path)
    if fps is not None:
        log.warning("%s: ignoring fps=%g, the EuRoC dataset has its own timestamps", path, fps)
    stamps, files, _ = read_data_csv(mav0 / "cam0" / "data.csv")
    if max_frames is not None:
        stamps, files = stamps[:max_frames], files[:max_frames]
    own, body_from_cam = euroc_camera(mav0)
    refs = [FrameRef(k, float(t), f) for k, (t, f) in enumerate(zip(stamps, files, strict=True))]
    rig = None
    if stereo:
        rig, refs = euroc_stereo(mav0, camera, refs)
    camera = rig.camera if rig is not None else camera or own
    first_ref, first = first_readable(refs, mav0)
    check_size(camera, first.shape[1], first.shape[0], first_ref.path)
    name = mav0.parent.name or "mav0"
    info = SequenceInfo(name, "euroc", mav0, camera, len(refs), False, euroc_groundtruth(mav0, body_from_cam),
                        rig)
    return FileSequence(info, refs, with_depth)
