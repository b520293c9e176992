"""``vslam camera``: conversions between every pair of formats, field of view against closed forms, undistortion
of a rendered board against its ideal projection, and one-line errors for bad files."""

from __future__ import annotations

import math
from dataclasses import replace
from itertools import permutations
from pathlib import Path

import cv2
import numpy as np
import pytest

from vslam.calibration import formats
from vslam.calibration.boards import board_texture, object_points, parse_board, render_view
from vslam.calibration.camera_cli import ALL_FORMATS, detect_format, field_of_view, load_cameras
from vslam.calibration.detect import detect_chessboard
from vslam.camera import Camera
from vslam.cli import main as vslam_main
from vslam.transforms import make_pose, so3_exp

RADTAN4 = Camera(752, 480, 458.654321987654, 457.296123456789, 367.215987654321, 248.375123456789,
                 distortion=(-0.28340811, 0.07395907, 0.00019359, 1.76187114e-05))
FISHEYE = Camera(960, 600, 227.512345678901, 227.023456789012, 472.412345678901, 307.456789012345,
                 distortion=(0.012859899764153051, 0.0026610233, -0.0058712, 0.00125987), model="fisheye")
NAMES = {"vslam": "cam.yaml", "opencv": "cam_opencv.yml", "kalibr": "camchain.yaml", "ros": "camera_info.yaml",
         "orbslam3": "orb_settings.yaml"}


def _run(argv: list[str], capsys: pytest.CaptureFixture[str]) -> tuple[int, str, str]:
    code = vslam_main(["camera", *argv])
    out = capsys.readouterr()
    return code, out.out, out.err


def _params(cam: Camera) -> np.ndarray:
    """Size, K and the distortion padded to 8 (a trailing zero k3 is the same model: ROS writes 5)."""
    dist = list(cam.distortion) + [0.0] * (8 - len(cam.distortion))
    return np.array([cam.width, cam.height, cam.fx, cam.fy, cam.cx, cam.cy, *dist], dtype=float)


@pytest.mark.parametrize("cam", [RADTAN4, FISHEYE], ids=["radtan4", "fisheye"])
@pytest.mark.parametrize("src,dst", list(permutations(ALL_FORMATS, 2)))
def test_convert_round_trip_every_pair(tmp_path: Path, capsys: pytest.CaptureFixture[str], cam: Camera,
                                       src: str, dst: str) -> None:
    """src -> dst (format from the output's name) -> src again: the same camera to 1e-9."""
    a, b, back = tmp_path / ("a_" + NAMES[src]), tmp_path / ("b_" + NAMES[dst]), tmp_path / ("c_" + NAMES[src])
    formats.write_cameras(src, a, cam)
    assert detect_format(a) == src
    code, out, err = _run(["convert", str(a), str(b)], capsys)
    assert code == 0, err
    assert f"({src}) -> {dst}" in out and detect_format(b) == dst
    code, _, err = _run(["convert", str(b), str(back), "--to", src], capsys)
    assert code == 0, err
    for path in (b, back):
        (got,) = load_cameras(path)
        assert got.model == cam.model
        np.testing.assert_allclose(_params(got), _params(cam), rtol=0, atol=1e-9)


@pytest.mark.parametrize("fmt", ["opencv", "kalibr", "orbslam3", "vslam"])
def test_convert_stereo(tmp_path: Path, capsys: pytest.CaptureFixture[str], fmt: str) -> None:
    pose = make_pose(so3_exp(np.array([0.01, -0.02, 0.003])), np.array([-0.11, 0.001, 0.002]))
    cam0 = replace(RADTAN4, cam1_from_cam0=tuple(pose.ravel()))
    cam1 = replace(RADTAN4, fx=460.1, cx=370.0)
    src = tmp_path / "stereo_camchain.yaml"
    formats.write_kalibr(src, cam0, cam1)
    code, out, err = _run(["convert", str(src), str(tmp_path / "out.yaml"), "--to", fmt], capsys)
    assert code == 0 and "stereo pair" in out, err
    c0, c1 = load_cameras(tmp_path / "out.yaml")
    np.testing.assert_allclose(_params(c1), _params(cam1), atol=1e-9)
    np.testing.assert_allclose(np.reshape(c0.cam1_from_cam0, (4, 4)), pose, atol=1e-9)


def test_field_of_view_closed_forms() -> None:
    pin = Camera(640, 480, 500.0, 400.0, 300.0, 250.0)
    fov = field_of_view(pin)
    assert fov["horizontal"] == pytest.approx(math.degrees(math.atan(300.5 / 500) + math.atan(339.5 / 500)))
    assert fov["vertical"] == pytest.approx(math.degrees(math.atan(250.5 / 400) + math.atan(229.5 / 400)))
    diag = math.atan(math.hypot(300.5 / 500, 250.5 / 400)) + math.atan(math.hypot(339.5 / 500, 229.5 / 400))
    assert fov["diagonal"] == pytest.approx(math.degrees(diag))
    # equidistant fisheye without distortion: angle = radius / f, so the horizontal field is width / fx
    fish = Camera(960, 600, 300.0, 300.0, 479.5, 299.5, distortion=(0.0, 0.0, 0.0, 0.0), model="fisheye")
    assert field_of_view(fish)["horizontal"] == pytest.approx(math.degrees(960 / 300.0), rel=1e-9)  # 183 deg
    assert field_of_view(fish)["vertical"] == pytest.approx(math.degrees(600 / 300.0), rel=1e-9)
    # with distortion: the angle theta whose theta (1 + k1 theta^2 + ...) is the normalised radius
    fk = replace(fish, distortion=(0.05, -0.01, 0.002, 0.0))
    t = 1.2
    theta_d = t * (1 + 0.05 * t**2 - 0.01 * t**4 + 0.002 * t**6)
    edge = replace(fk, fx=480.0 / theta_d)  # the edges 480 px left and right of cx = 479.5
    assert field_of_view(edge)["horizontal"] == pytest.approx(math.degrees(2 * t), rel=1e-6)


def test_show_prints_parameters_and_writes_figure(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    path = tmp_path / "cam.yaml"
    RADTAN4.save(path)
    code, out, err = _run(["show", str(path), "--figure", str(tmp_path / "fig.png")], capsys)
    assert code == 0, err
    fov = field_of_view(RADTAN4)
    assert f"horizontal {fov['horizontal']:.2f} deg" in out and "fx 458.654" in out
    assert (tmp_path / "fig.png").stat().st_size > 10000


def test_undistort_straightens_a_rendered_board(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    """A board rendered through a distorted camera, undistorted: its corners sit where the distortion-free
    camera with the same K projects them."""
    cam = Camera(640, 480, 420.0, 420.0, 322.0, 238.0, distortion=(-0.3, 0.1, 0.0005, -0.0003, -0.01))
    spec = parse_board("chessboard:9x6:0.03")
    pose = make_pose(so3_exp(np.array([0.15, -0.2, 0.05])), np.array([-0.13, -0.08, 0.38]))
    img = render_view(board_texture(spec), cam, pose, supersample=3)
    cv2.imwrite(str(tmp_path / "view.png"), img)
    cam.save(tmp_path / "cam.yaml")
    code, _, err = _run(["undistort", str(tmp_path / "cam.yaml"), str(tmp_path / "view.png"), "--out",
                         str(tmp_path / "und")], capsys)
    assert code == 0, err
    out = cv2.imread(str(tmp_path / "und" / "view.png"), cv2.IMREAD_GRAYSCALE)
    pts = object_points(spec) @ pose[:3, :3].T + pose[:3, 3]
    ideal = replace(cam, distortion=()).project(pts)
    found = detect_chessboard(out, spec)
    assert not isinstance(found, str)
    if np.linalg.norm(found[0] - ideal[0]) > np.linalg.norm(found[-1] - ideal[0]):
        found = found[::-1]
    assert np.abs(found - ideal).max() < 0.3
    raw = detect_chessboard(img, spec)
    assert not isinstance(raw, str)
    assert max(np.abs(raw - ideal).max(), np.abs(raw[::-1] - ideal).max()) > 5.0  # the distortion was there


def test_bad_files_one_line_exit_2(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    unknown = tmp_path / "notes.yaml"
    unknown.write_text("hello: world\n")
    binary = tmp_path / "image.yaml"
    binary.write_bytes(bytes(range(256)))
    no_cy = tmp_path / "no_cy.yaml"
    no_cy.write_text("model: pinhole\nwidth: 640\nheight: 480\nfx: 500\nfy: 500\ncx: 320\n")
    no_intr = tmp_path / "chain_camchain.yaml"
    no_intr.write_text("cam0: {camera_model: pinhole, distortion_model: radtan, resolution: [640, 480]}\n")
    stereo = tmp_path / "stereo.yml"
    formats.write_opencv(stereo, replace(RADTAN4, cam1_from_cam0=tuple(np.eye(4).ravel())), RADTAN4)
    cases = [
        (["show", str(unknown)], "notes.yaml: unknown camera file format"),
        (["convert", str(binary), str(tmp_path / "o.yaml")], "image.yaml: not a camera file"),
        (["show", str(no_cy)], "no_cy.yaml: camera file is missing key(s): cy"),
        (["convert", str(no_intr), str(tmp_path / "o.yaml")], "chain_camchain.yaml: cam0: bad or missing entry"),
        (["undistort", str(stereo), "x.png", "--out", str(tmp_path / "u")], "stereo.yml: a stereo file"),
        (["show", str(tmp_path / "none.yaml")], "none.yaml: camera file not found"),
        (["convert", str(no_cy.with_name("x.yaml")), str(tmp_path / "o.txt")], "not found"),
    ]
    RADTAN4.save(tmp_path / "x.yaml")
    cases[-1] = (["convert", str(tmp_path / "x.yaml"), str(tmp_path / "o.txt")], "o.txt: cannot tell the format")
    for argv, needle in cases:
        code, _, err = _run(argv, capsys)
        assert code == 2, argv
        assert needle in err and len(err.strip().splitlines()) == 1, (argv, err)
    RADTAN4.save(tmp_path / "ok.yaml")
    code, _, err = _run(["undistort", str(tmp_path / "ok.yaml"), str(tmp_path / "missing.png"), "--out",
                         str(tmp_path / "u")], capsys)
    assert code == 2 and "missing.png: image not found" in err
