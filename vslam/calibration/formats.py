"""Camera files of other tools, read and written: OpenCV FileStorage YAML, Kalibr camchain, ROS camera_info
and ORB-SLAM3 settings.

Every reader returns ``[camera0]`` or ``[camera0, camera1]`` (camera 0 carrying ``cam1_from_cam0`` when the
file has stereo extrinsics); every writer takes ``camera0[, camera1]``. What a format cannot hold raises
:class:`InputError` instead of being dropped silently (e.g. Kalibr's radtan has no k3, ORB-SLAM3 has no
rational model).

* OpenCV: the keys of OpenCV's calibration samples: ``camera_matrix`` / ``distortion_coefficients`` (mono),
  ``M1 D1 M2 D2 R T`` (stereo_calib) or ``K1 D1 K2 D2 R T`` (fisheye stereo), plus ``image_width``,
  ``image_height`` and ``distortion_model`` (``radtan`` or ``fisheye``, written by this module).
* Kalibr camchain: ``cam0`` / ``cam1`` with ``camera_model: pinhole``, ``intrinsics [fu fv pu pv]``,
  ``distortion_model radtan | equidistant``, ``distortion_coeffs``, ``resolution`` and, for cam1,
  ``T_cn_cnm1`` (= ``cam1_from_cam0``).
* ROS camera_info: ``plumb_bob`` (5), ``rational_polynomial`` (8) or ``equidistant`` (4); one camera per file,
  written unrectified (R = I, P = [K | 0]).
* ORB-SLAM3 settings, file version 1.0: ``Camera.type PinHole | KannalaBrandt8``, ``Camera1.fx ...``,
  ``Camera2.*`` and ``Stereo.T_c1_c2`` (the pose of camera 2 in camera 1 = inverse of ``cam1_from_cam0``).
  Reading also accepts the older ``Camera.fx`` keys (mono).
"""

from __future__ import annotations

from dataclasses import replace
from pathlib import Path
from typing import Any

import cv2
import numpy as np
import yaml

from vslam.camera import Camera
from vslam.errors import InputError
from vslam.transforms import invert_pose, make_pose

FORMATS = ("opencv", "kalibr", "ros", "orbslam3")


def _stereo(cam0: Camera, cam1: Camera | None) -> np.ndarray | None:
    if cam1 is None:
        return None
    if cam0.cam1_from_cam0 is None:
        raise InputError("a stereo camera file needs cam1_from_cam0 on camera 0")
    return np.asarray(cam0.cam1_from_cam0, dtype=float).reshape(4, 4)


def _with_pose(cam0: Camera, pose: np.ndarray | None) -> Camera:
    if pose is None:
        return cam0
    return replace(cam0, cam1_from_cam0=tuple(float(v) for v in np.asarray(pose, dtype=float).ravel()))


def _trim(d: np.ndarray, model: str) -> tuple[float, ...]:
    """Distortion coefficients as a Camera accepts them (trailing zeros of a long vector trimmed)."""
    d = [float(v) for v in np.asarray(d, dtype=float).ravel()]
    if model == "fisheye":
        return tuple(d[:4]) if len(d) >= 4 else tuple(d + [0.0] * (4 - len(d))) if d else ()
    for n in (5, 8, 12, 14):
        if len(d) >= n and not any(d[n:]):
            return tuple(d[:n])
    return tuple(d)


def _camera(k: np.ndarray, d: np.ndarray | None, size: tuple[int, int], model: str, source: Path) -> Camera:
    try:
        return Camera(int(size[0]), int(size[1]), float(k[0, 0]), float(k[1, 1]), float(k[0, 2]),
                      float(k[1, 2]), distortion=_trim(np.zeros(0) if d is None else d, model), model=model)
    except ValueError as exc:
        raise InputError(f"bad camera: {exc}", path=source) from None


# ----------------------------------------------------------------------------------------------------- OpenCV
def _fs_mat(fs: cv2.FileStorage, key: str) -> np.ndarray | None:
    node = fs.getNode(key)
    if node.empty():
        return None
    if node.isSeq():
        return np.array([node.at(i).real() for i in range(node.size())], dtype=float)
    if node.isInt() or node.isReal():
        return np.array([node.real()])
    if not node.isMap():
        return None
    m = node.mat()
    return None if m is None else np.asarray(m, dtype=float)


def read_opencv(path: str | Path, model: str | None = None, size: tuple[int, int] | None = None
                ) -> list[Camera]:
    """Cameras of an OpenCV FileStorage file; ``model``/``size`` fill in what the file does not say."""
    p = Path(path)
    if not p.is_file():
        raise InputError("camera file not found", path=p)
    try:
        fs = cv2.FileStorage(str(p), cv2.FILE_STORAGE_READ)
    except cv2.error:
        raise InputError("not an OpenCV FileStorage file", path=p) from None
    try:
        if not fs.isOpened() or not fs.root().isMap():
            raise InputError("not an OpenCV FileStorage file", path=p)
        node = fs.getNode("distortion_model")
        name = node.string() if not node.empty() else ""
        is_fisheye = name.lower() in ("fisheye", "equidistant", "kannala-brandt")
        model = model or ("fisheye" if is_fisheye else "pinhole")
        w, h = _fs_mat(fs, "image_width"), _fs_mat(fs, "image_height")
        if w is not None and h is not None:
            size = (int(w.ravel()[0]), int(h.ravel()[0]))
        if size is None:
            raise InputError("the file has no image_width / image_height; give the image size", path=p)
        for k0, d0, k1, d1 in (("camera_matrix", "distortion_coefficients", "", ""),
                               ("M1", "D1", "M2", "D2"), ("K1", "D1", "K2", "D2")):
            km = _fs_mat(fs, k0)
            if km is None:
                continue
            cams = [_camera(km, _fs_mat(fs, d0), size, model, p)]
            km1 = _fs_mat(fs, k1) if k1 else None
            if km1 is not None:
                rot, t = _fs_mat(fs, "R"), _fs_mat(fs, "T")
                pose = None if rot is None or t is None else make_pose(rot.reshape(3, 3), t.reshape(3))
                cams = [_with_pose(cams[0], pose), _camera(km1, _fs_mat(fs, d1), size, model, p)]
            return cams
        raise InputError("no camera_matrix, M1 or K1 in the file", path=p)
    finally:
        fs.release()


def write_opencv(path: str | Path, cam0: Camera, cam1: Camera | None = None) -> None:
    """Write an OpenCV FileStorage YAML file (calibration-sample keys; M1 D1 M2 D2 R T for stereo)."""
    pose = _stereo(cam0, cam1)
    fs = cv2.FileStorage(str(path), cv2.FILE_STORAGE_WRITE)
    fs.write("image_width", cam0.width)
    fs.write("image_height", cam0.height)
    fs.write("distortion_model", "fisheye" if cam0.model == "fisheye" else "radtan")
    if cam1 is None or pose is None:
        fs.write("camera_matrix", cam0.K)
        fs.write("distortion_coefficients", cam0.dist_coeffs.reshape(-1, 1))
    else:
        fs.write("M1", cam0.K)
        fs.write("D1", cam0.dist_coeffs.reshape(-1, 1))
        fs.write("M2", cam1.K)
        fs.write("D2", cam1.dist_coeffs.reshape(-1, 1))
        fs.write("R", pose[:3, :3])
        fs.write("T", pose[:3, 3].reshape(3, 1))
    fs.release()


# ----------------------------------------------------------------------------------------------------- Kalibr
def _load_yaml(path: str | Path) -> Any:
    p = Path(path)
    if not p.is_file():
        raise InputError("camera file not found", path=p)
    text = p.read_text()
    if text.startswith("%YAML:"):
        text = text.split("\n", 1)[1] if "\n" in text else ""
    try:
        return yaml.safe_load(text.replace("!!opencv-matrix", ""))
    except yaml.YAMLError as exc:
        raise InputError(f"not valid YAML ({str(exc).splitlines()[0]})", path=p) from None


def read_kalibr(path: str | Path) -> list[Camera]:
    """Cameras ``cam0`` (and ``cam1``) of a Kalibr camchain YAML file."""
    p = Path(path)
    data = _load_yaml(p)
    if not isinstance(data, dict) or "cam0" not in data:
        raise InputError("not a Kalibr camchain (no cam0)", path=p)
    cams: list[Camera] = []
    for key in ("cam0", "cam1"):
        c = data.get(key)
        if c is None:
            break
        try:
            if c.get("camera_model", "pinhole") != "pinhole":
                raise InputError(f"{key}: camera_model '{c['camera_model']}' is not supported (pinhole only)",
                                 path=p)
            dm = c.get("distortion_model", "radtan")
            if dm not in ("radtan", "equidistant", "none"):
                raise InputError(f"{key}: distortion_model '{dm}' is not supported (radtan, equidistant)",
                                 path=p)
            fu, fv, pu, pv = (float(v) for v in c["intrinsics"])
            w, h = (int(v) for v in c["resolution"])
            model = "fisheye" if dm == "equidistant" else "pinhole"
            k = np.array([[fu, 0, pu], [0, fv, pv], [0, 0, 1.0]])
            cam = _camera(k, np.asarray(c.get("distortion_coeffs") or [], dtype=float), (w, h), model, p)
        except (KeyError, TypeError, ValueError) as exc:
            raise InputError(f"{key}: bad or missing entry ({exc})", path=p) from None
        cams.append(cam)
    if len(cams) == 2 and "T_cn_cnm1" in data["cam1"]:
        cams[0] = _with_pose(cams[0], np.asarray(data["cam1"]["T_cn_cnm1"], dtype=float).reshape(4, 4))
    return cams


def _kalibr_cam(cam: Camera) -> dict[str, Any]:
    d = [float(v) for v in cam.distortion] or [0.0] * 4
    if cam.model == "pinhole" and (len(d) > 5 or (len(d) == 5 and d[4] != 0.0)):
        raise InputError("Kalibr's radtan model has 4 coefficients (k1 k2 p1 p2); calibrate with --fix-k3")
    return {"camera_model": "pinhole",
            "intrinsics": [float(cam.fx), float(cam.fy), float(cam.cx), float(cam.cy)],
            "distortion_model": "equidistant" if cam.model == "fisheye" else "radtan",
            "distortion_coeffs": d[:4], "resolution": [cam.width, cam.height]}


def write_kalibr(path: str | Path, cam0: Camera, cam1: Camera | None = None) -> None:
    """Write a Kalibr camchain YAML file."""
    pose = _stereo(cam0, cam1)
    data: dict[str, Any] = {"cam0": _kalibr_cam(cam0)}
    if cam1 is not None and pose is not None:
        data["cam1"] = {**_kalibr_cam(cam1), "T_cn_cnm1": pose.tolist()}
    Path(path).write_text(yaml.safe_dump(data, sort_keys=False, default_flow_style=None))


# -------------------------------------------------------------------------------------------------------- ROS
_ROS_MODELS = {"plumb_bob": 5, "rational_polynomial": 8, "equidistant": 4}


def read_ros(path: str | Path) -> list[Camera]:
    """The camera of a ROS camera_info YAML file."""
    p = Path(path)
    data = _load_yaml(p)
    try:
        dm = data.get("distortion_model", "plumb_bob")
        if dm not in _ROS_MODELS:
            raise InputError(f"distortion_model '{dm}' is not supported ({', '.join(_ROS_MODELS)})", path=p)
        k = np.asarray(data["camera_matrix"]["data"], dtype=float).reshape(3, 3)
        d = np.asarray(data.get("distortion_coefficients", {}).get("data") or [], dtype=float)
        size = (int(data["image_width"]), int(data["image_height"]))
    except (KeyError, TypeError, ValueError, AttributeError) as exc:
        raise InputError(f"not a ROS camera_info file ({exc})", path=p) from None
    return [_camera(k, d, size, "fisheye" if dm == "equidistant" else "pinhole", p)]


def write_ros(path: str | Path, cam: Camera, name: str = "camera") -> None:
    """Write a ROS camera_info YAML file (unrectified: R = I, P = [K | 0])."""
    if cam.model == "fisheye":
        dm, n = "equidistant", 4
    else:
        n = 8 if len(cam.distortion) > 5 else 5
        if len(cam.distortion) > 8 and any(cam.distortion[8:]):
            raise InputError("ROS camera_info holds at most 8 pinhole coefficients (rational_polynomial)")
        dm = "rational_polynomial" if n == 8 else "plumb_bob"
    d = (list(cam.dist_coeffs) + [0.0] * n)[:n]
    p = np.concatenate([cam.K, np.zeros((3, 1))], axis=1)

    def mat(rows: int, cols: int, values: Any) -> dict[str, Any]:
        return {"rows": rows, "cols": cols, "data": [float(v) for v in np.asarray(values).ravel()]}

    data = {"image_width": cam.width, "image_height": cam.height, "camera_name": name,
            "camera_matrix": mat(3, 3, cam.K), "distortion_model": dm,
            "distortion_coefficients": mat(1, n, d), "rectification_matrix": mat(3, 3, np.eye(3)),
            "projection_matrix": mat(3, 4, p)}
    Path(path).write_text(yaml.safe_dump(data, sort_keys=False, default_flow_style=None))


# ---------------------------------------------------------------------------------------------- ORB-SLAM3
def read_orbslam3(path: str | Path) -> list[Camera]:
    """Cameras of an ORB-SLAM3 settings file (version 1.0 keys, or the older mono ``Camera.fx`` keys)."""
    p = Path(path)
    data = _load_yaml(p)
    if not isinstance(data, dict):
        raise InputError("not an ORB-SLAM3 settings file", path=p)
    kind = str(data.get("Camera.type", "PinHole"))
    if kind not in ("PinHole", "KannalaBrandt8"):
        raise InputError(f"Camera.type '{kind}' is not supported (PinHole, KannalaBrandt8)", path=p)
    model = "fisheye" if kind == "KannalaBrandt8" else "pinhole"
    names = ("k1", "k2", "k3", "k4") if model == "fisheye" else ("k1", "k2", "p1", "p2", "k3")
    try:
        size = (int(data["Camera.width"]), int(data["Camera.height"]))
        cams = []
        for prefix in ("Camera1.", "Camera2.") if "Camera1.fx" in data else ("Camera.",):
            if prefix + "fx" not in data:
                continue
            k = np.array([[data[prefix + "fx"], 0, data[prefix + "cx"]], [0, data[prefix + "fy"],
                          data[prefix + "cy"]], [0, 0, 1.0]], dtype=float)
            d = [float(data.get(prefix + n, 0.0)) for n in names]
            if model == "pinhole" and prefix + "k3" not in data:
                d = d[:4]
            cams.append(_camera(k, np.asarray(d), size, model, p))
        if not cams:
            raise KeyError("Camera1.fx")
        fps = data.get("Camera.fps")
        cams = [replace(c, fps=None if fps is None else float(fps)) for c in cams]
        t12 = data.get("Stereo.T_c1_c2")
        if len(cams) == 2 and isinstance(t12, dict):
            cams[0] = _with_pose(cams[0], invert_pose(np.asarray(t12["data"], dtype=float).reshape(4, 4)))
    except (KeyError, TypeError, ValueError) as exc:
        raise InputError(f"bad or missing ORB-SLAM3 setting ({exc})", path=p) from None
    return cams


def write_orbslam3(path: str | Path, cam0: Camera, cam1: Camera | None = None,
                   fps: float | None = None) -> None:
    """Write an ORB-SLAM3 settings file (version 1.0)."""
    pose = _stereo(cam0, cam1)
    if cam0.model == "pinhole" and len(cam0.distortion) > 5:
        raise InputError("ORB-SLAM3's PinHole camera has at most 5 coefficients (k1 k2 p1 p2 k3)")
    fisheye = cam0.model == "fisheye"
    names = ("k1", "k2", "k3", "k4") if fisheye else ("k1", "k2", "p1", "p2", "k3")
    lines = ["%YAML:1.0", "---", 'File.version: "1.0"', "",
             f'Camera.type: "{"KannalaBrandt8" if fisheye else "PinHole"}"']
    for i, cam in enumerate([cam0] + ([cam1] if cam1 is not None else []), start=1):
        lines += [f"Camera{i}.{k}: {float(getattr(cam, k))!r}" for k in ("fx", "fy", "cx", "cy")]
        lines += [f"Camera{i}.{n}: {float(v)!r}" for n, v in zip(names, cam.dist_coeffs, strict=False)]
    lines += [f"Camera.width: {cam0.width}", f"Camera.height: {cam0.height}",
              f"Camera.fps: {int(round(fps or cam0.fps or 30))}", "Camera.RGB: 1"]
    if pose is not None:
        t12 = invert_pose(pose)
        data = ", ".join(f"{float(v)!r}" for v in t12.ravel())
        lines += ["", "Stereo.ThDepth: 60.0", "Stereo.T_c1_c2: !!opencv-matrix", "  rows: 4", "  cols: 4",
                  "  dt: f", f"  data: [{data}]"]
    Path(path).write_text("\n".join(lines) + "\n")


# ------------------------------------------------------------------------------------------------------ any
def read_cameras(fmt: str, path: str | Path) -> list[Camera]:
    """Read cameras in format ``fmt`` (one of :data:`FORMATS`, or ``vslam`` for the project's YAML)."""
    if fmt == "vslam":
        return [Camera.load(path)]
    readers = {"opencv": read_opencv, "kalibr": read_kalibr, "ros": read_ros, "orbslam3": read_orbslam3}
    if fmt not in readers:
        raise InputError(f"unknown camera file format '{fmt}' (choose from vslam, {', '.join(FORMATS)})")
    return readers[fmt](path)


def write_cameras(fmt: str, path: str | Path, cam0: Camera, cam1: Camera | None = None) -> list[Path]:
    """Write cameras in format ``fmt``; returns the files written (ROS: one per camera, ``_right`` suffix)."""
    p = Path(path)
    if fmt == "vslam":
        cam0.save(p)
        return [p]
    if fmt == "ros":
        write_ros(p, cam0, "left" if cam1 is not None else "camera")
        if cam1 is None:
            return [p]
        right = p.with_name(p.stem + "_right" + p.suffix)
        write_ros(right, cam1, "right")
        return [p, right]
    writers = {"opencv": write_opencv, "kalibr": write_kalibr, "orbslam3": write_orbslam3}
    if fmt not in writers:
        raise InputError(f"unknown camera file format '{fmt}' (choose from vslam, {', '.join(FORMATS)})")
    writers[fmt](p, cam0, cam1)
    return [p]
