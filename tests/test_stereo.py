"""Stereo mode: row matching against exact disparities of a synthetic rectified pair (``tools/make_rgbd_sequence.py
--stereo``), runs on it and on the real EuRoC stereo frames (rectified from their sensor.yaml), and bad input."""

from __future__ import annotations

import shutil
import sys
from pathlib import Path

import cv2
import numpy as np
import pytest
from test_run import assert_one_line_error, vslam_run

import vslam
from vslam.camera import Camera
from vslam.mapio import load_map
from vslam.pipeline import resolve_mode
from vslam.slam.config import SlamConfig
from vslam.slam.features import OrbExtractor
from vslam.slam.stereo import match_stereo, stereo_depths
from vslam.sources import open_sequence
from vslam.sources.euroc import euroc_camera

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "tools"))

import make_rgbd_sequence  # noqa: E402

DATA = ROOT.parent / "shared" / "data"
EUROC = DATA / "euroc_v101_static"
needs_euroc = pytest.mark.skipif(not (EUROC / "mav0" / "cam1").is_dir(), reason="no euroc_v101_static")


@pytest.fixture(scope="module")
def synthetic(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """The small synthetic stereo sequence (KITTI layout): hand-held over a desk, 752x480, 30 frames, baseline
    8 cm, no image noise, exact poses; returns its ``sequences/00`` folder."""
    out = tmp_path_factory.mktemp("stereo") / "desk"
    assert make_rgbd_sequence.main(["--stereo", "--small", "--out", str(out)]) == 0
    return out / "sequences" / "00"


def _copy(seq: Path, dst: Path, frames: int = 4) -> Path:
    """A KITTI-layout copy of the first ``frames`` frames of ``seq`` (images, calib, times, camera)."""
    dst.mkdir(parents=True)
    for sub in ("image_0", "image_1"):
        (dst / sub).mkdir()
        for k in range(frames):
            shutil.copy(seq / sub / f"{k:06d}.png", dst / sub / f"{k:06d}.png")
    shutil.copy(seq / "calib.txt", dst / "calib.txt")
    lines = (seq / "times.txt").read_text().splitlines()[:frames]
    (dst / "times.txt").write_text("\n".join(lines) + "\n")
    return dst


def test_matches_have_the_exact_disparity(synthetic: Path) -> None:
    """Each matched left keypoint's disparity is that of the renderer's exact depth at it (bf / z): sub-pixel
    refinement brings the median error to a tenth of a pixel and leaves no gross mismatch."""
    camera = Camera.load(synthetic / "camera.yaml")
    assert camera.stereo_baseline == 0.08 and not camera.is_distorted
    scenario = make_rgbd_sequence.build_rgbd("desk_plane", 0, 30, 1.0, 0.0, DATA, supersample=1)
    config = SlamConfig.for_image(camera.width, camera.height, sensor="stereo")
    extractor = OrbExtractor(camera, config)
    errors = []
    for k in (0, 12, 25):
        left, lv = extractor.extract(cv2.imread(str(synthetic / "image_0" / f"{k:06d}.png"), cv2.IMREAD_GRAYSCALE))
        right, rv = extractor.extract(cv2.imread(str(synthetic / "image_1" / f"{k:06d}.png"), cv2.IMREAD_GRAYSCALE))
        matches = match_stereo(left, lv, right, rv, camera, config)
        assert len(matches) > 0.4 * len(left)
        exact = scenario.renderer.depth(scenario.world_from_cam(k))
        px = np.rint(left.pixels[matches.left]).astype(int)
        z_true = exact[px[:, 1], px[:, 0]]
        seen = z_true > 0
        errors.append((matches.disparity - 0.08 * camera.fx / np.where(seen, z_true, 1.0))[seen])
        z = stereo_depths(matches, len(left), camera)
        np.testing.assert_allclose(z[matches.left], 0.08 * camera.fx / matches.disparity)
        assert (z > 0).sum() == len(matches)
    err = np.abs(np.concatenate(errors))
    assert np.median(err) < 0.2 and np.percentile(err, 99) < 1.0, (np.median(err), np.percentile(err, 99))


def test_synthetic_stereo_run_is_metric_and_exact(synthetic: Path, tmp_path: Path) -> None:
    """`auto` picks stereo for a KITTI folder with image_1; the map starts on the first frame, every frame is
    tracked, and the trajectory matches the exact ground truth to under a millimetre without fitting a scale."""
    assert resolve_mode("auto", synthetic) == "stereo"
    result = vslam.run(synthetic, out=tmp_path / "run", mode="auto", asynchronous=False)
    s = result.summary
    assert s["mode"] == "stereo" and s["align"] == "se3" and s["initialized_at_frame"] == 0
    assert s["frames_tracked"] == 30 and s["skipped_frames"] == 0 and s["landmarks"] > 500
    assert s["ate_rmse_m"] <= 0.001, s["ate_rmse_m"]
    saved = Camera.load(tmp_path / "run" / "map" / "camera.yaml")
    assert saved.stereo_baseline == 0.08
    assert all(str(p) for p in load_map(tmp_path / "run").kf_image_paths)  # rectified on disk: the map names them
    # the scale is metric: the estimated path length is the true one (SE3 alignment fits none)
    est = np.linalg.norm(np.diff(result.trajectory.positions, axis=0), axis=1).sum()
    gt = result.groundtruth
    assert gt is not None
    true = np.linalg.norm(np.diff(gt.positions, axis=0), axis=1).sum()
    assert abs(est / true - 1.0) < 0.01


def test_missing_right_image_is_a_counted_skip(synthetic: Path, tmp_path: Path) -> None:
    """One frame without its right image (missing, or of another size) is skipped and counted; the others are
    tracked."""
    seq = _copy(synthetic, tmp_path / "seq", 5)
    (seq / "image_1" / "000002.png").unlink()
    small = cv2.imread(str(seq / "image_1" / "000003.png"), cv2.IMREAD_GRAYSCALE)[:100, :100]
    cv2.imwrite(str(seq / "image_1" / "000003.png"), small)
    result = vslam.run(seq, mode="stereo", asynchronous=False)
    assert result.summary["skipped_frames"] == 2 and result.summary["frames"] == 3
    assert result.summary["frames_tracked"] == 3


def test_slam_rejects_a_right_image_of_another_size(synthetic: Path) -> None:
    camera = Camera.load(synthetic / "camera.yaml")
    slam = vslam.Slam(camera, SlamConfig.for_image(camera.width, camera.height, sensor="stereo"))
    image = np.zeros((camera.height, camera.width), np.uint8)
    with pytest.raises(ValueError, match="right image is"):
        slam.track(image, 0.0, right=image[:-1])
    with pytest.raises(ValueError, match="rectified camera"):  # no stereo_baseline
        vslam.Slam(Camera(camera.width, camera.height, camera.fx, camera.fy, camera.cx, camera.cy),
                   SlamConfig(sensor="stereo"))
    slam.close()


def test_bad_stereo_input_is_a_one_line_error(synthetic: Path, tmp_path: Path) -> None:
    """No image_1 at all, a calib.txt without a usable baseline, right images of another size: exit 2 naming the
    file; stereo on a layout with one camera too."""
    seq = _copy(synthetic, tmp_path / "no_right", 3)
    shutil.rmtree(seq / "image_1")
    assert_one_line_error(vslam_run(seq, "--mode", "stereo", "--max-frames", "3"), "image_1")
    seq = _copy(synthetic, tmp_path / "zero_baseline", 3)
    calib = (seq / "calib.txt").read_text().splitlines()
    p1 = calib[1].split()
    p1[4] = "0.0"  # P1[0, 3]: no baseline
    (seq / "calib.txt").write_text(calib[0] + "\n" + " ".join(p1) + "\n")
    assert_one_line_error(vslam_run(seq, "--mode", "stereo", "--max-frames", "3"), "calib.txt", "baseline")
    seq = _copy(synthetic, tmp_path / "vertical", 3)
    p1 = calib[1].split()
    p1[4], p1[8] = "0.0", "-36.7"  # P1[1, 3]: the right camera below the left one
    (seq / "calib.txt").write_text(calib[0] + "\n" + " ".join(p1) + "\n")
    assert_one_line_error(vslam_run(seq, "--mode", "stereo", "--max-frames", "3"), "calib.txt", "horizontal")
    seq = _copy(synthetic, tmp_path / "sizes", 3)
    for f in (seq / "image_1").glob("*.png"):
        cv2.imwrite(str(f), cv2.imread(str(f), cv2.IMREAD_GRAYSCALE)[:, :-8])
    assert_one_line_error(vslam_run(seq, "--mode", "stereo", "--max-frames", "3"), "000000.png", "right image")
    tum = ROOT / "datasets" / "tum_fr3_teddy_sample"
    assert_one_line_error(vslam_run(tum, "--mode", "stereo", "--max-frames", "3"), "stereo", "KITTI")


def _rectify_error_for(tmp_path: Path, edits: list[tuple[str, str]]) -> str:
    """The error of a copy of euroc_v101_static (3 frames) whose cam1 sensor.yaml has the ``(old, new)`` text
    ``edits`` made."""
    mav0 = tmp_path / "euroc" / "mav0"
    for cam in ("cam0", "cam1"):
        (mav0 / cam / "data").mkdir(parents=True)
        lines = (EUROC / "mav0" / cam / "data.csv").read_text().splitlines()[:4]
        (mav0 / cam / "data.csv").write_text("\n".join(lines) + "\n")
        for line in lines[1:]:
            name = line.split(",")[1]
            shutil.copy(EUROC / "mav0" / cam / "data" / name, mav0 / cam / "data" / name)
        shutil.copy(EUROC / "mav0" / cam / "sensor.yaml", mav0 / cam / "sensor.yaml")
    yaml1 = mav0 / "cam1" / "sensor.yaml"
    text = yaml1.read_text()
    for old, new in edits:
        assert text.count(old) == 1
        text = text.replace(old, new)
    yaml1.write_text(text)
    proc = vslam_run(mav0.parent, "--max-frames", "3")
    return assert_one_line_error(proc, "cam1/sensor.yaml")


#: cam1's T_BS translation (body frame, metres) as its sensor.yaml spells it; cam0's is (-0.0216401454975,
#: -0.064676986768, 0.00981073058949)
_CAM1_T = ("-0.0198435579556,", "0.0453689425024,", "0.00786212447038,")


@needs_euroc
def test_euroc_cameras_that_cannot_be_rectified(tmp_path: Path) -> None:
    """cam1 at cam0's place (no baseline), beside cam0 along cam0's y (vertical stereo: cam0's y is about the
    body's -x), of another image size: exit 2 naming cam1's sensor.yaml."""
    at_cam0 = list(zip(_CAM1_T, ("-0.0216401454975,", "-0.064676986768,", "0.00981073058949,"), strict=True))
    assert "mm apart" in _rectify_error_for(tmp_path / "a", at_cam0)
    below = list(zip(_CAM1_T, ("0.0883598545025,", "-0.064676986768,", "0.00981073058949,"), strict=True))
    assert "left-right" in _rectify_error_for(tmp_path / "b", below)
    assert "752x480" in _rectify_error_for(tmp_path / "c", [("resolution: [752, 480]", "resolution: [640, 480]")])


@needs_euroc
def test_euroc_rectified_baseline_is_the_extrinsics_baseline() -> None:
    """The rectified pair's baseline is |t| of cam1_from_cam0 from the two T_BS, and its camera has no
    distortion; `auto` picks stereo for a mav0 with cam0 and cam1."""
    assert resolve_mode("auto", EUROC) == "stereo"
    seq = open_sequence(EUROC, stereo=True, max_frames=2)
    rig = seq.info.stereo
    assert rig is not None and seq.camera is rig.camera and not rig.camera.is_distorted
    _, b0 = euroc_camera(EUROC / "mav0", "cam0")
    _, b1 = euroc_camera(EUROC / "mav0", "cam1")
    t = (np.linalg.inv(b1) @ b0)[:3, 3]
    assert rig.camera.stereo_baseline == pytest.approx(np.linalg.norm(t), rel=1e-9)
    np.testing.assert_allclose(rig.rect_from_cam0[:3, :3] @ rig.rect_from_cam0[:3, :3].T, np.eye(3), atol=1e-12)
    frame = next(iter(seq))
    assert frame.right is not None and frame.right.shape == frame.image.shape


@needs_euroc
def test_euroc_stereo_depths_agree_with_the_raw_calibration() -> None:
    """The depth of each stereo match, taken back to the raw (distorted, unrectified) cameras with the sensor.yaml
    intrinsics and extrinsics (not through the rectification), predicts where the point is in the raw cam1
    image: the raw cam0 patch found there by normalized cross-correlation is within a pixel for most matches.
    With the baseline 15 % off, the same check fails (it measures the depth)."""
    mav0 = EUROC / "mav0"
    seq = open_sequence(EUROC, stereo=True, max_frames=1)
    rig, camera = seq.info.stereo, seq.camera
    assert rig is not None
    cam0, body0 = euroc_camera(mav0, "cam0")
    cam1, body1 = euroc_camera(mav0, "cam1")
    cam1_from_cam0 = np.linalg.inv(body1) @ body0
    ref = seq.refs[0]
    raw0 = cv2.imread(str(ref.path), cv2.IMREAD_GRAYSCALE)
    raw1 = cv2.imread(str(ref.right_path), cv2.IMREAD_GRAYSCALE)
    left_img, right_img = rig.pair(ref, raw0)
    assert right_img is not None
    config = SlamConfig.for_image(camera.width, camera.height, sensor="stereo")
    extractor = OrbExtractor(camera, config)
    left, lv = extractor.extract(left_img)
    right, rv = extractor.extract(right_img)
    matches = match_stereo(left, lv, right, rv, camera, config)
    assert len(matches) > 300
    z = stereo_depths(matches, len(left), camera)[matches.left]
    uv = left.pixels[matches.left]

    def offsets(depth: np.ndarray) -> np.ndarray:
        rect = np.stack([(uv[:, 0] - camera.cx) / camera.fx * depth, (uv[:, 1] - camera.cy) / camera.fy * depth,
                         depth], axis=1)
        in0 = rect @ rig.rect_from_cam0[:3, :3]  # cam0_from_rect = R1^T
        p0 = cam0.project(in0)
        p1 = cam1.project(in0 @ cam1_from_cam0[:3, :3].T + cam1_from_cam0[:3, 3])
        out = np.full(len(uv), np.inf)
        r, s = 7, 6  # template half size, search half size
        for i, ((x0, y0), (x1, y1)) in enumerate(zip(np.rint(p0).astype(int), np.rint(p1).astype(int), strict=True)):
            if not (r <= x0 < raw0.shape[1] - r and r <= y0 < raw0.shape[0] - r and r + s <= x1 <
                    raw1.shape[1] - r - s and r + s <= y1 < raw1.shape[0] - r - s):
                continue
            tpl = raw0[y0 - r:y0 + r + 1, x0 - r:x0 + r + 1]
            win = raw1[y1 - r - s:y1 + r + s + 1, x1 - r - s:x1 + r + s + 1]
            score = cv2.matchTemplate(win, tpl, cv2.TM_CCOEFF_NORMED)
            dy, dx = np.unravel_index(np.argmax(score), score.shape)
            found = np.array([x1 - s + dx, y1 - s + dy], float)
            out[i] = np.linalg.norm(found - p1[i])
        return out

    good = offsets(z)
    assert np.isfinite(good).mean() > 0.8
    assert np.median(good[np.isfinite(good)]) < 1.0 and (good < 1.5).mean() > 0.9, np.median(good)
    # the same check with a baseline 15 % too long: the predictions miss by several pixels
    wrong = offsets(1.15 * z)
    assert (wrong < 1.5).mean() < 0.5 * (good < 1.5).mean()


@needs_euroc
def test_euroc_static_camera_stays_put(tmp_path: Path) -> None:
    """The 40 frames of the static MAV: the map starts on the first frame, every frame is tracked, and the
    estimated camera (cam0, in the original frame) moves less than 5 mm (ground truth: 2.7 mm)."""
    result = vslam.run(EUROC, out=tmp_path / "run", mode="auto", asynchronous=False)
    s = result.summary
    assert s["mode"] == "stereo" and s["initialized_at_frame"] == 0 and s["frames_tracked"] == 40
    p = result.trajectory.positions
    assert np.linalg.norm(p - p[0], axis=1).max() <= 0.005
    # the output is of cam0, rotated by R1 from the rectified camera the run tracked (the first one at the origin)
    rig = open_sequence(EUROC, stereo=True, max_frames=1).info.stereo
    assert rig is not None
    np.testing.assert_allclose(result.trajectory.poses[0][:3, :3], rig.rect_from_cam0[:3, :3], atol=1e-9)
    # the map describes the rectified images, made in memory: it names no image file (not the raw cam0 ones)
    assert not any(str(p) for p in load_map(tmp_path / "run").kf_image_paths)
