"""``vslam export``: COLMAP round trip with pycolmap, nerfstudio camera centres, PLY, TUM / KITTI."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from vslam.mapio import load_map
from vslam.outputs import read_ply_points
from vslam.trajectory.io import read_trajectory
from vslam.transforms import invert_pose

ROOT = Path(__file__).resolve().parents[1]


@pytest.fixture(scope="module")
def run_dir(sample_run_dir: Path) -> Path:
    """A synchronous run of the sample (shared, read only)."""
    return sample_run_dir


def _export(run_dir: Path, *args: object) -> subprocess.CompletedProcess[str]:
    proc = subprocess.run([sys.executable, "-m", "vslam", "export", str(run_dir), *map(str, args)],
                          capture_output=True, text=True, cwd=ROOT, timeout=120)
    assert proc.returncode == 0, proc.stderr
    return proc


@pytest.mark.parametrize("ascii_", [False, True])
def test_colmap_round_trip(run_dir: Path, tmp_path: Path, ascii_: bool) -> None:
    import pycolmap

    saved = load_map(run_dir)
    _export(run_dir, "--colmap", tmp_path / "sparse", *(["--ascii"] if ascii_ else []))
    rec = pycolmap.Reconstruction(str(tmp_path / "sparse"))
    assert rec.num_images() == saved.n_keyframes
    assert rec.num_points3D() == saved.n_landmarks
    for i, kf_id in enumerate(saved.kf_ids.tolist()):
        image = rec.image(kf_id + 1)
        pose = image.cam_from_world()
        assert np.abs(pose.matrix() - saved.kf_cam_from_world[i][:3]).max() <= 1e-9
        n = int(saved.kf_offsets[i + 1] - saved.kf_offsets[i])
        assert image.num_points2D() == n
    tracks = sum(len(p.track.elements) for p in rec.points3D.values())
    assert tracks == len(saved.obs_point)
    for pid, j in ((int(p), k) for k, p in enumerate(saved.point_ids[:50])):
        assert np.allclose(rec.point3D(pid + 1).xyz, saved.point_positions[j], atol=1e-9 if not ascii_ else 1e-5)
    error = rec.compute_mean_reprojection_error()
    assert error <= 2.0, error


def test_nerfstudio_centres_are_the_keyframes(run_dir: Path, tmp_path: Path) -> None:
    _export(run_dir, "--nerfstudio", tmp_path / "ns")
    data = json.loads((tmp_path / "ns" / "transforms.json").read_text())
    saved = load_map(run_dir)
    assert {"fl_x", "fl_y", "cx", "cy", "w", "h"} <= data.keys()
    assert data["w"] == saved.camera.width
    c2w = np.array([f["transform_matrix"] for f in data["frames"]])
    keyframes = read_trajectory(run_dir / "keyframes.tum")
    assert np.allclose(c2w[:, :3, 3], keyframes.positions, atol=1e-9)
    # OpenGL axes: the camera looks down its -z; OpenCV's +z of the same camera
    world_from_cam = invert_pose(saved.kf_cam_from_world)
    assert np.allclose(-c2w[:, :3, 2], world_from_cam[:, :3, 2], atol=1e-9)
    assert np.allclose(-c2w[:, :3, 1], world_from_cam[:, :3, 1], atol=1e-9)
    assert all(Path(f["file_path"]).is_file() for f in data["frames"])


@pytest.mark.parametrize("ascii_", [False, True])
def test_ply_and_trajectories(run_dir: Path, tmp_path: Path, ascii_: bool) -> None:
    saved = load_map(run_dir)
    ply = tmp_path / "points.ply"
    _export(run_dir, "--ply", ply, "--tum", tmp_path / "t.tum", "--kitti", tmp_path / "t.kitti",
            *(["--ascii"] if ascii_ else []))
    header = ply.read_bytes()[:300]
    assert (b"format ascii" in header) == ascii_
    assert f"element vertex {saved.n_landmarks}".encode() in header
    if not ascii_:
        assert np.allclose(read_ply_points(ply), saved.point_positions, atol=1e-5)
    else:
        rows = np.loadtxt(ply, skiprows=11)
        assert rows.shape == (saved.n_landmarks, 6)
    tum = read_trajectory(tmp_path / "t.tum")
    ref = read_trajectory(run_dir / "trajectory.tum")
    assert np.allclose(tum.poses, ref.poses)
    kitti = np.loadtxt(tmp_path / "t.kitti")
    assert kitti.shape == (len(ref), 12)


def test_nothing_to_export_is_an_error(run_dir: Path) -> None:
    proc = subprocess.run([sys.executable, "-m", "vslam", "export", str(run_dir)], capture_output=True, text=True,
                          cwd=ROOT, timeout=60)
    assert proc.returncode == 2 and "nothing to export" in proc.stderr
