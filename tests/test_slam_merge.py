"""Map merging on two directly built maps of one synthetic room, each in its own similarity frame, with exact
keypoints: the current map's keyframes that come back to the older map's place find it, the merge joins the
keyframes that look at the same walls, every keyframe and frame of both maps agrees with the ground truth after
one Sim(3) alignment, the duplicated landmarks at the seam are fused, and a map that never comes back is not
merged."""

from __future__ import annotations

import numpy as np
import pytest

from vslam.bow import default_vocabulary
from vslam.camera import Camera
from vslam.slam.backend import Backend
from vslam.slam.config import SlamConfig
from vslam.slam.features import Features
from vslam.slam.local_mapper import LocalMapper
from vslam.slam.map import Map
from vslam.slam.map_merger import MapMerger
from vslam.slam.records import FrameRecords
from vslam.trajectory.align import umeyama
from vslam.transforms import make_pose, make_similarity, rotation_angle, so3_exp

CAMERA = Camera(640, 480, 400.0, 400.0, 320.0, 240.0, fps=30.0, rgbd_baseline=0.08)
WALL_RADIUS = 3.0
"""The room: points on a vertical cylinder of this radius around the origin (metres)."""
PATH_RADIUS = 1.0
"""The camera walks on a circle of this radius, looking outward."""
STEP_DEG = 10.0
"""Keyframes every this many degrees of the circle."""


def _world(rng: np.random.Generator, n: int = 1500) -> tuple[np.ndarray, np.ndarray]:
    """``(points (n, 3), descriptors (n, 32))``: the room's wall points, world frame (z up), one random ORB-like
    descriptor each."""
    azimuth = rng.uniform(0, 2 * np.pi, n)
    points = np.column_stack([WALL_RADIUS * np.cos(azimuth), WALL_RADIUS * np.sin(azimuth), rng.uniform(-1.2, 1.2, n)])
    return points, rng.integers(0, 256, (n, 32), dtype=np.uint8)


def _cam_from_world(phi_deg: float) -> np.ndarray:
    """The rigid pose of the camera at angle ``phi`` of the path, looking outward (optical axis radial, image y
    down the world's z)."""
    phi = np.radians(phi_deg)
    centre = PATH_RADIUS * np.array([np.cos(phi), np.sin(phi), 0.0])
    forward = np.array([np.cos(phi), np.sin(phi), 0.0])
    down = np.array([0.0, 0.0, -1.0])
    right = np.cross(down, forward)
    rot = np.stack([right, down, forward])  # rows: camera axes in the world
    return make_pose(rot, -rot @ centre)


def _in_frame(cam_from_world: np.ndarray, map_from_world: np.ndarray) -> np.ndarray:
    """A rigid camera pose in a map whose frame is ``map_from_world`` (a similarity): the same camera, lengths in
    the map's units."""
    s = float(np.cbrt(np.linalg.det(map_from_world[:3, :3])))
    pose = cam_from_world @ np.linalg.inv(map_from_world)  # [R / s | t], t in metres
    pose[:3] *= s
    return pose


def _build(world: tuple[np.ndarray, np.ndarray], phis: list[float], map_from_world: np.ndarray, first_kf: int,
           rng: np.random.Generator, sensor: str = "mono") -> tuple[Map, FrameRecords, dict[int, np.ndarray]]:
    """A map of keyframes at path angles ``phis`` (ids from ``first_kf``) in frame ``map_from_world``: a landmark
    for every wall point two of them see, observed at its exact projection (descriptor: the point's, 3 bits
    flipped; RGB-D: with its exact depth); each keyframe's frame is recorded. Also returns the true
    ``cam_from_world`` of each keyframe id."""
    cfg = SlamConfig.for_image(CAMERA.width, CAMERA.height, sensor=sensor)
    points, descriptors = world
    m = Map(cfg.scale_factor, cfg.n_levels, cfg.covisibility_min_weight, first_kf)
    vocabulary = default_vocabulary()
    views, truth = [], {}
    for phi in phis:
        pose = _cam_from_world(phi)
        pc = points @ pose[:3, :3].T + pose[:3, 3]
        uv = pc[:, :2] / np.maximum(pc[:, 2:], 1e-9) * CAMERA.fx + [CAMERA.cx, CAMERA.cy]
        seen = np.flatnonzero((pc[:, 2] > 0.1) & CAMERA.in_image(uv))
        desc = descriptors[seen].copy()
        flips = rng.integers(0, 256, (len(seen), 3))
        for j in range(3):
            byte, bit = flips[:, j] // 8, flips[:, j] % 8
            desc[np.arange(len(seen)), byte] ^= (1 << bit).astype(np.uint8)
        n = len(seen)
        features = Features(uv[seen], uv[seen].copy(), np.zeros(n, np.int64), np.zeros(n, np.float32), desc,
                            pc[seen, 2].copy() if sensor == "rgbd" else None)
        kf = m.insert_keyframe(len(truth) + first_kf, float(phi), features, _in_frame(pose, map_from_world),
                               np.full(n, -1, np.int64))
        truth[kf.id] = pose
        views.append((kf.id, seen))
    owners: dict[int, list[tuple[int, int]]] = {}
    for kf_id, seen in views:
        for kp, point in enumerate(seen.tolist()):
            owners.setdefault(point, []).append((kf_id, kp))
    shared = sorted(p for p, obs in owners.items() if len(obs) >= 2)
    for creator in sorted(m.keyframes):  # each landmark made by the first keyframe that sees it
        made = [p for p in shared if owners[p][0][0] == creator]
        positions = points[made] @ map_from_world[:3, :3].T + map_from_world[:3, 3]
        ids = m.add_landmarks(positions.reshape(-1, 3), descriptors[made], creator)
        for pid, point in zip(ids.tolist(), made, strict=True):
            for kf_id, kp in owners[point]:
                m.add_observation(pid, kf_id, kp)
    m.update_landmarks(m.live_ids())
    records = FrameRecords(CAMERA, cfg, map_number=0 if first_kf == 0 else 1)
    for kf_id in sorted(m.keyframes):
        kf = m.keyframes[kf_id]
        words, nodes = vocabulary.transform(kf.features.descriptors, cfg.bow_direct_level)
        m.set_words(kf_id, words, nodes, vocabulary.bow_from_words(words))
        records.add(kf.frame_index, kf.timestamp, kf_id, np.eye(4))
    return m, records, truth


def _merge_setup(current_phis: list[float], sensor: str = "mono") -> tuple[MapMerger, LocalMapper, Map,
                                                                             FrameRecords, dict[int, np.ndarray]]:
    """An older map over the first third of the circle in one frame, and a current map over ``current_phis`` in
    another (turned by 100 degrees; monocular: scales 1.8 and 0.55, RGB-D: both metric), with the merger and the
    current map's local mapper in line."""
    rng = np.random.default_rng(0)
    world = _world(rng)
    mono = sensor == "mono"
    frame_old = make_similarity(1.8 if mono else 1.0, so3_exp([0.1, -0.2, 0.3]), [0.5, -1.0, 2.0])
    frame_cur = make_similarity(0.55 if mono else 1.0, so3_exp(np.radians(100.0) * np.array([0.0, 0.6, 0.8])),
                                [3.0, 1.0, -2.0])
    old_map, old_records, truth = _build(world, [STEP_DEG * k for k in range(13)], frame_old, 0, rng, sensor)
    cur_map, cur_records, truth_cur = _build(world, current_phis, frame_cur, 100, rng, sensor)
    truth.update(truth_cur)
    # exact data: the global bundle adjustment starts at the optimum, a few iterations do
    cfg = SlamConfig.for_image(CAMERA.width, CAMERA.height, loop_ba_iterations=3, sensor=sensor)
    backend = Backend("inline", "")
    older = [(old_map, old_records)]
    merger = MapMerger(CAMERA, cfg, backend, older)
    mapper = LocalMapper(CAMERA, cfg, cur_map, backend, cur_map.remove_keyframe)
    merger.start_map(mapper, cur_records)
    return merger, mapper, cur_map, cur_records, truth


def _feed(merger: MapMerger, mapper: LocalMapper, m: Map) -> list[int]:
    """Hand the current map's keyframes to the merger in order, as local mapping does; apply what comes back.
    Returns the keyframes whose check was submitted."""
    checked = []
    for kf_id in sorted(m.keyframes):
        if kf_id not in m.keyframes:
            continue
        before = merger.checks
        merger.keyframe_mapped(m.keyframes[kf_id])
        if merger.checks > before:
            checked.append(kf_id)
        mapper.step(set(), wait=True)  # the check, then the essential graph and the global BA
        if merger.maps_merged:
            break
    return checked


def _aligned_error(poses: dict[int, np.ndarray], truth: dict[int, np.ndarray], with_scale: bool) -> float:
    """Largest camera-centre error (metres) after the Sim(3) (else SE(3)) alignment of the estimated centres on
    the true ones."""
    ids = sorted(poses)
    est = np.array([-poses[k][:3, :3].T @ poses[k][:3, 3] for k in ids])
    ref = np.array([-truth[k][:3, :3].T @ truth[k][:3, 3] for k in ids])
    rot, t, c = umeyama(est, ref, with_scale=with_scale)
    return float(np.abs(est @ (c * rot).T + t - ref).max())


@pytest.mark.parametrize("sensor", ["mono", "rgbd"])
def test_current_map_coming_back_merges_the_older_map_at_the_same_place(sensor: str) -> None:
    # the current map starts opposite the older one and walks round to where the older one started
    merger, mapper, m, records, truth = _merge_setup([180.0 + STEP_DEG * k for k in range(21)], sensor)
    mono = sensor == "mono"
    n_old_frames = 13
    checked = _feed(merger, mapper, m)
    assert merger.maps_merged == 1 and not merger.older
    # the merge edge joins two keyframes facing the same wall, one of each map
    (a, b), = m.loop_edges
    assert a < 100 <= b, (a, b)
    turn = np.degrees(rotation_angle(truth[a][:3, :3] @ truth[b][:3, :3].T))
    assert turn < np.degrees(np.arctan(CAMERA.width / 2 / CAMERA.fx)), (a, b, turn)  # in each other's view
    assert b == checked[-1]
    # one map with every keyframe, one spanning tree, the keyframe database of both
    assert sorted(m.keyframes) == [*range(13), *range(100, 121)]
    assert sum(p is None for p in m.parent.values()) == 1
    assert set(m.database.keyframes()) == set(m.keyframes)
    poses = {k: kf.cam_from_world for k, kf in m.keyframes.items()}
    assert _aligned_error(poses, truth, mono) < 1e-6
    # the frames of both maps, in order, agree with the truth too
    idx, _, frame_poses = records.trajectory(m)
    assert len(idx) == n_old_frames + 21 and np.all(np.diff(idx) > 0)
    by_frame = {kf.frame_index: kf.id for kf in m.keyframes.values()}
    assert _aligned_error(dict(zip(idx.tolist(), frame_poses, strict=True)),
                          {i: truth[by_frame[i]] for i in idx.tolist()}, mono) < 1e-6
    # the seam is fused: no landmark of the merge keyframe has a duplicate (another live landmark at its place),
    # and many of them are the older map's
    kf = m.keyframes[b]
    seen = kf.point_ids[kf.point_ids >= 0]
    live = m.live_ids()
    gaps = np.linalg.norm(m.positions[seen][:, None] - m.positions[live][None], axis=2)
    assert np.all(np.sort(gaps, axis=1)[:, 1] > 1e-3)
    assert sum(min(m.observations[pid]) < 100 for pid in seen.tolist()) > 50


def test_a_map_that_never_comes_back_is_not_merged() -> None:
    # the current map stays on the far side of the room: it never sees the older map's walls
    merger, mapper, m, _, _ = _merge_setup([200.0 + STEP_DEG * k for k in range(10)] +
                                              [300.0 - STEP_DEG * k for k in range(1, 11)])
    _feed(merger, mapper, m)
    assert merger.maps_merged == 0 and len(merger.older) == 1
    assert not m.loop_edges and all(k >= 100 for k in m.keyframes)


@pytest.mark.parametrize("kf_from", [0, 5])
def test_absorb_keeps_the_map_consistent(kf_from: int) -> None:
    """Map.absorb and join_trees on their own: observations, covisibility and the tree of the merged map."""
    rng = np.random.default_rng(3)
    world = _world(rng)
    a, _, _ = _build(world, [STEP_DEG * k for k in range(6)], np.eye(4), 0, rng)
    b, _, _ = _build(world, [STEP_DEG * k for k in range(4)], np.eye(4), 10, rng)
    n_a, n_b = a.n_landmarks, b.n_landmarks
    covis = {k: dict(kf.covisibility) for k, kf in [*a.keyframes.items(), *b.keyframes.items()]}
    id_map = b.absorb(a)
    b.join_trees(10, kf_from)
    assert b.n_landmarks == n_a + n_b and len(b.keyframes) == 10
    assert {k: dict(kf.covisibility) for k, kf in b.keyframes.items()} == covis
    for pid, obs in b.observations.items():
        for kf_id, kp in obs.items():
            assert b.keyframes[kf_id].point_ids[kp] == pid
    assert np.all(id_map[id_map >= 0] >= n_b)
    roots = [k for k, p in b.parent.items() if p is None]
    assert roots == [0] and b.parent[10] == kf_from
    for k in b.keyframes:
        steps, node = 0, k
        while b.parent[node] is not None:
            node, steps = b.parent[node], steps + 1
            assert steps <= 10
    with pytest.raises(ValueError):
        b.join_trees(11, 3)
