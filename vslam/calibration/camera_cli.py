"""``vslam camera``: convert, show and apply camera files.

Examples::

    vslam camera convert camera.yaml orbslam3_settings.yaml --to orbslam3
    vslam camera convert kalibr_camchain.yaml stereo.yaml          # formats from the content / the name
    vslam camera show camera.yaml --figure undistortion.png
    vslam camera undistort camera.yaml images/*.png --out undistorted/

Formats: ``vslam`` (the project's YAML), ``opencv`` (FileStorage), ``kalibr`` (camchain), ``ros``
(camera_info), ``orbslam3`` (settings). An input's format is recognised from its content; an output's from
``--to`` or else from its file name (``.xml`` or ``opencv``, ``kalibr`` or ``camchain``, ``ros`` or
``camera_info``, ``orb``; any other ``.yaml`` / ``.yml`` is the project's format).
"""

from __future__ import annotations

import argparse
import logging
import math
from pathlib import Path

import cv2
import numpy as np
import yaml

from vslam.calibration.formats import FORMATS, read_cameras, write_cameras
from vslam.camera import Camera
from vslam.errors import InputError

log = logging.getLogger(__name__)

ALL_FORMATS = ("vslam", *FORMATS)
_NAME_HINTS = (("camchain", "kalibr"), ("kalibr", "kalibr"), ("camera_info", "ros"), ("ros", "ros"),
               ("orb", "orbslam3"), ("opencv", "opencv"))


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Sub-commands of ``vslam camera``."""
    sub = parser.add_subparsers(dest="action", required=True, metavar="ACTION")
    p = sub.add_parser("convert", help="convert a camera file to another tool's format")
    p.add_argument("input", help="camera file (vslam, OpenCV, Kalibr, ROS or ORB-SLAM3)")
    p.add_argument("output", help="file to write")
    p.add_argument("--to", choices=ALL_FORMATS, help="output format (default: from the output's name)")
    p.add_argument("--from", dest="source_format", choices=ALL_FORMATS,
                   help="input format (default: from the content)")
    p.add_argument("--size", metavar="WxH", help="image size, for OpenCV files that do not state it")
    p = sub.add_parser("show", help="parameters and field of view; --figure: the undistortion of a checker")
    p.add_argument("input", help="camera file")
    p.add_argument("--figure", metavar="PNG", help="write the undistortion of a checker pattern as a figure")
    p.add_argument("--size", metavar="WxH", help="image size, for OpenCV files that do not state it")
    p = sub.add_parser("undistort", help="undistort images with a camera file (same K, no distortion)")
    p.add_argument("input", help="camera file (one camera)")
    p.add_argument("images", nargs="+", help="images to undistort")
    p.add_argument("--out", required=True, metavar="DIR", help="folder for the undistorted images")
    p.add_argument("--size", metavar="WxH", help="image size, for OpenCV files that do not state it")


# ------------------------------------------------------------------------------------------------ formats
def _read_text(path: Path) -> str:
    if not path.is_file():
        raise InputError("camera file not found", path=path)
    try:
        return path.read_bytes().decode("utf-8")
    except UnicodeDecodeError:
        raise InputError("not a camera file (not text)", path=path) from None


def detect_format(path: str | Path) -> str:
    """The format of a camera file from its content; an unknown one raises :class:`InputError`."""
    p = Path(path)
    text = _read_text(p)
    if text.lstrip().startswith("<?xml") or "<opencv_storage>" in text:
        return "opencv"
    body = text.split("\n", 1)[1] if text.startswith("%YAML") and "\n" in text else text
    try:
        data = yaml.safe_load(body.replace("!!opencv-matrix", ""))
    except yaml.YAMLError:
        data = None
    if not isinstance(data, dict):
        raise InputError("unknown camera file format (not a vslam, OpenCV, Kalibr, ROS or ORB-SLAM3 file)",
                         path=p)
    keys = set(map(str, data))
    if any(k.startswith(("Camera.", "Camera1.")) for k in keys):
        return "orbslam3"
    if "cam0" in keys:
        return "kalibr"
    if keys & {"camera_matrix", "M1", "K1"}:
        node = data.get("camera_matrix")
        is_ros = isinstance(node, dict) and "dt" not in node and not text.startswith("%YAML")
        return "ros" if is_ros else "opencv"
    if keys & {"fx", "fy", "width", "height", "model"}:
        return "vslam"
    raise InputError("unknown camera file format (not a vslam, OpenCV, Kalibr, ROS or ORB-SLAM3 file)", path=p)


def format_from_name(path: str | Path) -> str:
    """The output format from a file name; :class:`InputError` when the name does not tell."""
    p = Path(path)
    name = p.name.lower()
    if p.suffix.lower() == ".xml":
        return "opencv"
    for hint, fmt in _NAME_HINTS:
        if hint in name:
            return fmt
    if p.suffix.lower() in (".yaml", ".yml"):
        return "vslam"
    raise InputError(f"cannot tell the format from the name; give --to ({', '.join(ALL_FORMATS)})", path=p)


def _size(text: str | None) -> tuple[int, int] | None:
    if not text:
        return None
    w, sep, h = text.lower().partition("x")
    if not sep or not w.isdigit() or not h.isdigit() or int(w) <= 0 or int(h) <= 0:
        raise InputError(f"--size: expected WIDTHxHEIGHT, got '{text}'")
    return int(w), int(h)


def load_cameras(path: str | Path, fmt: str | None = None, size: tuple[int, int] | None = None
                 ) -> list[Camera]:
    """The camera(s) of a file in any known format (``[cam0]`` or ``[cam0, cam1]``).

    A vslam file with ``cam1_from_cam0`` is stereo when its ``NAME_right.yaml`` partner exists.
    """
    p = Path(path)
    fmt = fmt or detect_format(p)
    if fmt == "opencv":
        from vslam.calibration.formats import read_opencv

        return read_opencv(p, size=size)
    cams = read_cameras(fmt, p)
    if fmt == "vslam" and cams[0].cam1_from_cam0 is not None:
        partner = p.with_name(p.stem + "_right" + p.suffix)
        if partner.is_file():
            cams.append(Camera.load(partner))
    return cams


def load_mono(path: str | Path, size: tuple[int, int] | None = None) -> Camera:
    """The one camera of a file; a stereo file raises :class:`InputError`."""
    cams = load_cameras(path, size=size)
    if len(cams) != 1:
        raise InputError(f"a stereo file ({len(cams)} cameras) where one camera is expected; convert it to "
                         "one camera per file first", path=path)
    return cams[0]


# ------------------------------------------------------------------------------------------- field of view
def axis_angle(cam: Camera, pixels: np.ndarray) -> np.ndarray:
    """Angle (radians) between the optical axis and the rays of pixels ``(N, 2)``; fisheye rays may pass 90
    degrees (solved from ``theta_d = theta (1 + k1 theta^2 + ...)`` by Newton steps)."""
    q = np.asarray(pixels, dtype=float).reshape(-1, 2)
    if cam.model != "fisheye":
        return np.arctan(np.linalg.norm(cam.undistort_points(q), axis=1))
    k = list(cam.distortion) or [0.0] * 4
    theta_d = np.hypot((q[:, 0] - cam.cx) / cam.fx, (q[:, 1] - cam.cy) / cam.fy)
    theta = theta_d.copy()
    for _ in range(50):
        t2 = theta * theta
        f = theta * (1 + t2 * (k[0] + t2 * (k[1] + t2 * (k[2] + t2 * k[3])))) - theta_d
        df = 1 + t2 * (3 * k[0] + t2 * (5 * k[1] + t2 * (7 * k[2] + t2 * 9 * k[3])))
        theta = theta - f / df
    return theta


def field_of_view(cam: Camera) -> dict[str, float]:
    """Horizontal, vertical and diagonal field of view, degrees: the angles from the optical axis of the rays
    through two opposite edges of the image, added (pixel-centre convention: the image spans -0.5 .. width
    - 0.5). Horizontal: along the principal point's row; vertical: its column; diagonal: the top-left and the
    bottom-right corners. Fisheye fields can exceed 180 degrees."""
    w, h = cam.width, cam.height
    pairs = {"horizontal": ((-0.5, cam.cy), (w - 0.5, cam.cy)), "vertical": ((cam.cx, -0.5), (cam.cx, h - 0.5)),
             "diagonal": ((-0.5, -0.5), (w - 0.5, h - 0.5))}
    return {name: math.degrees(float(axis_angle(cam, np.array([a, b])).sum())) for name, (a, b) in pairs.items()}


def describe(cam: Camera, tag: str = "camera") -> list[str]:
    """Lines of ``vslam camera show`` for one camera."""
    fov = field_of_view(cam)
    model = "fisheye (Kannala-Brandt)" if cam.model == "fisheye" else f"pinhole radtan, {len(cam.distortion)} coef."
    lines = [f"{tag}: {model}, {cam.width}x{cam.height}",
             f"  fx {cam.fx:.6g}  fy {cam.fy:.6g}  cx {cam.cx:.6g}  cy {cam.cy:.6g}",
             f"  distortion {', '.join(f'{d:.6g}' for d in cam.distortion) or 'none'}",
             f"  field of view: horizontal {fov['horizontal']:.2f} deg, vertical {fov['vertical']:.2f} deg, "
             f"diagonal {fov['diagonal']:.2f} deg"]
    if cam.fps is not None:
        lines.append(f"  fps {cam.fps:g}")
    if cam.cam1_from_cam0 is not None:
        pose = np.reshape(cam.cam1_from_cam0, (4, 4))
        lines.append(f"  stereo: baseline {np.linalg.norm(pose[:3, 3]):.6g} (cam1_from_cam0 translation)")
    report = cam.extra.get("report")
    if isinstance(report, dict) and isinstance(report.get("uncertainty"), dict):
        u = report["uncertainty"]
        lines.append(f"  calibration: RMS {report.get('rms_px')} px, {report.get('views')} views; projection "
                     f"uncertainty at {u.get('distance')} {u.get('distance_unit', '')}: centre "
                     f"{u.get('centre_px')} px, worst corner {u.get('worst_corner_px')} px "
                     f"({u.get('worst_corner')})")
    return lines


# ----------------------------------------------------------------------------------------------- undistort
def undistort_maps(cam: Camera) -> tuple[np.ndarray, np.ndarray]:
    """``(map_x, map_y)`` for ``cv2.remap``: the undistorted image with the same K and no distortion."""
    size = cam.size
    if cam.model == "fisheye":
        return cv2.fisheye.initUndistortRectifyMap(cam.K, cam.dist_coeffs, np.eye(3), cam.K, size, cv2.CV_32FC1)
    return cv2.initUndistortRectifyMap(cam.K, cam.dist_coeffs, np.eye(3), cam.K, size, cv2.CV_32FC1)


def checker(cam: Camera, squares: int = 12) -> np.ndarray:
    """A checker pattern with square cells, as the ideal (undistorted) pinhole camera would see it."""
    cell = max(cam.width, cam.height) / squares
    u, v = np.meshgrid(np.arange(cam.width), np.arange(cam.height))
    pattern = ((np.floor((u - cam.cx) / cell) + np.floor((v - cam.cy) / cell)) % 2).astype(np.uint8)
    return np.where(pattern == 1, 230, 25).astype(np.uint8)


def distorted_view(cam: Camera, ideal: np.ndarray) -> np.ndarray:
    """What the camera records of a scene whose ideal pinhole image (same K) is ``ideal``."""
    u, v = np.meshgrid(np.arange(cam.width, dtype=float), np.arange(cam.height, dtype=float))
    src = cam.undistort_pixels(np.column_stack([u.ravel(), v.ravel()])).reshape(cam.height, cam.width, 2)
    return cv2.remap(ideal, src[..., 0].astype(np.float32), src[..., 1].astype(np.float32), cv2.INTER_LINEAR,
                     borderMode=cv2.BORDER_CONSTANT, borderValue=128)


def undistortion_figure(cam: Camera, path: str | Path) -> None:
    """A PNG: a checker pattern as the camera records it, and the same after undistortion."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    seen = distorted_view(cam, checker(cam))
    mx, my = undistort_maps(cam)
    fixed = cv2.remap(seen, mx, my, cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT, borderValue=128)
    fig, axes = plt.subplots(1, 2, figsize=(11, 5.5 * cam.height / cam.width + 0.8))
    for ax, img, title in ((axes[0], seen, "recorded (distorted)"), (axes[1], fixed, "undistorted (same K)")):
        ax.imshow(img, cmap="gray", vmin=0, vmax=255)
        ax.set_title(title)
        ax.set_axis_off()
    fov = field_of_view(cam)
    fig.suptitle(f"{cam.model}, {cam.width}x{cam.height}, fx {cam.fx:.1f}; field of view "
                 f"{fov['horizontal']:.1f} x {fov['vertical']:.1f} deg")
    fig.tight_layout()
    fig.savefig(str(path), dpi=90)
    plt.close(fig)


def undistort_images(cam: Camera, images: list[str], out_dir: str | Path) -> list[Path]:
    """Undistort every image into ``out_dir`` (same names); returns the files written."""
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    mx, my = undistort_maps(cam)
    written = []
    for name in images:
        img = cv2.imread(name, cv2.IMREAD_UNCHANGED)
        if img is None:
            raise InputError("cannot read the image" if Path(name).is_file() else "image not found", path=name)
        if (img.shape[1], img.shape[0]) != cam.size:
            raise InputError(f"image is {img.shape[1]}x{img.shape[0]}, the camera is {cam.width}x{cam.height}",
                             path=name)
        target = out / Path(name).name
        if target.resolve() == Path(name).resolve():
            raise InputError("--out would overwrite the input image", path=name)
        cv2.imwrite(str(target), cv2.remap(img, mx, my, cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT))
        written.append(target)
    return written


# --------------------------------------------------------------------------------------------------- main
def _convert(args: argparse.Namespace) -> list[str]:
    src = Path(args.input)
    fmt_in = args.source_format or detect_format(src)
    cams = load_cameras(src, fmt_in, _size(args.size))
    fmt_out = args.to or format_from_name(args.output)
    Path(args.output).parent.mkdir(parents=True, exist_ok=True)
    if fmt_out == "vslam" and len(cams) == 2:
        out = Path(args.output)
        cams[0].save(out)
        right = out.with_name(out.stem + "_right" + out.suffix)
        cams[1].save(right)
        files = [out, right]
    else:
        files = write_cameras(fmt_out, args.output, *cams)
    what = "stereo pair" if len(cams) == 2 else "camera"
    return [f"{src} ({fmt_in}) -> {fmt_out}: {what}, wrote {', '.join(map(str, files))}"]


def main(args: argparse.Namespace) -> int:
    """Run ``vslam camera ACTION``; returns the exit code."""
    lines: list[str]
    if args.action == "convert":
        lines = _convert(args)
    elif args.action == "show":
        cams = load_cameras(args.input, size=_size(args.size))
        lines = [f"{args.input} ({detect_format(args.input)})"]
        for i, cam in enumerate(cams):
            lines += describe(cam, "camera" if len(cams) == 1 else f"camera {i}")
        if args.figure:
            Path(args.figure).parent.mkdir(parents=True, exist_ok=True)
            undistortion_figure(cams[0], args.figure)
            lines.append(f"wrote {args.figure}")
    else:
        cam = load_mono(args.input, size=_size(args.size))
        files = undistort_images(cam, list(args.images), args.out)
        lines = [f"undistorted {len(files)} image(s) into {args.out} (same K, no distortion)"]
    print("\n".join(lines))
    return 0
