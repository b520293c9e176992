"""Mono calibration: OpenCV calibration, per-view errors, outlier views, intrinsic standard deviations,
and the split-half cross-check.

* ``pinhole-radtan``: ``cv2.calibrateCameraExtended`` (its standard deviations are used as they are; with a
  fixed aspect ratio fx is ``aspect * fy``, so its deviation is ``aspect * std(fy)``).
* ``fisheye`` (Kannala-Brandt): ``cv2.fisheye.calibrate`` with a fixed zero skew. OpenCV 5 starts it from a
  focal length that can be far off for wide lenses and then fails, so the focal length is first chosen by a
  1-D search (equidistant model, one PnP per view and candidate). OpenCV gives no deviations for this model,
  so they are computed here the way calibrateCameraExtended does: ``sigma^2 (J^T J)^-1`` over all intrinsics
  and view poses, with ``sigma^2 = sum(r^2) / (2 N - P)``.

Outlier views: a view whose RMS error exceeds ``max(outlier_factor * median, median + outlier_floor_px)`` is
flagged; by default flagged views are dropped and the camera is calibrated again (up to 3 rounds, never below
``min_views``).

Split-half cross-check: the used views are split into two interleaved halves (even / odd positions, so both
halves cover the same range of poses) and each half is calibrated alone. For each of fx, fy, cx, cy the
difference of the two halves is compared with ``sigma_diff = sqrt(s_a^2 + s_b^2)``, the standard deviation of
the difference of two independent estimates with deviations ``s_a`` and ``s_b``; it passes when
``|a - b| <= 3 sigma_diff``. The largest projection difference is the largest distance between where the two
half-calibrations put the same ray, over a grid of pixels on the whole image (and on the part covered by
corners).
"""

from __future__ import annotations

import logging
from collections.abc import Sequence
from dataclasses import dataclass, field, replace

import cv2
import numpy as np

from vslam.calibration.detect import Detection
from vslam.camera import Camera
from vslam.errors import InputError

log = logging.getLogger(__name__)

MODELS = ("pinhole-radtan", "fisheye")
INTRINSICS = ("fx", "fy", "cx", "cy")
_RADTAN_NAMES = ("k1", "k2", "p1", "p2", "k3", "k4", "k5", "k6")
_FISHEYE_NAMES = ("k1", "k2", "k3", "k4")
_CRITERIA = (cv2.TERM_CRITERIA_COUNT + cv2.TERM_CRITERIA_EPS, 100, 1e-12)


@dataclass(frozen=True)
class CalibrationOptions:
    """What to estimate and how to treat outlier views."""

    model: str = "pinhole-radtan"
    """``"pinhole-radtan"`` or ``"fisheye"`` (Kannala-Brandt)."""
    fix_aspect_ratio: bool = False
    """Pinhole: estimate one focal length (fx / fy fixed at 1, OpenCV CALIB_FIX_ASPECT_RATIO)."""
    fix_k3: bool = False
    """Pinhole: keep k3 at zero (4 effective coefficients)."""
    rational: bool = False
    """Pinhole: the rational model, 8 coefficients (k1 k2 p1 p2 k3 k4 k5 k6)."""
    zero_tangent: bool = False
    """Pinhole: keep p1 = p2 = 0."""
    fix_principal_point: bool = False
    """Keep the principal point at the image centre."""
    drop_outliers: bool = True
    """Drop flagged outlier views and calibrate again (otherwise they are only flagged)."""
    outlier_factor: float = 3.0
    """A view is an outlier when its RMS exceeds this many times the median view RMS..."""
    outlier_floor_px: float = 0.5
    """...and also exceeds the median by this many pixels."""
    min_views: int = 5
    """Fewest usable views accepted."""

    def __post_init__(self) -> None:
        if self.model not in MODELS:
            raise InputError(f"--model: unknown model '{self.model}' (choose from {', '.join(MODELS)})")
        pinhole_only = self.fix_aspect_ratio or self.fix_k3 or self.rational or self.zero_tangent
        if self.model == "fisheye" and pinhole_only:
            raise InputError("--fix-aspect-ratio, --fix-k3, --rational and --zero-tangent are pinhole-radtan "
                             "options; the fisheye model has 4 radial coefficients and two focal lengths")

    def opencv_flags(self) -> int:
        """The flags for ``calibrateCameraExtended`` or ``cv2.fisheye.calibrate``."""
        if self.model == "fisheye":
            flags = cv2.fisheye.CALIB_FIX_SKEW | cv2.fisheye.CALIB_RECOMPUTE_EXTRINSIC
            if self.fix_principal_point:
                flags |= cv2.fisheye.CALIB_FIX_PRINCIPAL_POINT
            return flags
        flags = 0
        if self.fix_aspect_ratio:
            flags |= cv2.CALIB_FIX_ASPECT_RATIO
        if self.fix_k3:
            flags |= cv2.CALIB_FIX_K3
        if self.rational:
            flags |= cv2.CALIB_RATIONAL_MODEL
        if self.zero_tangent:
            flags |= cv2.CALIB_ZERO_TANGENT_DIST
        if self.fix_principal_point:
            flags |= cv2.CALIB_FIX_PRINCIPAL_POINT
        return flags

    @property
    def coefficient_names(self) -> tuple[str, ...]:
        """Names of the distortion coefficients written to the camera file."""
        if self.model == "fisheye":
            return _FISHEYE_NAMES
        return _RADTAN_NAMES if self.rational else _RADTAN_NAMES[:5]


@dataclass(frozen=True)
class CalibrationResult:
    """A mono calibration and everything the report shows about it."""

    camera: Camera
    """The calibrated camera (model ``pinhole`` or ``fisheye``)."""
    rms_px: float
    """RMS reprojection error over all corners of the used views, pixels."""
    per_view_rms: dict[str, float]
    """View name -> RMS reprojection error, pixels: every view of the final calibration and every outlier."""
    std_intrinsics: dict[str, float]
    """Parameter name (fx, fy, cx, cy, k1, ...) -> standard deviation (pixels for fx..cy)."""
    used_views: tuple[str, ...]
    """Views in the final calibration, in input order."""
    rejected_views: dict[str, str]
    """View name -> why it is not used (no board, outlier, ...)."""
    outlier_views: tuple[str, ...]
    """Views flagged as outliers (dropped unless ``drop_outliers`` was off)."""
    image_points: dict[str, np.ndarray] = field(repr=False)
    """View name -> detected corners ``(N, 2)`` (used and outlier views)."""
    residuals: dict[str, np.ndarray] = field(repr=False)
    """View name -> reprojection residual ``detected - projected`` ``(N, 2)`` pixels."""
    cam_from_board: dict[str, np.ndarray] = field(repr=False)
    """View name -> 4x4 board pose in the camera frame."""
    options: CalibrationOptions = CalibrationOptions()
    """The options of this calibration."""
    outlier_threshold_px: float = 0.0
    """Per-view RMS above which a view was flagged (last round)."""


def _camera_from(k: np.ndarray, d: np.ndarray, size: tuple[int, int], options: CalibrationOptions) -> Camera:
    coeffs = tuple(float(c) for c in np.asarray(d).ravel()[: len(options.coefficient_names)])
    return Camera(size[0], size[1], float(k[0, 0]), float(k[1, 1]), float(k[0, 2]), float(k[1, 2]),
                  distortion=coeffs, model="fisheye" if options.model == "fisheye" else "pinhole")


def project_board(camera: Camera, cam_from_board: np.ndarray, obj: np.ndarray) -> np.ndarray:
    """Pixels ``(N, 2)`` of board points ``(N, 3)`` at pose ``cam_from_board``."""
    p = obj @ cam_from_board[:3, :3].T + cam_from_board[:3, 3]
    return camera.project(p)


def _pose(rvec: np.ndarray, tvec: np.ndarray) -> np.ndarray:
    pose = np.eye(4)
    pose[:3, :3] = cv2.Rodrigues(np.asarray(rvec, dtype=np.float64).reshape(3))[0]
    pose[:3, 3] = np.asarray(tvec, dtype=np.float64).reshape(3)
    return pose


def _fisheye_focal_guess(views: Sequence[Detection], size: tuple[int, int]) -> list[float]:
    """Candidate focal lengths for cv2.fisheye.calibrate, lowest equidistant reprojection error first."""
    w, h = size
    cx, cy = (w - 1) / 2, (h - 1) / 2
    scores: list[tuple[float, float]] = []
    for f in np.geomspace(0.08, 1.5, 28) * max(w, h):
        k = np.array([[f, 0, cx], [0, f, cy], [0, 0, 1.0]])
        r = np.hypot(*(np.concatenate([v.image_points for v in views]) - [cx, cy]).T) / f
        if r.max() >= 0.95 * np.pi / 2:  # the equidistant model cannot see these corners at this focal length
            continue
        cost = 0.0
        for v in views:
            und = cv2.fisheye.undistortPoints(v.image_points.reshape(-1, 1, 2), k, np.zeros(4)).reshape(-1, 2)
            ok, rvec, tvec = cv2.solvePnP(v.object_points, und, np.eye(3), None, flags=cv2.SOLVEPNP_IPPE)
            if not ok:
                cost += 1e6
                continue
            proj, _ = cv2.fisheye.projectPoints(v.object_points.reshape(-1, 1, 3), rvec, tvec, k, np.zeros(4))
            cost += float(np.sum((proj.reshape(-1, 2) - v.image_points) ** 2))
        scores.append((cost, float(f)))
    return [f for _, f in sorted(scores)]


def _fisheye_std(views: Sequence[Detection], k: np.ndarray, d: np.ndarray, poses: Sequence[np.ndarray],
                 options: CalibrationOptions) -> np.ndarray:
    """Standard deviations of fx, fy, cx, cy, k1..k4 from the Gauss-Newton normal equations."""
    free = [True] * 8
    if options.fix_principal_point:
        free[2] = free[3] = False
    n_intr = 8
    p = n_intr + 6 * len(views)
    jtj = np.zeros((p, p))
    sq = 0.0
    m = 0
    for i, (v, pose) in enumerate(zip(views, poses, strict=True)):
        rvec = cv2.Rodrigues(pose[:3, :3])[0]
        proj, jac = cv2.fisheye.projectPoints(v.object_points.reshape(-1, 1, 3), rvec, pose[:3, 3], k, d)
        r = (proj.reshape(-1, 2) - v.image_points).ravel()
        sq += float(r @ r)
        m += r.size
        ji = np.zeros((r.size, p))
        ji[:, :n_intr] = jac[:, :n_intr]  # f(2), c(2), k(4); then om(3), T(3), alpha
        ji[:, n_intr + 6 * i: n_intr + 6 * i + 6] = jac[:, 8:14]
        jtj += ji.T @ ji
    keep = np.array(free + [True] * (p - n_intr))
    sigma2 = sq / max(m - int(keep.sum()), 1)
    cov = np.linalg.pinv(jtj[np.ix_(keep, keep)]) * sigma2
    std = np.zeros(n_intr)
    std[np.array(free)] = np.sqrt(np.clip(np.diag(cov)[: int(np.sum(free))], 0, None))
    return std


def _run_opencv(views: Sequence[Detection], size: tuple[int, int], options: CalibrationOptions
                ) -> tuple[Camera, list[np.ndarray], dict[str, float]]:
    """One OpenCV calibration: camera, board poses, standard deviations by name."""
    obj = [v.object_points.astype(np.float64) for v in views]
    img = [v.image_points.astype(np.float64) for v in views]
    names = ("fx", "fy", "cx", "cy") + options.coefficient_names
    if options.model == "fisheye":
        obj64 = [o.reshape(-1, 1, 3).astype(np.float64) for o in obj]
        img64 = [i.reshape(-1, 1, 2).astype(np.float64) for i in img]
        flags = options.opencv_flags() | cv2.fisheye.CALIB_USE_INTRINSIC_GUESS
        last_error = "no focal length candidate"
        for f in _fisheye_focal_guess(views, size)[:6]:
            k0 = np.array([[f, 0, (size[0] - 1) / 2], [0, f, (size[1] - 1) / 2], [0, 0, 1.0]])
            try:
                _, k, d, rvecs, tvecs = cv2.fisheye.calibrate(
                    obj64, img64, size, k0, np.zeros(4), flags=flags, criteria=_CRITERIA)
            except cv2.error as exc:
                last_error = str(exc).strip().splitlines()[-1]
                log.debug("fisheye.calibrate from f=%.1f failed: %s", f, last_error)
                continue
            poses = [_pose(r, t) for r, t in zip(rvecs, tvecs, strict=True)]
            std = _fisheye_std(views, k, d, poses, options)
            return _camera_from(k, d, size, options), poses, dict(zip(names, map(float, std), strict=True))
        raise InputError(f"the fisheye calibration did not converge ({last_error}); check the board size and "
                         "that the views show the board at different angles")
    n_coef = 8 if options.rational else 5
    try:
        out = cv2.calibrateCameraExtended(obj, img, size, np.eye(3), np.zeros(n_coef),
                                          flags=options.opencv_flags(), criteria=_CRITERIA)
    except cv2.error as exc:
        raise InputError(f"OpenCV calibration failed: {str(exc).strip().splitlines()[-1]}") from None
    _, k, d, rvecs, tvecs, std_intr = out[:6]
    std = np.asarray(std_intr, dtype=float).ravel()
    if options.fix_aspect_ratio:
        std[0] = std[1] * k[0, 0] / k[1, 1]
    std_map = {n: float(std[i]) for i, n in enumerate(names)}
    poses = [_pose(r, t) for r, t in zip(rvecs, tvecs, strict=True)]
    return _camera_from(k, d, size, options), poses, std_map


def _view_errors(camera: Camera, views: Sequence[Detection], poses: Sequence[np.ndarray]
                 ) -> dict[str, np.ndarray]:
    return {v.name: v.image_points - project_board(camera, pose, v.object_points)
            for v, pose in zip(views, poses, strict=True)}


def _rms(res: np.ndarray) -> float:
    return float(np.sqrt(np.mean(np.sum(res**2, axis=1)))) if len(res) else 0.0


def _not_enough(n: int, total: int, rejected: dict[str, str], min_views: int) -> InputError:
    from vslam.calibration.detect import rejection_summary

    why = rejection_summary(rejected) if rejected else "no other views"
    return InputError(f"only {n} of {total} views usable, need at least {min_views} ({why})")


def calibrate(views: Sequence[Detection], image_size: tuple[int, int],
              options: CalibrationOptions = CalibrationOptions(),
              rejected: dict[str, str] | None = None) -> CalibrationResult:
    """Calibrate one camera from its detections; too few usable views raise :class:`InputError`.

    ``rejected`` lists views that were already unusable (e.g. no board); they are carried into the result.
    """
    rejected = dict(rejected or {})
    total = len(views) + len(rejected)
    if len(views) < options.min_views:
        raise _not_enough(len(views), total, rejected, options.min_views)
    used = list(views)
    outliers: list[str] = []
    all_res: dict[str, np.ndarray] = {}
    all_poses: dict[str, np.ndarray] = {}
    threshold = 0.0
    for _round in range(4):
        camera, poses, std = _run_opencv(used, image_size, options)
        res = _view_errors(camera, used, poses)
        all_res.update(res)
        all_poses.update({v.name: p for v, p in zip(used, poses, strict=True)})
        rms = {n: _rms(r) for n, r in res.items()}
        med = float(np.median(list(rms.values())))
        threshold = max(options.outlier_factor * med, med + options.outlier_floor_px)
        new = [n for n, e in rms.items() if e > threshold]
        if not new or not options.drop_outliers or _round == 3:
            outliers += [n for n in new if n not in outliers]
            break
        if len(used) - len(new) < options.min_views:
            log.warning("not dropping %d outlier view(s): fewer than %d views would be left", len(new),
                        options.min_views)
            outliers += new
            break
        outliers += new
        log.info("dropping outlier view(s) %s (RMS above %.3f px)", ", ".join(new), threshold)
        used = [v for v in used if v.name not in new]
    final = _view_errors(camera, used, poses)
    if options.drop_outliers:
        for n in outliers:
            rejected[n] = f"outlier: RMS {_rms(all_res[n]):.3f} px above {threshold:.3f} px"
    per_view = {n: _rms(r) for n, r in final.items()}
    per_view.update({n: _rms(all_res[n]) for n in outliers if n not in per_view})
    residuals = dict(final)
    residuals.update({n: all_res[n] for n in outliers if n not in residuals})
    rms_all = float(np.sqrt(np.mean(np.concatenate([np.sum(r**2, axis=1) for r in final.values()]))))
    by_name = {v.name: v for v in views}
    return CalibrationResult(
        camera=camera, rms_px=rms_all, per_view_rms=per_view, std_intrinsics=std,
        used_views=tuple(v.name for v in used), rejected_views=rejected, outlier_views=tuple(outliers),
        image_points={n: by_name[n].image_points for n in residuals}, residuals=residuals,
        cam_from_board={n: all_poses[n] for n in residuals}, options=options, outlier_threshold_px=threshold,
    )


# ------------------------------------------------------------------------------------------ split-half check
@dataclass(frozen=True)
class SplitHalfCheck:
    """Two calibrations from the two interleaved halves of the used views, and how far apart they are."""

    half_a: CalibrationResult
    """Calibration of the views at even positions."""
    half_b: CalibrationResult
    """Calibration of the views at odd positions."""
    difference: dict[str, float]
    """fx, fy, cx, cy: ``half_a - half_b`` in pixels."""
    sigma_difference: dict[str, float]
    """fx, fy, cx, cy: ``sqrt(std_a^2 + std_b^2)``, the standard deviation of the difference, pixels."""
    max_projection_diff_px: float
    """Largest distance over the image between the two halves' projections of the same ray, pixels."""
    max_projection_diff_covered_px: float
    """The same, over the part of the image covered by detected corners."""

    @property
    def sigmas(self) -> dict[str, float]:
        """fx, fy, cx, cy: ``|difference| / sigma_difference`` (inf when the deviation is 0)."""
        return {k: abs(self.difference[k]) / s if s > 0 else float("inf") if self.difference[k] else 0.0
                for k, s in self.sigma_difference.items()}

    @property
    def within_3_sigma(self) -> bool:
        """Whether every difference is within 3 standard deviations of the difference."""
        return all(v <= 3.0 for v in self.sigmas.values())


def projection_difference(a: Camera, b: Camera, mask_points: np.ndarray | None = None,
                          step: int = 8) -> float:
    """Largest distance in pixels between camera ``b``'s projection of the rays of camera ``a``'s pixels.

    The pixels are a grid with ``step`` spacing over the image; with ``mask_points`` ``(N, 2)`` only the grid
    pixels inside their convex hull count.
    Pixels where camera ``a``'s model does not invert (project(unproject(p)) is not p within 0.01 px, e.g. the
    corners of a fisheye image beyond the lens's field of view) are skipped.
    """
    u, v = np.meshgrid(np.arange(0, a.width, step, dtype=float), np.arange(0, a.height, step, dtype=float))
    grid = np.column_stack([u.ravel(), v.ravel()])
    if mask_points is not None and len(mask_points) >= 3:
        hull = cv2.convexHull(mask_points.astype(np.float32))
        inside = np.array([cv2.pointPolygonTest(hull, (float(x), float(y)), False) >= 0 for x, y in grid])
        grid = grid[inside]
    if len(grid) == 0:
        return 0.0
    rays = a.unproject(grid)
    ok = rays[:, 2] > 1e-6
    rays, grid = rays[ok], grid[ok]
    with np.errstate(all="ignore"):
        valid = np.linalg.norm(a.project(rays) - grid, axis=1) < 0.01
        d = np.linalg.norm(b.project(rays[valid]) - grid[valid], axis=1)
    d = d[np.isfinite(d)]
    return float(d.max()) if len(d) else float("nan")


def split_half(result: CalibrationResult, views: Sequence[Detection]) -> SplitHalfCheck:
    """The split-half cross-check of ``result`` (calibrated from ``views``); halves keep their outliers."""
    used = [v for v in views if v.name in set(result.used_views)]
    opts = replace(result.options, drop_outliers=False, min_views=min(result.options.min_views, 3))
    a = calibrate(used[0::2], result.camera.size, opts)
    b = calibrate(used[1::2], result.camera.size, opts)
    ca, cb = a.camera, b.camera
    diff = {k: float(getattr(ca, k) - getattr(cb, k)) for k in INTRINSICS}
    sig = {k: float(np.hypot(a.std_intrinsics[k], b.std_intrinsics[k])) for k in INTRINSICS}
    corners = np.concatenate([v.image_points for v in used])
    return SplitHalfCheck(a, b, diff, sig, projection_difference(ca, cb),
                          projection_difference(ca, cb, mask_points=corners))
