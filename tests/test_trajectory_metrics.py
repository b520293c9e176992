"""ATE / RPE against the evo oracle on real trajectory pairs; association, interpolation, KITTI metric.

evo (GPL-3) is used here only as a test-time oracle through its public Python API; the package never
imports it.
"""

from __future__ import annotations

import copy
from pathlib import Path

import numpy as np
import pytest

from vslam.errors import InputError
from vslam.trajectory.associate import associate
from vslam.trajectory.evaluate import EvalOptions, evaluate
from vslam.trajectory.io import Trajectory, read_trajectory
from vslam.trajectory.metrics import kitti_metric, rpe, rpe_pairs, tracked_fraction
from vslam.transforms import make_pose, so3_exp

DATA = Path(__file__).resolve().parents[1].parent / "shared" / "data"
SAMPLES = DATA / "trajectories" / "tum_kitti_euroc_samples"
pytestmark = pytest.mark.skipif(not SAMPLES.is_dir(), reason="../shared/data not present")
REL = 1e-6

#: (ground truth, estimate, alignment) as in the acceptance list
PAIRS = [
    ("freiburg1_xyz-groundtruth.txt", "freiburg1_xyz-ORB_kf_mono.txt", "sim3"),
    ("freiburg1_xyz-groundtruth.txt", "freiburg1_xyz-rgbdslam.txt", "se3"),
    ("fr2_desk_groundtruth.txt", "fr2_desk_ORB.txt", "se3"),
    ("KITTI_00_gt.txt", "KITTI_00_ORB.txt", "se3"),
    ("V102_groundtruth.csv", "V102.txt", "se3"),
    ("V102_groundtruth.csv", "V102.txt", "sim3"),
]
STATS = ("rmse", "mean", "median", "std", "min", "max")


def evo_pair(gt: str, est: str, align: str, max_diff: float = 0.02, n_to_align: int = -1):
    """evo's associated and aligned (reference, estimate)."""
    from evo.core import sync
    from evo.tools import file_interface

    if gt.startswith("KITTI"):
        ref = file_interface.read_kitti_poses_file(SAMPLES / gt)
        traj = file_interface.read_kitti_poses_file(SAMPLES / est)
    else:
        reader = file_interface.read_euroc_csv_trajectory if gt.endswith(".csv") else None
        ref = reader(SAMPLES / gt) if reader else file_interface.read_tum_trajectory_file(SAMPLES / gt)
        traj = file_interface.read_tum_trajectory_file(SAMPLES / est)
        ref, traj = sync.associate_trajectories(ref, traj, max_diff=max_diff)
    traj = copy.deepcopy(traj)
    if align != "none":
        traj.align(ref, correct_scale=(align == "sim3"), n=n_to_align)
    return ref, traj


def evo_stats(ref, traj, kind: str, delta: float = 1, unit: str = "frames", all_pairs: bool = False) -> dict:
    from evo.core import metrics

    if kind == "ape":
        m = metrics.APE(metrics.PoseRelation.translation_part)
    else:
        relation = metrics.PoseRelation.translation_part
        if kind == "rpe_r":
            relation = metrics.PoseRelation.rotation_angle_deg
        u = metrics.Unit.frames if unit == "frames" else metrics.Unit.meters
        m = metrics.RPE(relation, delta, u, all_pairs=all_pairs, pairs_from_reference=True)
    m.process_data((ref, traj))
    return m.get_all_statistics()


def ours(gt: str, est: str, options: EvalOptions):
    return evaluate(
        read_trajectory(SAMPLES / gt, allow_duplicates=True),
        read_trajectory(SAMPLES / est, allow_duplicates=True),
        options,
    )


def assert_stats_close(evo: dict, mine, rel: float = REL) -> None:
    for name in STATS:
        assert getattr(mine, name) == pytest.approx(evo[name], rel=rel), name


@pytest.mark.parametrize("gt,est,align", PAIRS, ids=[f"{p[1]}-{p[2]}" for p in PAIRS])
def test_ate_rpe_match_evo(gt: str, est: str, align: str) -> None:
    ref, traj = evo_pair(gt, est, align)
    result = ours(gt, est, EvalOptions(align=align))
    assert result.association.matched == ref.num_poses
    assert_stats_close(evo_stats(ref, traj, "ape"), result.ate.stats)
    assert_stats_close(evo_stats(ref, traj, "rpe_t"), result.rpe.translation)
    assert_stats_close(evo_stats(ref, traj, "rpe_r"), result.rpe.rotation)
    if align == "sim3":
        assert result.alignment.scale != pytest.approx(1.0, abs=1e-3)


@pytest.mark.parametrize(
    "delta,unit,all_pairs", [(10, "frames", False), (10, "frames", True), (0.1, "m", False), (0.5, "m", True)]
)
def test_rpe_deltas_match_evo(delta: float, unit: str, all_pairs: bool) -> None:
    gt, est = "freiburg1_xyz-groundtruth.txt", "freiburg1_xyz-rgbdslam.txt"
    ref, traj = evo_pair(gt, est, "se3")
    opts = EvalOptions(align="se3", rpe_delta=delta, rpe_unit=unit, rpe_all_pairs=all_pairs)  # type: ignore[arg-type]
    result = ours(gt, est, opts)
    evo_t = evo_stats(ref, traj, "rpe_t", delta, unit, all_pairs)
    assert result.rpe.translation.count == int(evo_t["sse"] / evo_t["rmse"] ** 2 + 0.5)
    assert_stats_close(evo_t, result.rpe.translation)
    assert_stats_close(evo_stats(ref, traj, "rpe_r", delta, unit, all_pairs), result.rpe.rotation)


def test_align_first_n_matches_evo() -> None:
    gt, est = "freiburg1_xyz-groundtruth.txt", "freiburg1_xyz-rgbdslam.txt"
    ref, traj = evo_pair(gt, est, "sim3", n_to_align=50)
    result = ours(gt, est, EvalOptions(align="sim3", align_first=50))
    assert result.alignment.pairs == 50
    assert_stats_close(evo_stats(ref, traj, "ape"), result.ate.stats)


def test_association_counts_and_max_dt() -> None:
    gt = read_trajectory(SAMPLES / "fr2_desk_groundtruth.txt", allow_duplicates=True)
    est = read_trajectory(SAMPLES / "fr2_desk_ORB.txt")
    for max_dt in (0.005, 0.02):
        ref, _ = evo_pair("fr2_desk_groundtruth.txt", "fr2_desk_ORB.txt", "none", max_diff=max_dt)
        a = associate(gt, est, max_dt)
        assert a.matched == ref.num_poses
        assert a.unmatched_estimate == len(est) - ref.num_poses
        dt = np.abs(gt.timestamps[a.reference_indices] - est.timestamps[a.estimate_indices])
        assert dt.max() <= max_dt


def test_one_to_one_and_no_overlap() -> None:
    ref = Trajectory(np.array([0.0, 1.0, 2.0]), np.tile(np.eye(4), (3, 1, 1)))
    est = Trajectory(np.array([0.99, 1.005, 2.0]), np.tile(np.eye(4), (3, 1, 1)))
    assert associate(ref, est, 0.02).matched == 3
    a = associate(ref, est, 0.02, one_to_one=True)
    assert a.estimate_indices.tolist() == [1, 2] and a.reference_indices.tolist() == [1, 2]
    late = Trajectory(np.array([10.0, 11.0]), np.tile(np.eye(4), (2, 1, 1)))
    with pytest.raises(InputError, match="no overlap in time"):
        associate(ref, late, 0.02)


def _constant_twist(stamps: np.ndarray) -> Trajectory:
    """Constant linear velocity and constant angular velocity about a fixed axis: exact under lerp/slerp."""
    axis = np.array([0.3, -0.5, 0.8]) / np.linalg.norm([0.3, -0.5, 0.8])
    rotations = np.stack([so3_exp(axis * 0.7 * t) for t in stamps])
    return Trajectory(stamps, make_pose(rotations, np.outer(stamps, [1.0, -2.0, 0.5]) + [3.0, 0.0, 1.0]))


def test_interpolated_ground_truth_is_exact_for_constant_twist() -> None:
    gt = _constant_twist(np.arange(0.0, 2.0, 0.01))  # 100 Hz
    stamps = np.arange(0.003, 2.1, 1 / 30)  # 30 Hz, between ground-truth stamps; the last past its end
    truth = _constant_twist(stamps)
    a = associate(gt, truth, 0.02, interpolate=True)
    assert a.matched == int(np.sum(stamps <= gt.timestamps[-1]))
    assert a.unmatched_estimate == len(stamps) - a.matched
    np.testing.assert_allclose(a.reference.poses, truth.poses[a.estimate_indices], atol=1e-12)
    near = associate(gt, truth, 0.02)
    assert np.abs(near.reference.positions - near.estimate.positions).max() > 1e-3  # nearest is not exact


def _straight_road(n: int = 1201, step: float = 1.0) -> Trajectory:
    x = np.arange(n) * step
    poses = make_pose(np.tile(np.eye(3), (n, 1, 1)), np.c_[x, 0 * x, 0 * x])
    return Trajectory(np.arange(n, dtype=float), poses)


def _segment_counts() -> dict[int, int]:
    """Per length L, the start frames (every 10th of the 1200 m road) whose segment end, L + 1, is on it."""
    starts = range(0, 1201, 10)
    return {length: len([f for f in starts if f + length + 1 <= 1200]) for length in range(100, 801, 100)}


def test_kitti_metric_scale_drift_is_its_percentage() -> None:
    gt = _straight_road()
    est = Trajectory(gt.timestamps, make_pose(gt.rotations, gt.positions * 1.02))
    k = kitti_metric(gt, est)
    assert k is not None
    # segments: every 10th start frame whose end, the first frame more than L metres on, is on the road;
    # such a segment is L + 1 m long, so its error is 2 % of L + 1 m
    counts = _segment_counts()
    want = sum(n * 2.0 * (length + 1) / length for length, n in counts.items()) / sum(counts.values())
    assert k.translation_pct == pytest.approx(want, rel=1e-9)
    assert k.rotation_deg_per_100m == pytest.approx(0.0, abs=1e-9)
    assert k.segments == sum(counts.values())
    assert k.per_length[800.0] == pytest.approx((2.0 * 801 / 800, 0.0, counts[800]))
    assert sorted(k.per_length) == [100.0 * i for i in range(1, 9)]


def test_kitti_metric_yaw_drift_rate() -> None:
    """Estimated heading drifts 0.01 deg per metre: 1 deg/100 m of rotation error whatever the segment."""
    gt = _straight_road()
    yaw = np.radians(0.01) * gt.positions[:, 0]
    rot = np.stack([so3_exp([0.0, 0.0, a]) for a in yaw])
    est = Trajectory(gt.timestamps, make_pose(rot, gt.positions))
    k = kitti_metric(gt, est)
    assert k is not None
    # each segment is L + 1 metres long (first end beyond L): 0.01 deg/m * (L + 1) / L, averaged
    lengths = _segment_counts()
    want = sum(n * 0.01 * (length + 1) / length for length, n in lengths.items()) / sum(lengths.values())
    want *= 100
    assert k.rotation_deg_per_100m == pytest.approx(want, rel=1e-9)
    assert kitti_metric(_straight_road(50), _straight_road(50)) is None


def test_kitti_00_orb_matches_published_orbslam2_figures() -> None:
    """KITTI_00_ORB is ORB-SLAM2 stereo on 00; its paper reports t_rel 0.70 % and r_rel 0.25 deg/100 m."""
    result = ours("KITTI_00_gt.txt", "KITTI_00_ORB.txt", EvalOptions(align="se3", kitti=True))
    assert result.kitti is not None
    assert round(result.kitti.translation_pct, 2) == 0.70
    assert round(result.kitti.rotation_deg_per_100m, 2) == 0.25


def test_rpe_pairs_and_errors_on_synthetic() -> None:
    gt = _straight_road(11)
    assert rpe_pairs(gt, 3, "frames", False).tolist() == [[0, 3], [3, 6], [6, 9]]
    assert rpe_pairs(gt, 2.5, "m", False).tolist() == [[0, 3], [3, 6], [6, 9]]
    assert len(rpe_pairs(gt, 3, "frames", True)) == 8
    est = Trajectory(gt.timestamps, make_pose(gt.rotations, gt.positions * 1.1))
    r = rpe(gt, est, 1)
    np.testing.assert_allclose(r.translation_errors, 0.1)
    np.testing.assert_allclose(r.rotation_errors, 0.0, atol=1e-12)
    with pytest.raises(InputError):
        rpe(gt, est, 20)


def test_tracked_fraction() -> None:
    assert tracked_fraction(196, 200) == pytest.approx(0.98)
    result = ours("freiburg1_xyz-groundtruth.txt", "freiburg1_xyz-rgbdslam.txt", EvalOptions(frames=798))
    assert result.tracked_fraction == pytest.approx(788 / 798)
    with pytest.raises(InputError):
        tracked_fraction(1, 0)
