"""Umeyama alignment: exact recovery of random Sim3 / SE3 transforms from noiseless points (hypothesis)."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from vslam.errors import InputError
from vslam.trajectory.align import align, umeyama
from vslam.trajectory.io import Trajectory
from vslam.transforms import make_pose, rotation_angle, so3_exp

finite = st.floats(-1.0, 1.0, allow_nan=False)
axis_angle = st.tuples(finite, finite, finite).map(lambda v: np.array(v) * np.pi)
translation = st.tuples(finite, finite, finite).map(lambda v: np.array(v) * 100.0)
scale = st.floats(0.01, 100.0)
seed = st.integers(0, 2**31 - 1)
n_points = st.integers(3, 60)


def _points(n: int, rng_seed: int) -> np.ndarray:
    rng = np.random.default_rng(rng_seed)
    return rng.normal(size=(n, 3)) * rng.uniform(0.1, 10.0, size=3)


def _trajectory(points: np.ndarray) -> Trajectory:
    n = points.shape[0]
    return Trajectory(np.arange(n, dtype=float), make_pose(np.tile(np.eye(3), (n, 1, 1)), points))


@settings(max_examples=150, deadline=None)
@given(axis_angle, translation, scale, seed, n_points)
def test_umeyama_recovers_sim3(w: np.ndarray, t: np.ndarray, s: float, rng_seed: int, n: int) -> None:
    r = so3_exp(w)
    x = _points(n, rng_seed)
    y = s * x @ r.T + t
    r_est, t_est, s_est = umeyama(x, y, with_scale=True)
    assert rotation_angle(r_est.T @ r) < 1e-9
    assert s_est == pytest.approx(s, rel=1e-9)
    np.testing.assert_allclose(t_est, t, atol=1e-9 * (1 + np.abs(t).max() + s * np.abs(x).max()))
    assert np.linalg.det(r_est) == pytest.approx(1.0)


@settings(max_examples=150, deadline=None)
@given(axis_angle, translation, seed, n_points)
def test_umeyama_recovers_se3(w: np.ndarray, t: np.ndarray, rng_seed: int, n: int) -> None:
    r = so3_exp(w)
    x = _points(n, rng_seed)
    y = x @ r.T + t
    r_est, t_est, s_est = umeyama(x, y, with_scale=False)
    assert s_est == 1.0
    assert rotation_angle(r_est.T @ r) < 1e-9
    np.testing.assert_allclose(t_est, t, atol=1e-9 * (1 + np.abs(t).max() + np.abs(x).max()))


@settings(max_examples=50, deadline=None)
@given(axis_angle, translation, scale, seed)
def test_align_first_n_and_apply(w: np.ndarray, t: np.ndarray, s: float, rng_seed: int) -> None:
    """Alignment from the first poses only; applying it maps the estimate onto the ground truth."""
    r = so3_exp(w)
    x = _points(30, rng_seed)
    est = _trajectory(x)
    y = s * x @ r.T + t
    y[10:] += 5.0  # the later poses disagree: only the first 10 define the alignment
    ref = _trajectory(y)
    a = align(ref, est, "sim3", first_n=10)
    assert a.pairs == 10
    aligned = a.apply(est)
    np.testing.assert_allclose(aligned.positions[:10], y[:10], atol=1e-8 * (1 + np.abs(y).max()))
    np.testing.assert_allclose(aligned.rotations[0], r, atol=1e-9)


def test_reflection_is_not_returned() -> None:
    """A mirrored point set: the best proper rotation, never a reflection (Umeyama's S matrix)."""
    x = _points(20, 3)
    y = x * np.array([1.0, 1.0, -1.0])
    r_est, _, _ = umeyama(x, y, with_scale=False)
    assert np.linalg.det(r_est) == pytest.approx(1.0)


def test_none_and_degenerate() -> None:
    x = _points(5, 0)
    traj = _trajectory(x)
    assert align(traj, traj, "none").scale == 1.0
    with pytest.raises(InputError, match="at least 2"):
        align(traj.subset([0]), traj.subset([0]), "se3")
    same = _trajectory(np.zeros((4, 3)))
    with pytest.raises(InputError, match="all the same"):
        align(traj.subset([0, 1, 2, 3]), same, "sim3")
