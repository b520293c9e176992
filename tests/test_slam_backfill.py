"""Frames that arrive while a monocular map is being initialized get their poses once the map exists
(vslam.slam.backfill): the first 40 frames of the stress suite's room loop at half resolution, against its exact
ground truth, and exact synthetic frames far from the poses interpolated between the keyframes."""

from __future__ import annotations

import sys
from pathlib import Path

import numpy as np
import pytest

import vslam
from vslam.camera import Camera
from vslam.slam.backfill import track_between
from vslam.slam.config import SlamConfig
from vslam.slam.features import Features
from vslam.slam.geometry import project
from vslam.slam.map import Map
from vslam.slam.tracking import FrameTracker
from vslam.trajectory.align import umeyama
from vslam.transforms import make_pose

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


def test_frames_far_from_the_interpolated_pose_are_tracked_from_their_neighbours() -> None:
    """Exact synthetic frames between two keyframes 1 m apart, the camera covering the whole baseline in the
    first fifth of the time and then standing still: the poses interpolated in time are 0.2-0.7 m off for most
    frames (too far for the search around them), and the frames are tracked from the pose of a tracked neighbour
    instead (the second keyframe's, then each other's), each at its true pose."""
    camera = Camera(width=640, height=480, fx=500.0, fy=500.0, cx=320.0, cy=240.0)
    config = SlamConfig.for_image(camera.width, camera.height)
    rng = np.random.default_rng(3)
    pts = rng.uniform([-2.5, -1.8, 2.0], [3.5, 1.8, 4.0], (400, 3))
    descriptors = rng.integers(0, 256, (len(pts), 32), dtype=np.uint8)

    def pose_at(x: float) -> np.ndarray:  # cam_from_world of a camera at (x, 0, 0) looking along z
        return make_pose(np.eye(3), [-x, 0.0, 0.0])

    def features(cam_from_world: np.ndarray) -> tuple[Features, np.ndarray]:
        uv, z = project(camera.K, cam_from_world, pts)
        seen = np.flatnonzero((z > 0) & camera.in_image(np.nan_to_num(uv, nan=-1.0), 20.0))
        n = len(seen)
        return Features(uv[seen], uv[seen].copy(), np.zeros(n, int), np.zeros(n, np.float32),
                        descriptors[seen].copy()), seen

    the_map = Map(config.scale_factor, config.n_levels)
    ids = the_map.add_landmarks(pts, descriptors, 0)
    kfs = []
    for k, x in enumerate((0.0, 1.0)):
        f, seen = features(pose_at(x))
        kfs.append(the_map.insert_keyframe(10 * k, float(k), f, pose_at(x), ids[seen]))
    times = np.arange(1, 10) / 10.0
    truth = [pose_at(min(1.0, 5.0 * t)) for t in times]
    frames = [(i + 1, float(t), features(p)[0]) for i, (t, p) in enumerate(zip(times, truth, strict=True))]
    done = track_between(FrameTracker(camera, config), the_map, kfs[0], kfs[1], frames, config.min_tracked)
    got = {b.index: b.result.cam_from_world for b in done}
    assert set(range(2, 10)) <= set(got), sorted(got)  # every frame from t = 0.2 on (at the second keyframe)
    for i, p in enumerate(truth, start=1):
        if i in got:
            np.testing.assert_allclose(got[i], p, atol=1e-6)
