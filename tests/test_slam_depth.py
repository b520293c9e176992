"""RGB-D as a virtual stereo camera (:mod:`vslam.slam.depth`) on exact synthetic data.

The bundle-adjustment scene of ``tests/ba_scene.py`` (six keyframes on an arc around 400 points) with a depth for
a share of the observations, given as the virtual right column ``u_R = u - bf / z``. With depth, one fixed keyframe
holds the gauge (position and orientation; depth fixes the scale), so the unique optimum of exact observations is
the truth; without depth one fixed keyframe leaves the scale free, and the solver does not find the truth's scale.
"""

from __future__ import annotations

import numpy as np
import pytest
from ba_scene import CAMERA, N_KF, N_POINTS, arc_scene

from vslam.slam import bundle, bundle_schur, depth
from vslam.slam.bundle import BundleProblem
from vslam.slam.config import SlamConfig
from vslam.slam.features import Features
from vslam.slam.geometry import optimize_pose, project
from vslam.transforms import invert_pose, make_pose, so3_exp

BASELINE = 0.08
BF = BASELINE * CAMERA.fx
TOL = 1e-6


def _observations(poses: np.ndarray, pts: np.ndarray, rng: np.random.Generator, share: float
                  ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Every point in every keyframe: ``(kf (M,), point (M,), uv (M, 2), u_R (M,) NaN without depth, sigma)``,
    a ``share`` of them with depth."""
    kf, pt = (a.ravel() for a in np.meshgrid(np.arange(len(poses)), np.arange(len(pts)), indexing="ij"))
    uv = np.zeros((len(kf), 2))
    z = np.zeros(len(kf))
    for k in range(len(poses)):
        sel = kf == k
        uv[sel], z[sel] = project(CAMERA.K, poses[k], pts[pt[sel]])
    right = np.where(rng.random(len(kf)) < share, uv[:, 0] - BF / z, np.nan)
    sigma = 1.2 ** rng.integers(0, 3, len(kf)).astype(float)
    return kf, pt, uv, right, sigma


def _problem(seed: int, share: float, n_fixed: int = 1, solver: str = "schur") -> tuple[BundleProblem, np.ndarray,
                                                                                         np.ndarray]:
    """A problem whose free keyframes are moved by ~3 cm / 1 degree and points by ~3 cm, and the truth."""
    poses, pts, rng = arc_scene(seed)
    kf, pt, uv, right, sigma = _observations(poses, pts, rng, share)
    fixed = np.arange(N_KF) < n_fixed
    start = poses.copy()
    for k in np.flatnonzero(~fixed):
        start[k] = make_pose(so3_exp(rng.normal(0.0, np.radians(1.0), 3)), rng.normal(0.0, 0.03, 3)) @ start[k]
    start_pts = pts + rng.normal(0.0, 0.03, pts.shape)
    problem = BundleProblem((CAMERA.fx, CAMERA.fy, CAMERA.cx, CAMERA.cy), np.arange(N_KF), start, fixed,
                            np.arange(N_POINTS), start_pts, kf, pt, uv, sigma, iterations=20, solver=solver,
                            obs_right=right if share > 0 else None, bf=BF if share > 0 else 0.0)
    return problem, poses, pts


@pytest.mark.parametrize("solve", [bundle_schur.solve, bundle.solve], ids=["schur", "gtsam"])
def test_depth_holds_the_scale_with_one_fixed_keyframe(solve: object) -> None:
    problem, poses, pts = _problem(0, share=0.3)
    result = solve(problem)  # type: ignore[operator]
    assert result.obs_inlier.all()
    np.testing.assert_allclose(result.cam_from_world, poses, rtol=0, atol=TOL)
    np.testing.assert_allclose(result.points, pts, rtol=0, atol=TOL)


def test_without_depth_one_fixed_keyframe_leaves_the_scale_free() -> None:
    """The premise of the test above: without depth the same problem is fitted exactly (zero cost) by a map of
    another scale, so the solver stops away from the truth."""
    problem, poses, pts = _problem(0, share=0.0)
    result = bundle_schur.solve(problem)
    assert result.final_error < 1e-12
    assert np.abs(result.cam_from_world - poses).max() > 100 * TOL


def test_schur_and_gtsam_reach_the_same_optimum_on_noisy_depth() -> None:
    problem, _, _ = _problem(1, share=0.5)
    rng = np.random.default_rng(5)
    noisy = BundleProblem(**{**problem.__dict__,
                             "obs_uv": problem.obs_uv + rng.normal(0.0, 0.7, problem.obs_uv.shape),
                             "obs_right": problem.obs_right + rng.normal(0.0, 0.7, len(problem.obs_uv))})
    a, b = bundle_schur.solve(noisy), bundle.solve(noisy)
    assert a.initial_error == pytest.approx(b.initial_error, rel=1e-9)
    assert a.final_error == pytest.approx(b.final_error, rel=1e-4)
    np.testing.assert_array_equal(a.obs_inlier, b.obs_inlier)
    np.testing.assert_allclose(a.points, b.points, rtol=0, atol=1e-4)


def test_all_nan_rights_solve_as_monocular() -> None:
    """Observations without depth in a depth problem count exactly as monocular ones."""
    problem, _, _ = _problem(2, share=0.0, n_fixed=2)
    mixed = BundleProblem(**{**problem.__dict__, "obs_right": np.full(len(problem.obs_uv), np.nan), "bf": BF})
    a, b = bundle_schur.solve(problem), bundle_schur.solve(mixed)
    np.testing.assert_allclose(a.cam_from_world, b.cam_from_world, rtol=0, atol=1e-12)
    np.testing.assert_allclose(a.points, b.points, rtol=0, atol=1e-12)
    assert a.final_error == pytest.approx(b.final_error, rel=1e-12, abs=1e-15)


def test_gross_depth_outliers_are_rejected() -> None:
    problem, poses, pts = _problem(3, share=1.0)
    right = problem.obs_right.copy()
    bad = np.random.default_rng(0).choice(len(right), 10, replace=False)
    right[bad] += 25.0  # 25 px of disparity: a wrong depth
    result = bundle_schur.solve(BundleProblem(**{**problem.__dict__, "obs_right": right}))
    assert set(np.flatnonzero(~result.obs_inlier).tolist()) == set(bad.tolist())
    np.testing.assert_allclose(result.cam_from_world, poses, rtol=0, atol=1e-4)


def test_pose_optimization_with_depth_finds_the_exact_pose_and_rejects_bad_depths() -> None:
    poses, pts, rng = arc_scene(4)
    truth = poses[3]
    uv, z = project(CAMERA.K, truth, pts)
    right = np.where(rng.random(len(pts)) < 0.6, uv[:, 0] - BF / z, np.nan)
    stereo = np.flatnonzero(np.isfinite(right))
    bad = stereo[:8]
    right[bad] -= 30.0
    start = make_pose(so3_exp(np.radians([2.0, -1.0, 1.5])), np.array([0.05, -0.03, 0.08])) @ truth
    est = depth.optimize_pose_depth(CAMERA.K, BF, start, pts, uv, right, np.ones(len(pts)))
    np.testing.assert_allclose(est.cam_from_world, truth, rtol=0, atol=1e-7)
    assert set(np.flatnonzero(~est.inliers).tolist()) == set(bad.tolist())


def test_pose_optimization_without_depth_matches_the_monocular_one() -> None:
    poses, pts, rng = arc_scene(5)
    uv, _ = project(CAMERA.K, poses[2], pts)
    uv = uv + rng.normal(0.0, 1.0, uv.shape)
    start = make_pose(so3_exp(np.radians([1.0, 1.0, -1.0])), np.array([0.02, 0.03, -0.04])) @ poses[2]
    a = optimize_pose(CAMERA.K, start, pts, uv, np.ones(len(pts)))
    b = depth.optimize_pose_depth(CAMERA.K, BF, start, pts, uv, np.full(len(pts), np.nan), np.ones(len(pts)))
    np.testing.assert_allclose(a.cam_from_world, b.cam_from_world, rtol=0, atol=1e-9)
    np.testing.assert_array_equal(a.inliers, b.inliers)


def _features(pixels: np.ndarray, z: np.ndarray | None) -> Features:
    n = len(pixels)
    return Features(pixels, pixels.copy(), np.zeros(n, np.int64), np.zeros(n, np.float32),
                    np.zeros((n, 32), np.uint8), z)


def test_keypoint_depths_read_the_nearest_pixel_and_zero_where_none() -> None:
    image = np.zeros((4, 5), np.float32)
    image[1, 2] = 1.5
    image[3, 4] = np.nan
    image[0, 0] = -1.0
    px = np.array([[2.4, 0.6], [1.6, 1.4], [4.2, 3.0], [0.0, 0.0], [9.0, 9.0]])
    np.testing.assert_array_equal(depth.keypoint_depths(image, px), [1.5, 1.5, 0.0, 0.0, 0.0])
    assert depth.keypoint_depths(image, px[:1])[0] == 1.5


def test_keypoint_depths_drop_keypoints_on_a_depth_edge() -> None:
    """A box 1 m away in front of a wall 2 m away: keypoints on the outline (a neighbour on the other side) get no
    depth; keypoints inside either surface, including one beside a hole, get theirs."""
    image = np.full((20, 20), 2.0, np.float32)
    image[5:15, 5:15] = 1.0
    image[10, 3] = 0.0  # a hole in the wall
    px = np.array([[10.0, 10.0], [2.0, 2.0], [5.0, 10.0], [4.0, 10.0], [14.0, 14.0], [2.0, 10.0], [10.0, 4.4]])
    np.testing.assert_array_equal(depth.keypoint_depths(image, px), [1.0, 2.0, 0.0, 0.0, 0.0, 2.0, 0.0])
    # a smooth slope (a floor seen at an angle) keeps its depths: 1 % per pixel is far under the edge test
    slope = np.tile(np.linspace(1.0, 1.2, 20, dtype=np.float32), (20, 1))
    assert (depth.keypoint_depths(slope, px) > 0).all()


def test_right_coordinate_and_backprojection_invert_projection() -> None:
    pose = make_pose(so3_exp(np.array([0.1, -0.2, 0.05])), np.array([0.3, -0.1, 0.5]))
    world = np.array([[0.2, 0.1, 3.0], [-0.5, 0.4, 1.2]])
    uv, z = project(CAMERA.K, pose, world)
    np.testing.assert_allclose(depth.backproject(CAMERA, pose, uv, z), world, atol=1e-12)
    right = depth.right_coordinates(uv[:, 0], np.r_[z[0], 0.0], BF)
    assert right[0] == pytest.approx(uv[0, 0] - BF / z[0]) and np.isnan(right[1])
    np.testing.assert_allclose(invert_pose(invert_pose(pose)), pose)


def test_new_keyframe_landmarks_are_the_close_free_keypoints_or_the_nearest_hundred() -> None:
    config = SlamConfig(rgbd_min_new_points=3)
    cam = CAMERA.__class__(**{**CAMERA.__dict__, "rgbd_baseline": 0.1})  # close: under 4 m
    z = np.array([1.0, 5.0, 0.0, 2.0, 6.0, 3.0, 7.0])
    matched = np.array([-1, -1, -1, 7, -1, -1, -1])
    f = _features(np.zeros((7, 2)), z)
    np.testing.assert_array_equal(depth.new_landmark_keypoints(f, matched, cam, config), [0, 5])
    # few close ones: the nearest three with depth are passed, matched ones counted
    z2 = np.array([9.0, 5.0, 0.0, 8.0, 6.0])
    f2 = _features(np.zeros((5, 2)), z2)
    np.testing.assert_array_equal(depth.new_landmark_keypoints(f2, np.array([-1, 3, -1, -1, -1]), cam, config),
                                  [3, 4])
    assert len(depth.new_landmark_keypoints(_features(np.zeros((2, 2)), None), np.full(2, -1), cam, config)) == 0
