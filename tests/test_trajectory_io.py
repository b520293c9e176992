"""Trajectory files: format detection, quaternion order of each format, round trips, and bad files."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from vslam.errors import InputError
from vslam.trajectory.io import Trajectory, detect_format, read_trajectory, write_trajectory
from vslam.transforms import make_pose, so3_exp

DATA = Path(__file__).resolve().parents[1].parent / "shared" / "data"
SAMPLES = DATA / "trajectories" / "tum_kitti_euroc_samples"
needs_samples = pytest.mark.skipif(not SAMPLES.is_dir(), reason="../shared/data not present")

S = np.sqrt(0.5)
#: 90 degrees about z: camera x axis -> world y axis
RZ90 = np.array([[0.0, -1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, 1.0]])


def _random_trajectory(n: int = 50, seed: int = 1) -> Trajectory:
    rng = np.random.default_rng(seed)
    rotations = np.stack([so3_exp(rng.normal(size=3) * 1.5) for _ in range(n)])
    stamps = 1305031102.0 + np.cumsum(rng.uniform(0.01, 0.05, n))
    return Trajectory(stamps, make_pose(rotations, rng.normal(size=(n, 3)) * 10.0))


def test_tum_quaternion_order_is_xyzw(tmp_path: Path) -> None:
    f = tmp_path / "a.txt"
    f.write_text(f"# t tx ty tz qx qy qz qw\n1.0 1 2 3 0 0 {S} {S}\n2.0 0 0 0 0 0 0 1\n")
    traj = read_trajectory(f)
    np.testing.assert_allclose(traj.poses[0, :3, :3], RZ90, atol=1e-12)
    np.testing.assert_allclose(traj.positions[0], [1, 2, 3])
    np.testing.assert_allclose(traj.timestamps, [1.0, 2.0])
    out = tmp_path / "b.txt"
    write_trajectory(out, traj, "tum")
    first = [float(v) for v in out.read_text().splitlines()[1].split()]
    np.testing.assert_allclose(first[4:], [0, 0, S, S], atol=1e-12)


def test_euroc_quaternion_order_is_wxyz_and_timestamps_ns(tmp_path: Path) -> None:
    f = tmp_path / "data.csv"
    f.write_text(
        "#timestamp, p_RS_R_x [m], p_RS_R_y [m], p_RS_R_z [m], q_RS_w [], q_RS_x [], q_RS_y [], q_RS_z [], "
        "v\n"
        f"1403715524907143168,1,2,3,{S},0,0,{S},9\n1403715524912143104,0,0,0,1,0,0,0,9\n"
    )
    traj = read_trajectory(f)
    np.testing.assert_allclose(traj.poses[0, :3, :3], RZ90, atol=1e-12)
    np.testing.assert_allclose(traj.timestamps[1] - traj.timestamps[0], 0.005, atol=1e-6)
    out = tmp_path / "out.csv"
    write_trajectory(out, traj, "euroc")
    row = out.read_text().splitlines()[1].split(",")
    assert abs(int(row[0]) - 1403715524907143168) < 1000
    np.testing.assert_allclose([float(v) for v in row[4:8]], [S, 0, 0, S], atol=1e-12)


def test_kitti_is_row_major_3x4(tmp_path: Path) -> None:
    f = tmp_path / "00.txt"
    f.write_text("0 -1 0 1 1 0 0 2 0 0 1 3\n1 0 0 0 0 1 0 0 0 0 1 0\n")
    traj = read_trajectory(f)
    np.testing.assert_allclose(traj.poses[0, :3, :3], RZ90)
    np.testing.assert_allclose(traj.positions[0], [1, 2, 3])
    assert not traj.has_timestamps
    np.testing.assert_array_equal(traj.timestamps, [0.0, 1.0])
    times = tmp_path / "times.txt"
    times.write_text("0.0\n0.1037\n")
    timed = read_trajectory(f, times=times)
    assert timed.has_timestamps
    np.testing.assert_allclose(timed.timestamps, [0.0, 0.1037])


def test_round_trip_tum_kitti_euroc_keeps_poses(tmp_path: Path) -> None:
    traj = _random_trajectory()
    write_trajectory(tmp_path / "a.tum", traj, "tum")
    a = read_trajectory(tmp_path / "a.tum")
    write_trajectory(tmp_path / "b.txt", a, "kitti", times=tmp_path / "times.txt")
    b = read_trajectory(tmp_path / "b.txt", times=tmp_path / "times.txt")
    write_trajectory(tmp_path / "c.csv", b, "euroc")
    c = read_trajectory(tmp_path / "c.csv")
    write_trajectory(tmp_path / "d.tum", c, "tum")
    d = read_trajectory(tmp_path / "d.tum")
    assert [detect_format(tmp_path / n) for n in ("a.tum", "b.txt", "c.csv", "d.tum")] == [
        "tum", "kitti", "euroc", "tum",
    ]  # fmt: skip
    for other in (a, b, c, d):
        assert np.abs(other.poses - traj.poses).max() < 1e-9
    for other in (a, b):
        np.testing.assert_array_equal(other.timestamps, traj.timestamps)
    np.testing.assert_allclose(d.timestamps, traj.timestamps, rtol=0, atol=1e-6)  # EuRoC: integer ns


@needs_samples
@pytest.mark.parametrize(
    "name,fmt",
    [
        ("freiburg1_xyz-groundtruth.txt", "tum"),
        ("KITTI_00_gt.txt", "kitti"),
        ("V102_groundtruth.csv", "euroc"),
        ("V101_gt.txt", "tum"),
    ],
)
def test_real_files_round_trip(tmp_path: Path, name: str, fmt: str) -> None:
    traj = read_trajectory(SAMPLES / name)
    assert detect_format(SAMPLES / name) == fmt
    out = tmp_path / ("x.csv" if fmt == "euroc" else "x.txt")
    write_trajectory(out, traj, fmt)  # type: ignore[arg-type]
    again = read_trajectory(out)
    assert np.abs(again.poses - traj.poses).max() < 1e-9
    assert np.abs(again.timestamps - traj.timestamps).max() < 1e-6


@needs_samples
def test_kitti_sample_first_pose_and_times() -> None:
    traj = read_trajectory(SAMPLES / "KITTI_00_gt.txt", times=SAMPLES / "KITTI_00_gt_times.txt")
    assert len(traj) == 4541
    np.testing.assert_allclose(traj.positions[1], [-4.690294e-02, -2.839928e-02, 8.586941e-01])
    assert traj.timestamps[1] == pytest.approx(1.037359e-01)


def test_format_override(tmp_path: Path) -> None:
    f = tmp_path / "t.csv"  # TUM content with a .csv name
    f.write_text("1.0 0 0 0 0 0 0 1\n2.0 1 0 0 0 0 0 1\n")
    assert detect_format(f) == "euroc"
    np.testing.assert_allclose(read_trajectory(f).timestamps, [1e-9, 2e-9])  # read as EuRoC: ns
    tum = read_trajectory(f, fmt="tum")
    np.testing.assert_allclose(tum.timestamps, [1.0, 2.0])
    np.testing.assert_allclose(tum.poses[:, :3, :3], np.tile(np.eye(3), (2, 1, 1)))


@pytest.mark.parametrize(
    "text,line,match",
    [
        ("1.0 0 0 0 0 0 0 1\n2.0 0 0 0 0 0 1\n", 2, "expected 8 columns"),
        ("1.0 0 0 0 0 0 0 1\n2.0 0 0 x 0 0 0 1\n", 2, "not a number: 'x'"),
        ("1.0 0 0 0 0 0 0 1\n2.0 0 nan 0 0 0 0 1\n", 2, "not a finite number"),
        ("# c\n1.0 0 0 0 0 0 0 1\n0.5 0 0 0 0 0 0 1\n", 3, "goes backwards"),
        ("1.0 0 0 0 0 0 0 1\n1.0 1 0 0 0 0 0 1\n", 2, "duplicate timestamp"),
        ("1.0 0 0 0 0 0 0 1\n2.0 0 0 0 0 0 0 0\n", 2, "zero quaternion"),
    ],
)
def test_bad_tum_lines_name_file_and_line(tmp_path: Path, text: str, line: int, match: str) -> None:
    f = tmp_path / "bad.txt"
    f.write_text(text)
    with pytest.raises(InputError, match=match) as err:
        read_trajectory(f)
    assert err.value.line == line
    assert str(err.value).startswith(f"{f}:{line}: ")


def test_duplicates_can_be_allowed(tmp_path: Path) -> None:
    f = tmp_path / "dup.txt"
    f.write_text("1.0 0 0 0 0 0 0 1\n1.0 1 0 0 0 0 0 1\n2.0 0 0 0 0 0 0 1\n")
    assert len(read_trajectory(f, allow_duplicates=True)) == 3


def test_bad_kitti_and_times(tmp_path: Path) -> None:
    f = tmp_path / "k.txt"
    f.write_text("1 0 0 0 0 1 0 0 0 0 1 0\n2 0 0 0 0 1 0 0 0 0 1 0\n")
    with pytest.raises(InputError, match="not a rotation") as err:
        read_trajectory(f)
    assert err.value.line == 2
    f.write_text("1 0 0 0 0 1 0 0 0 0 1 0\n1 0 0 1 0 1 0 0 0 0 1 0\n")
    times = tmp_path / "times.txt"
    times.write_text("0.0\n")
    with pytest.raises(InputError, match="has 1 times but"):
        read_trajectory(f, times=times)


@pytest.mark.parametrize("text", ["", "# only a comment\n\n"])
def test_empty_file(tmp_path: Path, text: str) -> None:
    f = tmp_path / "empty.txt"
    f.write_text(text)
    with pytest.raises(InputError, match="no poses"):
        read_trajectory(f)


def test_missing_file_and_unknown_layout(tmp_path: Path) -> None:
    with pytest.raises(InputError, match="no such file"):
        read_trajectory(tmp_path / "nope.txt")
    f = tmp_path / "five.txt"
    f.write_text("1 2 3 4 5\n")
    with pytest.raises(InputError, match="cannot tell the trajectory format"):
        read_trajectory(f)
