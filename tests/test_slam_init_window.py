"""The initialization's matching windows follow each reference keypoint between the frames tried (exact, synthetic
keypoints): where it was last matched when the frame before was tried, carried on at its image velocity since the
reference when frames between were not."""

from __future__ import annotations

import numpy as np

from vslam.camera import Camera
from vslam.slam.config import SlamConfig
from vslam.slam.features import Features
from vslam.slam.initializer import InitOutcome
from vslam.slam.tracker import Tracker

CAMERA = Camera(width=640, height=480, fx=500.0, fy=500.0, cx=320.0, cy=240.0)
CONFIG = SlamConfig.for_image(640, 480, seed=0)


def _features(px: np.ndarray) -> Features:
    n = len(px)
    rng = np.random.default_rng(n)
    return Features(px, px.copy(), np.zeros(n, np.int64), np.zeros(n, np.float32),
                    rng.integers(0, 256, (n, 32), dtype=np.uint8))


def test_windows_are_carried_on_at_the_image_velocity_over_frames_not_tried() -> None:
    rng = np.random.default_rng(0)
    n = 2 * CONFIG.init_min_matches
    ref_px = rng.uniform([50, 50], [590, 430], (n, 2))
    velocity = rng.uniform(-4, 4, (n, 2))  # pixels a frame
    tracker = Tracker(CAMERA, CONFIG)
    assert tracker.init_job(0, 0.0, _features(ref_px)) is None  # the reference
    job = tracker.init_job(1, 0.1, _features(ref_px + velocity))
    assert job is not None
    np.testing.assert_allclose(job.centres, ref_px)  # nothing matched yet: the reference's own positions
    # frame 3 was tried (frame 2 not), and matched the first 150 reference keypoints where they moved to
    job = tracker.init_job(3, 0.3, _features(ref_px + 3 * velocity))
    assert job is not None
    matched = np.arange(150)
    outcome = InitOutcome((matched, matched), None, False)
    assert tracker.init_outcome(job, outcome) is None
    # the next frame tried: frame 4, the one after: the windows are where the keypoints were matched
    job = tracker.init_job(4, 0.4, _features(ref_px + 4 * velocity))
    assert job is not None
    np.testing.assert_allclose(job.centres[matched], ref_px[matched] + 3 * velocity[matched])
    np.testing.assert_allclose(job.centres[150:], ref_px[150:])
    # frames 5-8 not tried: at frame 9 the windows are carried on at the velocity seen from frame 0 to frame 3
    job = tracker.init_job(9, 0.9, _features(ref_px + 9 * velocity))
    assert job is not None
    np.testing.assert_allclose(job.centres[matched], ref_px[matched] + 9 * velocity[matched], atol=1e-9)
    np.testing.assert_allclose(job.centres[150:], ref_px[150:])  # never matched: no velocity known
