"""RGB-D input as a virtual stereo camera: keypoint depths, right coordinates, landmarks from one frame.

The model is the one of ORB-SLAM2's RGB-D mode (Mur-Artal and Tardos, IEEE T-RO 2017), written fresh from the
paper. The depth image is registered to the colour camera (TUM's are): a keypoint at distorted pixel ``p`` gets
the depth ``z`` of the depth image at ``round(p)`` (0: none). With the baseline-times-focal term
``bf = Camera.rgbd_baseline * fx`` it also gets the coordinate it would have in the right image of a rectified
stereo pair, ``u_R = u - bf / z`` (``u`` the ideal pinhole column), so that an observation with depth has three
coordinates ``(u, v, u_R)`` with the keypoint's pyramid-level standard deviation on each, and its chi-square test
has three degrees of freedom (95 %: 7.815). ``bf / z`` is the disparity, so the depth's uncertainty grows with
``z^2`` as a stereo camera's does.

A keypoint is *close* when ``z < SlamConfig.close_depth_baselines * baseline`` (ORB-SLAM's ``ThDepth``, 40
baselines, about 3 m on TUM): a close keypoint's depth is trusted to make a landmark from one keyframe
(:func:`add_depth_landmarks`); a far one only gets a landmark by triangulation between keyframes, though its
right coordinate still enters pose optimization and bundle adjustment.
"""

from __future__ import annotations

import logging
from dataclasses import replace

import numpy as np

from vslam.camera import Camera
from vslam.slam.config import SlamConfig
from vslam.slam.features import Features, scale_sigma2
from vslam.slam.geometry import CHI2_2DOF, PoseEstimate, fill_pixel_jacobian, pose_step
from vslam.transforms import invert_pose, orthonormalize_pose

log = logging.getLogger(__name__)

CHI2_3DOF = 7.815
"""95 % quantile of the chi-square distribution with 3 degrees of freedom (test of a ``(u, v, u_R)``
observation)."""

DEFAULT_RGBD_BASELINE_M = 0.0747
"""Virtual baseline when the camera file gives none, metres (ORB-SLAM3's TUM fr3 settings: bf = 40 px)."""


def baseline(camera: Camera) -> float:
    """The stereo baseline, metres: a rectified stereo camera's ``stereo_baseline``, else the virtual one of an
    RGB-D camera (:data:`DEFAULT_RGBD_BASELINE_M` when the camera file has no ``rgbd_baseline``)."""
    if camera.stereo_baseline is not None:
        return float(camera.stereo_baseline)
    return DEFAULT_RGBD_BASELINE_M if camera.rgbd_baseline is None else float(camera.rgbd_baseline)


def bf(camera: Camera) -> float:
    """Baseline times focal length, pixels * metres: the disparity of a point at depth ``z`` is ``bf / z``."""
    return baseline(camera) * camera.fx


def close_depth(camera: Camera, config: SlamConfig) -> float:
    """Depth under which a keypoint is close, metres."""
    return config.close_depth_baselines * baseline(camera)


DEPTH_EDGE_RATIO = 0.05
"""A keypoint's depth is dropped when the depths of its 3 x 3 pixel neighbourhood spread by more than this share
of it: at a depth discontinuity (an object's outline, where corners are found most) a depth camera mixes the
foreground and the background, and the pixel's depth may be either or neither."""


def keypoint_depths(depth_image: np.ndarray, pixels: np.ndarray) -> np.ndarray:
    """Depth ``(N,)`` float64 metres at keypoints ``pixels`` ``(N, 2)`` (distorted image pixels, as registered)
    from a ``(H, W)`` depth image in metres; 0 where the image has none (0, negative, not finite) or where the
    keypoint is on a depth edge (:data:`DEPTH_EDGE_RATIO`)."""
    h, w = depth_image.shape[:2]
    if len(pixels) == 0:
        return np.zeros(0)
    x = np.rint(pixels[:, 0]).astype(np.int64)
    y = np.rint(pixels[:, 1]).astype(np.int64)
    offsets = np.array([-1, 0, 1])
    xs = np.clip(x[:, None, None] + offsets[None, None, :], 0, w - 1)
    ys = np.clip(y[:, None, None] + offsets[None, :, None], 0, h - 1)
    patch = depth_image[ys, xs].astype(np.float64).reshape(len(pixels), 9)
    valid = np.isfinite(patch) & (patch > 0)
    z = patch[:, 4]
    spread = np.where(valid, patch, -np.inf).max(1) - np.where(valid, patch, np.inf).min(1)
    ok = valid[:, 4] & (spread <= DEPTH_EDGE_RATIO * np.where(valid[:, 4], z, 0.0))
    return np.where(ok, z, 0.0)


def with_depth(features: Features, depth_image: np.ndarray) -> Features:
    """The features with :attr:`Features.depth` read from a registered ``(H, W)`` depth image in metres."""
    return replace(features, depth=keypoint_depths(depth_image, features.pixels))


def right_coordinates(u: np.ndarray, depth: np.ndarray, bf_px_m: float) -> np.ndarray:
    """Virtual right-image columns ``u - bf / z`` ``(N,)`` of ideal columns ``u`` ``(N,)`` at depths ``(N,)``;
    NaN where there is no depth (``z <= 0``)."""
    with np.errstate(divide="ignore", invalid="ignore"):
        return np.where(depth > 0, u - bf_px_m / np.where(depth > 0, depth, 1.0), np.nan)


def backproject(camera: Camera, cam_from_world: np.ndarray, uv: np.ndarray, z: np.ndarray) -> np.ndarray:
    """World points ``(N, 3)`` of ideal pinhole pixels ``uv`` ``(N, 2)`` at depths ``z`` ``(N,)``."""
    pc = np.stack([(uv[:, 0] - camera.cx) / camera.fx * z, (uv[:, 1] - camera.cy) / camera.fy * z, z], axis=1)
    world_from_cam = invert_pose(cam_from_world)
    return pc @ world_from_cam[:3, :3].T + world_from_cam[:3, 3]


def new_landmark_keypoints(features: Features, point_ids: np.ndarray, camera: Camera,
                           config: SlamConfig) -> np.ndarray:
    """Keypoints ``(Q,)`` of a new keyframe whose depth makes a landmark: by increasing depth, the unmatched
    keypoints with depth while they are close, or while fewer than ``rgbd_min_new_points`` keypoints with depth
    (matched or not) have been passed (ORB-SLAM's rule for a new stereo / RGB-D keyframe)."""
    z = features.depth
    if z is None:
        return np.zeros(0, np.int64)
    has = np.flatnonzero(z > 0)
    order = has[np.argsort(z[has], kind="stable")]
    rank = np.arange(len(order))
    keep = (z[order] <= close_depth(camera, config)) | (rank < config.rgbd_min_new_points)
    chosen = order[keep]
    return np.sort(chosen[point_ids[chosen] < 0])


def add_depth_landmarks(the_map: object, kf_id: int, camera: Camera, config: SlamConfig,
                        keypoints: np.ndarray | None = None) -> np.ndarray:
    """Make a landmark of each keypoint ``keypoints`` (default: :func:`new_landmark_keypoints`) of keyframe
    ``kf_id`` from its depth, observed by that keyframe only; returns their ids ``(Q,)``. ``the_map`` is a
    :class:`vslam.slam.map.Map` (untyped here to keep this module below the map)."""
    from vslam.slam.map import Map

    assert isinstance(the_map, Map)
    kf = the_map.keyframes[kf_id]
    f = kf.features
    if f.depth is None:
        return np.zeros(0, np.int64)
    kps = new_landmark_keypoints(f, kf.point_ids, camera, config) if keypoints is None else keypoints
    if len(kps) == 0:
        return np.zeros(0, np.int64)
    positions = backproject(camera, kf.cam_from_world, f.undistorted[kps], f.depth[kps])
    ids = the_map.add_landmarks(positions, f.descriptors[kps], kf_id, kf.colors[kps])
    for pid, kp in zip(ids.tolist(), kps.tolist(), strict=True):
        the_map.add_observation(pid, kf_id, kp)
    the_map.update_landmarks(ids)
    return ids


def needs_close_keyframe(features: Features, point_ids: np.ndarray, camera: Camera, config: SlamConfig) -> bool:
    """Whether a tracked frame wants a keyframe for its close keypoints: fewer than 100 of them are tracked and
    more than 70 are not (ORB-SLAM's test for stereo and RGB-D: the map near the camera is running out)."""
    z = features.depth
    if z is None:
        return False
    close = (z > 0) & (z < close_depth(camera, config))
    tracked = int((close & (point_ids >= 0)).sum())
    return tracked < 100 and int(close.sum()) - tracked > 70


def optimize_pose_depth(
    K: np.ndarray,  # noqa: N803
    bf_px_m: float,
    cam_from_world: np.ndarray,
    points_w: np.ndarray,
    uv: np.ndarray,
    u_right: np.ndarray,
    sigma2: np.ndarray,
    rounds: int = 4,
    iterations: int = 10,
) -> PoseEstimate:
    """Pose-only Gauss-Newton of :func:`vslam.slam.geometry.optimize_pose` with a third residual ``u_R``.

    Observations ``uv`` ``(N, 2)`` and right columns ``u_right`` ``(N,)`` (NaN: no depth, a 2-D observation)
    of world points ``(N, 3)`` with variances ``sigma2`` ``(N,)`` pixels^2 on each coordinate. Huber kernel and
    chi-square test at the 95 % quantile of 2 or 3 degrees of freedom; the rounds and the update
    ``T <- exp(delta) T`` are those of ``optimize_pose``.
    """
    pose = cam_from_world.copy()
    n = len(points_w)
    if n < 3:
        return PoseEstimate(pose, np.zeros(n, dtype=bool))
    inliers = np.ones(n, dtype=bool)
    info_all = 1.0 / np.asarray(sigma2, dtype=np.float64)
    stereo_all = np.isfinite(u_right)
    ur_all = np.where(stereo_all, u_right, 0.0)
    thr_all = np.where(stereo_all, CHI2_3DOF, CHI2_2DOF)
    points_w = np.asarray(points_w, dtype=np.float64)
    fx, fy, cx, cy = K[0, 0], K[1, 1], K[0, 2], K[1, 2]
    for rnd in range(rounds):
        sel = np.flatnonzero(inliers)
        pts, u, v, ur, info = points_w[sel], uv[sel, 0], uv[sel, 1], ur_all[sel], info_all[sel]
        stf = stereo_all[sel].astype(np.float64)  # 1 with depth, 0 without: the u_R row vanishes
        bfs, delta = bf_px_m * stf, np.sqrt(thr_all[sel])
        m = len(sel)
        jac = np.zeros((6, 3, m))
        res = np.empty((3, m))
        converged = False
        for _ in range(iterations):
            pc = pts @ pose[:3, :3].T + pose[:3, 3]
            z = pc[:, 2]
            iz = 1.0 / np.maximum(z, 1e-6)
            xz, yz = pc[:, 0] * iz, pc[:, 1] * iz
            pu = fx * xz + cx
            np.subtract(u, pu, out=res[0])
            np.subtract(v, fy * yz + cy, out=res[1])
            res[2] = stf * (ur - pu) + bfs * iz  # u_R - (u - bf / z)
            chi2 = (res[0] * res[0] + res[1] * res[1] + res[2] * res[2]) * info
            w = info * np.minimum(1.0, delta / np.sqrt(np.maximum(chi2, 1e-300)))
            w[z <= 0] = 0.0
            fill_pixel_jacobian(jac, fx, fy, xz, yz, iz)
            # u_R = u - bf / z: the u row plus the derivative of -bf / z (pc <- pc + omega x pc + v); 0 without depth
            b_iz = bfs * iz
            np.multiply(jac[:, 0], stf, out=jac[:, 2])
            jac[0, 2] += b_iz * yz
            jac[1, 2] -= b_iz * xz
            jac[5, 2] += b_iz * iz
            stepped = pose_step(jac, w, res, pose)
            if stepped is None:
                break
            pose, converged = stepped
            if converged:
                break
        pc = points_w @ pose[:3, :3].T + pose[:3, 3]
        z = pc[:, 2]
        iz = 1.0 / np.where(z > 0, z, 1.0)
        pu = fx * pc[:, 0] * iz + cx
        du = uv[:, 0] - pu
        dv = uv[:, 1] - (fy * pc[:, 1] * iz + cy)
        dr = np.where(stereo_all, ur_all - (pu - bf_px_m * iz), 0.0)
        chi2 = (du * du + dv * dv + dr * dr) * info_all
        previous = inliers
        inliers = (chi2 < thr_all) & (z > 0)
        if inliers.sum() < 10 and rnd < rounds - 1:
            break
        if converged and np.array_equal(inliers, previous):
            break
    return PoseEstimate(orthonormalize_pose(pose), inliers)


def observation_rights(features: Features, keypoints: np.ndarray, camera: Camera) -> np.ndarray:
    """Right columns ``(M,)`` of keypoints ``keypoints`` of a frame (NaN where it has no depth, or no depth at
    all: a monocular keyframe)."""
    if features.depth is None:
        return np.full(len(keypoints), np.nan)
    return right_coordinates(features.undistorted[keypoints, 0], features.depth[keypoints], bf(camera))


def pose_sigma2(config: SlamConfig, features: Features, keypoints: np.ndarray) -> np.ndarray:
    """Variances ``(M,)`` pixels^2 of keypoints (their pyramid level's, on each of ``u``, ``v``, ``u_R``)."""
    return scale_sigma2(config, features.octaves[keypoints])


def initial_keypoints(features: Features, config: SlamConfig) -> np.ndarray | None:
    """The keypoints ``(Q,)`` with depth that start a map from this frame, or None when they are fewer than
    ``rgbd_init_min_points`` (ORB-SLAM starts a stereo / RGB-D map from every keypoint with depth)."""
    if features.depth is None:
        return None
    kps = np.flatnonzero(features.depth > 0)
    if len(kps) < config.rgbd_init_min_points:
        log.debug("%d keypoints with depth: too few to start the map", len(kps))
        return None
    return kps
