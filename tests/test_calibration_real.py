"""Calibration acceptance on the real chessboard sets in ../shared/data, against OpenCV's references.

Detections are made once per module (module-scoped fixture); every test below reuses them.
"""

from __future__ import annotations

import sys
from pathlib import Path

import numpy as np
import pytest

from vslam.calibration.boards import parse_board
from vslam.calibration.calibrate import CalibrationOptions, calibrate, split_half
from vslam.calibration.detect import DetectionSet, detect_views
from vslam.calibration.formats import read_opencv
from vslam.calibration.stereo import calibrate_stereo
from vslam.camera import Camera
from vslam.cli import main as vslam_main

DATA = Path(__file__).resolve().parents[1].parent / "shared" / "data"
pytestmark = pytest.mark.skipif(not DATA.is_dir(), reason="needs ../shared/data")

OPENCV = DATA / "calib_opencv_stereo_9x6"
XIMEA = DATA / "calib_stereo_ximea_9x6"
FISH = DATA / "calib_fisheye_stereo_9x6" / "imgs"
BOARD_25 = "chessboard:9x6:0.025"
BOARD_FISH = "chessboard:9x6:0.02423"


def _pairs(folder: Path, count: range) -> tuple[list[str], list[str]]:
    left = [str(folder / f"left{i:02d}.jpg") for i in count if (folder / f"left{i:02d}.jpg").is_file()]
    return left, [p.replace("/left", "/right") for p in left]


class Sets:
    """Paths and detections of the three real sets, made once."""

    def __init__(self) -> None:
        self.opencv = _pairs(OPENCV, range(1, 15))
        self.ximea = _pairs(XIMEA, range(1, 26))
        fl = [str(FISH / f"left{i}.jpg") for i in range(1, 30)]
        self.fish = (fl, [p.replace("/left", "/right") for p in fl])
        b25, bf = parse_board(BOARD_25), parse_board(BOARD_FISH)
        self.det: dict[str, DetectionSet] = {}
        for name, (left, right), board in (("opencv", self.opencv, b25), ("ximea", self.ximea, b25),
                                           ("fish", self.fish, bf)):
            self.det[name + "_l"] = detect_views(left, board)
            self.det[name + "_r"] = detect_views(right, board)
        # OpenCV's calibration sample refines corners with a fixed 11 px half-window
        self.det["opencv_l_win11"] = detect_views(self.opencv[0], b25, subpix_window=11)


@pytest.fixture(scope="module")
def sets() -> Sets:
    return Sets()


def _pct(value: float, ref: float) -> float:
    return abs(value - ref) / ref * 100.0


REF = read_opencv(OPENCV / "left_intrinsics.yml")[0] if DATA.is_dir() else None


def test_all_boards_detected(sets: Sets) -> None:
    for name, n in (("opencv", 13), ("ximea", 25), ("fish", 29)):
        for side in ("_l", "_r"):
            assert len(sets.det[name + side].detections) == n, sets.det[name + side].rejected


def test_opencv_left_reproduces_opencv_reference(sets: Sets) -> None:
    """Same model, flags, views and corner refinement as left_intrinsics.yml: within 0.5 %, RMS <= 0.45."""
    d = sets.det["opencv_l_win11"]
    r = calibrate(d.detections, d.image_size, CalibrationOptions(fix_aspect_ratio=True, drop_outliers=False))
    assert REF is not None
    for k in ("fx", "fy", "cx", "cy"):
        assert _pct(getattr(r.camera, k), getattr(REF, k)) < 0.5, k
    assert r.rms_px <= 0.45
    assert r.camera.fx == r.camera.fy
    assert r.std_intrinsics["fx"] == pytest.approx(r.std_intrinsics["fy"])
    # the reference's worst view (left02, 1.18 px there) is flagged
    assert [Path(n).name for n in r.outlier_views] == ["left02.jpg"]


def test_opencv_left_default_pipeline(sets: Sets) -> None:
    """With spacing-sized corner windows left02 is no outlier and the RMS halves; fx stays within 0.5 %."""
    d = sets.det["opencv_l"]
    r = calibrate(d.detections, d.image_size, CalibrationOptions(fix_aspect_ratio=True))
    assert REF is not None
    assert r.rms_px <= 0.25 and r.outlier_views == () and len(r.used_views) == 13
    assert max(r.per_view_rms.values()) < 0.3
    assert _pct(r.camera.fx, REF.fx) < 0.5
    for k in ("cx", "cy"):  # the reference's cy is pulled by left02's biased corners (0.67 % here)
        assert _pct(getattr(r.camera, k), getattr(REF, k)) < 1.0, k


def test_opencv_stereo(sets: Sets) -> None:
    left, right = sets.opencv
    s = calibrate_stereo(left, right, sets.det["opencv_l"], sets.det["opencv_r"],
                         CalibrationOptions(fix_aspect_ratio=True))
    assert len(s.pairs) == 13
    assert s.baseline_split_diff_pct < 1.0
    assert s.epipolar_rms_px <= 0.5
    assert 0.08 < s.baseline_m < 0.09  # OpenCV's stereo sample rig: about 83 mm with 25 mm squares
    assert s.cam1_from_cam0[0, 3] < 0  # camera 0 (left) is at -x in the right camera


@pytest.mark.parametrize("rational", [False, True])
def test_ximea_split_half_within_3_sigma(sets: Sets, rational: bool) -> None:
    ref0, ref1 = read_opencv(XIMEA / "intrinsics.yml", size=(640, 512))
    for side, ref in (("_l", ref0), ("_r", ref1)):
        d = sets.det["ximea" + side]
        r = calibrate(d.detections, d.image_size, CalibrationOptions(rational=rational))
        assert len(r.camera.distortion) == (8 if rational else 5)
        assert r.rms_px < 0.25
        assert _pct(r.camera.fx, ref.fx) < 1.0  # reference: equal focal lengths, fixed, both cameras
        check = split_half(r, d.detections)
        assert check.within_3_sigma, (side, check.sigmas)


def test_ximea_stereo(sets: Sets) -> None:
    left, right = sets.ximea
    s = calibrate_stereo(left, right, sets.det["ximea_l"], sets.det["ximea_r"],
                         CalibrationOptions(rational=True))
    assert s.epipolar_rms_px < 0.3 and s.baseline_split_diff_pct < 1.0
    ref_t = np.array([91.204379214855877, -2.6467940379585433, 12.201294785624963])  # unknown unit
    cos = float(s.cam1_from_cam0[:3, 3] @ ref_t / (s.baseline_m * np.linalg.norm(ref_t)))
    assert cos > 0.999  # same baseline direction as OpenCV's stereo_calib output


def test_fisheye_split_half_within_3_sigma(sets: Sets) -> None:
    ref0, ref1 = read_opencv(DATA / "calib_fisheye_stereo_9x6" / "mystereocalib_reference.yml",
                             model="fisheye", size=(960, 600))
    for side, ref in (("_l", ref0), ("_r", ref1)):
        d = sets.det["fish" + side]
        r = calibrate(d.detections, d.image_size, CalibrationOptions(model="fisheye"))
        assert r.camera.model == "fisheye" and r.rms_px < 0.3
        for k in ("fx", "fy"):
            assert _pct(getattr(r.camera, k), getattr(ref, k)) < 1.5, (side, k)
        check = split_half(r, d.detections)
        assert check.within_3_sigma, (side, check.sigmas)
        assert check.max_projection_diff_covered_px < 2.0


def test_fisheye_stereo(sets: Sets) -> None:
    left, right = sets.fish
    s = calibrate_stereo(left, right, sets.det["fish_l"], sets.det["fish_r"],
                         CalibrationOptions(model="fisheye"))
    assert s.baseline_m == pytest.approx(0.110, rel=0.02)  # the reference's baseline
    assert s.baseline_split_diff_pct < 1.0
    assert s.epipolar_rms_px < 1.0


# ------------------------------------------------------------------------------------------------ the CLI
def _run(argv: list[str], capsys: pytest.CaptureFixture[str]) -> tuple[int, str, str]:
    code = vslam_main(["calibrate", *argv])
    out = capsys.readouterr()
    return code, out.out, out.err


def test_cli_mono_writes_camera_and_report(sets: Sets, tmp_path: Path, capsys: pytest.CaptureFixture[str]
                                           ) -> None:
    left = sets.opencv[0]
    code, out, err = _run([*left, "--board", BOARD_25, "--fix-aspect-ratio", "--out",
                           str(tmp_path / "c.yaml"),
                           "--report", str(tmp_path / "rep"), "--export", f"kalibr:{tmp_path / 'k.yaml'}"],
                          capsys)
    assert code == 2 and "Kalibr's radtan" in err  # k3 is estimated: Kalibr cannot hold it
    code, out, err = _run([*left, "--board", BOARD_25, "--fix-aspect-ratio", "--fix-k3", "--out",
                           str(tmp_path / "c.yaml"), "--report", str(tmp_path / "rep"), "--export",
                           f"kalibr:{tmp_path / 'k.yaml'}"], capsys)
    assert code == 0, err
    cam = Camera.load(tmp_path / "c.yaml")
    assert cam.model == "pinhole" and cam.fx == pytest.approx(533.0, rel=0.01)
    report = (tmp_path / "rep" / "report.md").read_text()
    for needle in ("RMS reprojection error", "| fx |", "Split-half cross-check", "sigma_diff", "left02.jpg"):
        assert needle in report
    for png in ("camera_coverage.png", "camera_residuals.png", "camera_per_view.png"):
        assert (tmp_path / "rep" / png).stat().st_size > 5000
    assert "13 of 13 views used" in out


def test_cli_stereo(sets: Sets, tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    left, right = sets.opencv
    code, out, err = _run(["--stereo", *left, "--right", *right, "--board", BOARD_25, "--fix-aspect-ratio",
                           "--out", str(tmp_path / "s.yaml"), "--report", str(tmp_path / "rep")], capsys)
    assert code == 0, err
    cam0 = Camera.load(tmp_path / "s.yaml")
    assert cam0.cam1_from_cam0 is not None
    assert np.linalg.norm(np.reshape(cam0.cam1_from_cam0, (4, 4))[:3, 3]) == pytest.approx(0.0833, rel=0.01)
    assert Camera.load(tmp_path / "s_right.yaml").fx > 500
    assert "Epipolar error RMS" in (tmp_path / "rep" / "report.md").read_text()
    assert "baseline" in out


def _teddy(n: int) -> list[str]:
    return [str(p) for p in sorted((DATA / "tum_fr3_teddy" / "rgb").glob("*.png"))[:n]]


def test_cli_no_board_in_any_image(capsys: pytest.CaptureFixture[str], tmp_path: Path) -> None:
    code, _, err = _run([*_teddy(3), "--board", BOARD_25, "--out", str(tmp_path / "c.yaml")], capsys)
    assert code == 2
    assert "0 of 3 images usable" in err and "no 9x6 chessboard found" in err
    assert not (tmp_path / "c.yaml").exists()


def test_cli_wrong_board_size(sets: Sets, capsys: pytest.CaptureFixture[str], tmp_path: Path) -> None:
    code, _, err = _run([*sets.opencv[0][:4], "--board", "chessboard:8x6:0.025", "--out",
                         str(tmp_path / "c.yaml")], capsys)
    assert code == 2 and "0 of 4 images usable" in err and "more than 8x6 inner corners" in err


def test_cli_too_few_views(sets: Sets, capsys: pytest.CaptureFixture[str], tmp_path: Path) -> None:
    code, _, err = _run([*sets.opencv[0][:4], *_teddy(2), "--board", BOARD_25, "--out",
                         str(tmp_path / "c.yaml")],
                        capsys)
    assert code == 2
    assert "only 4 of 6 views usable, need at least 5" in err
    assert "no 9x6 chessboard found" in err and ".png" in err


def test_cli_bad_board_spec(capsys: pytest.CaptureFixture[str]) -> None:
    code, _, err = _run(["x.png", "--board", "chessboard:9x6"], capsys)
    assert code == 2 and "--board" in err and len(err.strip().splitlines()) == 1


if __name__ == "__main__":  # pragma: no cover
    sys.exit(pytest.main([__file__, "-q"]))
