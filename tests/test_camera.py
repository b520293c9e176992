"""Camera model: projection against OpenCV, undistortion round trips, YAML files."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from vslam.camera import Camera
from vslam.errors import InputError

RADTAN = Camera(640, 480, 458.654, 457.296, 367.215, 248.375,
                distortion=(-0.28340811, 0.07395907, 0.00019359, 1.76187114e-05, 0.0))
FISHEYE = Camera(960, 600, 227.5, 227.0, 472.4, 307.4, distortion=(0.01286, 0.00266, -0.00587, 0.00126),
                 model="fisheye")


def _points(n: int = 200, seed: int = 0) -> np.ndarray:
    rng = np.random.default_rng(seed)
    xy = rng.uniform(-0.6, 0.6, (n, 2))
    z = rng.uniform(0.5, 10.0, n)
    return np.column_stack([xy * z[:, None], z])


def test_pinhole_projection_matches_opencv() -> None:
    p = _points()
    ours = RADTAN.project(p)
    ref, _ = cv2.projectPoints(p, np.zeros(3), np.zeros(3), RADTAN.K, RADTAN.dist_coeffs)
    np.testing.assert_allclose(ours, ref.reshape(-1, 2), atol=1e-9)


def test_fisheye_projection_matches_opencv() -> None:
    p = _points()
    ours = FISHEYE.project(p)
    ref, _ = cv2.fisheye.projectPoints(p.reshape(-1, 1, 3), np.zeros(3), np.zeros(3), FISHEYE.K,
                                       FISHEYE.dist_coeffs)
    np.testing.assert_allclose(ours, ref.reshape(-1, 2), atol=1e-9)


@pytest.mark.parametrize("cam", [RADTAN, FISHEYE, Camera(640, 480, 500, 500, 320, 240)])
def test_unproject_inverts_project(cam: Camera) -> None:
    p = _points(seed=1)
    rays = cam.unproject(cam.project(p))
    expected = p / np.linalg.norm(p, axis=1, keepdims=True)
    np.testing.assert_allclose(rays, expected, atol=1e-8)


def test_yaml_round_trip(tmp_path) -> None:
    cam = Camera(640, 480, 535.4, 539.2, 320.1, 247.6, distortion=(0.1, -0.2, 0.001, 0.002, 0.05), fps=30.0,
                 depth_scale=5000.0)
    path = tmp_path / "cam.yaml"
    cam.save(path)
    assert Camera.load(path) == cam


def test_missing_key_names_file_and_key(tmp_path) -> None:
    path = tmp_path / "bad.yaml"
    path.write_text("model: pinhole\nwidth: 640\nheight: 480\nfx: 500\nfy: 500\ncx: 320\n")
    with pytest.raises(InputError, match=r"bad\.yaml.*cy"):
        Camera.load(path)


def test_scaled_camera_projects_consistently() -> None:
    cam = Camera(640, 480, 500, 510, 319.5, 239.5)
    half = cam.scaled(0.5)
    p = _points(seed=2)
    np.testing.assert_allclose((cam.project(p) + 0.5) * 0.5 - 0.5, half.project(p), atol=1e-9)
