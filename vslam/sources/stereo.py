"""Stereo pairs of KITTI and EuRoC sequences (``--mode stereo``): the rectified left camera, the right images.

A stereo sequence yields frames whose :attr:`~vslam.sources.Frame.image` is the left image and
:attr:`~vslam.sources.Frame.right` the right one of a rectified pair, both of the size of
:attr:`StereoRig.camera` (pinhole, no distortion, ``stereo_baseline`` set), which is the camera of the run.

* KITTI: the images are rectified already. The baseline comes from ``calib.txt``: ``P1 = K [I | (-b, 0, 0)]``,
  so ``b = -P1[0, 3] / P1[0, 0]``; ``P1`` must have ``P0``'s intrinsics and no vertical or depth offset.
* EuRoC: cam0 and cam1 (pinhole + radial-tangential, ``T_BS`` = body_from_cam in their ``sensor.yaml``) are
  rectified here with OpenCV's ``stereoRectify`` (``CALIB_ZERO_DISPARITY``, ``alpha = 0``: only valid pixels,
  the image size kept); the undistort-rectify maps are computed once and both images remapped per frame. The
  rectified left camera is rotated from cam0 by ``R1`` (:attr:`StereoRig.rect_from_cam0`): the run's poses are
  of that camera, and the pipeline turns them back into cam0 poses (``world_from_cam0 = world_from_rect @
  rect_from_cam0``), so the trajectory files and the evaluation are of the original cam0, as the ground truth.

Cameras that give no usable rectified pair (a baseline of about 0, the second camera above or left of the first,
different image sizes, a fisheye model) are a one-line :class:`InputError` naming the calibration file. A frame
whose right image is missing or unreadable, or of another size than the left, has ``right = None`` (the pipeline
skips and counts it); the first right image that decodes must have the camera's size (a systematic mismatch is
an :class:`InputError`).
"""

from __future__ import annotations

import logging
from dataclasses import dataclass, replace
from pathlib import Path
from typing import TYPE_CHECKING

import cv2
import numpy as np

from vslam.camera import Camera
from vslam.errors import InputError

if TYPE_CHECKING:
    from vslam.sources.base import FrameRef

log = logging.getLogger(__name__)

MIN_BASELINE_M = 1e-3
"""A pair with a shorter baseline is not usable as stereo (no disparity to measure), metres."""


@dataclass(frozen=True, eq=False)
class StereoRig:
    """How to read a sequence's rectified stereo pairs."""

    camera: Camera
    """The rectified left camera (pinhole, no distortion, ``stereo_baseline`` set): the camera of the run."""
    rect_from_cam0: np.ndarray
    """``(4, 4)`` pose of the original left camera (cam0) in the rectified left camera's frame: a rotation
    (``R1`` of ``stereoRectify``), the identity for pairs that are rectified already."""
    maps: tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray] | None = None
    """``(left map1, left map2, right map1, right map2)`` of ``cv2.initUndistortRectifyMap`` (fixed point,
    ``CV_16SC2``); ``None`` when the images are rectified already."""
    source: Path | None = None
    """The calibration the rig comes from (for messages)."""

    def pair(self, ref: FrameRef, left: np.ndarray) -> tuple[np.ndarray, np.ndarray | None]:
        """``(left, right)`` rectified ``(H, W)`` uint8 images of a frame from its decoded raw left image; the
        right is ``None`` (logged) when the frame has none, it cannot be read or its size differs."""
        from vslam.sources.base import decode_gray

        right, reason = (None, "no right image listed") if ref.right_path is None else decode_gray(ref.right_path)
        if right is not None and right.shape != left.shape:
            reason = f"size {right.shape[1]}x{right.shape[0]} differs from the left image's"
            right = None
        if right is None:
            log.warning("no right image for frame %d: %s: %s", ref.index, ref.right_path or ref.path, reason)
        if self.maps is not None:
            left = cv2.remap(left, self.maps[0], self.maps[1], cv2.INTER_LINEAR)
            if right is not None:
                right = cv2.remap(right, self.maps[2], self.maps[3], cv2.INTER_LINEAR)
        return left, right


def check_right_images(refs: list[FrameRef], size: tuple[int, int], folder: Path) -> None:
    """InputError naming the file when the first right image that decodes is not ``size`` ``(W, H)`` (a
    systematic mismatch), or naming ``folder`` when none decodes."""
    from vslam.sources.base import decode_gray

    for ref in refs:
        if ref.right_path is None:
            continue
        image, _ = decode_gray(ref.right_path)
        if image is None:
            continue
        if (image.shape[1], image.shape[0]) != size:
            raise InputError(f"right image is {image.shape[1]}x{image.shape[0]}, the left camera "
                             f"{size[0]}x{size[1]}: not a stereo pair", path=ref.right_path)
        return
    raise InputError("none of the right images can be read (all missing or corrupt)", path=folder)


def rectified_camera(camera: Camera, source: Path) -> Camera:
    """An explicit camera taken as the left camera of a rectified pair: it needs ``stereo_baseline`` and no
    distortion (InputError naming ``source`` otherwise)."""
    if camera.stereo_baseline is None or camera.is_distorted or camera.model != "pinhole":
        raise InputError("--mode stereo with --camera needs a rectified pinhole camera without distortion and "
                         "with stereo_baseline (metres)", path=source)
    return camera


def kitti_baseline(p0: np.ndarray, p1: np.ndarray, source: Path) -> float:
    """The baseline (metres) of KITTI's rectified projection matrices ``P0``, ``P1`` ``(3, 4)``; InputError
    naming ``source`` when they are not a horizontal rectified pair with the right camera to the right."""
    same_k = np.allclose(p0[:, :3], p1[:, :3], rtol=1e-6, atol=1e-6)
    if not same_k or abs(p1[1, 3] - p0[1, 3]) > 1e-9 or abs(p1[2, 3] - p0[2, 3]) > 1e-9:
        raise InputError("P1 is not the rectified right camera of P0 (other intrinsics, or a vertical or depth "
                         "offset): not a rectified horizontal stereo pair", path=source)
    b = -(p1[0, 3] - p0[0, 3]) / p1[0, 0]
    if not np.isfinite(b) or b < MIN_BASELINE_M:
        raise InputError(f"P1 gives a stereo baseline of {b:g} m (the right camera must be at least "
                         f"{MIN_BASELINE_M:g} m to the right of the left one)", path=source)
    return float(b)


def rectify_pinhole_pair(cam0: Camera, cam1: Camera, cam1_from_cam0: np.ndarray, source: Path) -> StereoRig:
    """The rig of two pinhole-radtan cameras ``cam0`` (left) and ``cam1`` with extrinsics ``cam1_from_cam0``
    ``(4, 4)``, rectified with ``cv2.stereoRectify``; InputError naming ``source`` (cam1's calibration) when the
    pair cannot be rectified into a horizontal left-right pair."""
    if cam0.model != "pinhole" or cam1.model != "pinhole":
        raise InputError("stereo rectification supports pinhole (radial-tangential) cameras only", path=source)
    if cam0.size != cam1.size:
        raise InputError(f"cam1 is {cam1.width}x{cam1.height}, cam0 {cam0.width}x{cam0.height}: not a stereo "
                         "pair of one image size", path=source)
    rot, t = cam1_from_cam0[:3, :3], cam1_from_cam0[:3, 3]
    if np.linalg.norm(t) < MIN_BASELINE_M:
        raise InputError(f"the cameras are {1000 * np.linalg.norm(t):.3g} mm apart: no stereo baseline",
                         path=source)
    if abs(np.linalg.det(rot) - 1.0) > 1e-3:
        raise InputError("the cam1-from-cam0 rotation is not a rotation", path=source)
    size = cam0.size
    r1, r2, p1, p2, _, _, _ = cv2.stereoRectify(cam0.K, cam0.dist_coeffs, cam1.K, cam1.dist_coeffs, size, rot,
                                                t.reshape(3, 1), flags=cv2.CALIB_ZERO_DISPARITY, alpha=0.0)
    # a horizontal pair gets P2 = [K' | (-fx' b, 0, 0)] with b > 0 (cam1 on the right); a vertical one has the
    # offset in the second row, and cam1 on the left a positive first-row term
    b = -p2[0, 3] / p2[0, 0]
    if abs(p2[1, 3]) > 1e-9 * abs(p2[0, 3]) + 1e-12 or not b >= MIN_BASELINE_M:
        raise InputError(f"the cameras are not a left-right pair (cam1 at {np.round(-rot.T @ t, 4).tolist()} m "
                         "in cam0): cannot rectify for horizontal stereo", path=source)
    camera = Camera(width=size[0], height=size[1], fx=float(p1[0, 0]), fy=float(p1[1, 1]), cx=float(p1[0, 2]),
                    cy=float(p1[1, 2]), fps=cam0.fps, stereo_baseline=float(b))
    maps_l = cv2.initUndistortRectifyMap(cam0.K, cam0.dist_coeffs, r1, p1, size, cv2.CV_16SC2)
    maps_r = cv2.initUndistortRectifyMap(cam1.K, cam1.dist_coeffs, r2, p2, size, cv2.CV_16SC2)
    rect_from_cam0 = np.eye(4)
    rect_from_cam0[:3, :3] = r1
    log.info("rectified stereo: fx %.2f, baseline %.4f m, left rotated %.2f deg", camera.fx, b,
             np.degrees(np.arccos(np.clip((np.trace(r1) - 1) / 2, -1, 1))))
    return StereoRig(camera, rect_from_cam0, (*maps_l, *maps_r), source)


def already_rectified(camera: Camera, source: Path | None = None) -> StereoRig:
    """The rig of a pair that is rectified already (KITTI, or an explicit rectified camera)."""
    return StereoRig(camera, np.eye(4), None, source)


def with_baseline(camera: Camera, baseline: float) -> Camera:
    """``camera`` with ``stereo_baseline`` (unless it has one)."""
    return camera if camera.stereo_baseline is not None else replace(camera, stereo_baseline=baseline)
