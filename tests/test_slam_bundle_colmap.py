"""The Ceres bundle adjustment (:mod:`vslam.slam.bundle_colmap`, pycolmap) on exact synthetic problems.

The scene of ``tests/ba_scene.py`` (six keyframes on a 50 degree arc around 400 points, all seen by all) with the
problems of ``test_slam_bundle_schur`` (observations at pyramid levels 0-2, standard deviation 1.2^level; the first
two keyframes fixed, which holds the gauge, so the unique optimum of exact observations is the truth itself). On
noisy observations the reference is the Schur solver (:func:`vslam.slam.bundle_schur.solve`), which minimizes the
same cost.
"""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
from ba_scene import N_FIXED, N_KF, N_POINTS, arc_scene
from test_slam_bundle_schur import TOL, _problem, assert_back_at_the_truth

from vslam.slam import bundle, bundle_colmap, bundle_schur
from vslam.transforms import invert_pose, rotation_angle

pytest.importorskip("pycolmap")


def test_exact_observations_return_to_the_truth() -> None:
    poses, pts, rng = arc_scene(0)
    problem = _problem(poses, pts, rng)
    assert np.abs(problem.cam_from_world - poses).max() > 100 * TOL  # premise: there is something to undo

    result = bundle_colmap.solve(problem)

    assert_back_at_the_truth(result, problem, poses, pts)
    # the errors are the graph error of the other solvers
    assert result.initial_error == pytest.approx(bundle_schur.solve(problem).initial_error, rel=1e-12)


def test_per_observation_sigma_is_the_whitening() -> None:
    """The levels' cameras (intrinsics / sigma) make Ceres' cost the whitened one: the same observations with
    another sigma pattern move the optimum, and the cost of the result is what the Schur solver reaches."""
    poses, pts, rng = arc_scene(3)
    # no outlier pass: the 5 % of observations failing the chi-square test at the end of a first pass depend on
    # the solver's path; here both minimize over the same observations
    problem = _problem(poses, pts, rng, noise=1.0, remove_outliers=False)
    flat = dataclasses.replace(problem, obs_sigma=np.ones_like(problem.obs_sigma))

    ours, ref = bundle_colmap.solve(problem), bundle_schur.solve(problem)
    ours_flat = bundle_colmap.solve(flat)

    assert ours.final_error == pytest.approx(ref.final_error, rel=1e-5)
    np.testing.assert_allclose(ours.points, ref.points, rtol=0, atol=1e-3)
    # the unweighted solve minimized another cost: under the right one it is clearly worse, and its points moved
    flat_cost = bundle_colmap.robust_cost(problem, ours_flat.cam_from_world, ours_flat.points)
    assert flat_cost > ours.final_error * (1 + 1e-3)
    assert np.abs(ours_flat.points - ref.points).max() > 10 * np.abs(ours.points - ref.points).max()


@pytest.mark.parametrize("remove_outliers", [True, False])
def test_noisy_problem_with_outliers_agrees_with_schur(remove_outliers: bool) -> None:
    poses, pts, rng = arc_scene(2)
    victims = rng.choice(N_POINTS, 12, replace=False)
    corrupt = {(int(k), int(i)): np.array([25.0, -20.0]) for k, i in zip(rng.integers(0, N_KF, 12), victims,
                                                                           strict=True)}
    problem = _problem(poses, pts, rng, noise=0.5, corrupt=corrupt, remove_outliers=remove_outliers,
                       solver="ceres")

    ours, ref = bundle.solve_any(problem), bundle_schur.solve(problem)

    assert ours.initial_error == pytest.approx(ref.initial_error, rel=1e-12)
    assert ours.final_error == pytest.approx(ref.final_error, rel=1e-5)
    assert ours.final_error < 0.05 * ours.initial_error
    centers = invert_pose(ours.cam_from_world)[:, :3, 3]
    np.testing.assert_allclose(centers, invert_pose(ref.cam_from_world)[:, :3, 3], rtol=0, atol=1e-4)
    rel = np.einsum("kji,kjl->kil", ours.cam_from_world[:, :3, :3], ref.cam_from_world[:, :3, :3])
    assert rotation_angle(rel).max() < 1e-5
    # kept outliers sit in Huber's linear tail, where the reweighted Gauss-Newton of the Schur solver converges
    # slowly: its stopping rule ends it 4e-3 above Ceres' cost (which takes the loss' curvature into account), one
    # point with a 32 px outlier 2-3 mm from Ceres' along its ray (0.04 % of its 7 m depth; Ceres' moves on
    # with more iterations, away from the Schur solver's), and another observation of that point in or out of the
    # chi-square test accordingly
    clean = np.ones(N_POINTS, dtype=bool)
    if not remove_outliers:
        assert ours.final_error < ref.final_error
        clean[[i for _, i in corrupt]] = False
        np.testing.assert_allclose(ours.points[~clean], ref.points[~clean], rtol=0, atol=5e-3)
    np.testing.assert_allclose(ours.points[clean], ref.points[clean], rtol=0, atol=1e-3)
    same = clean[problem.obs_point]
    np.testing.assert_array_equal(ours.obs_inlier[same], ref.obs_inlier[same])
    np.testing.assert_array_equal(ours.cam_from_world[:N_FIXED], problem.cam_from_world[:N_FIXED])
    # orthonormal rotations, and the noise-level distance to the truth
    np.testing.assert_allclose(np.einsum("kji,kjl->kil", ours.cam_from_world[:, :3, :3],
                                         ours.cam_from_world[:, :3, :3]), np.broadcast_to(np.eye(3), (N_KF, 3, 3)),
                               rtol=0, atol=1e-12)
    assert np.abs(ours.cam_from_world - poses).max() < 0.01
