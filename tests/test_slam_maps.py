"""A new map when tracking stays lost: the bundled TUM sample with a blackout of 1.5 s (black frames) between its
first 60 frames and its last 40. Nothing can be tracked or relocalized in the dark, so after
``new_map_after_s`` (1 s) a second map is started, which initializes on the frames after the blackout. Both maps
are kept; each matches the ground truth on its own (Sim3 alignment), and the main map is the one with more
frames."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

import vslam
from vslam.sources import open_sequence
from vslam.trajectory import Trajectory
from vslam.trajectory.evaluate import EvalOptions, evaluate
from vslam.transforms import invert_pose

SAMPLE = Path(__file__).resolve().parents[1] / "datasets" / "tum_fr3_teddy_sample"
MAX_ATE_M = 0.02
"""Per map, Sim3-aligned on its own frames (the sample's whole-run bound is 15 mm; the second map has only 40
frames to settle)."""


@pytest.mark.slow
def test_a_blackout_starts_a_second_map_and_both_match_the_ground_truth() -> None:
    sequence = open_sequence(SAMPLE)
    frames = list(sequence)
    camera = sequence.camera
    dark = np.zeros_like(frames[0].image)
    dt = 1.0 / 30.0
    feed = [(f.image, f.timestamp) for f in frames[:60]]
    t = frames[59].timestamp
    for _ in range(45):
        t += dt
        feed.append((dark, t))
    shift = t + dt - frames[60].timestamp  # the last 40 frames keep their spacing, after the blackout
    feed += [(f.image, f.timestamp + shift) for f in frames[60:]]
    slam = vslam.Slam(camera, vslam.SlamConfig.for_image(camera.width, camera.height, seed=0))
    try:
        results = [slam.track(image, stamp) for image, stamp in feed]
        slam.finish()
    finally:
        slam.close()
    assert slam.n_maps == 2
    assert all(r.state != vslam.TrackingState.OK for r in results[61:105])  # the dark frames
    trajectories = slam.map_trajectories()
    first_idx, second_idx = trajectories[0][0], trajectories[1][0]
    assert first_idx.max() < 60 and second_idx.min() >= 105
    assert len(first_idx) >= 55 and len(second_idx) >= 30
    assert np.array_equal(slam.trajectory()[0], first_idx)  # the main map has the most frames
    groundtruth = sequence.groundtruth
    assert groundtruth is not None
    for idx, _, cam_from_world in trajectories:
        # back to the sample's own timestamps to associate with its ground truth
        stamps = np.array([frames[i].timestamp if i < 60 else frames[i - 45].timestamp for i in idx.tolist()])
        estimate = Trajectory(stamps, invert_pose(cam_from_world))
        ev = evaluate(groundtruth, estimate, EvalOptions(align="sim3"))
        assert ev.ate.stats.rmse <= MAX_ATE_M, ev.ate.stats.rmse


@pytest.mark.slow
def test_a_run_with_two_maps_writes_each_map_trajectory(tmp_path: Path) -> None:
    """The same blackout as an image folder through ``vslam.run``: ``summary.json`` counts the maps and their
    frames, ``trajectory.tum`` is the main map's and ``maps/<k>/trajectory.tum`` each map's."""
    import cv2

    frames = list(open_sequence(SAMPLE))
    images = tmp_path / "images"
    images.mkdir()
    dark = np.zeros_like(frames[0].image)
    sequence = [f.image for f in frames[:60]] + [dark] * 45 + [f.image for f in frames[60:]]
    for i, image in enumerate(sequence):
        cv2.imwrite(str(images / f"{i:04d}.png"), image)
    out = tmp_path / "out"
    result = vslam.run(images, out=out, camera=open_sequence(SAMPLE).camera, fps=30.0, asynchronous=False, seed=0)
    summary = result.summary
    assert summary["maps"] == 2
    assert summary["map_frames"][0] == summary["frames_tracked"] >= 55
    assert 30 <= summary["map_frames"][1] < summary["map_frames"][0]
    assert summary["frames_tracked_all_maps"] == sum(summary["map_frames"])
    for k, n in enumerate(summary["map_frames"]):
        lines = (out / "maps" / str(k) / "trajectory.tum").read_text().splitlines()
        assert len([ln for ln in lines if ln and not ln.startswith("#")]) == n
    assert (out / "trajectory.tum").read_text() == (out / "maps" / "0" / "trajectory.tum").read_text()
