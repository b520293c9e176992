"""The Schur-complement bundle adjustment (:mod:`vslam.slam.bundle_schur`) on exact synthetic problems.

The scene of ``tests/ba_scene.py`` (six keyframes on a 50 degree arc around 400 points, all seen by all);
the :class:`BundleProblem` is built directly (observations at pyramid levels 0-2, standard deviation 1.2^level).
The first two keyframes are fixed, which holds the gauge of a monocular map (position, orientation, scale), so the
unique optimum of exact observations is the truth itself. On noisy observations the reference is gtsam's solver
(:func:`vslam.slam.bundle.solve`), which minimizes the same cost.
"""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest
from ba_scene import CAMERA, N_FIXED, N_KF, N_POINTS, arc_scene

from vslam.slam import bundle, bundle_schur
from vslam.slam.bundle import BundleProblem, BundleResult
from vslam.slam.geometry import project
from vslam.transforms import invert_pose, make_pose, rotation_angle, so3_exp

TOL = 1e-6
"""Pose (metres, rotation entries) and point (metres) tolerance on exact data. The solve ends at rounding level in
practice; the stopping rule (an iteration lowering the cost by less than 1e-6 absolute) allows an rms residual of
~3e-5 px over 2400 observations, i.e. ~4e-7 m at 6 m. An unoptimized pose or point is 1e-2 off."""



def _problem(poses: np.ndarray, pts: np.ndarray, rng: np.random.Generator, noise: float = 0.0,
             corrupt: dict[tuple[int, int], np.ndarray] | None = None, perturb: bool = True,
             **kwargs: object) -> BundleProblem:
    """Every point in every keyframe (observations shuffled), pixel noise ``noise`` times the level's standard
    deviation, ``corrupt`` offsets on ``(keyframe, point)``; the free keyframes moved by ~3 cm and ~1 degree per
    axis and the points by ~3 cm per axis."""
    kf, pt = np.meshgrid(np.arange(len(poses)), np.arange(len(pts)), indexing="ij")
    kf, pt = kf.ravel(), pt.ravel()
    order = rng.permutation(len(kf))
    kf, pt = kf[order], pt[order]
    sigma = 1.2 ** rng.integers(0, 3, len(kf)).astype(float)
    uv = np.concatenate([project(CAMERA.K, poses[k], pts[i][None])[0] for k, i in zip(kf, pt, strict=True)])
    uv += noise * sigma[:, None] * rng.normal(size=uv.shape)
    for m, (k, i) in enumerate(zip(kf.tolist(), pt.tolist(), strict=True)):
        if corrupt and (k, i) in corrupt:
            uv[m] += corrupt[(k, i)]
    fixed = np.arange(len(poses)) < N_FIXED
    start, start_pts = poses.copy(), pts.copy()
    if perturb:
        for k in np.flatnonzero(~fixed):
            start[k] = make_pose(so3_exp(rng.normal(0.0, np.radians(1.0), 3)), rng.normal(0.0, 0.03, 3)) @ start[k]
        start_pts = pts + rng.normal(0.0, 0.03, pts.shape)
    intrinsics = (CAMERA.fx, CAMERA.fy, CAMERA.cx, CAMERA.cy)
    return BundleProblem(intrinsics, np.arange(len(poses)) * 10, start, fixed, np.arange(len(pts)) + 100,
                         start_pts, kf, pt, uv, sigma, **kwargs)


def assert_back_at_the_truth(result: BundleResult, problem: BundleProblem, poses: np.ndarray, pts: np.ndarray
                             ) -> None:
    """A solve of exact observations (``poses`` ``(K, 4, 4)``, ``pts`` ``(P, 3)`` the truth): the same ids, every
    observation an inlier, no error left, the free poses and the points back at the truth, the fixed poses
    untouched."""
    np.testing.assert_array_equal(result.kf_ids, problem.kf_ids)
    np.testing.assert_array_equal(result.point_ids, problem.point_ids)
    assert result.obs_inlier.all()
    assert result.final_error < 1e-6 < result.initial_error
    np.testing.assert_allclose(result.cam_from_world, poses, rtol=0, atol=TOL)
    np.testing.assert_array_equal(result.cam_from_world[:N_FIXED], problem.cam_from_world[:N_FIXED])
    np.testing.assert_allclose(result.points, pts, rtol=0, atol=TOL)


def test_exact_observations_return_to_the_truth() -> None:
    poses, pts, rng = arc_scene(0)
    problem = _problem(poses, pts, rng)
    assert np.abs(problem.cam_from_world - poses).max() > 100 * TOL  # premise: there is something to undo

    result = bundle_schur.solve(problem)

    assert_back_at_the_truth(result, problem, poses, pts)
    # the initial error is gtsam's graph error of the same problem
    assert result.initial_error == pytest.approx(bundle.solve(problem).initial_error, rel=1e-12)


def test_gross_outliers_are_exactly_the_rejected_observations() -> None:
    poses, pts, rng = arc_scene(1)
    # twelve observations, on twelve different points, in fixed and free keyframes, moved by 20-60 px
    victims = rng.choice(N_POINTS, 12, replace=False)
    kfs = rng.integers(0, N_KF, 12)
    angle = rng.uniform(0.0, 2 * np.pi, 12)
    offsets = rng.uniform(20.0, 60.0, 12)[:, None] * np.c_[np.cos(angle), np.sin(angle)]
    corrupt = {(int(k), int(i)): o for k, i, o in zip(kfs, victims, offsets, strict=True)}
    problem = _problem(poses, pts, rng, corrupt=corrupt)

    result = bundle_schur.solve(problem)

    is_corrupt = np.array([(int(k), int(i)) in corrupt for k, i in zip(problem.obs_kf, problem.obs_point,
                                                                      strict=True)])
    assert is_corrupt.sum() == len(corrupt)
    np.testing.assert_array_equal(result.obs_inlier, ~is_corrupt)
    # they are dropped between the two solves, so the second solve sees exact data: the same tolerance holds
    np.testing.assert_allclose(result.cam_from_world, poses, rtol=0, atol=TOL)
    np.testing.assert_allclose(result.points, pts, rtol=0, atol=TOL)
    assert result.final_error < 1e-6


@pytest.mark.parametrize("remove_outliers", [True, False])
def test_noisy_problem_agrees_with_gtsam(remove_outliers: bool) -> None:
    poses, pts, rng = arc_scene(2)
    victims = rng.choice(N_POINTS, 12, replace=False)
    corrupt = {(int(k), int(i)): np.array([25.0, -20.0]) for k, i in zip(rng.integers(0, N_KF, 12), victims,
                                                                           strict=True)}
    problem = _problem(poses, pts, rng, noise=0.5, corrupt=corrupt, remove_outliers=remove_outliers)

    ours, ref = bundle_schur.solve(problem), bundle.solve(problem)

    assert ours.initial_error == pytest.approx(ref.initial_error, rel=1e-12)
    assert ours.final_error == pytest.approx(ref.final_error, rel=1e-3)
    assert ours.final_error < 0.05 * ours.initial_error
    centers = invert_pose(ours.cam_from_world)[:, :3, 3]
    np.testing.assert_allclose(centers, invert_pose(ref.cam_from_world)[:, :3, 3], rtol=0, atol=1e-4)
    rel = np.einsum("kji,kjl->kil", ours.cam_from_world[:, :3, :3], ref.cam_from_world[:, :3, :3])
    assert rotation_angle(rel).max() < 1e-4
    np.testing.assert_allclose(ours.points, ref.points, rtol=0, atol=1e-3)
    np.testing.assert_array_equal(ours.obs_inlier, ref.obs_inlier)
    # orthonormal rotations, and the noise-level distance to the truth
    np.testing.assert_allclose(np.einsum("kji,kjl->kil", ours.cam_from_world[:, :3, :3],
                                         ours.cam_from_world[:, :3, :3]), np.broadcast_to(np.eye(3), (N_KF, 3, 3)),
                               rtol=0, atol=1e-12)
    assert np.abs(ours.cam_from_world - poses).max() < 0.01


def test_single_view_point_and_unobserved_keyframe_stay_finite() -> None:
    poses, pts, rng = arc_scene(3)
    base = _problem(poses, pts, rng, noise=0.5)
    # a seventh, free keyframe that sees nothing; point 400 seen by keyframe 3 only, point 401 by nobody, point
    # 402 seen by keyframe 4 only and behind keyframe 2 (an observation that cannot be projected)
    extra_pose = make_pose(so3_exp([0.1, 0.2, 0.3]), [1.0, 2.0, 3.0])
    lonely = np.array([[0.3, -0.2, 5.5], [9.0, 9.0, 9.0], [0.1, 0.1, 6.0]])
    behind = invert_pose(poses[2])[:3, 3] - 1.0 * invert_pose(poses[2])[:3, 2]  # 1 m behind keyframe 2
    lonely[2] = behind
    uv3 = project(CAMERA.K, poses[3], lonely[:1])[0] + 0.7
    uv4 = project(CAMERA.K, poses[4], lonely[2:])[0]
    problem = BundleProblem(
        base.intrinsics, np.r_[base.kf_ids, 999], np.concatenate([base.cam_from_world, extra_pose[None]]),
        np.r_[base.fixed, False], np.r_[base.point_ids, 1, 2, 3], np.concatenate([base.points, lonely]),
        np.r_[base.obs_kf, 3, 4, 2], np.r_[base.obs_point, N_POINTS, N_POINTS + 2, N_POINTS + 2],
        np.concatenate([base.obs_uv, uv3, uv4, [[320.0, 240.0]]]), np.r_[base.obs_sigma, 1.0, 1.0, 1.0])

    result = bundle_schur.solve(problem)

    assert np.isfinite(result.cam_from_world).all() and np.isfinite(result.points).all()
    assert np.isfinite(result.initial_error) and np.isfinite(result.final_error)
    np.testing.assert_array_equal(result.cam_from_world[N_KF], extra_pose)  # no observations: not moved
    np.testing.assert_array_equal(result.points[N_POINTS + 1], lonely[1])
    # the single-view point stays near where it was (its depth is free: it may not move along the ray)
    assert np.linalg.norm(result.points[N_POINTS] - lonely[0]) < 0.05
    assert not result.obs_inlier[-1]  # behind keyframe 2
    assert result.obs_inlier[:len(base.obs_kf)].mean() > 0.99
    # the rest of the problem is solved as without the extras
    alone = bundle_schur.solve(base)
    np.testing.assert_allclose(result.cam_from_world[:N_KF], alone.cam_from_world, rtol=0, atol=1e-5)


def test_same_problem_gives_bit_identical_results() -> None:
    poses, pts, rng = arc_scene(4)
    problem = _problem(poses, pts, rng, noise=0.5, corrupt={(3, 7): np.array([30.0, 0.0])})
    before = (problem.cam_from_world.copy(), problem.points.copy())
    first, second = bundle_schur.solve(problem), bundle_schur.solve(problem)
    for name in ("cam_from_world", "points", "obs_inlier"):
        np.testing.assert_array_equal(getattr(first, name), getattr(second, name))
    assert (first.initial_error, first.final_error) == (second.initial_error, second.final_error)
    # and the problem's arrays are not written to
    np.testing.assert_array_equal(problem.cam_from_world, before[0])
    np.testing.assert_array_equal(problem.points, before[1])


def test_one_fixed_keyframe_lets_the_second_keyframes_error_be_undone() -> None:
    """The final bundle adjustment of a run fixes the first keyframe only (``Slam._finish``): fixing the second
    too holds 5 degrees of freedom more than a monocular map's gauge, and an error in its pose relative to the
    first can then not be undone. Exact observations, the second keyframe 5 cm and 1 degree off, every other value
    true: with one keyframe fixed every pose returns to the truth (the scale, free, stays where it is: at the
    truth); with two, the second keeps its error and the rest bends to fit it."""
    poses, pts, rng = arc_scene(3)
    problem = _problem(poses, pts, rng, perturb=False, remove_outliers=False)
    off = make_pose(so3_exp(np.radians([0.0, 1.0, 0.0])), np.array([0.05, 0.0, 0.0])) @ poses[1]
    start = problem.cam_from_world.copy()
    start[1] = off
    one = replace(problem, cam_from_world=start, fixed=np.arange(N_KF) < 1)
    two = replace(problem, cam_from_world=start, fixed=np.arange(N_KF) < 2)

    with_one, with_two = bundle_schur.solve(one), bundle_schur.solve(two)

    np.testing.assert_allclose(with_one.cam_from_world, poses, rtol=0, atol=1e-4)
    assert with_one.final_error < 1e-3
    np.testing.assert_array_equal(with_two.cam_from_world[1], off)
    assert with_two.final_error > 1.0
    assert np.abs(with_two.cam_from_world[2:] - poses[2:]).max() > 1e-3
