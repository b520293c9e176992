"""Relocalization on the bundled TUM sample: after the whole sample, frames 5-14 are fed again (with later
timestamps). The camera jumps back to an early place, tracking is lost, and it must relocalize against an old
keyframe (not one of the newest) at the pose the same image had on the first pass."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

import vslam
from vslam.sources import open_sequence
from vslam.transforms import invert_pose, rotation_angle

SAMPLE = Path(__file__).resolve().parents[1] / "datasets" / "tum_fr3_teddy_sample"
#: first-pass and replayed poses are two estimates of one image against the same map (its scale: median depth
#: 1 at initialization), so they agree to the tracking noise, a few thousandths; 2 % of the depth is a failure
MAX_CENTRE_DIFF = 0.02
MAX_ROTATION_DIFF_DEG = 1.0


@pytest.mark.slow
def test_relocalizes_on_an_old_keyframe_at_the_first_pass_pose() -> None:
    frames = list(open_sequence(SAMPLE))
    camera = open_sequence(SAMPLE).camera
    slam = vslam.Slam(camera, vslam.SlamConfig.for_image(camera.width, camera.height, seed=0))
    try:
        first = [slam.track(f.image, f.timestamp) for f in frames]
        newest_before = max(slam.map.keyframes)
        t = frames[-1].timestamp
        replay = []
        for i in range(5, 15):
            t += 1.0 / 30.0
            replay.append((i, slam.track(frames[i].image, t)))
    finally:
        slam.close()
    assert first[5].cam_from_world is not None and newest_before > 10
    # every keyframe is in the keyframe database that relocalization queries, and nothing else is
    assert set(slam.map.database.keyframes()) == set(slam.map.keyframes)
    assert replay[0][1].state == vslam.TrackingState.LOST  # the jump back cannot be tracked by the motion model
    ok = [(i, r) for i, r in replay if r.state == vslam.TrackingState.OK]
    assert ok and ok[0][0] <= 7, [r.state for _, r in replay]
    for i, r in ok:
        before = first[i].cam_from_world
        assert before is not None and r.cam_from_world is not None
        centre_diff = np.linalg.norm(invert_pose(r.cam_from_world)[:3, 3] - invert_pose(before)[:3, 3])
        assert centre_diff < MAX_CENTRE_DIFF, (i, centre_diff)
        angle = np.degrees(float(rotation_angle((r.cam_from_world[:3, :3] @ before[:3, :3].T)[None])[0]))
        assert angle < MAX_ROTATION_DIFF_DEG, (i, angle)
