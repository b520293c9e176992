"""Calibration on synthetic data with exact answers: projected corners (pinhole, fisheye, stereo), rendered
ChArUco and chessboard images, board specs, outliers and too-few-views errors."""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np
import pytest

from vslam.calibration.boards import board_texture, object_points, parse_board, render_view
from vslam.calibration.calibrate import CalibrationOptions, calibrate, split_half
from vslam.calibration.detect import Detection, DetectionSet, detect_views
from vslam.calibration.stereo import calibrate_stereo
from vslam.camera import Camera
from vslam.errors import InputError
from vslam.transforms import make_pose, so3_exp

PINHOLE = Camera(640, 480, 520.0, 515.0, 322.5, 241.0, distortion=(-0.25, 0.08, 0.001, -0.0005, 0.0))
FISHEYE = Camera(960, 600, 227.5, 227.0, 472.4, 307.4, distortion=(0.01286, 0.00266, -0.00587, 0.00126),
                 model="fisheye")
BOARD = parse_board("chessboard:9x6:0.03")


def _poses(n: int, seed: int, depth: float, spread: float, centre: np.ndarray) -> list[np.ndarray]:
    """Board poses looking at the camera from varied angles, board centre spread over the view."""
    rng = np.random.default_rng(seed)
    out = []
    for _ in range(n):
        rot = so3_exp(np.array([rng.uniform(-0.6, 0.6), rng.uniform(-0.6, 0.6), rng.uniform(-0.4, 0.4)]))
        target = np.array([rng.uniform(-spread, spread), rng.uniform(-spread * 0.7, spread * 0.7),
                           depth * rng.uniform(0.8, 1.3)])
        out.append(make_pose(rot, target - rot @ centre))
    return out


def _views(camera: Camera, poses: list[np.ndarray], noise: float = 0.0, seed: int = 0,
           prefix: str = "v") -> list[Detection]:
    obj = object_points(BOARD)
    rng = np.random.default_rng(seed)
    views = []
    for i, pose in enumerate(poses):
        pix = camera.project(obj @ pose[:3, :3].T + pose[:3, 3])
        views.append(Detection(f"{prefix}{i:02d}", pix + rng.normal(0, noise, pix.shape) if noise else pix,
                               obj, np.arange(len(obj))))
    return views


CENTRE = object_points(BOARD).mean(axis=0)


def test_board_specs() -> None:
    b = parse_board("charuco:7x5:0.04:0.03:DICT_5X5_100")
    assert (b.kind, b.cols, b.rows, b.corner_grid, b.dictionary) == ("charuco", 7, 5, (6, 4), "DICT_5X5_100")
    assert object_points(b).shape == (24, 3)
    np.testing.assert_allclose(object_points(b)[0], [0.04, 0.04, 0.0])
    c = parse_board("chessboard:9x6:0.025")
    np.testing.assert_allclose(object_points(c)[[0, 1, 9]], [[0, 0, 0], [0.025, 0, 0], [0, 0.025, 0]])
    for bad in ("chess:9x6:0.02", "chessboard:9x6", "chessboard:9by6:0.02", "chessboard:9x6:-1",
                "charuco:7x5:0.04:0.05:DICT_5X5_100", "charuco:7x5:0.04:0.03:DICT_NOPE",
                "charuco:20x20:0.04:0.03:DICT_4X4_50"):
        with pytest.raises(InputError):
            parse_board(bad)


def test_pinhole_exact_from_projections() -> None:
    views = _views(PINHOLE, _poses(12, 1, 0.7, 0.15, CENTRE))
    r = calibrate(views, PINHOLE.size, CalibrationOptions())
    for k in ("fx", "fy", "cx", "cy"):
        assert getattr(r.camera, k) == pytest.approx(getattr(PINHOLE, k), abs=1e-4)
    np.testing.assert_allclose(r.camera.distortion, PINHOLE.distortion, atol=1e-5)
    assert r.rms_px < 1e-4
    assert r.outlier_views == ()


def test_fisheye_exact_from_projections() -> None:
    views = _views(FISHEYE, _poses(15, 2, 0.45, 0.35, CENTRE))
    r = calibrate(views, FISHEYE.size, CalibrationOptions(model="fisheye"))
    assert r.camera.model == "fisheye"
    for k in ("fx", "fy", "cx", "cy"):
        assert getattr(r.camera, k) == pytest.approx(getattr(FISHEYE, k), abs=1e-4)
    np.testing.assert_allclose(r.camera.distortion, FISHEYE.distortion, atol=1e-5)
    assert r.rms_px < 1e-4


def test_fisheye_std_and_split_half_on_noisy_corners() -> None:
    """With 0.2 px noise the reported deviations must explain both the error and the split-half difference."""
    views = _views(FISHEYE, _poses(24, 3, 0.45, 0.35, CENTRE), noise=0.2, seed=3)
    r = calibrate(views, FISHEYE.size, CalibrationOptions(model="fisheye"))
    n_obs = 2 * sum(len(v.image_points) for v in views)
    n_par = 8 + 6 * len(views)
    expected = 0.2 * np.sqrt(2.0 * (n_obs - n_par) / n_obs)  # 2-D residual RMS of 0.2 px per coordinate
    assert r.rms_px == pytest.approx(expected, rel=0.1)
    for k in ("fx", "fy", "cx", "cy"):
        assert 0 < r.std_intrinsics[k] < 2.0
        assert abs(getattr(r.camera, k) - getattr(FISHEYE, k)) < 4 * r.std_intrinsics[k]
    check = split_half(r, views)
    assert check.within_3_sigma, check.sigmas
    assert check.max_projection_diff_covered_px < 3.0


def test_outlier_view_flagged_and_dropped() -> None:
    views = _views(PINHOLE, _poses(10, 4, 0.7, 0.15, CENTRE), noise=0.1, seed=4)
    bad = views[3]
    rng = np.random.default_rng(9)
    views[3] = Detection(bad.name, bad.image_points + rng.normal(0, 3.0, bad.image_points.shape),
                         bad.object_points, bad.ids)
    r = calibrate(views, PINHOLE.size, CalibrationOptions())
    assert r.outlier_views == (bad.name,)
    assert bad.name not in r.used_views and "outlier" in r.rejected_views[bad.name]
    assert r.rms_px < 0.15
    kept = calibrate(views, PINHOLE.size, CalibrationOptions(drop_outliers=False))
    assert bad.name in kept.used_views and kept.outlier_views == (bad.name,)


def test_too_few_views_says_how_many_and_why() -> None:
    views = _views(PINHOLE, _poses(3, 5, 0.7, 0.15, CENTRE))
    with pytest.raises(InputError, match=r"only 3 of 5 views usable.*a\.png: no 9x6 chessboard found"):
        calibrate(views, PINHOLE.size, CalibrationOptions(),
                  rejected={"a.png": "no 9x6 chessboard found", "b.png": "no 9x6 chessboard found"})


def test_stereo_exact_from_projections() -> None:
    right = Camera(640, 480, 530.0, 528.0, 318.0, 236.0, distortion=(-0.2, 0.05, 0.0, 0.0, 0.0))
    cam1_from_cam0 = make_pose(so3_exp(np.array([0.01, -0.03, 0.005])), np.array([-0.12, 0.002, 0.004]))
    poses = _poses(10, 6, 0.9, 0.12, CENTRE)
    left_v = _views(PINHOLE, poses, prefix="l")
    right_v = _views(right, [cam1_from_cam0 @ p for p in poses], prefix="r")
    ls = DetectionSet(tuple(left_v), {}, PINHOLE.size)
    rs = DetectionSet(tuple(right_v), {}, right.size)
    s = calibrate_stereo([v.name for v in left_v], [v.name for v in right_v], ls, rs, CalibrationOptions())
    np.testing.assert_allclose(s.cam1_from_cam0, cam1_from_cam0, atol=1e-5)
    assert s.baseline_m == pytest.approx(np.linalg.norm(cam1_from_cam0[:3, 3]), rel=1e-5)
    assert s.epipolar_rms_px < 1e-3 and s.baseline_split_diff_pct < 1e-3
    c0, c1 = s.cameras()
    np.testing.assert_allclose(np.reshape(c0.cam1_from_cam0, (4, 4)), s.cam1_from_cam0)
    assert c1.fx == pytest.approx(right.fx, abs=1e-3)


def test_fisheye_stereo_exact_from_projections() -> None:
    right = Camera(960, 600, 229.0, 228.0, 478.0, 298.0, distortion=(0.02, -0.01, 0.004, -0.001),
                   model="fisheye")
    cam1_from_cam0 = make_pose(so3_exp(np.array([0.004, 0.006, -0.002])), np.array([-0.11, 0.0005, 0.001]))
    poses = _poses(14, 7, 0.5, 0.25, CENTRE)
    left_v = _views(FISHEYE, poses, prefix="l")
    right_v = _views(right, [cam1_from_cam0 @ p for p in poses], prefix="r")
    ls, rs = DetectionSet(tuple(left_v), {}, FISHEYE.size), DetectionSet(tuple(right_v), {}, right.size)
    s = calibrate_stereo([v.name for v in left_v], [v.name for v in right_v], ls, rs,
                         CalibrationOptions(model="fisheye"))
    np.testing.assert_allclose(s.cam1_from_cam0, cam1_from_cam0, atol=1e-5)
    assert s.epipolar_rms_px < 1e-3


# ----------------------------------------------------------------------------------------- rendered images
def _render_set(tmp: Path, spec_text: str, camera: Camera, n: int, seed: int, legacy: bool = False
                ) -> list[str]:
    spec = parse_board(spec_text, legacy=legacy)
    tex = board_texture(spec, px_per_square=64)
    centre = object_points(spec).mean(axis=0)
    paths = []
    for i, pose in enumerate(_poses(n, seed, 0.55, 0.1, centre)):
        img = render_view(tex, camera, pose)
        p = tmp / f"view{i:02d}.png"
        cv2.imwrite(str(p), img)
        paths.append(str(p))
    return paths


CHARUCO = "charuco:7x5:0.04:0.03:DICT_5X5_100"


def test_charuco_rendered_images_recover_intrinsics(tmp_path: Path) -> None:
    cam = Camera(640, 480, 500.0, 500.0, 318.0, 242.0, distortion=(-0.15, 0.03, 0.0, 0.0, 0.0))
    paths = _render_set(tmp_path, CHARUCO, cam, 10, 11)
    found = detect_views(paths, parse_board(CHARUCO))
    assert len(found.detections) >= 9, found.rejected
    r = calibrate(found.detections, found.image_size, CalibrationOptions(fix_k3=True, zero_tangent=True))
    assert r.rms_px < 0.15
    for k in ("fx", "fy"):
        assert getattr(r.camera, k) == pytest.approx(getattr(cam, k), rel=0.005)
    for k in ("cx", "cy"):
        assert getattr(r.camera, k) == pytest.approx(getattr(cam, k), abs=2.0)
    assert r.camera.distortion[0] == pytest.approx(-0.15, abs=0.02)


def test_charuco_legacy_pattern(tmp_path: Path) -> None:
    """An even-row board printed with the pre-4.6 pattern is only read correctly with the legacy option."""
    cam = Camera(640, 480, 500.0, 500.0, 320.0, 240.0)
    spec = "charuco:6x6:0.04:0.03:DICT_4X4_50"
    paths = _render_set(tmp_path, spec, cam, 2, 12, legacy=True)
    legacy = detect_views(paths, parse_board(spec, legacy=True))
    assert len(legacy.detections) == 2
    for d in legacy.detections:
        assert len(d.ids) >= 20
        np.testing.assert_allclose(d.image_points, _expected(cam, paths, d, spec, 12), atol=0.3)
    modern = detect_views(paths, parse_board(spec))
    assert sum(len(d.ids) for d in modern.detections) < sum(len(d.ids) for d in legacy.detections) / 2


def _expected(cam: Camera, paths: list[str], d: Detection, spec: str, seed: int) -> np.ndarray:
    centre = object_points(parse_board(spec)).mean(axis=0)
    pose = _poses(len(paths), seed, 0.55, 0.1, centre)[paths.index(d.name)]
    return cam.project(d.object_points @ pose[:3, :3].T + pose[:3, 3])


def test_chessboard_rendered_through_fisheye_detected_subpixel(tmp_path: Path) -> None:
    spec = "chessboard:9x6:0.03"
    paths = _render_set(tmp_path, spec, FISHEYE, 3, 13)
    found = detect_views(paths, parse_board(spec))
    assert len(found.detections) == 3, found.rejected
    for d in found.detections:
        truth = _expected(FISHEYE, paths, d, spec, 13)
        # a chessboard's corner order is only defined up to a 180 degree turn
        rms = min(np.sqrt(np.mean(np.sum((d.image_points - t) ** 2, axis=1))) for t in (truth, truth[::-1]))
        assert rms < 0.2  # strongly curved corners near the fisheye border: about 0.06-0.14 px


def test_board_free_images_are_listed(tmp_path: Path) -> None:
    paths = []
    for i in range(2):
        p = tmp_path / f"blank{i}.png"
        cv2.imwrite(str(p), np.random.default_rng(i).integers(0, 255, (120, 160), dtype=np.uint8))
        paths.append(str(p))
    found = detect_views(paths + [str(tmp_path / "missing.png")], BOARD)
    assert found.detections == ()
    assert found.rejected[paths[0]] == "no 9x6 chessboard found"
    assert found.rejected[str(tmp_path / "missing.png")] == "file not found"
