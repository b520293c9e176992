"""The early-map comparison (:mod:`vslam.trajectory.early_map`) on trajectories with exact answers."""

from __future__ import annotations

import numpy as np
import pytest

from vslam.trajectory.early_map import early_map, split_point
from vslam.trajectory.evaluate import EvalOptions, evaluate
from vslam.trajectory.io import Trajectory
from vslam.transforms import so3_exp


def _ground_truth(n: int) -> Trajectory:
    """A camera on a rising spiral, one pose per 0.1 s."""
    t = np.arange(n) * 0.1
    poses = np.tile(np.eye(4), (n, 1, 1))
    poses[:, :3, 3] = np.stack([np.cos(0.05 * np.arange(n)), np.sin(0.05 * np.arange(n)), 0.01 * np.arange(n)], 1)
    for i in range(n):
        poses[i, :3, :3] = so3_exp(np.array([0.0, 0.0, 0.05 * i]))
    return Trajectory(t, poses)


def _similar(traj: Trajectory, idx: np.ndarray, scale: float, seed: int) -> np.ndarray:
    """The poses ``idx`` of ``traj`` moved by a random similarity of ``scale`` (world_from_cam)."""
    rng = np.random.default_rng(seed)
    r = so3_exp(rng.normal(size=3))
    t = rng.normal(size=3)
    out = traj.poses[idx].copy()
    out[:, :3, 3] = scale * traj.positions[idx] @ r.T + t
    out[:, :3, :3] = r @ out[:, :3, :3]
    return out


@pytest.mark.parametrize("n", [600, 300])
def test_an_early_map_at_another_scale_is_measured_exactly(n: int) -> None:
    """The first poses at a third of the ground truth's scale, the rest at half, each part in its own frame: the
    early part's own alignment scale is 3, the rest's 2, and both fit exactly."""
    gt = _ground_truth(n)
    k = split_point(n)
    assert k == min(200, n // 2)
    poses = np.concatenate([_similar(gt, np.arange(k), 1 / 3, 1), _similar(gt, np.arange(k, n), 1 / 2, 2)])
    e = early_map(gt, Trajectory(gt.timestamps, poses), "sim3")
    assert e is not None and (e.early_poses, e.rest_poses) == (k, n - k)
    assert (e.early_scale, e.rest_scale, e.scale_ratio) == pytest.approx((3.0, 2.0, 1.5), rel=1e-9)
    assert e.early_rmse_m < 1e-9 and e.rest_rmse_m < 1e-9


def test_the_error_ratio_is_that_of_the_noise() -> None:
    """One scale throughout, isotropic noise of 3 cm on the first 200 positions and 1 cm after: the ratio of
    the parts' own ATEs is 3 (to the sampling error of 200 and 400 draws), the scale ratio 1."""
    gt = _ground_truth(600)
    rng = np.random.default_rng(0)
    poses = _similar(gt, np.arange(600), 0.5, 3)
    sigma = np.where(np.arange(600) < 200, 0.03, 0.01)[:, None] * 0.5  # in the estimate's units
    poses[:, :3, 3] += rng.normal(size=(600, 3)) * sigma
    e = early_map(gt, Trajectory(gt.timestamps, poses), "sim3")
    assert e is not None
    assert e.scale_ratio == pytest.approx(1.0, abs=0.01)
    assert e.error_ratio == pytest.approx(3.0, rel=0.1)
    assert e.early_rmse_m == pytest.approx(0.03 * np.sqrt(3), rel=0.1)


def test_too_short_to_compare() -> None:
    gt = _ground_truth(19)
    assert early_map(gt, gt, "sim3") is None  # 9 poses against 10: a part would be under 10 poses
    assert early_map(_ground_truth(20), _ground_truth(20), "sim3") is not None


def test_the_evaluation_reports_it() -> None:
    gt = _ground_truth(300)
    poses = np.concatenate([_similar(gt, np.arange(150), 0.9, 4), _similar(gt, np.arange(150, 300), 1.0, 5)])
    ev = evaluate(gt, Trajectory(gt.timestamps, poses), EvalOptions(align="sim3"))
    assert ev.early is not None
    js = ev.to_json()
    assert js["early_scale_ratio"] == pytest.approx(1 / 0.9, rel=1e-9)
    assert js["early_map"]["early_poses"] == 150
    assert any(line.startswith("early map") for line in ev.summary_lines())


def test_segment_tool_finds_where_the_scale_was_other() -> None:
    """``tools/segment_errors.py``: a straight path whose first 10 estimated steps are half as long as the ground
    truth's (a map at half the scale there): the first segment's relative scale is 2, the others' 1, and only the
    first segment has an error."""
    import sys
    from pathlib import Path

    sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tools"))
    from segment_errors import segments

    gt = np.stack([np.arange(40.0), np.zeros(40), np.zeros(40)], 1)
    est = gt.copy()
    est[:11, 0] = 10.0 - 0.5 * (10.0 - np.arange(11.0))  # steps 0-9 halved, meeting the ground truth at pose 10
    rows = segments(gt, est, np.arange(40), 10, 10)
    assert [first for first, _, _ in rows] == [0, 10, 20, 30]
    assert [scale for _, _, scale in rows] == pytest.approx([2.0, 1.0, 1.0, 1.0])
    assert rows[0][1] > 0 and [err for _, err, _ in rows[1:]] == pytest.approx([0.0, 0.0, 0.0])


def test_a_part_that_never_moved_cannot_be_compared() -> None:
    gt = _ground_truth(40)
    poses = gt.poses.copy()
    poses[:20, :3, 3] = 0.0  # the early estimate stood still: no alignment of its own
    assert early_map(gt, Trajectory(gt.timestamps, poses), "sim3") is None
