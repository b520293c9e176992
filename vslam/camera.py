"""Camera models and the project's camera YAML file.

Two models:

* ``pinhole``: pinhole with OpenCV radial-tangential distortion, coefficients ``(k1, k2, p1, p2[, k3])``.
* ``fisheye``: Kannala-Brandt / OpenCV fisheye (equidistant) with ``(k1, k2, k3, k4)``.

A pinhole camera may also carry a ``correction``: a smooth field added to the distorted normalized coordinates,
``x_d += sum_n a_n phi_n(x, y)``, ``y_d += sum_n b_n phi_n(x, y)`` over the monomials ``phi`` of degree 2 and up
of the ideal normalized coordinates (:func:`correction_basis`). The final refinement of a monocular run estimates
it when the data ask for it (:mod:`vslam.slam.camera_field`); no camera file of a dataset has one.

Points in the camera frame follow OpenCV's convention: x right, y down, z forward. Pixel coordinates have the
centre of the top-left pixel at (0, 0).

The YAML file (what ``vslam run --camera`` reads)::

    model: pinhole          # or fisheye
    width: 640
    height: 480
    fx: 535.4
    fy: 539.2
    cx: 320.1
    cy: 247.6
    distortion: [0, 0, 0, 0, 0]   # OpenCV order; optional, default no distortion
    correction: [a_1, ..., a_n, b_1, ..., b_n]  # optional (pinhole), see above
    fps: 30                       # optional
    depth_scale: 5000             # optional, depth image value per metre (RGB-D)
    rgbd_baseline: 0.0747         # optional, virtual stereo baseline of RGB-D input, metres (bf = baseline * fx)
    stereo_baseline: 0.537        # optional, baseline of a rectified stereo pair (this camera the left), metres
    cam1_from_cam0: [16 numbers]  # optional, row-major 4x4 (stereo)
"""

from __future__ import annotations

from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

import cv2
import numpy as np
import yaml

from vslam.errors import InputError

MODELS = ("pinhole", "fisheye")
_REQUIRED = ("width", "height", "fx", "fy", "cx", "cy")


def correction_terms(n: int) -> list[tuple[int, int]]:
    """Exponents ``(i, j)`` of the first ``n`` correction monomials ``x^i y^j``: degree 2 (``x^2, xy, y^2``),
    then 3, and so on, each degree from the highest power of ``x`` down."""
    terms: list[tuple[int, int]] = []
    degree = 2
    while len(terms) < n:
        terms += [(degree - j, j) for j in range(degree + 1)]
        degree += 1
    return terms[:n]


def correction_basis(xy: np.ndarray, n: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The first ``n`` correction monomials at normalized points ``xy`` ``(N, 2)`` and their derivatives along
    x and y: three ``(N, n)`` arrays."""
    terms = correction_terms(n)
    top = max((max(t) for t in terms), default=0)
    xp = np.ones((len(xy), top + 1))
    yp = np.ones((len(xy), top + 1))
    for d in range(1, top + 1):
        xp[:, d] = xp[:, d - 1] * xy[:, 0]
        yp[:, d] = yp[:, d - 1] * xy[:, 1]
    i = np.array([t[0] for t in terms], dtype=np.int64)
    j = np.array([t[1] for t in terms], dtype=np.int64)
    value = xp[:, i] * yp[:, j]
    d_dx = i * xp[:, np.maximum(i - 1, 0)] * yp[:, j]
    d_dy = j * xp[:, i] * yp[:, np.maximum(j - 1, 0)]
    return value, d_dx, d_dy


@dataclass(frozen=True)
class Camera:
    """An intrinsic camera model (immutable)."""

    width: int
    """Image width in pixels."""
    height: int
    """Image height in pixels."""
    fx: float
    """Focal length along x, pixels."""
    fy: float
    """Focal length along y, pixels."""
    cx: float
    """Principal point x, pixels."""
    cy: float
    """Principal point y, pixels."""
    distortion: tuple[float, ...] = ()
    """Distortion coefficients in OpenCV order: pinhole ``(k1, k2, p1, p2[, k3])``, fisheye ``(k1..k4)``."""
    model: str = "pinhole"
    """``"pinhole"`` (radial-tangential) or ``"fisheye"`` (Kannala-Brandt)."""
    correction: tuple[float, ...] = ()
    """Pinhole only: coefficients ``(a_1..a_n, b_1..b_n)`` of the correction field added to the distorted
    normalized x and y (see the module); empty: none."""
    fps: float | None = None
    """Frame rate, frames per second, when known."""
    depth_scale: float | None = None
    """Depth image value per metre for RGB-D input (TUM: 5000)."""
    rgbd_baseline: float | None = None
    """Baseline of the virtual stereo camera of RGB-D input, metres: a keypoint at depth ``z`` gets the right
    coordinate ``u - baseline * fx / z`` (as ORB-SLAM's ``Stereo.b``), and points closer than
    ``SlamConfig.close_depth_baselines`` baselines count as close."""
    stereo_baseline: float | None = None
    """Baseline of a rectified stereo pair whose left camera this is, metres: the right camera sits at ``x =
    +baseline`` in this camera's frame with the same intrinsics and orientation, so a point at depth ``z`` is seen
    ``baseline * fx / z`` pixels to the left in the right image. Set on the rectified camera of a stereo run
    (``--mode stereo``); a camera file with it is taken as already rectified."""
    cam1_from_cam0: tuple[float, ...] | None = None
    """Stereo extrinsics: the 4x4 pose of camera 0 in camera 1, row-major (16 numbers)."""
    extra: dict[str, Any] = field(default_factory=dict, compare=False, hash=False)
    """Unrecognised keys of the YAML file, kept so that a round trip loses nothing."""

    def __post_init__(self) -> None:
        if self.model not in MODELS:
            raise ValueError(f"unknown camera model '{self.model}' (choose from {', '.join(MODELS)})")
        if self.width <= 0 or self.height <= 0 or self.fx <= 0 or self.fy <= 0:
            raise ValueError("width, height, fx and fy must be positive")
        n = len(self.distortion)
        if self.model == "pinhole" and n not in (0, 4, 5, 8, 12, 14):
            raise ValueError(f"pinhole distortion needs 4, 5, 8, 12 or 14 coefficients, got {n}")
        if self.model == "fisheye" and n not in (0, 4):
            raise ValueError(f"fisheye distortion needs 4 coefficients, got {n}")
        if self.correction and (self.model != "pinhole" or len(self.correction) % 2):
            raise ValueError("a correction needs a pinhole camera and an even number of coefficients "
                             f"(a_1..a_n, b_1..b_n), got {len(self.correction)} for a {self.model} camera")
        if self.depth_scale is not None and not self.depth_scale > 0:
            raise ValueError(f"depth_scale must be positive (depth image value per metre), got {self.depth_scale:g}")
        if self.rgbd_baseline is not None and not self.rgbd_baseline > 0:
            raise ValueError(f"rgbd_baseline must be positive (metres), got {self.rgbd_baseline:g}")
        if self.stereo_baseline is not None and not self.stereo_baseline > 0:
            raise ValueError(f"stereo_baseline must be positive (metres), got {self.stereo_baseline:g}")

    # ----------------------------------------------------------------- matrices
    @property
    def K(self) -> np.ndarray:  # noqa: N802 - the standard name
        """The 3x3 intrinsic matrix."""
        return np.array([[self.fx, 0.0, self.cx], [0.0, self.fy, self.cy], [0.0, 0.0, 1.0]])

    @property
    def dist_coeffs(self) -> np.ndarray:
        """Distortion coefficients as a float array for OpenCV (zeros when there is none)."""
        if self.distortion:
            return np.asarray(self.distortion, dtype=float)
        return np.zeros(4 if self.model == "fisheye" else 5)

    @property
    def is_distorted(self) -> bool:
        """Whether any distortion or correction coefficient is non-zero."""
        return any(abs(c) > 0 for c in self.distortion) or any(abs(c) > 0 for c in self.correction)

    def correction_at(self, xy: np.ndarray) -> np.ndarray:
        """The correction field ``(N, 2)`` at ideal normalized points ``xy`` ``(N, 2)`` (zeros without one)."""
        xy = np.asarray(xy, dtype=float).reshape(-1, 2)
        if not self.correction:
            return np.zeros_like(xy)
        n = len(self.correction) // 2
        phi = correction_basis(xy, n)[0]
        c = np.asarray(self.correction, dtype=float)
        return np.stack([phi @ c[:n], phi @ c[n:]], axis=1)

    def without_correction(self) -> Camera:
        """The same camera without its correction field."""
        return replace(self, correction=())

    @property
    def size(self) -> tuple[int, int]:
        """``(width, height)`` in pixels."""
        return (self.width, self.height)

    # ------------------------------------------------------------- projection
    def project(self, points_cam: np.ndarray) -> np.ndarray:
        """Pixels ``(N, 2)`` of points ``(N, 3)`` in the camera frame (z > 0 expected; not checked)."""
        p = np.asarray(points_cam, dtype=float).reshape(-1, 3)
        if self.model == "fisheye":
            xy = self._distort_fisheye(p)
        else:
            xy = self.distort_normalized(p[:, :2] / p[:, 2:3])
        return np.stack([self.fx * xy[:, 0] + self.cx, self.fy * xy[:, 1] + self.cy], axis=1)

    def distort_normalized(self, xy: np.ndarray) -> np.ndarray:
        """Distorted normalized coordinates ``(N, 2)`` of ideal ones ``(N, 2)`` (pinhole model)."""
        xy = np.asarray(xy, dtype=float).reshape(-1, 2)
        if self.model != "pinhole":
            pts = np.concatenate([xy, np.ones((len(xy), 1))], axis=1)
            return self._distort_fisheye(pts)
        if self.correction:
            return self.without_correction().distort_normalized(xy) + self.correction_at(xy)
        if not self.is_distorted:
            return xy.copy()
        if len(self.distortion) > 5:
            pix, _ = cv2.projectPoints(
                np.concatenate([xy, np.ones((len(xy), 1))], 1), np.zeros(3), np.zeros(3), np.eye(3),
                self.dist_coeffs,
            )
            return pix.reshape(-1, 2)
        d = list(self.distortion) + [0.0] * (5 - len(self.distortion))
        k1, k2, p1, p2, k3 = d
        x, y = xy[:, 0], xy[:, 1]
        r2 = x * x + y * y
        radial = 1 + r2 * (k1 + r2 * (k2 + r2 * k3))
        xd = x * radial + 2 * p1 * x * y + p2 * (r2 + 2 * x * x)
        yd = y * radial + p1 * (r2 + 2 * y * y) + 2 * p2 * x * y
        return np.stack([xd, yd], axis=1)

    def _distort_fisheye(self, p: np.ndarray) -> np.ndarray:
        """Distorted normalized coordinates ``(N, 2)`` of camera-frame points ``(N, 3)`` (Kannala-Brandt)."""
        k = list(self.distortion) if self.distortion else [0.0] * 4
        r = np.linalg.norm(p[:, :2], axis=1)
        theta = np.arctan2(r, p[:, 2])
        t2 = theta * theta
        theta_d = theta * (1 + t2 * (k[0] + t2 * (k[1] + t2 * (k[2] + t2 * k[3]))))
        scale = np.where(r > 1e-12, theta_d / np.maximum(r, 1e-12), 1.0 / np.maximum(p[:, 2], 1e-12))
        return p[:, :2] * scale[:, None]

    def undistort_points(self, pixels: np.ndarray) -> np.ndarray:
        """Ideal normalized coordinates ``(N, 2)`` (x/z, y/z) of distorted pixels ``(N, 2)``."""
        uv = np.asarray(pixels, dtype=np.float64).reshape(-1, 1, 2)
        if len(uv) == 0:
            return np.zeros((0, 2))
        if self.model == "fisheye":
            crit = (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 30, 1e-12)
            out = cv2.fisheye.undistortPoints(uv, self.K, self.dist_coeffs, criteria=crit)
            return out.reshape(-1, 2)
        if self.correction:
            return self._undistort_corrected(uv.reshape(-1, 2))
        if not self.is_distorted:
            u = uv.reshape(-1, 2)
            return np.stack([(u[:, 0] - self.cx) / self.fx, (u[:, 1] - self.cy) / self.fy], axis=1)
        crit = (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 40, 1e-14)
        out = cv2.undistortPoints(uv, self.K, self.dist_coeffs, R=None, P=None, criteria=crit)
        return out.reshape(-1, 2)

    def _undistort_corrected(self, pixels: np.ndarray) -> np.ndarray:
        """:meth:`undistort_points` with a correction field: the fixed point of ``x = g(x_d - c(x))``, ``g`` the
        inverse of the OpenCV part and ``c`` the field (small and smooth, so a contraction: 9 steps to 1e-13 over
        KITTI 07's image with its field)."""
        base = self.without_correction()
        observed = np.stack([(pixels[:, 0] - self.cx) / self.fx, (pixels[:, 1] - self.cy) / self.fy], axis=1)
        ideal = base.undistort_points(pixels)
        for _ in range(50):
            target = observed - self.correction_at(ideal)
            step = base.undistort_points(np.stack([self.fx * target[:, 0] + self.cx,
                                                   self.fy * target[:, 1] + self.cy], axis=1))
            done = np.abs(step - ideal).max(initial=0.0) < 1e-13
            ideal = step
            if done:
                break
        return ideal

    def undistort_pixels(self, pixels: np.ndarray) -> np.ndarray:
        """Pixels ``(N, 2)`` of the ideal pinhole camera with the same K, for distorted pixels ``(N, 2)``."""
        xy = self.undistort_points(pixels)
        return np.stack([self.fx * xy[:, 0] + self.cx, self.fy * xy[:, 1] + self.cy], axis=1)

    def distort_pixels(self, ideal: np.ndarray) -> np.ndarray:
        """Pixels ``(N, 2)`` of the (distorted) image for pixels ``(N, 2)`` of the ideal pinhole camera with the
        same K: the inverse of :meth:`undistort_pixels`."""
        xy = (np.asarray(ideal, dtype=float).reshape(-1, 2) - [self.cx, self.cy]) / [self.fx, self.fy]
        return self.project(np.c_[xy, np.ones(len(xy))])

    def unproject(self, pixels: np.ndarray) -> np.ndarray:
        """Unit bearing vectors ``(N, 3)`` in the camera frame for pixels ``(N, 2)``."""
        xy = self.undistort_points(pixels)
        rays = np.concatenate([xy, np.ones((len(xy), 1))], axis=1)
        return rays / np.linalg.norm(rays, axis=1, keepdims=True)

    def in_image(self, pixels: np.ndarray, margin: float = 0.0) -> np.ndarray:
        """Boolean mask ``(N,)``: pixels inside the image with a margin in pixels."""
        uv = np.asarray(pixels, dtype=float).reshape(-1, 2)
        return (
            (uv[:, 0] >= margin)
            & (uv[:, 1] >= margin)
            & (uv[:, 0] <= self.width - 1 - margin)
            & (uv[:, 1] <= self.height - 1 - margin)
        )

    def scaled(self, factor: float) -> Camera:
        """The same camera for images resized by ``factor`` (pixel-centre convention)."""
        return replace(
            self,
            width=int(round(self.width * factor)),
            height=int(round(self.height * factor)),
            fx=self.fx * factor,
            fy=self.fy * factor,
            cx=(self.cx + 0.5) * factor - 0.5,
            cy=(self.cy + 0.5) * factor - 0.5,
        )

    # ------------------------------------------------------------------- files
    def to_dict(self) -> dict[str, Any]:
        """The YAML mapping of this camera."""
        d: dict[str, Any] = {
            "model": self.model,
            "width": self.width,
            "height": self.height,
            "fx": float(self.fx),
            "fy": float(self.fy),
            "cx": float(self.cx),
            "cy": float(self.cy),
            "distortion": [float(c) for c in self.distortion],
        }
        if self.correction:
            d["correction"] = [float(c) for c in self.correction]
        if self.fps is not None:
            d["fps"] = float(self.fps)
        if self.depth_scale is not None:
            d["depth_scale"] = float(self.depth_scale)
        if self.rgbd_baseline is not None:
            d["rgbd_baseline"] = float(self.rgbd_baseline)
        if self.stereo_baseline is not None:
            d["stereo_baseline"] = float(self.stereo_baseline)
        if self.cam1_from_cam0 is not None:
            d["cam1_from_cam0"] = [float(v) for v in self.cam1_from_cam0]
        d.update(self.extra)
        return d

    def save(self, path: str | Path) -> None:
        """Write the camera YAML file."""
        Path(path).write_text(yaml.safe_dump(self.to_dict(), sort_keys=False))

    @staticmethod
    def from_dict(data: dict[str, Any], source: str | Path = "<camera>") -> Camera:
        """A camera from a YAML mapping; a missing or bad key raises :class:`InputError` naming ``source``."""
        if not isinstance(data, dict):
            raise InputError("camera file is not a YAML mapping", path=source)
        missing = [k for k in _REQUIRED if k not in data]
        if missing:
            raise InputError(f"camera file is missing key(s): {', '.join(missing)}", path=source)
        known = {"model", "distortion", "correction", "fps", "depth_scale", "rgbd_baseline", "stereo_baseline",
                 "cam1_from_cam0", *_REQUIRED}
        try:
            dist = data.get("distortion") or []
            if not isinstance(dist, list | tuple):
                raise TypeError("distortion must be a list")
            correction = data.get("correction") or []
            if not isinstance(correction, list | tuple):
                raise TypeError("correction must be a list")
            c1c0 = data.get("cam1_from_cam0")
            if c1c0 is not None:
                c1c0 = tuple(float(v) for v in np.asarray(c1c0, dtype=float).reshape(-1))
                if len(c1c0) != 16:
                    raise ValueError("cam1_from_cam0 must have 16 numbers (row-major 4x4)")
            cam = Camera(
                width=int(data["width"]),
                height=int(data["height"]),
                fx=float(data["fx"]),
                fy=float(data["fy"]),
                cx=float(data["cx"]),
                cy=float(data["cy"]),
                distortion=tuple(float(c) for c in dist),
                model=str(data.get("model", "pinhole")),
                correction=tuple(float(c) for c in correction),
                fps=None if data.get("fps") is None else float(data["fps"]),
                depth_scale=None if data.get("depth_scale") is None else float(data["depth_scale"]),
                rgbd_baseline=None if data.get("rgbd_baseline") is None else float(data["rgbd_baseline"]),
                stereo_baseline=None if data.get("stereo_baseline") is None else float(data["stereo_baseline"]),
                cam1_from_cam0=c1c0,
                extra={k: v for k, v in data.items() if k not in known},
            )
        except (TypeError, ValueError) as exc:
            raise InputError(f"bad camera file: {exc}", path=source) from None
        return cam

    @staticmethod
    def load(path: str | Path) -> Camera:
        """Read a camera YAML file; errors name the file and the problem."""
        p = Path(path)
        if not p.is_file():
            raise InputError("camera file not found", path=p)
        try:
            data = yaml.safe_load(p.read_text())
        except yaml.YAMLError as exc:
            raise InputError(f"not valid YAML ({str(exc).splitlines()[0]})", path=p) from None
        return Camera.from_dict(data, source=p)
