"""Frames that arrive while a monocular map is being initialized get their poses once the map exists
(vslam.slam.backfill): the first 40 frames of the stress suite's room loop at half resolution, against its exact
ground truth."""

from __future__ import annotations

import sys
from pathlib import Path

import numpy as np
import pytest

import vslam
from vslam.trajectory.align import umeyama

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "tools"))

from synthetic.scenarios import build  # noqa: E402
from synthetic.writer import write_scenario  # noqa: E402

FRAMES = 40


@pytest.fixture(scope="module")
def room_start(tmp_path_factory: pytest.TempPathFactory) -> Path:
    folder = tmp_path_factory.mktemp("room_start") / "room_loop"
    write_scenario(build("room_loop", seed=0, scale=0.5), folder, max_frames=FRAMES)
    return folder


def test_frames_between_the_initial_keyframes_are_tracked_and_agree_with_ground_truth(room_start: Path) -> None:
    result = vslam.run(room_start, camera=room_start / "camera.yaml", mode="mono", seed=0, asynchronous=False)
    init = result.summary["initialized_at_frame"]
    assert init is not None and init >= 3  # the premise: frames came between the reference and the initializing one
    idx = result.frame_indices
    first = int(idx.min())
    assert first < init - 1
    # every frame from the reference frame on has a pose, the frames before initialization included, in order
    assert idx.tolist() == list(range(first, FRAMES))
    assert np.all(np.diff(result.trajectory.timestamps) > 0)
    # and those poses agree with the ground truth as well as the others do, under one Sim3 for the trajectory
    gt = result.groundtruth
    assert gt is not None
    rows = np.searchsorted(gt.timestamps, result.trajectory.timestamps)
    np.testing.assert_allclose(gt.timestamps[rows], result.trajectory.timestamps, atol=1e-9)  # exact times
    est, ref = result.trajectory.poses[:, :3, 3], gt.poses[rows, :3, 3]
    rot, t, scale = umeyama(est, ref, with_scale=True)
    err = np.linalg.norm(scale * est @ rot.T + t - ref, axis=1)
    keyframe = np.isin(result.trajectory.timestamps, result.keyframes.timestamps)
    before = (idx < init) & ~keyframe
    assert before.sum() >= 2
    rest = float(np.sqrt(np.mean(err[~before] ** 2)))
    assert float(err[before].max()) <= 2.0 * rest, (err[before], rest)
