"""Two-view initialization on synthetic scenes with exact answers: relative pose, scale, points, pairing, gates."""

from __future__ import annotations

import numpy as np
import pytest

from vslam.camera import Camera
from vslam.slam import two_view
from vslam.slam.config import SlamConfig
from vslam.slam.features import Features
from vslam.slam.geometry import parallax_cos, project
from vslam.slam.initializer import Initializer, _pose_difference_deg
from vslam.transforms import make_pose, so3_exp

CAMERA = Camera(width=640, height=480, fx=500.0, fy=500.0, cx=320.0, cy=240.0)
CONFIG = SlamConfig.for_image(CAMERA.width, CAMERA.height)
ROTATION_DEG = (1.0, 5.0, 2.0)
"""Axis-angle of the second camera, degrees: the 5 degrees about y turn it back towards the points it moves away
from, so that the image motion of every point (2-44 px here) stays inside the initializer's 100-pixel window."""


def _features(uv: np.ndarray, descriptors: np.ndarray) -> Features:
    """Exact level-0 keypoints of an undistorted camera (distorted pixels = ideal pixels)."""
    return Features(uv.copy(), uv.copy(), np.zeros(len(uv), dtype=int), np.zeros(len(uv), dtype=np.float32),
                    descriptors.copy())


def _scene(baseline: float, seed: int = 0, n: int = 300
           ) -> tuple[np.ndarray, np.ndarray, Features, Features, np.ndarray]:
    """``n`` points at 3-8 m depth seen from the origin and from a camera ``baseline`` m to the right.

    Returns ``(points in camera 1 (n, 3), cam2_from_cam1 (4, 4), features 1, features 2, perm)``: keypoint ``i`` of
    frame 1 is point ``i``, keypoint ``j`` of frame 2 is point ``perm[j]``; each point has a random descriptor that
    both its observations share.
    """
    rng = np.random.default_rng(seed)
    rot = so3_exp(np.radians(ROTATION_DEG))
    cam2_from_cam1 = make_pose(rot, -rot @ np.array([baseline, 0.0, 0.0]))
    z = rng.uniform(3.0, 8.0, 10 * n)
    uv = rng.uniform([0.0, 0.0], [CAMERA.width - 1.0, CAMERA.height - 1.0], (10 * n, 2))
    pts = np.c_[(uv - [CAMERA.cx, CAMERA.cy]) / CAMERA.fx * z[:, None], z]
    uv2, z2 = project(CAMERA.K, cam2_from_cam1, pts)
    keep = CAMERA.in_image(uv, 10.0) & CAMERA.in_image(np.nan_to_num(uv2, nan=-1.0), 10.0) & (z2 > 0)
    pts = pts[keep][:n]
    assert len(pts) == n
    uv1, _ = project(CAMERA.K, np.eye(4), pts)
    uv2, _ = project(CAMERA.K, cam2_from_cam1, pts)
    descriptors = rng.integers(0, 256, (n, 32), dtype=np.uint8)
    perm = rng.permutation(n)
    return pts, cam2_from_cam1, _features(uv1, descriptors), _features(uv2[perm], descriptors[perm]), perm


def _ranked_parallax_deg(pts: np.ndarray, cam2_from_cam1: np.ndarray) -> np.ndarray:
    """True parallax of every point, degrees, largest first."""
    center2 = -cam2_from_cam1[:3, :3].T @ cam2_from_cam1[:3, 3]
    cos = parallax_cos(np.zeros(3), center2, pts)
    return np.sort(np.degrees(np.arccos(np.clip(cos, -1.0, 1.0))))[::-1]


def test_two_view_init_recovers_pose_scale_points_and_pairing() -> None:
    pts, truth, f1, f2, perm = _scene(0.5)
    # premises: the scene passes every gate with all points (match window, counts, parallax of rank 50)
    flow = np.linalg.norm(f2.undistorted - f1.undistorted[perm], axis=1)
    assert flow.max() < 100.0
    assert _ranked_parallax_deg(pts, truth)[CONFIG.init_parallax_rank - 1] > CONFIG.init_min_parallax_deg
    assert _ranked_parallax_deg(pts, truth)[-1] > 0.5  # the initializer drops points below ~0.36 deg

    init = Initializer(CAMERA, CONFIG).try_initialize(f1, f2)

    assert init is not None
    assert init.model == "essential"  # a 3-D scene, not a plane or a pure rotation
    # every point is matched and triangulated, and the pairs are the true ones
    assert sorted(init.idx1.tolist()) == list(range(len(pts)))
    np.testing.assert_array_equal(perm[init.idx2], init.idx1)
    # Exact pixels: the 5-point/LO-RANSAC essential matrix, its decomposition and the DLT triangulation are linear
    # algebra on exact input, so the only error is rounding times conditioning (about 1e-15 here). 1e-9 leaves
    # six orders of margin for other BLAS builds; a real defect is far larger (a half-pixel principal-point
    # convention mismatch moves the rotation by 3e-5, a wrong decomposition branch or scale by 1e-1).
    rel = init.cam2_from_cam1
    np.testing.assert_allclose(rel[:3, :3], truth[:3, :3], rtol=0, atol=1e-9)
    np.testing.assert_allclose(rel[3], [0, 0, 0, 1], rtol=0, atol=0)
    # the map scale makes the median depth in camera 1 equal to 1
    scale = 1.0 / float(np.median(pts[init.idx1, 2]))
    np.testing.assert_allclose(rel[:3, 3], truth[:3, 3] * scale, rtol=0, atol=1e-9)
    np.testing.assert_allclose(init.points, pts[init.idx1] * scale, rtol=1e-9, atol=0)
    assert abs(float(np.median(init.points[:, 2])) - 1.0) < 1e-12


@pytest.mark.parametrize("baseline", [0.001, 0.01, 0.05])
def test_two_view_init_rejects_short_baselines(baseline: float) -> None:
    pts, truth, f1, f2, _ = _scene(baseline)
    # premise: the true parallax of the tested rank is far below the threshold (0.7 deg at 5 cm, 0.01 at 1 mm)
    assert _ranked_parallax_deg(pts, truth)[CONFIG.init_parallax_rank - 1] < CONFIG.init_min_parallax_deg
    assert Initializer(CAMERA, CONFIG).try_initialize(f1, f2) is None


def test_two_view_init_parallax_gate_uses_the_ranked_point() -> None:
    pts, truth, f1, f2, _ = _scene(0.5)
    ranked = _ranked_parallax_deg(pts, truth)
    rank = CONFIG.init_parallax_rank
    threshold = float(ranked[rank - 1])
    margin = 1e-6  # degrees; the triangulated points' parallax matches the truth to ~1e-12 deg
    # premise: the neighbouring ranks are far outside the margin, so an off-by-one rank would flip an outcome
    assert ranked[rank - 2] - threshold > 100 * margin and threshold - ranked[rank] > 100 * margin
    initializer = Initializer(CAMERA, CONFIG)
    assert initializer.try_initialize(f1, f2, min_parallax_deg=threshold - margin) is not None
    assert initializer.try_initialize(f1, f2, min_parallax_deg=threshold + margin) is None


def _unit(v: np.ndarray) -> np.ndarray:
    return np.asarray(v, dtype=float) / np.linalg.norm(v)


def test_pose_difference_is_the_larger_of_rotation_and_direction_angles() -> None:
    rng = np.random.default_rng(7)
    base = make_pose(so3_exp(rng.normal(0, 0.3, 3)), _unit(rng.normal(size=3)))
    axis = _unit(rng.normal(size=3))
    # Away from 0 and 180 degrees arccos is well conditioned: the error is about eps / sin(angle), far below 1e-9.
    for angle in (0.5, 3.0, 37.0, 120.0):
        turned = base.copy()
        turned[:3, :3] = so3_exp(np.radians(angle) * axis) @ base[:3, :3]  # same translation
        assert abs(_pose_difference_deg(base, turned) - angle) < 1e-9
        assert abs(_pose_difference_deg(turned, base) - angle) < 1e-9
        moved = base.copy()
        normal = _unit(np.cross(base[:3, 3], axis))  # rotating about a normal of t turns t by exactly `angle`
        moved[:3, 3] = so3_exp(np.radians(angle) * normal) @ base[:3, 3]  # same rotation
        assert abs(_pose_difference_deg(base, moved) - angle) < 1e-9
    both = base.copy()
    both[:3, :3] = so3_exp(np.radians(4.0) * axis) @ base[:3, :3]
    both[:3, 3] = so3_exp(np.radians(9.0) * _unit(np.cross(base[:3, 3], axis))) @ base[:3, 3]
    assert abs(_pose_difference_deg(base, both) - 9.0) < 1e-9
    both[:3, :3] = so3_exp(np.radians(12.0) * axis) @ base[:3, :3]
    assert abs(_pose_difference_deg(base, both) - 12.0) < 1e-9


def test_pose_difference_is_zero_for_identical_poses() -> None:
    exact = make_pose(np.eye(3), [0.0, 0.0, 1.0])
    assert _pose_difference_deg(exact, exact) == 0.0
    # A generic pose gives trace(R R^T) and |t|^2 one rounding off 3 and 1, and arccos(1 - eps) = sqrt(2 eps)
    # rad = 1.2e-6 deg: that is the floor of this formula, so identical generic poses are "0" to 1e-5 deg.
    rng = np.random.default_rng(8)
    for _ in range(20):
        pose = make_pose(so3_exp(rng.normal(size=3)), _unit(rng.normal(size=3)))
        assert _pose_difference_deg(pose, pose.copy()) < 1e-5


def _plane_scene(baseline: float, seed: int = 3, n: int = 300
                 ) -> tuple[np.ndarray, np.ndarray, Features, Features]:
    """``n`` points on a tilted plane 4 m ahead (``n . X = 4`` in camera 1), seen from the origin and from a
    camera ``baseline`` m to the right; keypoint ``i`` of both frames is point ``i``."""
    rng = np.random.default_rng(seed)
    normal = np.array([0.15, -0.25, 1.0])
    rot = so3_exp(np.radians(ROTATION_DEG))
    cam2_from_cam1 = make_pose(rot, -rot @ np.array([baseline, 0.0, 0.0]))
    uv = rng.uniform([20.0, 20.0], [CAMERA.width - 20.0, CAMERA.height - 20.0], (4 * n, 2))
    rays = np.c_[(uv - [CAMERA.cx, CAMERA.cy]) / CAMERA.fx, np.ones(len(uv))]
    pts = rays * (4.0 / (rays @ normal))[:, None]
    uv2, z2 = project(CAMERA.K, cam2_from_cam1, pts)
    keep = CAMERA.in_image(np.nan_to_num(uv2, nan=-1.0), 20.0) & (z2 > 0)
    pts, uv = pts[keep][:n], uv[keep][:n]
    assert len(pts) == n
    uv2, _ = project(CAMERA.K, cam2_from_cam1, pts)
    descriptors = rng.integers(0, 256, (n, 32), dtype=np.uint8)
    return pts, cam2_from_cam1, _features(uv, descriptors), _features(uv2, descriptors)


def test_planar_scene_initializes_from_the_homography() -> None:
    """A plane fits a fundamental matrix better than an essential one, which made COLMAP's configuration test
    call a calibrated camera uncalibrated; scored against the essential matrix, the homography wins and its
    decomposition gives the true pose."""
    pts, truth, f1, f2 = _plane_scene(0.5)
    assert _ranked_parallax_deg(pts, truth)[CONFIG.init_parallax_rank - 1] > CONFIG.init_min_parallax_deg
    init = Initializer(CAMERA, CONFIG).try_initialize(f1, f2)
    assert init is not None and init.model == "homography"
    assert len(init.idx1) == len(pts)
    np.testing.assert_array_equal(init.idx1, init.idx2)
    rel = init.cam2_from_cam1
    # exact pixels: the homography, its decomposition and the triangulation are exact up to conditioning
    np.testing.assert_allclose(rel[:3, :3], truth[:3, :3], rtol=0, atol=1e-7)
    scale = 1.0 / float(np.median(pts[init.idx1, 2]))
    np.testing.assert_allclose(rel[:3, 3], truth[:3, 3] * scale, rtol=0, atol=1e-7)
    np.testing.assert_allclose(init.points, pts[init.idx1] * scale, rtol=1e-6, atol=0)


def test_general_scene_scores_for_the_essential_matrix_and_plane_for_the_homography() -> None:
    initializer = Initializer(CAMERA, CONFIG)
    options = initializer._options[0]
    for scene, kind in ((_scene(0.5)[2:4], "essential"), (_plane_scene(0.5)[2:4], "homography")):
        f1, f2 = scene
        i1, i2 = initializer.match(f1, f2)
        sigma2 = np.ones(len(i1))
        model = two_view.select(f1.undistorted[i1], f2.undistorted[i2], sigma2, initializer._cam, CAMERA.K,
                                options)
        assert model is not None and model.kind == kind
        assert (model.homography_share > two_view.HOMOGRAPHY_RATIO) == (kind == "homography")
        assert model.inliers.all()  # exact matches


def test_homography_decompositions_contain_the_true_pose() -> None:
    rot = so3_exp(np.radians([2.0, -4.0, 1.0]))
    t = np.array([0.3, -0.1, 0.05])
    normal, d = np.array([0.1, 0.2, 1.0]) / np.linalg.norm([0.1, 0.2, 1.0]), 3.0
    h = CAMERA.K @ (rot + np.outer(t, normal) / d) @ np.linalg.inv(CAMERA.K)
    poses = two_view.homography_poses(h / h[2, 2], CAMERA.K)
    errors = [np.abs(p[:3, :3] - rot).max() + np.abs(p[:3, 3] - t / np.linalg.norm(t)).max() for p in poses]
    assert min(errors) < 1e-9


def test_matching_window_follows_the_motion() -> None:
    """Keypoints 150 px from where they were: outside a window around their old place, inside one around where
    they were matched last."""
    rng = np.random.default_rng(2)
    uv = rng.uniform([200.0, 40.0], [600.0, 440.0], (200, 2))
    descriptors = rng.integers(0, 256, (200, 32), dtype=np.uint8)
    f1 = _features(uv, descriptors)
    shift = np.array([-150.0, 0.0])
    f2 = _features(uv + shift, descriptors)
    initializer = Initializer(CAMERA, CONFIG)
    assert len(initializer.match(f1, f2)[0]) < 20
    i1, i2 = initializer.match(f1, f2, uv + shift + rng.normal(0, 10, uv.shape))
    assert len(i1) == len(uv) and np.array_equal(i1, i2)
