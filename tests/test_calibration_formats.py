"""Camera files in other tools' formats: round trips, OpenCV's own reference files, unrepresentable models."""

from __future__ import annotations

from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest

from vslam.calibration import formats
from vslam.camera import Camera
from vslam.errors import InputError
from vslam.transforms import make_pose, so3_exp

DATA = Path(__file__).resolve().parents[1].parent / "shared" / "data"
POSE = make_pose(so3_exp(np.array([0.01, -0.02, 0.003])), np.array([-0.11, 0.001, 0.002]))
RADTAN4 = Camera(752, 480, 458.654, 457.296, 367.215, 248.375, distortion=(-0.2834, 0.0739, 0.0002, 1.8e-05))
RADTAN5 = replace(RADTAN4, distortion=(-0.2834, 0.0739, 0.0002, 1.8e-05, 0.01))
RATIONAL = replace(RADTAN4, distortion=(-0.05, 0.07, 0.001, 0.0, -0.14, 0.01, 0.0, -0.14))
FISHEYE = Camera(960, 600, 227.5, 227.0, 472.4, 307.4, distortion=(0.0129, 0.0027, -0.0059, 0.0013),
                 model="fisheye")
RIGHT = replace(RADTAN4, fx=460.1, cx=370.0)


def _same(a: Camera, b: Camera) -> None:
    assert (a.model, a.width, a.height) == (b.model, b.width, b.height)
    np.testing.assert_allclose([a.fx, a.fy, a.cx, a.cy], [b.fx, b.fy, b.cx, b.cy], rtol=1e-6)
    n = max(len(a.distortion), len(b.distortion))
    np.testing.assert_allclose(list(a.distortion) + [0] * (n - len(a.distortion)),
                               list(b.distortion) + [0] * (n - len(b.distortion)), atol=1e-9)


CASES = {
    "opencv": [RADTAN5, RATIONAL, FISHEYE],
    "kalibr": [RADTAN4, FISHEYE],
    "ros": [RADTAN5, RATIONAL, FISHEYE],
    "orbslam3": [RADTAN4, RADTAN5, FISHEYE],
}


@pytest.mark.parametrize("fmt,cam", [(f, c) for f, cams in CASES.items() for c in cams])
def test_mono_round_trip(tmp_path: Path, fmt: str, cam: Camera) -> None:
    path = tmp_path / "cam.yaml"
    formats.write_cameras(fmt, path, cam)
    back = formats.read_cameras(fmt, path)
    assert len(back) == 1
    _same(back[0], cam)


@pytest.mark.parametrize("fmt", ["opencv", "kalibr", "orbslam3"])
@pytest.mark.parametrize("cam", [RADTAN4, FISHEYE])
def test_stereo_round_trip(tmp_path: Path, fmt: str, cam: Camera) -> None:
    cam0 = replace(cam, cam1_from_cam0=tuple(POSE.ravel()))
    cam1 = replace(cam, fx=cam.fx + 2.0, cy=cam.cy - 1.0)
    path = tmp_path / "stereo.yaml"
    formats.write_cameras(fmt, path, cam0, cam1)
    c0, c1 = formats.read_cameras(fmt, path)
    _same(c0, cam0)
    _same(c1, cam1)
    atol = 1e-6 if fmt != "orbslam3" else 1e-12
    np.testing.assert_allclose(np.reshape(c0.cam1_from_cam0, (4, 4)), POSE, atol=atol)


def test_ros_stereo_writes_one_file_per_camera(tmp_path: Path) -> None:
    cam0 = replace(RADTAN5, cam1_from_cam0=tuple(POSE.ravel()))
    files = formats.write_cameras("ros", tmp_path / "left.yaml", cam0, RIGHT)
    assert [f.name for f in files] == ["left.yaml", "left_right.yaml"]
    _same(formats.read_ros(files[1])[0], RIGHT)


def test_orbslam3_t_c1_c2_is_pose_of_camera2_in_camera1(tmp_path: Path) -> None:
    cam0 = replace(RADTAN4, cam1_from_cam0=tuple(POSE.ravel()))
    formats.write_orbslam3(tmp_path / "s.yaml", cam0, RIGHT)
    text = (tmp_path / "s.yaml").read_text()
    data = [float(v) for v in text.split("data: [")[1].split("]")[0].split(",")]
    t12 = np.reshape(data, (4, 4))
    np.testing.assert_allclose(t12 @ POSE, np.eye(4), atol=1e-12)
    assert 'Camera.type: "PinHole"' in text and text.startswith("%YAML:1.0")


def test_unrepresentable_models_raise(tmp_path: Path) -> None:
    with pytest.raises(InputError, match="--fix-k3"):
        formats.write_kalibr(tmp_path / "k.yaml", RADTAN5)
    with pytest.raises(InputError, match="at most 5"):
        formats.write_orbslam3(tmp_path / "o.yaml", RATIONAL)
    with pytest.raises(InputError, match="unknown camera file format"):
        formats.write_cameras("colmap", tmp_path / "x", RADTAN4)
    with pytest.raises(InputError, match="cam1_from_cam0"):
        formats.write_opencv(tmp_path / "x.yml", RADTAN4, RIGHT)


def test_bad_files_raise_input_error(tmp_path: Path) -> None:
    p = tmp_path / "bad.yaml"
    p.write_text("cam0: {camera_model: omni, intrinsics: [1, 2, 3, 4], resolution: [10, 10]}\n")
    with pytest.raises(InputError, match="omni"):
        formats.read_kalibr(p)
    p.write_text("image_width: 640\n")
    with pytest.raises(InputError, match="ROS"):
        formats.read_ros(p)
    with pytest.raises(InputError, match="not found"):
        formats.read_opencv(tmp_path / "none.yml")


@pytest.mark.skipif(not DATA.is_dir(), reason="needs ../shared/data")
def test_reads_opencv_reference_files() -> None:
    (left,) = formats.read_opencv(DATA / "calib_opencv_stereo_9x6" / "left_intrinsics.yml")
    assert (left.width, left.height) == (640, 480)
    assert left.fx == pytest.approx(535.91573396163199) and left.cy == pytest.approx(235.57082909788173)
    assert left.distortion[0] == pytest.approx(-0.26637260909660682) and len(left.distortion) == 5
    m1, m2 = formats.read_opencv(DATA / "calib_stereo_ximea_9x6" / "intrinsics.yml", size=(640, 512))
    assert m1.fx == pytest.approx(518.05160946433762) and len(m1.distortion) == 8  # rational, zeros trimmed
    assert m2.cx == pytest.approx(327.59438060833475)
    with pytest.raises(InputError, match="image size"):
        formats.read_opencv(DATA / "calib_stereo_ximea_9x6" / "intrinsics.yml")
    f0, f1 = formats.read_opencv(DATA / "calib_fisheye_stereo_9x6" / "mystereocalib_reference.yml",
                                 model="fisheye", size=(960, 600))
    assert f0.model == "fisheye" and f0.distortion[0] == pytest.approx(0.012859899764153051)
    pose = np.reshape(f0.cam1_from_cam0, (4, 4))
    assert np.linalg.norm(pose[:3, 3]) == pytest.approx(0.110, abs=0.001)
    assert f1.fx == pytest.approx(226.8582542842548)
