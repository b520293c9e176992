"""Writes a built scenario in the TUM RGB-D layout that ``vslam run FOLDER --camera FOLDER/camera.yaml`` reads.

Files of a scenario folder:

* ``rgb/<timestamp>.png``: 8-bit gray images;
* ``rgb.txt``: ``timestamp rgb/<timestamp>.png`` lines (timestamps in seconds, 6 decimals, frame ``i`` at
  ``i / fps``);
* ``groundtruth.txt``: TUM ``timestamp tx ty tz qx qy qz qw`` of every frame, ``world_from_cam`` (the optical
  centre and the camera's orientation; world z up), the same timestamps, full float64 precision;
* ``camera.yaml``: the camera in vslam's format (``vslam.camera.Camera.save``), with ``fps``;
* ``scenario.json``: the settings, seed, frame range, the claimed motion segments and statistics;
* with ``depth_scale`` (RGB-D): ``depth/<timestamp>.png`` 16-bit depth images registered to the colour camera
  (value = round(z * depth_scale), z the exact camera-frame depth of :meth:`Renderer.depth`, 0 where only the
  backdrop is seen or z is beyond 16 bits), ``depth.txt`` with the same timestamps, and ``camera.yaml`` with
  ``depth_scale`` and ``rgbd_baseline``.
"""

from __future__ import annotations

import json
import logging
import time
from dataclasses import asdict, replace
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from vslam.trajectory.io import Trajectory, write_trajectory

from .scenarios import Scenario

log = logging.getLogger(__name__)


def scenario_trajectory(scenario: Scenario) -> Trajectory:
    """The ground truth of the frames the scenario writes: ``(N,)`` timestamps, ``(N, 4, 4)`` world_from_cam."""
    idx = list(scenario.indices)
    return Trajectory(
        np.array([scenario.timestamp(i) for i in idx]), np.stack([scenario.world_from_cam(i) for i in idx])
    )


def write_scenario(scenario: Scenario, folder: Path, max_frames: int | None = None,
                   depth_scale: float | None = None, rgbd_baseline: float = 0.08) -> dict[str, Any]:
    """Render and write ``scenario`` into ``folder`` (its ``rgb/*.png`` of an earlier run are replaced);
    returns the summary also written to ``scenario.json``. ``depth_scale`` (depth value per metre) also writes
    the exact depth images, for RGB-D (see the module docstring)."""
    start = time.perf_counter()
    s = scenario.settings
    rgb = folder / "rgb"
    rgb.mkdir(parents=True, exist_ok=True)
    for old in rgb.glob("*.png"):
        old.unlink()
    depth_lines = ["# depth maps", f"# file: 'synthetic scenario {s.name}, seed {scenario.seed}'",
                   "# timestamp filename"]
    if depth_scale is not None:
        (folder / "depth").mkdir(exist_ok=True)
        for old in (folder / "depth").glob("*.png"):
            old.unlink()
    indices = list(scenario.indices)[: max_frames if max_frames else None]
    lines = [
        "# color images",
        f"# file: 'synthetic stress scenario {s.name}, seed {scenario.seed}'",
        "# timestamp filename",
    ]
    labels = [f.label for f in scenario.renderer.faces]
    share: dict[str, float] = {}
    for i in indices:
        image, render = scenario.render(i)
        if render.empty:
            raise RuntimeError(f"{s.name} frame {i}: {render.empty} pixels left empty")
        name = f"rgb/{scenario.timestamp(i):.6f}.png"
        if not cv2.imwrite(str(folder / name), image):
            raise OSError(f"cannot write {folder / name}")
        lines.append(f"{scenario.timestamp(i):.6f} {name}")
        if depth_scale is not None:
            z = scenario.renderer.depth(scenario.world_from_cam(i)) * depth_scale
            depth_name = f"depth/{scenario.timestamp(i):.6f}.png"
            if not cv2.imwrite(str(folder / depth_name), np.where(z <= 65535, np.rint(z), 0).astype(np.uint16)):
                raise OSError(f"cannot write {folder / depth_name}")
            depth_lines.append(f"{scenario.timestamp(i):.6f} {depth_name}")
        ids = render.face_id.ravel()
        counts = np.bincount(ids, minlength=len(labels) + 1)
        for k in np.flatnonzero(counts):
            label = "backdrop" if k == 0 else labels[k - 1]
            share[label] = share.get(label, 0.0) + float(counts[k]) / ids.size / len(indices)
    (folder / "rgb.txt").write_text("\n".join(lines) + "\n", encoding="utf-8")
    gt = scenario_trajectory(scenario)
    gt = Trajectory(gt.timestamps[: len(indices)], gt.poses[: len(indices)])
    write_trajectory(folder / "groundtruth.txt", gt, fmt="tum")
    camera = s.camera
    if depth_scale is not None:
        (folder / "depth.txt").write_text("\n".join(depth_lines) + "\n", encoding="utf-8")
        camera = replace(camera, depth_scale=float(depth_scale), rgbd_baseline=float(rgbd_baseline))
    camera.save(folder / "camera.yaml")
    steps = np.linalg.norm(np.diff(gt.positions, axis=0), axis=1)
    summary: dict[str, Any] = {
        "name": s.name,
        "seed": scenario.seed,
        "frames": len(indices),
        "first_frame": indices[0],
        "fps": s.fps,
        "width": s.camera.width,
        "height": s.camera.height,
        "segments": {k: list(v) for k, v in scenario.motion.segments.items()},
        "path_length_m": float(steps.sum()),
        "speed_mps": {"min": float(steps.min() * s.fps), "max": float(steps.max() * s.fps)} if len(steps) else {},
        "faces": len(labels),
        "pixel_share": {k: round(v, 6) for k, v in sorted(share.items())},
        "settings": {k: v for k, v in asdict(s).items() if k != "camera"},
    }
    (folder / "scenario.json").write_text(json.dumps(summary, indent=2, sort_keys=True) + "\n", encoding="utf-8")
    log.info("%s: %d frames in %.1f s", s.name, len(indices), time.perf_counter() - start)
    return summary
