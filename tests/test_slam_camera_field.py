"""The camera's correction field (:attr:`vslam.camera.Camera.correction`) and its self-calibration
(:mod:`vslam.slam.camera_field`) on an exact synthetic scene: a lens with a smooth non-radial deformation of up to
1.5 px, imaged by a camera turning around inside a shell of points and read through a camera file without the
deformation, gets it back (the pixels of the same rays then differ by under 0.3 of it: 0.24 px against 1.54); the
true camera of a lens without one is kept, over four seeds; the solver's Jacobians match finite differences."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from vslam.camera import Camera, correction_basis, correction_terms
from vslam.errors import InputError
from vslam.slam import bundle
from vslam.slam.bundle import BundleProblem
from vslam.slam.camera_field import FOLDS, MIN_Z, refine_field
from vslam.slam.geometry import project
from vslam.transforms import look_at, make_pose, so3_exp

LENS = Camera(width=640, height=480, fx=500.0, fy=505.0, cx=320.0, cy=240.0, distortion=(0.06, -0.02, 0.0, 0.0))
FIELD = np.zeros((2, 12))
FIELD[0, :3] = (0.006, -0.004, 0.0)  # x: x^2, xy, y^2
FIELD[1, 3:7] = (0.0, 0.008, 0.0, 0.003)  # y: x^3, x^2 y, x y^2, y^3
WARPED = dataclasses.replace(LENS, correction=tuple(FIELD.ravel()))


def _sweep_scene(seed: int) -> tuple[np.ndarray, np.ndarray, np.random.Generator]:
    """``(cam_from_world (36, 4, 4), points (1500, 3), rng)``: a camera turning once around inside a shell of
    points 5-12 m away, 10 degrees a keyframe, rolling by up to 20 degrees and moving on a 1 m circle, so that each
    point crosses the image at several places (a field is observable only from points seen at different places in
    the image: over :func:`ba_scene.arc_scene`'s orbit a bundle adjustment absorbs a deformation)."""
    rng = np.random.default_rng(seed)
    d = rng.normal(size=(1500, 3))
    d[:, 1] *= 0.4  # flatter than a sphere: most of the points near the horizon the camera looks along
    pts = d / np.linalg.norm(d, axis=1, keepdims=True) * rng.uniform(5.0, 12.0, (1500, 1))
    poses = []
    for yaw in np.radians(np.arange(0.0, 360.0, 10.0)):
        center = np.array([np.cos(yaw), 0.0, np.sin(yaw)]) + rng.normal(0.0, 0.02, 3)
        pose = look_at(center, center + np.array([np.sin(yaw), 0.1 * np.sin(3 * yaw), np.cos(yaw)]))
        roll = np.eye(4)
        roll[:3, :3] = so3_exp(np.array([0.0, 0.0, np.radians(20.0) * np.sin(2 * yaw)]))
        poses.append(roll @ pose)
    return np.stack(poses), pts, rng


def _problem(lens: Camera, nominal: Camera, seed: int, noise_px: float = 0.3) -> BundleProblem:
    """The points of the sweep scene in the keyframes that see them, imaged by ``lens`` with pixel noise, as ideal
    pixels of the ``nominal`` camera; the first keyframe fixed."""
    poses, pts, rng = _sweep_scene(seed)
    kf, pt = (a.ravel() for a in np.meshgrid(np.arange(len(poses)), np.arange(len(pts)), indexing="ij"))
    cam_pts = np.einsum("kij,kj->ki", poses[kf][:, :3, :3], pts[pt]) + poses[kf][:, :3, 3]
    seen = cam_pts[:, 2] > 1.0
    kf, pt, cam_pts = kf[seen], pt[seen], cam_pts[seen]
    px = lens.project(cam_pts)
    # in the image, and so as a pinhole would see them (the radial polynomial folds far rays back into the image)
    inside = lens.in_image(px, 5.0) & lens.without_correction().in_image(project(lens.K, np.eye(4), cam_pts)[0], 0.0)
    kf, pt, px = kf[inside], pt[inside], px[inside] + rng.normal(0.0, noise_px, (int(inside.sum()), 2))
    fixed = np.arange(len(poses)) < 1
    return BundleProblem((nominal.fx, nominal.fy, nominal.cx, nominal.cy), np.arange(len(poses)), poses.copy(),
                         fixed, np.arange(len(pts)), pts.copy(), kf, pt, nominal.undistort_pixels(px),
                         np.full(len(kf), noise_px), 20)


def test_the_basis_lists_monomials_by_degree_and_differentiates_them() -> None:
    assert correction_terms(7) == [(2, 0), (1, 1), (0, 2), (3, 0), (2, 1), (1, 2), (0, 3)]
    xy = np.random.default_rng(0).uniform(-0.6, 0.6, (20, 2))
    value, d_dx, d_dy = correction_basis(xy, 12)
    h = 1e-6
    assert np.allclose((correction_basis(xy + [h, 0], 12)[0] - value) / h, d_dx, atol=1e-5)
    assert np.allclose((correction_basis(xy + [0, h], 12)[0] - value) / h, d_dy, atol=1e-5)
    assert np.allclose(value[:, 4], xy[:, 0] ** 2 * xy[:, 1])


def test_a_corrected_camera_undistorts_its_own_projections(tmp_path) -> None:
    rays = np.c_[np.random.default_rng(1).uniform(-0.6, 0.45, (200, 2)), np.ones(200)]
    px = WARPED.project(rays)
    shift = np.linalg.norm(px - LENS.project(rays), axis=1)
    assert 1.0 < shift.max() < 10.0  # a deformation of a few pixels
    assert np.abs(WARPED.undistort_points(px) - rays[:, :2]).max() < 1e-10
    assert np.abs(WARPED.distort_pixels(WARPED.undistort_pixels(px)) - px).max() < 1e-8
    WARPED.save(tmp_path / "cam.yaml")
    assert Camera.load(tmp_path / "cam.yaml") == WARPED
    with pytest.raises(InputError, match="correction needs a pinhole camera"):
        Camera.from_dict({**WARPED.to_dict(), "correction": [0.1, 0.2, 0.3]}, source=tmp_path / "bad.yaml")


def test_a_lens_deformation_missing_from_the_camera_file_is_found() -> None:
    problem = _problem(WARPED, LENS, seed=0)
    refinement = refine_field(problem, bundle.solve_any(problem), LENS)
    assert refinement.accepted, refinement.reason
    assert len(refinement.held_out_gains) == FOLDS and min(refinement.held_out_gains) > 0 and refinement.z > MIN_Z
    cam = refinement.camera
    assert len(cam.correction) == 24 and (cam.cx, cam.cy) == (LENS.cx, LENS.cy)
    rays = np.c_[np.random.default_rng(2).uniform(-0.55, 0.55, (100, 2)), np.ones(100)]
    before = np.linalg.norm(LENS.project(rays) - WARPED.project(rays), axis=1)
    after = np.linalg.norm(cam.project(rays) - WARPED.project(rays), axis=1)
    assert before.max() > 1.0 and after.max() < 0.3 * before.max()


@pytest.mark.parametrize("seed", [0, 1, 2, 3])
def test_the_true_camera_gets_no_field(seed: int) -> None:
    problem = _problem(LENS, LENS, seed=seed)
    refinement = refine_field(problem, bundle.solve_any(problem), LENS, seed=seed)
    assert not refinement.accepted and refinement.z <= MIN_Z, refinement.held_out_gains
    assert refinement.camera is LENS and "held-out" in refinement.reason


def test_unsupported_cameras_are_left_alone() -> None:
    problem = _problem(LENS, LENS, seed=0)
    result = bundle.solve_any(problem)
    for cam in (dataclasses.replace(LENS, distortion=(0.06, -0.02, 0.001, 0.0)), WARPED,
                dataclasses.replace(LENS, model="fisheye", distortion=(0.01, 0.0, 0.0, 0.0))):
        refinement = refine_field(problem, result, cam)
        assert not refinement.accepted and refinement.camera is cam and refinement.observations == 0


def test_the_solver_jacobians_match_finite_differences() -> None:
    from vslam.slam.camera_field import _Intrinsics, _Observations, _residuals

    rng = np.random.default_rng(3)
    poses = _sweep_scene(0)[0]
    obs = _Observations(np.array([3, 7, 11]), np.array([0, 1, 2]), rng.uniform(0, 400, (3, 2)), np.ones(3))
    pts = np.stack([poses[k, :3, :3].T  # a point 6 m in front of each of keyframes 3, 7, 11
                     @ (np.array([0.2, -0.1, 6.0]) - poses[k, :3, 3]) for k in (3, 7, 11)])
    for free in ("radial", "field"):
        cam = _Intrinsics(500.0, np.array([0.05, -0.02]), rng.normal(0.0, 0.01, (2, 12)), 320.0, 240.0, free)
        res, (j_pose, j_point, j_cam) = _residuals(cam, poses, pts, obs, True)
        h = 1e-6
        for i in range(cam.size):
            step = np.zeros(cam.size)
            step[i] = h
            numeric = (_residuals(cam.moved(step), poses, pts, obs, False)[0] - res) / h
            assert np.allclose(numeric, j_cam[:, :, i], atol=1e-4 * max(1.0, np.abs(j_cam[:, :, i]).max()))
        for i in range(3):
            moved = pts.copy()
            moved[:, i] += h
            assert np.allclose((_residuals(cam, poses, moved, obs, False)[0] - res) / h, j_point[:, :, i], atol=1e-3)
        for i in range(6):
            d = np.zeros(6)
            d[i] = h
            t = make_pose(so3_exp(d[:3]), d[3:])
            numeric = (_residuals(cam, np.einsum("ij,kjl->kil", t, poses), pts, obs, False)[0] - res) / h
            assert np.allclose(numeric, j_pose[:, :, i], atol=1e-2)
