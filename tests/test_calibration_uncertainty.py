"""Projection uncertainty: the parameter covariance against OpenCV's own deviations, the projection deviation
against a Monte Carlo of noisy calibrations, and the real Ximea set losing the views of one image corner."""

from __future__ import annotations

import logging
from pathlib import Path

import numpy as np
import pytest

from vslam.calibration.boards import object_points, parse_board
from vslam.calibration.calibrate import CalibrationOptions, calibrate
from vslam.calibration.detect import Detection, DetectionSet, detect_views
from vslam.calibration.uncertainty import (
    CORNERS,
    parameter_covariance,
    projection_std,
    uncertainty_map,
    uncertainty_warnings,
)
from vslam.camera import Camera
from vslam.cli import main as vslam_main
from vslam.transforms import make_pose, so3_exp

DATA = Path(__file__).resolve().parents[1].parent / "shared" / "data"
XIMEA = DATA / "calib_stereo_ximea_9x6"
BOARD = "chessboard:9x6:0.025"
needs_data = pytest.mark.skipif(not XIMEA.is_dir(), reason="needs ../shared/data")


@pytest.fixture(scope="module")
def ximea() -> DetectionSet:
    return detect_views([str(XIMEA / f"left{i:02d}.jpg") for i in range(1, 26)], parse_board(BOARD))


@needs_data
@pytest.mark.parametrize("options", [CalibrationOptions(), CalibrationOptions(fix_aspect_ratio=True, fix_k3=True),
                                     CalibrationOptions(zero_tangent=True, fix_principal_point=True)])
def test_covariance_matches_opencv_deviations(ximea: DetectionSet, options: CalibrationOptions) -> None:
    """The marginal deviations of the intrinsics equal calibrateCameraExtended's (its own Jacobian).

    Not for the rational model: its coefficients are nearly degenerate there (deviations of hundreds) and
    OpenCV's deviations come out smaller than sigma^2 (J^T J)^-1 gives."""
    r = calibrate(ximea.detections, ximea.image_size, options)
    cov, names, sigma, _ = parameter_covariance(r, ximea.detections)
    std = dict(zip(names, np.sqrt(np.diag(cov)[: len(names)]), strict=True))
    if "f" in std:
        std["fy"] = std["f"]
    for k, v in std.items():
        if k != "f":
            assert v == pytest.approx(r.std_intrinsics[k], rel=1e-4), k
    n = sum(len(r.residuals[v]) for v in r.used_views)
    assert sigma == pytest.approx(r.rms_px * np.sqrt(n / (2 * n - cov.shape[0])), rel=1e-9)


PINHOLE = Camera(640, 480, 520.0, 515.0, 322.5, 241.0, distortion=(-0.25, 0.08, 0.001, -0.0005, 0.0))
SYN_BOARD = parse_board("chessboard:9x6:0.03")


def _poses(n: int, seed: int) -> list[np.ndarray]:
    rng = np.random.default_rng(seed)
    centre = object_points(SYN_BOARD).mean(axis=0)
    out = []
    for _ in range(n):
        rot = so3_exp(np.array([rng.uniform(-0.5, 0.5), rng.uniform(-0.5, 0.5), rng.uniform(-0.3, 0.3)]))
        target = np.array([rng.uniform(-0.12, 0.12), rng.uniform(-0.08, 0.08), rng.uniform(0.45, 0.65)])
        out.append(make_pose(rot, target - rot @ centre))
    return out


def _views(poses: list[np.ndarray], noise: float, rng: np.random.Generator) -> list[Detection]:
    obj = object_points(SYN_BOARD)
    views = []
    for i, pose in enumerate(poses):
        pix = PINHOLE.project(obj @ pose[:3, :3].T + pose[:3, 3])
        views.append(Detection(f"v{i:02d}", pix + rng.normal(0, noise, pix.shape), obj, np.arange(len(obj))))
    return views


def test_projection_std_matches_monte_carlo() -> None:
    """The predicted deviation of the projection of a point fixed to the boards equals the spread of that
    projection over many calibrations from independently noisy corners (within the Monte Carlo's own error)."""
    poses = _poses(10, seed=3)
    rng = np.random.default_rng(7)
    opts = CalibrationOptions(drop_outliers=False)
    pixels = np.array([[319.5, 239.5], [110.0, 80.0], [540.0, 420.0], [90.0, 400.0]])
    distance = 2.0
    points = distance * PINHOLE.unproject(pixels)  # in the true camera frame
    board_pts = [(points - pose[:3, 3]) @ pose[:3, :3] for pose in poses]  # the same points in every board frame
    trials = []
    predicted = None
    for k in range(60):
        views = _views(poses, 0.3, rng)
        r = calibrate(views, PINHOLE.size, opts)
        if predicted is None:
            predicted = projection_std(r, views, pixels, distance)
        est = [r.cam_from_board[v.name] for v in views]
        mean = np.mean([b @ e[:3, :3].T + e[:3, 3] for b, e in zip(board_pts, est, strict=True)], axis=0)
        trials.append(r.camera.project(mean))
        if k == 0:
            assert r.rms_px == pytest.approx(0.3 * np.sqrt(2), rel=0.15)
    q = np.array(trials)  # (trials, points, 2)
    empirical = np.array([np.sqrt(np.linalg.eigvalsh(np.cov(q[:, j].T))[-1]) for j in range(len(pixels))])
    assert predicted is not None
    # 60 samples estimate a deviation to about 1 / sqrt(2 * 60) = 9 %; allow 3 such errors
    np.testing.assert_allclose(predicted, empirical, rtol=0.27)
    assert predicted[0] < predicted[1:].min()  # the centre is the best-known part of the image


@needs_data
def test_dropping_a_corner_grows_its_uncertainty(ximea: DetectionSet, caplog: pytest.LogCaptureFixture,
                                                 capsys: pytest.CaptureFixture[str], tmp_path: Path) -> None:
    """Without the views that put corners in the top-left ninth of the image, the uncertainty there grows
    more than 2x, the top-left corner becomes the worst and the warning names it."""
    w, h = ximea.image_size
    full = calibrate(ximea.detections, ximea.image_size)
    before = uncertainty_map(full, ximea.detections)
    covers = [v for v in ximea.detections
              if np.any((v.image_points[:, 0] < w / 3) & (v.image_points[:, 1] < h / 3))]
    keep = [v for v in ximea.detections if v not in covers]
    assert len(covers) == 8 and len(keep) == 17
    reduced = calibrate(keep, ximea.image_size)
    after = uncertainty_map(reduced, keep)
    growth = after.corners_px["top-left corner"] / before.corners_px["top-left corner"]
    assert growth > 2.0, growth
    assert after.worst_corner == "top-left corner" and after.worst_corner_px > 1.0
    assert "top-left corner" in uncertainty_warnings(after)[0]
    assert set(after.corners_px) == set(CORNERS)
    # the map: a share of the image under 0.5 px that shrinks, a centre that stays well known
    assert after.share_under_half_px < before.share_under_half_px
    assert after.centre_px < 0.5
    # the CLI logs the warning and writes the numbers to the camera file
    with caplog.at_level(logging.WARNING):
        code = vslam_main(["calibrate", *[v.name for v in keep], "--board", BOARD, "--out",
                           str(tmp_path / "c.yaml")])
    assert code == 0, capsys.readouterr().err
    warned = [r.getMessage() for r in caplog.records if r.levelno == logging.WARNING]
    assert any("top-left corner" in m and "add views" in m for m in warned), warned
    section = Camera.load(tmp_path / "c.yaml").extra["report"]["uncertainty"]
    assert section["worst_corner"] == "top-left corner"
    assert section["worst_corner_px"] == pytest.approx(after.worst_corner_px, abs=1e-4)


@needs_data
def test_distance_and_through_boards(ximea: DetectionSet) -> None:
    """Points at the boards' own distance are better known than far ones; the intrinsics alone (the ray
    without the boards' frames) give a larger deviation at the centre, the same at every distance."""
    r = calibrate(ximea.detections, ximea.image_size)
    near = uncertainty_map(r, ximea.detections, distance=0.5, columns=16)
    far = uncertainty_map(r, ximea.detections, distance=50.0, columns=16)
    assert near.centre_px < far.centre_px
    ray_a = uncertainty_map(r, ximea.detections, distance=0.5, columns=16, through_boards=False)
    ray_b = uncertainty_map(r, ximea.detections, distance=50.0, columns=16, through_boards=False)
    np.testing.assert_allclose(ray_a.std_px, ray_b.std_px, rtol=1e-6)
    assert ray_a.centre_px > far.centre_px
