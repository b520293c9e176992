"""The scale-collapse monitor on exact synthetic keyframes: a keyframe's new landmarks triangulated from a motion
estimate that shrank come out closer than the landmarks it tracks, by the shrink factor."""

from __future__ import annotations

import logging

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from vslam.camera import Camera
from vslam.slam.geometry import project, triangulate
from vslam.slam.scale_monitor import MIN_LANDMARKS, NEIGHBOUR_PX, ScaleMonitor, depth_ratio
from vslam.transforms import invert_pose, make_pose, so3_exp

CAMERA = Camera(width=640, height=480, fx=500.0, fy=500.0, cx=320.0, cy=240.0)


def _depth(uv: np.ndarray) -> np.ndarray:
    """The scene's depth at pixels ``(N, 2)``: a floor-like slope from 2 m (bottom) to 6 m (top) with a box 1.5 m
    away in the middle (what a depth-median comparison of the whole view would take for a scale change)."""
    z = 6.0 - 4.0 * uv[:, 1] / CAMERA.height
    box = (np.abs(uv[:, 0] - 320.0) < 120.0) & (np.abs(uv[:, 1] - 240.0) < 90.0)
    return np.where(box, 1.5, z)


def _new_landmarks(shrink: float, seed: int = 0) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray,
                                                          np.ndarray]:
    """A keyframe at the origin tracking 400 landmarks of the scene :func:`_depth`, and 300 new ones triangulated
    with a neighbour 0.3 m to the left whose estimated pose has its translation scaled by ``shrink`` (1: exact);
    the new ones are mostly on the box (the part of the view that just came in). Returns ``(keyframe pose,
    tracked landmarks (400, 3), their pixels, new landmarks (300, 3), their pixels)``."""
    rng = np.random.default_rng(seed)

    def points(uv: np.ndarray) -> np.ndarray:
        z = _depth(uv)
        return np.c_[(uv - [CAMERA.cx, CAMERA.cy]) / CAMERA.fx * z[:, None], z]

    kf = np.eye(4)
    uv_tracked = rng.uniform([40.0, 40.0], [600.0, 440.0], (400, 2))
    uv_new = np.r_[rng.uniform([210.0, 160.0], [430.0, 320.0], (240, 2)), rng.uniform([40.0, 40.0], [600.0, 440.0],
                                                                                      (60, 2))]
    tracked, new_true = points(uv_tracked), points(uv_new)
    neighbour_true = make_pose(so3_exp(np.radians([0.0, 2.0, 0.0])), np.array([0.3, 0.0, 0.0]))
    neighbour_est = neighbour_true.copy()
    neighbour_est[:3, 3] *= shrink
    uv_nb = project(CAMERA.K, neighbour_true, new_true)[0]
    return kf, tracked, uv_tracked, triangulate(CAMERA.K, kf, neighbour_est, uv_new, uv_nb), uv_new


def test_depth_ratio_is_one_for_an_exact_motion_and_the_shrink_factor_for_a_shrunk_one() -> None:
    kf, tracked, uv_t, new, uv_n = _new_landmarks(1.0)
    # the new landmarks as a whole are much closer than the tracked ones (the box), yet their neighbours agree
    assert np.median(new[:, 2]) < 0.5 * np.median(tracked[:, 2])
    assert depth_ratio(CAMERA.K, kf, tracked, uv_t, new, uv_n) == pytest.approx(1.0, abs=0.05)
    for shrink in (0.6, 0.3):
        kf, tracked, uv_t, shrunk, uv_n = _new_landmarks(shrink)
        assert depth_ratio(CAMERA.K, kf, tracked, uv_t, shrunk, uv_n) == pytest.approx(shrink, rel=0.05)


def test_depth_ratio_needs_enough_neighbouring_landmarks_in_front() -> None:
    kf, tracked, uv_t, new, uv_n = _new_landmarks(1.0)
    assert depth_ratio(CAMERA.K, kf, tracked[:5], uv_t[:5], new, uv_n) is None
    behind = invert_pose(make_pose(so3_exp(np.radians([0.0, 180.0, 0.0])), np.zeros(3)))
    assert depth_ratio(CAMERA.K, behind, tracked, uv_t, new, uv_n) is None


def test_a_collapse_is_reported_once_after_a_run_of_shrinking_keyframes(caplog: pytest.LogCaptureFixture) -> None:
    monitor = ScaleMonitor(collapse_ratio=0.5, window=3, drift_ratio=0.0)  # the sudden criterion alone
    normal = [1.1, 0.9, 0.35, 1.0, 0.8]  # one keyframe's new landmarks on a close object: no collapse
    collapsing = [0.45, 0.3, 0.25, 0.2, 0.2]
    with caplog.at_level(logging.WARNING, logger="vslam.slam.scale_monitor"):
        started = [monitor.observe(k, 10 * k, r) for k, r in enumerate(normal + collapsing + [None, 1.0, 1.0, 1.0])]
    assert started == [False] * 7 + [True] + [False] * 6  # the third shrinking keyframe in a row
    assert monitor.collapses == 1
    assert sum("scale collapse at frame 70" in r.message for r in caplog.records) == 1
    for r in (0.3, 0.3, 0.3):  # a second episode after recovering counts again
        monitor.observe(0, 0, r)
    assert monitor.collapses == 2


def test_a_steady_collapse_of_a_few_per_cent_per_keyframe_is_reported(caplog: pytest.LogCaptureFixture) -> None:
    """Each keyframe's new landmarks 8-12 % closer than those it tracks: no three keyframes in a row under the
    sudden-collapse ratio, but the map shrinks 3x over ten keyframes."""
    rng = np.random.default_rng(0)
    monitor = ScaleMonitor()
    normal = list(rng.uniform(0.98, 1.02, 30)) + [0.92, 0.35, 1.0]  # a run without a collapse, one close object
    steady = list(rng.uniform(0.88, 0.92, 12))
    with caplog.at_level(logging.WARNING, logger="vslam.slam.scale_monitor"):
        started = [monitor.observe(k, k, r) for k, r in enumerate(normal + steady)]
    assert not any(started[: len(normal)])
    assert monitor.collapses == 1
    first = started.index(True)
    assert len(normal) < first < len(normal) + monitor.drift_window  # before the window is all shrinking ones
    assert sum("shrinking steadily" in r.message for r in caplog.records) == 1


def test_the_real_depth_ratio_of_a_steadily_shrinking_motion_is_seen() -> None:
    """The exact scene: a motion estimate 10 % short gives a ratio the steady criterion counts as shrinking."""
    kf, tracked, uv_t, shrunk, uv_n = _new_landmarks(0.9)
    ratio = depth_ratio(CAMERA.K, kf, tracked, uv_t, shrunk, uv_n)
    assert ratio is not None and ratio < ScaleMonitor().drift_ratio


def _depth_ratio_by_all_pairs(K: np.ndarray, cam_from_world: np.ndarray, tracked_w: np.ndarray,  # noqa: N803
                              tracked_uv: np.ndarray, new_w: np.ndarray, new_uv: np.ndarray) -> float | None:
    """The definition of :func:`depth_ratio`, every pair of landmarks compared."""
    z_t = project(K, cam_from_world, tracked_w)[1]
    z_n = project(K, cam_from_world, new_w)[1]
    ratios = []
    for i in np.flatnonzero(z_n > 0):
        d2 = [((new_uv[i] - tracked_uv[j]) ** 2).sum() if z_t[j] > 0 else np.inf for j in range(len(z_t))]
        j = int(np.argmin(d2)) if d2 else -1
        if j >= 0 and d2[j] <= NEIGHBOUR_PX**2:
            ratios.append(z_n[i] / z_t[j])
    return float(np.median(ratios)) if len(ratios) >= MIN_LANDMARKS else None


@settings(max_examples=60, deadline=None)
@given(seed=st.integers(0, 10_000), n_tracked=st.integers(0, 120), n_new=st.integers(0, 120),
       grid=st.sampled_from([1.0, 7.0, 25.0]))
def test_depth_ratio_equals_its_all_pairs_definition(seed: int, n_tracked: int, n_new: int, grid: float) -> None:
    """The grid search of the nearest tracked landmark gives what comparing every pair gives, ties (pixels on a
    coarse lattice), landmarks behind the camera and new ones with no neighbour in reach included."""
    rng = np.random.default_rng(seed)
    kf = np.eye(4)
    tracked = rng.uniform([-2, -2, -1], [2, 2, 6], (n_tracked, 3))
    new = rng.uniform([-2, -2, -1], [2, 2, 6], (n_new, 3))
    uv_t = np.round(rng.uniform(0, 200, (n_tracked, 2)) / grid) * grid
    uv_n = np.round(rng.uniform(0, 200, (n_new, 2)) / grid) * grid
    expected = _depth_ratio_by_all_pairs(CAMERA.K, kf, tracked, uv_t, new, uv_n)
    got = depth_ratio(CAMERA.K, kf, tracked, uv_t, new, uv_n)
    assert got == expected
