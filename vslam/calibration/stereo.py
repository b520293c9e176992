"""Stereo calibration: both intrinsics, ``cam1_from_cam0``, the baseline and the epipolar error.

Each camera is first calibrated alone from all of its views (with outlier rejection, standard deviations and
the split-half check of :mod:`vslam.calibration.calibrate`). The extrinsics are then estimated by
``cv2.stereoCalibrate`` (``cv2.fisheye.stereoCalibrate`` for Kannala-Brandt) with the intrinsics fixed, from
the pairs where both images show the board and neither view is an outlier. Fixing the intrinsics keeps the
written intrinsics exactly the ones whose deviations and split-half check the report shows.

Pairs are formed by position: the i-th left image with the i-th right image. A chessboard is found with its
corners in either of two opposite orders; when the first-to-last corner direction of the two images disagrees,
the right image's corners are reversed. ChArUco pairs keep the corners seen in both images (by id).

Epipolar error: the detected corners are undistorted to ideal pixels, and each corner's distance to the
epipolar line of its partner (``F = K1^-T [t]x R K0^-1``) is measured in both images; the RMS is over both
directions. Fisheye cameras use the angle to the epipolar plane times the focal length instead (see
:func:`epipolar_distances`).
"""

from __future__ import annotations

import logging
from collections.abc import Sequence
from dataclasses import dataclass, field

import cv2
import numpy as np

from vslam.calibration.calibrate import CalibrationOptions, CalibrationResult, calibrate
from vslam.calibration.detect import Detection, DetectionSet, rejection_summary
from vslam.camera import Camera
from vslam.errors import InputError
from vslam.transforms import make_pose, skew

log = logging.getLogger(__name__)

_CRITERIA = (cv2.TERM_CRITERIA_COUNT + cv2.TERM_CRITERIA_EPS, 100, 1e-12)


@dataclass(frozen=True)
class StereoPair:
    """Matched corners of one left / right image pair."""

    left: str
    """Left image name."""
    right: str
    """Right image name."""
    object_points: np.ndarray
    """Board corners ``(N, 3)`` seen in both images, metres."""
    left_points: np.ndarray
    """Their pixels in the left image ``(N, 2)``."""
    right_points: np.ndarray
    """Their pixels in the right image ``(N, 2)``."""


@dataclass(frozen=True)
class StereoResult:
    """A stereo calibration and what the report shows about it."""

    left: CalibrationResult
    """Mono calibration of camera 0 (left)."""
    right: CalibrationResult
    """Mono calibration of camera 1 (right)."""
    cam1_from_cam0: np.ndarray
    """4x4 pose of camera 0 in camera 1 (OpenCV stereoCalibrate's R, T)."""
    rms_px: float
    """RMS reprojection error of the stereo estimation over both images, pixels."""
    epipolar_rms_px: float
    """RMS distance of corners to their partner's epipolar line (both directions), pixels."""
    per_pair_epipolar_rms: dict[str, float]
    """Left image name -> epipolar RMS of that pair, pixels."""
    pairs: tuple[tuple[str, str], ...]
    """(left, right) names of the pairs used."""
    rejected_pairs: dict[str, str]
    """Left image name -> why its pair is not used."""
    split_baselines_m: tuple[float, float]
    """Baselines from the even-position and odd-position halves of the pairs, metres."""
    epipolar_residuals: dict[str, np.ndarray] = field(repr=False, default_factory=dict)
    """Left image name -> signed epipolar distances of the pair's corners in the right image, pixels."""

    @property
    def baseline_m(self) -> float:
        """Distance between the optical centres, metres."""
        return float(np.linalg.norm(self.cam1_from_cam0[:3, 3]))

    @property
    def baseline_split_diff_pct(self) -> float:
        """Difference of the two halves' baselines in percent of the full baseline."""
        a, b = self.split_baselines_m
        return float(abs(a - b) / self.baseline_m * 100.0)

    def cameras(self) -> tuple[Camera, Camera]:
        """(camera 0 with ``cam1_from_cam0`` set, camera 1)."""
        from dataclasses import replace

        c0 = replace(self.left.camera, cam1_from_cam0=tuple(float(v) for v in self.cam1_from_cam0.ravel()))
        return c0, self.right.camera


def match_pairs(left: Sequence[str], right: Sequence[str], left_set: DetectionSet, right_set: DetectionSet,
                left_cal: CalibrationResult, right_cal: CalibrationResult
                ) -> tuple[list[StereoPair], dict[str, str]]:
    """Stereo pairs by position and the reason for every left image without a usable pair."""
    if len(left) != len(right):
        raise InputError(f"stereo needs as many right images as left images, got {len(left)} left and "
                         f"{len(right)} right")
    by_l = {d.name: d for d in left_set.detections}
    by_r = {d.name: d for d in right_set.detections}
    used_l, used_r = set(left_cal.used_views), set(right_cal.used_views)
    pairs: list[StereoPair] = []
    rejected: dict[str, str] = {}
    for ln, rn in zip(map(str, left), map(str, right), strict=True):
        why = []
        for name, used, cal in ((ln, used_l, left_cal), (rn, used_r, right_cal)):
            if name not in used:
                why.append(f"{name}: {cal.rejected_views.get(name, 'not used')}")
        if why:
            rejected[ln] = "; ".join(why)
            continue
        pair = _pair(by_l[ln], by_r[rn])
        if len(pair.object_points) < 6:
            rejected[ln] = f"only {len(pair.object_points)} corners seen in both images"
            continue
        pairs.append(pair)
    return pairs, rejected


def _pair(a: Detection, b: Detection) -> StereoPair:
    common, ia, ib = np.intersect1d(a.ids, b.ids, return_indices=True)
    if len(common) == len(a.ids) == len(b.ids) and len(a.ids) > 1:
        da = a.image_points[-1] - a.image_points[0]
        db = b.image_points[-1] - b.image_points[0]
        if float(da @ db) < 0 and np.array_equal(a.ids, np.arange(len(a.ids))):  # chessboard seen reversed
            log.info("%s: corner order reversed to match %s", b.name, a.name)
            return StereoPair(a.name, b.name, a.object_points, a.image_points, b.image_points[::-1].copy())
    return StereoPair(a.name, b.name, a.object_points[ia], a.image_points[ia], b.image_points[ib])


def _extrinsics(pairs: Sequence[StereoPair], c0: Camera, c1: Camera) -> tuple[np.ndarray, float]:
    """``cam1_from_cam0`` and the RMS error of a stereoCalibrate with fixed intrinsics."""
    size = c0.size
    try:
        if c0.model == "fisheye":
            obj = [p.object_points.reshape(-1, 1, 3).astype(np.float64) for p in pairs]
            il = [p.left_points.reshape(-1, 1, 2).astype(np.float64) for p in pairs]
            ir = [p.right_points.reshape(-1, 1, 2).astype(np.float64) for p in pairs]
            out = cv2.fisheye.stereoCalibrate(obj, il, ir, c0.K, c0.dist_coeffs, c1.K, c1.dist_coeffs, size,
                                              flags=cv2.fisheye.CALIB_FIX_INTRINSIC, criteria=_CRITERIA)
            rms, rot, t = out[0], out[5], out[6]
        else:
            obj = [p.object_points.astype(np.float32) for p in pairs]
            il = [p.left_points.astype(np.float32) for p in pairs]
            ir = [p.right_points.astype(np.float32) for p in pairs]
            flags = cv2.CALIB_FIX_INTRINSIC
            if max(len(c0.distortion), len(c1.distortion)) > 5:  # else OpenCV would use only 5 coefficients
                flags |= cv2.CALIB_RATIONAL_MODEL
            out = cv2.stereoCalibrate(obj, il, ir, c0.K, c0.dist_coeffs, c1.K, c1.dist_coeffs, size,
                                      flags=flags, criteria=_CRITERIA)
            rms, rot, t = out[0], out[5], out[6]
    except cv2.error as exc:
        raise InputError(f"OpenCV stereo calibration failed: {str(exc).strip().splitlines()[-1]}") from None
    return make_pose(np.asarray(rot, dtype=float), np.asarray(t, dtype=float).reshape(3)), float(rms)


def epipolar_distances(pair: StereoPair, c0: Camera, c1: Camera, cam1_from_cam0: np.ndarray
                       ) -> tuple[np.ndarray, np.ndarray]:
    """Signed distances, pixels, of the right corners to the left corners' epipolar lines and vice versa.

    Pinhole: distances in the ideal (undistorted) images, as OpenCV's stereo sample measures them. Fisheye:
    the ideal pinhole image of a wide lens is unbounded, so the distance is the angle between a ray and its
    partner's epipolar plane times the mean focal length (pixels per radian of the equidistant model).
    """
    rot, t = cam1_from_cam0[:3, :3], cam1_from_cam0[:3, 3]
    if c0.model == "fisheye" or c1.model == "fisheye":
        r0, r1 = c0.unproject(pair.left_points), c1.unproject(pair.right_points)
        n1 = np.cross(t, r0 @ rot.T)  # epipolar plane normals in camera 1
        n0 = np.cross(r1, t) @ rot  # ... and in camera 0
        a1 = np.arcsin(np.clip(np.sum(n1 * r1, 1) / np.linalg.norm(n1, axis=1), -1, 1))
        a0 = np.arcsin(np.clip(np.sum(n0 * r0, 1) / np.linalg.norm(n0, axis=1), -1, 1))
        return a1 * 0.5 * (c1.fx + c1.fy), a0 * 0.5 * (c0.fx + c0.fy)
    f = np.linalg.inv(c1.K).T @ skew(t) @ rot @ np.linalg.inv(c0.K)
    x0 = np.column_stack([c0.undistort_pixels(pair.left_points), np.ones(len(pair.left_points))])
    x1 = np.column_stack([c1.undistort_pixels(pair.right_points), np.ones(len(pair.right_points))])
    l1 = x0 @ f.T  # lines in image 1
    l0 = x1 @ f  # lines in image 0
    d1 = np.sum(x1 * l1, axis=1) / np.hypot(l1[:, 0], l1[:, 1])
    d0 = np.sum(x0 * l0, axis=1) / np.hypot(l0[:, 0], l0[:, 1])
    return d1, d0


def calibrate_stereo(left: Sequence[str], right: Sequence[str], left_set: DetectionSet,
                     right_set: DetectionSet, options: CalibrationOptions | None = None
                     ) -> StereoResult:
    """Calibrate a stereo pair from position-matched left / right images and their detections."""
    options = options or CalibrationOptions()
    if left_set.image_size != right_set.image_size:
        log.info("left images are %s, right images %s", left_set.image_size, right_set.image_size)
    left_cal = calibrate(left_set.detections, left_set.image_size, options, left_set.rejected)
    right_cal = calibrate(right_set.detections, right_set.image_size, options, right_set.rejected)
    pairs, rejected = match_pairs(left, right, left_set, right_set, left_cal, right_cal)
    if len(pairs) < options.min_views:
        raise InputError(f"only {len(pairs)} of {len(left)} stereo pairs usable, need at least "
                         f"{options.min_views} ({rejection_summary(rejected) or 'too few common corners'})")
    c0, c1 = left_cal.camera, right_cal.camera
    pose, rms = _extrinsics(pairs, c0, c1)
    per_pair: dict[str, float] = {}
    resid: dict[str, np.ndarray] = {}
    all_d: list[np.ndarray] = []
    for p in pairs:
        d1, d0 = epipolar_distances(p, c0, c1, pose)
        per_pair[p.left] = float(np.sqrt(np.mean(np.concatenate([d1, d0]) ** 2)))
        resid[p.left] = d1
        all_d += [d1, d0]
    epi = float(np.sqrt(np.mean(np.concatenate(all_d) ** 2)))
    half_a, _ = _extrinsics(pairs[0::2], c0, c1)
    half_b, _ = _extrinsics(pairs[1::2], c0, c1)
    splits = (float(np.linalg.norm(half_a[:3, 3])), float(np.linalg.norm(half_b[:3, 3])))
    names = tuple((p.left, p.right) for p in pairs)
    return StereoResult(left_cal, right_cal, pose, rms, epi, per_pair, names, rejected, splits, resid)
