"""The exact synthetic scene of the bundle-adjustment tests (``test_slam_bundle``, ``test_slam_bundle_schur``).

Six keyframes on a 50 degree arc, 6 m from the centre of a 3 m cube of 400 points, every point in every image of a
640x480 camera with a 500 px focal length. Fixing the first two keyframes holds the gauge of a monocular map
(position, orientation and scale), so the unique optimum of exact observations is the truth itself.
"""

from __future__ import annotations

import numpy as np

from vslam.camera import Camera
from vslam.slam.geometry import project
from vslam.transforms import look_at

CAMERA = Camera(width=640, height=480, fx=500.0, fy=500.0, cx=320.0, cy=240.0)
N_KF, N_FIXED, N_POINTS = 6, 2, 400


def arc_scene(seed: int) -> tuple[np.ndarray, np.ndarray, np.random.Generator]:
    """True ``(cam_from_world (N_KF, 4, 4), points (N_POINTS, 3), rng)``; the rng continues the seeded stream."""
    rng = np.random.default_rng(seed)
    target = np.array([0.0, 0.0, 6.0])
    poses = []
    for a in np.radians(np.linspace(-25.0, 25.0, N_KF)):
        center = target + 6.0 * np.array([np.sin(a), 0.0, -np.cos(a)]) + rng.normal(0.0, 0.05, 3)
        poses.append(look_at(center, target + rng.normal(0.0, 0.1, 3)))
    pts = target + rng.uniform(-1.5, 1.5, (N_POINTS, 3))
    for pose in poses:
        uv, z = project(CAMERA.K, pose, pts)
        assert (z > 0).all() and CAMERA.in_image(uv, 5.0).all()
    return np.stack(poses), pts, rng
