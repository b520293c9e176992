"""Local bundle adjustment on an exact synthetic map: convergence back to the truth, and outlier observations.

Six keyframes on an arc look at 400 points; the map is built with the :class:`Map` API, the problem with
:func:`vslam.slam.local_mapper.build_problem`, solved by :func:`vslam.slam.bundle.solve` and written back with
:meth:`Map.apply_bundle`. The first two keyframes are fixed, which holds the gauge of a monocular map
(position, orientation and scale), so the unique optimum of exact observations is the truth itself.
"""

from __future__ import annotations

import numpy as np
from ba_scene import CAMERA, N_FIXED, N_KF, N_POINTS, arc_scene

from vslam.slam import bundle
from vslam.slam.config import SlamConfig
from vslam.slam.features import Features
from vslam.slam.geometry import project
from vslam.slam.local_mapper import build_problem
from vslam.slam.map import Map
from vslam.transforms import make_pose, so3_exp

CONFIG = SlamConfig.for_image(CAMERA.width, CAMERA.height)
TOL = 1e-6
"""Pose (metres, rotation entries) and point (metres) tolerance. On exact data the solve ends at rounding level
(~1e-15). The bound that the solver itself guarantees is looser: gtsam's Levenberg-Marquardt stops once an
iteration lowers the error (half the sum of squared whitened residuals) by less than its absolute tolerance 1e-6
(relative 1e-5), so it may stop with an error of order 1e-6 over 2400 observations, an rms residual of about
3e-5 px, i.e. ~6e-8 rad and ~4e-7 m at 6 m. 1e-6 covers that and still catches real defects: with one
fixed keyframe (scale gauge free) the solve ends 2.5e-4 off, and an unoptimized pose or point is 1e-2 off."""



def _build_map(poses: np.ndarray, pts: np.ndarray, rng: np.random.Generator,
               corrupt: dict[tuple[int, int], np.ndarray] | None = None) -> tuple[Map, np.ndarray]:
    """The map of the scene with exact observations at pyramid levels 0-2 (keypoints shuffled per keyframe);
    ``corrupt`` maps ``(keyframe, point index)`` to a pixel offset added to that observation. Returns
    ``(map, landmark ids (P,))``; keyframe ``k`` gets id ``k``."""
    the_map = Map(CONFIG.scale_factor, CONFIG.n_levels)
    descriptors = rng.integers(0, 256, (len(pts), 32), dtype=np.uint8)
    ids = the_map.add_landmarks(pts, descriptors, 0)
    for k, pose in enumerate(poses):
        uv, _ = project(CAMERA.K, pose, pts)
        for (kk, i), offset in (corrupt or {}).items():
            if kk == k:
                uv[i] += offset
        order = rng.permutation(len(pts))
        features = Features(uv[order], uv[order].copy(), rng.integers(0, 3, len(pts)),
                            np.zeros(len(pts), dtype=np.float32), descriptors[order])
        kf = the_map.insert_keyframe(k, float(k), features, pose, ids[order])
        assert kf.id == k
    return the_map, ids


def _perturb(the_map: Map, ids: np.ndarray, rng: np.random.Generator) -> None:
    """Move the free keyframes by ~3 cm and ~1 degree per axis, the points by ~3 cm per axis."""
    for k in range(N_FIXED, N_KF):
        kf = the_map.keyframes[k]
        delta = make_pose(so3_exp(rng.normal(0.0, np.radians(1.0), 3)), rng.normal(0.0, 0.03, 3))
        kf.cam_from_world = delta @ kf.cam_from_world
    the_map.positions[ids] += rng.normal(0.0, 0.03, (len(ids), 3))


def _solve(the_map: Map, ids: np.ndarray) -> tuple[bundle.BundleProblem, bundle.BundleResult]:
    free, fixed = list(range(N_FIXED, N_KF)), list(range(N_FIXED))
    problem = build_problem(the_map, CAMERA, CONFIG, free, fixed, ids, CONFIG.ba_iterations)
    result = bundle.solve(problem)
    the_map.apply_bundle(problem, result)
    return problem, result


def test_local_bundle_adjustment_returns_to_the_truth() -> None:
    poses, pts, rng = arc_scene(0)
    the_map, ids = _build_map(poses, pts, rng)
    _perturb(the_map, ids, rng)
    start = np.stack([the_map.keyframes[k].cam_from_world for k in range(N_KF)])
    assert np.abs(start[N_FIXED:] - poses[N_FIXED:]).max() > 100 * TOL  # premise: there is something to undo

    problem, result = _solve(the_map, ids)

    # the problem holds every observation exactly, with the level's standard deviation
    assert len(problem.obs_kf) == N_KF * N_POINTS
    np.testing.assert_array_equal(problem.fixed, np.arange(N_KF) >= N_KF - N_FIXED)  # free ones come first
    kf_of = problem.kf_ids[problem.obs_kf]
    np.testing.assert_array_equal(problem.point_ids, ids)
    uv_true = np.concatenate([project(CAMERA.K, poses[k], pts[i][None])[0]
                              for k, i in zip(kf_of, problem.obs_point, strict=True)])
    np.testing.assert_allclose(problem.obs_uv, uv_true, rtol=0, atol=1e-9)
    octave = [the_map.keyframes[int(k)].features.octaves[the_map.observations[int(ids[i])][int(k)]]
              for k, i in zip(kf_of, problem.obs_point, strict=True)]
    np.testing.assert_allclose(problem.obs_sigma, CONFIG.scale_factor ** np.array(octave, dtype=float), rtol=1e-15)

    assert result.obs_inlier.all()
    assert result.final_error < 1e-6 < result.initial_error
    for k in range(N_KF):
        np.testing.assert_allclose(the_map.keyframes[k].cam_from_world, poses[k], rtol=0, atol=TOL)
    for k in range(N_FIXED):  # fixed keyframes are not written back at all
        np.testing.assert_array_equal(the_map.keyframes[k].cam_from_world, poses[k])
    np.testing.assert_allclose(the_map.positions[ids], pts, rtol=0, atol=TOL)
    assert all(len(the_map.observations[int(p)]) == N_KF for p in ids)


def test_local_bundle_adjustment_rejects_gross_outlier_observations() -> None:
    poses, pts, rng = arc_scene(1)
    # twelve observations, on twelve different points, in fixed and free keyframes, moved by 20-60 px
    victims = rng.choice(N_POINTS, 12, replace=False)
    kfs = rng.integers(0, N_KF, 12)
    angle = rng.uniform(0.0, 2 * np.pi, 12)
    offsets = rng.uniform(20.0, 60.0, 12)[:, None] * np.c_[np.cos(angle), np.sin(angle)]
    corrupt = {(int(k), int(i)): o for k, i, o in zip(kfs, victims, offsets, strict=True)}
    the_map, ids = _build_map(poses, pts, rng, corrupt)
    _perturb(the_map, ids, rng)
    before = {(k, int(i)): the_map.observations[int(ids[i])][k] for k, i in corrupt}

    problem, result = _solve(the_map, ids)

    kf_of = problem.kf_ids[problem.obs_kf]
    is_corrupt = np.array([(int(k), int(i)) in corrupt for k, i in zip(kf_of, problem.obs_point, strict=True)])
    assert is_corrupt.sum() == len(corrupt)
    np.testing.assert_array_equal(result.obs_inlier, ~is_corrupt)  # exactly the corrupted ones are flagged
    # they are dropped between the two solves, so the second solve sees exact data: the same tolerance holds
    for k in range(N_KF):
        np.testing.assert_allclose(the_map.keyframes[k].cam_from_world, poses[k], rtol=0, atol=TOL)
    np.testing.assert_allclose(the_map.positions[ids], pts, rtol=0, atol=TOL)
    # apply_bundle removed the flagged observations from the map; the landmarks keep their other five
    for (k, i), kp in before.items():
        pid = int(ids[i])
        assert the_map.alive[pid]
        assert k not in the_map.observations[pid] and len(the_map.observations[pid]) == N_KF - 1
        assert the_map.keyframes[k].point_ids[kp] == -1
    # and the covisibility weights count only the remaining shared landmarks
    for a in range(N_KF):
        for b in range(N_KF):
            if a != b:
                lost = sum(1 for k, _ in corrupt if k in (a, b))
                assert the_map.keyframes[a].covisibility[b] == N_POINTS - lost
