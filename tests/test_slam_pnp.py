"""Pose of a frame from a keyframe's landmarks (RANSAC PnP, then pose-only refinement) on exact synthetic scenes.

:meth:`FrameTracker.track_keyframe` is the tracker's only 2D-3D pose estimator that does not start from a pose
prediction: it matches the keyframe's landmarks to the frame by descriptor, runs pycolmap's absolute pose
estimation with RANSAC and refines with :func:`optimize_pose`. The map is built with the :class:`Map` API.
"""

from __future__ import annotations

import numpy as np

from vslam.camera import Camera
from vslam.slam.config import SlamConfig
from vslam.slam.features import Features
from vslam.slam.geometry import project
from vslam.slam.map import KeyFrame, Map
from vslam.slam.tracking import FrameTracker
from vslam.transforms import make_pose, so3_exp

CAMERA = Camera(width=640, height=480, fx=500.0, fy=500.0, cx=320.0, cy=240.0)
CONFIG = SlamConfig.for_image(CAMERA.width, CAMERA.height)


def _features(uv: np.ndarray, descriptors: np.ndarray) -> Features:
    """Exact level-0 keypoints of an undistorted camera (distorted pixels = ideal pixels)."""
    return Features(uv.copy(), uv.copy(), np.zeros(len(uv), dtype=int), np.zeros(len(uv), dtype=np.float32),
                    descriptors.copy())


def _scene(n: int, n_hidden: int, seed: int) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.random.Generator]:
    """World points seen by a keyframe pose and a frame pose (the first ``n`` by both, the last ``n_hidden`` by
    the keyframe only). Returns ``(points (n + n_hidden, 3), keyframe cam_from_world, frame cam_from_world, rng)``."""
    rng = np.random.default_rng(seed)
    kf_pose = make_pose(so3_exp(np.radians([3.0, -10.0, 2.0])), [0.3, -0.1, 0.2])
    frame_pose = make_pose(so3_exp(np.radians([-2.0, -4.0, 5.0])), [-0.2, 0.05, 0.4])
    pts = rng.uniform([-5.0, -4.0, 2.0], [5.0, 4.0, 9.0], (40 * (n + n_hidden), 3))
    uv_k, z_k = project(CAMERA.K, kf_pose, pts)
    uv_f, z_f = project(CAMERA.K, frame_pose, pts)
    in_k = (z_k > 0) & CAMERA.in_image(np.nan_to_num(uv_k, nan=-1.0), 10.0)
    in_f = (z_f > 0) & CAMERA.in_image(np.nan_to_num(uv_f, nan=-1.0), 10.0)
    both, only_k = pts[in_k & in_f][:n], pts[in_k & ~in_f][:n_hidden]
    assert len(both) == n and len(only_k) == n_hidden
    return np.concatenate([both, only_k]), kf_pose, frame_pose, rng


def _map_with_keyframe(pts: np.ndarray, kf_pose: np.ndarray, rng: np.random.Generator
                       ) -> tuple[Map, KeyFrame, np.ndarray]:
    """A map with one keyframe observing every point exactly (keypoints in shuffled order); returns
    ``(map, keyframe, landmark ids (P,))``, landmark ``ids[i]`` being point ``i``."""
    the_map = Map(CONFIG.scale_factor, CONFIG.n_levels)
    descriptors = rng.integers(0, 256, (len(pts), 32), dtype=np.uint8)
    ids = the_map.add_landmarks(pts, descriptors, 0)
    uv, _ = project(CAMERA.K, kf_pose, pts)
    order = rng.permutation(len(pts))
    kf = the_map.insert_keyframe(0, 0.0, _features(uv[order], descriptors[order]), kf_pose, ids[order])
    return the_map, kf, ids


def test_track_keyframe_recovers_the_pose_and_flags_gross_outliers() -> None:
    n, n_hidden, n_bad, n_clutter = 300, 40, 60, 50
    pts, kf_pose, truth, rng = _scene(n, n_hidden, seed=0)
    the_map, kf, ids = _map_with_keyframe(pts, kf_pose, rng)
    # the frame: exact observations of the visible points, 20 % of them displaced by 20-60 px in a random
    # direction (a wrong keypoint with the right descriptor), plus keypoints with unrelated descriptors
    uv, _ = project(CAMERA.K, truth, pts[:n])
    bad = rng.choice(n, n_bad, replace=False)
    angle = rng.uniform(0.0, 2 * np.pi, n_bad)
    uv[bad] += rng.uniform(20.0, 60.0, n_bad)[:, None] * np.c_[np.cos(angle), np.sin(angle)]
    clutter = rng.uniform([10.0, 10.0], [CAMERA.width - 11.0, CAMERA.height - 11.0], (n_clutter, 2))
    frame_uv = np.concatenate([uv, clutter])
    frame_desc = np.concatenate([the_map.descriptors[ids[:n]], rng.integers(0, 256, (n_clutter, 32), np.uint8)])
    order = rng.permutation(n + n_clutter)  # frame keypoint j shows point order[j] (clutter when >= n)
    frame = _features(frame_uv[order], frame_desc[order])

    result = FrameTracker(CAMERA, CONFIG).track_keyframe(the_map, frame, kf)

    assert result is not None
    # Exact inlier correspondences: pycolmap's LO-RANSAC + refinement and the Gauss-Newton of optimize_pose
    # (quadratic convergence on zero residuals, run until the step is below 1e-8) end at rounding level
    # (~1e-16 here); 1e-9 is far above that and far below real defects (a half-pixel principal-point slip
    # moves the pose by ~1e-5, an outlier left in the refinement by more).
    np.testing.assert_allclose(result.cam_from_world, truth, rtol=0, atol=1e-9)
    shown = np.concatenate([ids[:n], np.full(n_clutter, -1)])  # landmark id of each point, -1 for clutter
    shown[bad] = -1
    np.testing.assert_array_equal(result.point_ids, shown[order])  # outliers and clutter -1, inliers their id
    assert result.n_inliers == n - n_bad


def test_track_keyframe_needs_fifteen_live_landmarks() -> None:
    pts, kf_pose, truth, rng = _scene(20, 0, seed=1)
    the_map, kf, ids = _map_with_keyframe(pts, kf_pose, rng)
    uv, _ = project(CAMERA.K, truth, pts)
    frame = _features(uv, the_map.descriptors[ids])
    tracker = FrameTracker(CAMERA, CONFIG)
    result = tracker.track_keyframe(the_map, frame, kf)
    assert result is not None
    np.testing.assert_allclose(result.cam_from_world, truth, rtol=0, atol=1e-9)
    np.testing.assert_array_equal(result.point_ids, ids)
    for pid in ids[:6]:  # 14 left: removed landmarks must not count, even though the frame still shows them
        the_map.remove_landmark(int(pid))
    assert tracker.track_keyframe(the_map, frame, kf) is None
