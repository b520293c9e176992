"""Keyframe mapping on a synthetic scene with exact answers: triangulation between two keyframes of known pose,
with candidates near the epipolar line (no vocabulary) or of the same vocabulary node (the default vocabulary).

Each landmark has a real ORB descriptor (from a frame of the bundled TUM sample), seen in both keyframes with a few
bits flipped (random descriptors would be equally far from every vocabulary node); the pixels are exact
projections, so every triangulated landmark must sit at its true position."""

from __future__ import annotations

import functools
from pathlib import Path

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from vslam.bow import default_vocabulary
from vslam.camera import Camera
from vslam.slam.config import SlamConfig
from vslam.slam.features import Features, OrbExtractor
from vslam.slam.geometry import project
from vslam.slam.keyframe_mapping import NEW_ID_BASE, KeyframeView, LandmarkTable, MappingJob, map_keyframe
from vslam.slam.matching import same_node_pairs
from vslam.sources import open_sequence

CAMERA = Camera(width=640, height=480, fx=500.0, fy=500.0, cx=320.0, cy=240.0)
SAMPLE = Path(__file__).resolve().parents[1] / "datasets" / "tum_fr3_teddy_sample"


@functools.cache
def _real_descriptors() -> np.ndarray:
    """``(1000, 32)`` ORB descriptors of the sample's first frame."""
    frame = next(iter(open_sequence(SAMPLE)))
    return OrbExtractor(CAMERA, SlamConfig())(frame.image).descriptors


def _pose(yaw_deg: float, centre: tuple[float, float, float]) -> np.ndarray:
    """``cam_from_world`` of a camera at ``centre`` turned by ``yaw_deg`` about the vertical (y) axis."""
    a = np.radians(yaw_deg)
    rot = np.array([[np.cos(a), 0.0, -np.sin(a)], [0.0, 1.0, 0.0], [np.sin(a), 0.0, np.cos(a)]])
    pose = np.eye(4)
    pose[:3, :3] = rot
    pose[:3, 3] = -rot @ np.asarray(centre)
    return pose


def _features(cam_from_world: np.ndarray, points: np.ndarray, descriptors: np.ndarray,
              rng: np.random.Generator, flips: int) -> Features:
    uv, _ = project(CAMERA.K, cam_from_world, points)
    desc = descriptors.copy()
    bits = np.unpackbits(desc, axis=1)
    for row in bits:
        row[rng.choice(256, flips, replace=False)] ^= 1
    desc = np.packbits(bits, axis=1)
    n = len(points)
    return Features(uv.copy(), uv.copy(), np.zeros(n, np.int64), np.zeros(n, np.float32), desc)


def _scene(seed: int = 0, n: int = 400, known_span: float = np.pi,
           known_offset: float = 0.0) -> tuple[np.ndarray, MappingJob]:
    """Two keyframes 0.6 m apart seeing ``n`` points; the partner already has landmarks for the first ten, their
    rays spanning ``known_span`` radians and placed ``known_offset`` metres deeper than the truth."""
    rng = np.random.default_rng(seed)
    points = np.c_[rng.uniform(-2, 2, n), rng.uniform(-1.5, 1.5, n), rng.uniform(4, 8, n)]
    descriptors = _real_descriptors()[rng.choice(len(_real_descriptors()), n, replace=False)]
    pose1, pose2 = _pose(0.0, (0.0, 0.0, 0.0)), _pose(4.0, (0.6, 0.0, 0.1))
    f1 = _features(pose1, points, descriptors, rng, 6)
    f2 = _features(pose2, points, descriptors, rng, 6)
    free = np.full(n, -1, np.int64)
    # the partner already sees a few landmarks (its depth median gives the baseline test a scale)
    known = np.arange(10)
    partner_ids = free.copy()
    partner_ids[known] = known
    deeper = points[known] * (1.0 + known_offset / np.linalg.norm(points[known], axis=1))[:, None]
    table = LandmarkTable(known, deeper, descriptors[known], np.tile([0.0, 0.0, 1.0], (10, 1)),
                          np.full(10, 0.1), np.full(10, 100.0), np.full(10, 2), np.full(10, known_span))
    cfg = SlamConfig(seed=seed)
    job = MappingJob(KeyframeView(1, pose2, free.copy(), f2), (KeyframeView(0, pose1, partner_ids, f1),), (0,), (),
                     table, CAMERA, cfg, 0)
    return points, job


@pytest.mark.parametrize("with_vocabulary", [False, True])
def test_triangulated_landmarks_are_at_their_true_positions(with_vocabulary: bool) -> None:
    points, job = _scene()
    result = map_keyframe(job, default_vocabulary() if with_vocabulary else None)
    assert len(result.positions) > 0.7 * (len(points) - 10)
    # the keypoint index is the landmark index in both keyframes: a match is right only if they agree
    assert np.array_equal(result.kf_keypoints, result.partner_keypoints)
    err = np.linalg.norm(result.positions - points[result.kf_keypoints], axis=1)
    assert err.max() < 1e-6
    assert np.all(result.partner_ids == 0)
    if with_vocabulary:
        words, nodes = default_vocabulary().transform(job.kf.features.descriptors, job.config.bow_direct_level)
        assert np.array_equal(result.kf_words, words) and np.array_equal(result.kf_nodes, nodes)
    else:
        assert result.kf_words is None and result.kf_nodes is None


def test_a_landmark_resting_on_less_parallax_is_triangulated_again() -> None:
    """The partner's ten landmarks sit 2 m too deep and their rays span 0.1 degree: the pair of keyframes (about
    5-8 degrees at these points) triangulates them again at their true positions and replaces them."""
    points, job = _scene(known_span=np.radians(0.1), known_offset=2.0)
    result = map_keyframe(job, None)
    assert sorted(result.replaced.tolist()) == list(range(10))
    again = np.isin(result.kf_keypoints, np.arange(10))
    assert again.sum() == 10
    assert np.linalg.norm(result.positions[again] - points[result.kf_keypoints[again]], axis=1).max() < 1e-6


def test_a_landmark_resting_on_more_parallax_keeps_its_keypoints() -> None:
    _, job = _scene(known_span=np.radians(30.0), known_offset=2.0)
    result = map_keyframe(job, None)
    assert len(result.replaced) == 0
    assert not np.isin(result.partner_keypoints, np.arange(10)).any()


def test_vocabulary_candidates_are_a_large_subset_of_the_epipolar_search() -> None:
    """Descriptors 12 bits apart share their depth-2 node about 80 % of the time here (ORB-SLAM's trade: a few
    matches lost for candidates cut by the number of nodes); a broken grouping would fall far below 70 %."""
    _, job = _scene(seed=1)
    everything = map_keyframe(job, None)
    by_node = map_keyframe(job, default_vocabulary())
    found = set(by_node.kf_keypoints.tolist())
    assert found <= set(everything.kf_keypoints.tolist())
    assert len(found) >= 0.7 * len(everything.kf_keypoints)


def test_new_landmark_ids_are_numbered_from_the_base() -> None:
    _, job = _scene(seed=2)
    result = map_keyframe(job, default_vocabulary())
    observe = result.ops[result.ops[:, 0] == 0]
    assert np.all((observe[:, 1] < 10) | (observe[:, 1] >= NEW_ID_BASE))


@settings(max_examples=60, deadline=None)
@given(st.lists(st.integers(0, 6), max_size=40), st.lists(st.integers(0, 6), max_size=40))
def test_same_node_pairs_are_all_pairs_of_equal_nodes(a: list[int], b: list[int]) -> None:
    ia, ib = same_node_pairs(np.array(a, np.int64), np.array(b, np.int64))
    expected = sorted((i, j) for i in range(len(a)) for j in range(len(b)) if a[i] == b[j])
    assert sorted(zip(ia.tolist(), ib.tolist(), strict=True)) == expected
    assert np.all(np.diff(ia) >= 0)
