"""Writes a built scenario as a rectified stereo sequence in the KITTI odometry layout that ``vslam run
FOLDER/sequences/00 --mode stereo`` reads.

Files (``FOLDER`` the output folder)::

    sequences/00/image_0/000000.png ...   left 8-bit gray images (the scenario's camera, no distortion)
    sequences/00/image_1/000000.png ...   right images: the same renderer, the camera moved by the baseline
                                          along its own x axis (right camera = world_from_cam @ [I | (b, 0, 0)])
    sequences/00/calib.txt                P0 = K [I | 0], P1 = K [I | (-b, 0, 0)] (KITTI's convention:
                                          P1[0, 3] = -fx * b), as KITTI's rectified cameras
    sequences/00/times.txt                timestamps, seconds (frame i at i / fps, full precision)
    sequences/00/camera.yaml              the left camera with stereo_baseline and fps
    poses/00.txt                          KITTI poses: world_from_cam0 (3x4 row-major) of every frame, exact
    scenario.json                         the settings, seed, frames, baseline

Image noise (``noise_sigma`` of the scenario) is drawn independently for the two cameras, seeded.
"""

from __future__ import annotations

import json
import logging
import time
from dataclasses import replace
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from .scenarios import Scenario, _rng

log = logging.getLogger(__name__)

SEQUENCE = "00"
"""The sequence folder name under ``sequences/``."""


def right_from_left(baseline: float) -> np.ndarray:
    """``(4, 4)`` pose of the right camera in the left camera's frame: ``left_from_right``, ``x`` moved by
    ``baseline`` metres."""
    pose = np.eye(4)
    pose[0, 3] = baseline
    return pose


def write_stereo_scenario(scenario: Scenario, folder: Path, baseline: float) -> dict[str, Any]:
    """Render and write ``scenario`` as a rectified stereo pair with baseline ``baseline`` metres into
    ``folder`` (images of an earlier run replaced); returns the summary also written to ``scenario.json``."""
    if not baseline > 0:
        raise ValueError(f"baseline must be positive, got {baseline}")
    start = time.perf_counter()
    s = scenario.settings
    if s.camera.is_distorted:
        raise ValueError("a rectified stereo sequence needs a camera without distortion")
    seq = folder / "sequences" / SEQUENCE
    dirs = [seq / "image_0", seq / "image_1"]
    for d in dirs:
        d.mkdir(parents=True, exist_ok=True)
        for old in d.glob("*.png"):
            old.unlink()
    left_from_right = right_from_left(baseline)
    indices = list(scenario.indices)
    poses = []
    for k, i in enumerate(indices):
        left, render = scenario.render(i)
        if render.empty:
            raise RuntimeError(f"{s.name} frame {i}: {render.empty} pixels left empty")
        pose = scenario.world_from_cam(i)
        right = scenario.renderer.render(pose @ left_from_right).image
        if s.noise_sigma > 0:
            right = right + _rng(scenario.seed, s.name, 5, i).normal(0.0, s.noise_sigma, right.shape)
        right = np.clip(np.rint(right), 0, 255).astype(np.uint8)
        for d, image in zip(dirs, (left, right), strict=True):
            if not cv2.imwrite(str(d / f"{k:06d}.png"), image):
                raise OSError(f"cannot write {d / f'{k:06d}.png'}")
        poses.append(pose)
    cam = s.camera
    K = np.array([[cam.fx, 0.0, cam.cx, 0.0], [0.0, cam.fy, cam.cy, 0.0], [0.0, 0.0, 1.0, 0.0]])  # noqa: N806
    p1 = K.copy()
    p1[0, 3] = -cam.fx * baseline
    calib = [f"{name}: {' '.join(repr(float(v)) for v in m.ravel())}" for name, m in (("P0", K), ("P1", p1))]
    (seq / "calib.txt").write_text("\n".join(calib) + "\n", encoding="utf-8")
    (seq / "times.txt").write_text("".join(f"{scenario.timestamp(i)!r}\n" for i in indices), encoding="utf-8")
    replace(cam, stereo_baseline=float(baseline)).save(seq / "camera.yaml")
    (folder / "poses").mkdir(exist_ok=True)
    (folder / "poses" / f"{SEQUENCE}.txt").write_text(
        "".join(" ".join(repr(float(v)) for v in p[:3].ravel()) + "\n" for p in poses), encoding="utf-8")
    centres = np.array([p[:3, 3] for p in poses])
    summary: dict[str, Any] = {
        "name": s.name,
        "seed": scenario.seed,
        "frames": len(indices),
        "width": cam.width,
        "height": cam.height,
        "fps": s.fps,
        "baseline_m": float(baseline),
        "noise_sigma": s.noise_sigma,
        "path_length_m": float(np.linalg.norm(np.diff(centres, axis=0), axis=1).sum()),
        "sequence": str(seq.relative_to(folder)),
    }
    (folder / "scenario.json").write_text(json.dumps(summary, indent=2, sort_keys=True) + "\n", encoding="utf-8")
    log.info("%s: %d stereo frames in %.1f s", s.name, len(indices), time.perf_counter() - start)
    return summary
