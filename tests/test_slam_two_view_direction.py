"""The translation-direction check of two-view initialization, on synthetic scenes with exact answers: the rotation
fit per direction, the true direction's margin, the sideways optimum of distant points and of a homography's
decomposition under forward motion."""

from __future__ import annotations

import dataclasses

import numpy as np

from vslam.camera import Camera
from vslam.slam.config import SlamConfig
from vslam.slam.geometry import project
from vslam.slam.initializer import Initializer
from vslam.slam.two_view_direction import direction_profile, fit_poses, hemisphere
from vslam.transforms import make_pose, rotation_angle, so3_exp

CAMERA = Camera(width=640, height=480, fx=500.0, fy=500.0, cx=320.0, cy=240.0)
CONFIG = SlamConfig.for_image(CAMERA.width, CAMERA.height)


def _forward_pair(depths: tuple[float, float], forward_m: float, noise_px: float, seed: int = 0, n: int = 400,
                  rows: tuple[float, float] = (0.0, CAMERA.height - 1.0)) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """``(uv1, uv2 (n, 2), cam2_from_cam1 (4, 4))``: random points at the given depth range, in the image rows
    ``rows`` of the first frame, seen before and after the camera moved ``forward_m`` along its axis with a small
    rotation; Gaussian pixel noise ``noise_px``."""
    rng = np.random.default_rng(seed)
    rot = so3_exp(np.radians([0.3, -0.4, 0.1]))
    cam2_from_cam1 = make_pose(rot, -rot @ np.array([0.0, 0.0, forward_m]))
    z = rng.uniform(*depths, 20 * n)
    uv = rng.uniform([0.0, rows[0]], [CAMERA.width - 1.0, rows[1]], (20 * n, 2))
    pts = np.c_[(uv - [CAMERA.cx, CAMERA.cy]) / CAMERA.fx * z[:, None], z]
    uv2, z2 = project(CAMERA.K, cam2_from_cam1, pts)
    keep = CAMERA.in_image(np.nan_to_num(uv2, nan=-1.0), 5.0) & (z2 > 0)
    uv1, uv2 = uv[keep][:n], uv2[keep][:n]
    assert len(uv1) == n
    return uv1 + rng.normal(0.0, noise_px, uv1.shape), uv2 + rng.normal(0.0, noise_px, uv2.shape), cam2_from_cam1


def _sideways(pose: np.ndarray) -> np.ndarray:
    """The pose with its translation direction turned 90 degrees about the camera's y axis."""
    out = pose.copy()
    out[:3, 3] = so3_exp(np.radians([0.0, 90.0, 0.0])) @ pose[:3, 3]
    return out


def test_hemisphere_is_a_uniform_half_of_the_sphere() -> None:
    d = hemisphere(200)
    assert len(d) == 100
    np.testing.assert_allclose(np.linalg.norm(d, axis=1), 1.0, atol=1e-12)
    assert (d[:, 2] <= 0).all()
    # every direction of the half sphere is within 13 degrees of one of the lattice's (or of its opposite)
    probe = np.random.default_rng(0).normal(size=(2000, 3))
    probe /= np.linalg.norm(probe, axis=1)[:, None]
    nearest = np.degrees(np.arccos(np.clip(np.abs(probe @ d.T).max(1), -1.0, 1.0)))
    assert nearest.max() < 13.0


def test_the_descent_reaches_the_true_pose_from_a_nearby_start() -> None:
    uv1, uv2, truth = _forward_pair((3.0, 8.0), 0.3, 0.0)
    k_inv = np.linalg.inv(CAMERA.K)
    x1 = np.c_[uv1, np.ones(len(uv1))] @ k_inv.T
    x2 = np.c_[uv2, np.ones(len(uv2))] @ k_inv.T
    t = truth[:3, 3] / np.linalg.norm(truth[:3, 3])
    start_rot = truth[:3, :3] @ so3_exp(np.radians([1.0, -1.5, 0.5]))  # 1.9 degrees off
    start_t = so3_exp(np.radians([4.0, 3.0, 0.0])) @ t  # 5 degrees off
    rot, found = fit_poses(x1, x2, np.full(len(x1), CAMERA.fx**2), start_rot, start_t[None], 8)
    # exact pixels: Gauss-Newton converges quadratically once close (8 steps: to rounding)
    assert float(rotation_angle(rot[0] @ truth[:3, :3].T)) < 1e-9
    assert float(np.arccos(min(1.0, float(found[0] @ t)))) < 1e-7


def test_the_true_direction_beats_every_far_one_and_a_sideways_pose_does_not() -> None:
    uv1, uv2, truth = _forward_pair((3.0, 8.0), 0.3, 0.5)
    sigma2 = np.ones(len(uv1))
    true_profile = direction_profile(uv1, uv2, sigma2, CAMERA.K, truth, 30.0)
    wrong = direction_profile(uv1, uv2, sigma2, CAMERA.K, _sideways(truth), 30.0)
    assert true_profile.margin_per_match() > 2.0  # near points: the direction is well determined
    assert wrong.margin_per_match() < 0.0
    # the far optimum that beats the sideways pose is the true one (its descent lands within noise of it)
    t = truth[:3, 3] / np.linalg.norm(truth[:3, 3])
    assert np.degrees(np.arccos(abs(float(wrong.other_direction @ t)))) < 2.0


def test_distant_points_determine_the_direction_weakly_and_still_expose_the_sideways_optimum() -> None:
    """The highway's initialization: only distant points above the horizon matched (5-6 px of flow), so a sideways
    translation with a rotation explains the flow almost as well as the true forward one; the true direction
    still scores best."""
    uv1, uv2, truth = _forward_pair((60.0, 200.0), 2.0, 0.5, seed=1, rows=(40.0, 230.0))
    assert np.median(np.linalg.norm(uv2 - uv1, axis=1)) < 8.0
    sigma2 = np.ones(len(uv1))
    near = direction_profile(*_forward_pair((3.0, 8.0), 0.3, 0.5)[:2], sigma2, CAMERA.K, truth, 30.0)
    true_profile = direction_profile(uv1, uv2, sigma2, CAMERA.K, truth, 30.0)
    wrong = direction_profile(uv1, uv2, sigma2, CAMERA.K, _sideways(truth), 30.0)
    assert 0.0 < true_profile.margin_per_match() < near.margin_per_match() / 2
    assert wrong.margin_per_match() < 0.0


def _ground_and_wall(forward_m: float, seed: int = 4, n_ground: int = 340, n_wall: int = 60
                     ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """A walk: points on the ground 1.5 m below the camera, 2-20 m ahead (85 %), and on a wall 6 m ahead (15 %),
    the camera moving ``forward_m`` forward. Returns ``(uv1, uv2, sigma2, cam2_from_cam1)``."""
    rng = np.random.default_rng(seed)
    rot = so3_exp(np.radians([0.2, 0.5, 0.0]))
    cam2_from_cam1 = make_pose(rot, -rot @ np.array([0.0, 0.0, forward_m]))
    ground = np.c_[rng.uniform(-3.0, 3.0, 20 * n_ground), np.full(20 * n_ground, 1.5),
                   rng.uniform(2.0, 20.0, 20 * n_ground)]
    wall = np.c_[rng.uniform(-4.0, 4.0, 20 * n_wall), rng.uniform(-2.0, 1.4, 20 * n_wall), np.full(20 * n_wall, 6.0)]
    out = []
    for pts, n in ((ground, n_ground), (wall, n_wall)):
        uv1, z1 = project(CAMERA.K, np.eye(4), pts)
        uv2, z2 = project(CAMERA.K, cam2_from_cam1, pts)
        keep = CAMERA.in_image(uv1, 5.0) & CAMERA.in_image(np.nan_to_num(uv2, nan=-1.0), 5.0) & (z1 > 0) & (z2 > 0)
        out.append((uv1[keep][:n], uv2[keep][:n]))
    uv1 = np.vstack([o[0] for o in out])
    uv2 = np.vstack([o[1] for o in out])
    assert len(uv1) == n_ground + n_wall
    noise = np.random.default_rng(seed + 1).normal(0.0, 0.3, (2, *uv1.shape))
    return uv1 + noise[0], uv2 + noise[1], np.ones(len(uv1)), cam2_from_cam1


def test_a_walk_over_the_ground_keeps_the_true_decomposition_of_its_homography() -> None:
    """walk_rotation's initialization: most matches on the ground, the camera walking forward. The homography's
    sideways decomposition often triangulates more points (it has parallax everywhere, the true forward one none
    near the epipole), so choosing by triangulated points alone takes it; the wall's points, off the plane, show
    that the forward direction explains the matches better."""
    sideways_by_points = 0
    for seed in range(4, 10):
        uv1, uv2, s2, truth = _ground_and_wall(0.5, seed)
        t_true = truth[:3, 3] / np.linalg.norm(truth[:3, 3])

        def chosen(config: SlamConfig) -> np.ndarray | None:
            initializer = Initializer(CAMERA, config)
            found = initializer._reconstruct(uv1, uv2, s2, s2, initializer._options[0])  # noqa: B023
            return None if found is None else found.cam2_from_cam1

        def angle(pose: np.ndarray) -> float:
            return float(np.degrees(np.arccos(abs(float(pose[:3, 3] @ t_true)))))  # noqa: B023

        unchecked = chosen(dataclasses.replace(CONFIG, init_direction_margin=-np.inf))
        checked = chosen(CONFIG)
        assert unchecked is not None and checked is not None
        sideways_by_points += angle(unchecked) > 45.0
        assert angle(checked) < 5.0
        assert float(np.degrees(rotation_angle(checked[:3, :3] @ truth[:3, :3].T))) < 0.2
    assert sideways_by_points >= 2  # the premise: without the check, the wrong decomposition wins some of them
