"""RGB-D mode end to end: `vslam run --mode rgbd` on a synthetic sequence with exact depth and ground truth
(``tools/make_rgbd_sequence.py``), on the TUM sample, and its bad input."""

from __future__ import annotations

import json
import shutil
import sys
from pathlib import Path

import cv2
import numpy as np
import pytest
from test_run import SAMPLE, assert_one_line_error, vslam_run

import vslam
from vslam.camera import Camera
from vslam.sources import open_sequence

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "tools"))

import make_rgbd_sequence  # noqa: E402


@pytest.fixture(scope="module")
def synthetic(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """The small synthetic RGB-D sequence: hand-held over a desk, 752x480, 30 frames, no image noise, exact
    depth."""
    out = tmp_path_factory.mktemp("rgbd") / "desk"
    assert make_rgbd_sequence.main(["--small", "--out", str(out)]) == 0
    return out


def test_synthetic_depth_images_are_exact(synthetic: Path) -> None:
    """The depth PNGs are the renderer's exact depth quantized to 1 / depth_scale; a pixel's depth is the z of
    the face point it shows: the wall of the room is the plane seen there."""
    camera = Camera.load(synthetic / "camera.yaml")
    assert camera.depth_scale == 5000.0 and camera.rgbd_baseline == 0.08 and not camera.is_distorted
    scenario = make_rgbd_sequence.build_rgbd("desk_plane", 0, 30, 1.0, 0.0, make_rgbd_sequence.ROOT.parent /
                                             "shared" / "data", supersample=1)
    pose = scenario.world_from_cam(7)
    exact = scenario.renderer.depth(pose)
    stored = cv2.imread(str(sorted((synthetic / "depth").glob("*.png"))[7]), cv2.IMREAD_UNCHANGED)
    assert stored.dtype == np.uint16 and stored.shape == (camera.height, camera.width)
    np.testing.assert_array_less(np.abs(stored / 5000.0 - exact), 0.5 / 5000.0 + 1e-12)
    ids = scenario.renderer.render(pose).face_id
    np.testing.assert_array_equal(exact > 0, ids > 0)  # depth 0 exactly where the backdrop is seen
    # every pixel's back-projection lies on the face the renderer says it sees (the z-buffer's winner)
    ids = np.where(ids > 0, ids, 1)
    v, u = np.mgrid[0 : camera.height, 0 : camera.width]
    rays = np.stack([(u - camera.cx) / camera.fx, (v - camera.cy) / camera.fy, np.ones_like(u, float)], -1)
    world = (rays * exact[..., None]) @ pose[:3, :3].T + pose[:3, 3]
    faces = scenario.renderer.faces
    normal = np.array([np.cross(f.u_axis, f.v_axis) for f in faces])[ids - 1]
    origin = np.array([f.origin for f in faces])[ids - 1]
    off_plane = np.abs(((world - origin) * normal).sum(-1))
    seen = exact > 0
    # (a pixel on a face edge may see the neighbour face)
    assert np.median(off_plane[seen]) < 1e-9 and (off_plane[seen] < 1e-6).mean() > 0.98


def test_synthetic_rgbd_run_is_exact_to_a_millimetre(synthetic: Path, tmp_path: Path) -> None:
    result = vslam.run(synthetic, camera=synthetic / "camera.yaml", mode="rgbd", asynchronous=False, seed=0,
                       out=tmp_path / "o")
    s = result.summary
    assert s["mode"] == "rgbd" and s["align"] == "se3"
    assert s["initialized_at_frame"] == 0 and s["frames_tracked"] == s["frames"] == 30
    assert result.evaluation is not None and result.ate_rmse_m is not None
    assert result.ate_rmse_m <= 0.001  # SE3: metric scale from the first frame


def test_auto_mode_is_rgbd_for_a_tum_folder_with_depth(tmp_path: Path) -> None:
    proc = vslam_run(SAMPLE, "--out", tmp_path / "o", "--sync", "--max-frames", 30, "--no-viewer")
    assert proc.returncode == 0, proc.stderr
    s = json.loads((tmp_path / "o" / "summary.json").read_text())
    assert s["mode"] == "rgbd" and s["initialized_at_frame"] == 0 and "(SE3," in proc.stdout
    missing = 30 - s["frames"] - s["skipped_frames"]
    assert missing == 0 and s["frames_tracked"] == s["frames"]


def _sample_copy(dst: Path, n: int) -> Path:
    """The first ``n`` frames of the sample with their depth images (copies)."""
    shutil.copytree(SAMPLE, dst, ignore=shutil.ignore_patterns("*.png"))
    seq = open_sequence(SAMPLE, max_frames=n)
    for ref in seq.refs:  # type: ignore[attr-defined]
        for p in (ref.path, ref.depth_path):
            if p is not None:
                shutil.copyfile(p, dst / p.relative_to(SAMPLE))
    return dst


def test_a_missing_or_wrong_size_depth_image_skips_its_frame(tmp_path: Path) -> None:
    seq_dir = _sample_copy(tmp_path / "seq", 24)
    refs = open_sequence(seq_dir, max_frames=24).refs  # type: ignore[attr-defined]
    with_depth = [r for r in refs if r.depth_path is not None]
    with_depth[5].depth_path.unlink()
    cv2.imwrite(str(with_depth[9].depth_path), np.zeros((240, 320), np.uint16))
    result = vslam.run(seq_dir, mode="rgbd", asynchronous=False, max_frames=24)
    s = result.summary
    without = len(refs) - len(with_depth)  # colour images with no depth image within 20 ms
    assert s["skipped_frames"] == without + 2 and s["frames"] == 24 - without - 2
    assert s["frames_tracked"] == s["frames"]


def test_a_zero_depth_scale_is_a_one_line_error_naming_the_camera_file(tmp_path: Path) -> None:
    camera = tmp_path / "cam.yaml"
    text = (ROOT / "calib" / "tum_fr3.yaml").read_text().replace("depth_scale: 5000", "depth_scale: 0")
    camera.write_text(text)
    assert_one_line_error(vslam_run(SAMPLE, "--camera", camera, "--out", tmp_path / "o"), str(camera),
                          "depth_scale must be positive")


def test_rgbd_mode_without_depth_images_is_a_one_line_error(tmp_path: Path) -> None:
    seq = tmp_path / "seq"
    shutil.copytree(SAMPLE, seq, ignore=shutil.ignore_patterns("depth*"))
    assert_one_line_error(vslam_run(seq, "--mode", "rgbd", "--out", tmp_path / "o"), str(seq), "depth")


def test_slam_track_refuses_a_depth_image_of_another_size() -> None:
    slam = vslam.Slam(Camera.load(ROOT / "calib" / "tum_fr3.yaml"))
    image = np.zeros((480, 640), np.uint8)
    with pytest.raises(ValueError, match="depth image is 320x240"):
        slam.track(image, 0.0, depth=np.zeros((240, 320), np.float32))
    with pytest.raises(ValueError, match="right image is 640x479"):  # stereo: tests/test_stereo.py
        slam.track(image, 0.0, right=image[:-1])
