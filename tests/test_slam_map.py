"""Invariants of the map under random sequences of changes (hypothesis).

After every change: observations agree both ways, covisibility is symmetric and equals a count from scratch, the
spanning tree spans every keyframe with one root and no cycle, dead landmarks are seen nowhere, the version grows,
and a snapshot is a consistent copy that later changes leave untouched.
"""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from vslam.slam.bundle import BundleProblem, BundleResult
from vslam.slam.features import Features
from vslam.slam.landmarks import ray_spans, representative_descriptors
from vslam.slam.map import Map
from vslam.transforms import make_pose, so3_exp

N_KP = 30
OPS = ("insert", "insert", "landmarks", "observe", "observe_many", "unobserve", "remove_landmark", "merge",
       "remove_keyframe", "similarity", "bundle", "update")


def _features(rng: np.random.Generator) -> Features:
    uv = rng.uniform(0, 640, (N_KP, 2))
    return Features(uv, uv.copy(), rng.integers(0, 8, N_KP), np.zeros(N_KP, np.float32),
                    rng.integers(0, 256, (N_KP, 32), dtype=np.uint8))


def _pose(rng: np.random.Generator) -> np.ndarray:
    return make_pose(so3_exp(rng.normal(0, 0.1, 3)), rng.normal(0, 1, 3))


def _free_keypoints(m: Map, kf_id: int) -> np.ndarray:
    return np.flatnonzero(m.keyframes[kf_id].point_ids < 0)


def _apply(m: Map, op: str, rng: np.random.Generator) -> None:  # noqa: C901 - one branch per operation
    kfs = sorted(m.keyframes)
    live = m.live_ids()
    if op == "insert" or not kfs:
        point_ids = np.full(N_KP, -1, dtype=np.int64)
        if len(live):
            n = int(rng.integers(0, min(len(live), N_KP) + 1))
            point_ids[rng.choice(N_KP, n, replace=False)] = rng.choice(live, n, replace=False)
            if n and rng.random() < 0.3:  # tracking matched one landmark at two keypoints
                point_ids[rng.integers(0, N_KP)] = point_ids[point_ids >= 0][0]
        m.insert_keyframe(len(kfs), float(len(kfs)), _features(rng), _pose(rng), point_ids)
    elif op == "landmarks":
        ids = m.add_landmarks(rng.normal(0, 5, (5, 3)), rng.integers(0, 256, (5, 32), dtype=np.uint8), kfs[-1])
        for pid in ids.tolist():
            for kf_id in rng.choice(kfs, min(len(kfs), 3), replace=False).tolist():
                free = _free_keypoints(m, kf_id)
                if len(free):
                    m.add_observation(pid, kf_id, int(rng.choice(free)))
    elif op == "observe" and len(live):
        kf_id = int(rng.choice(kfs))
        m.add_observation(int(rng.choice(live)), kf_id, int(rng.integers(0, N_KP)))
    elif op == "observe_many" and len(live):
        kf_id = int(rng.choice(kfs))
        n = int(rng.integers(1, min(len(live), N_KP) + 1))
        if rng.random() < 0.5:  # free keypoints, landmarks the keyframe does not see: the one-pass path
            free = _free_keypoints(m, kf_id)
            unseen = np.array([p for p in live.tolist() if kf_id not in m.observations[p]], dtype=np.int64)
            n = min(n, len(free), len(unseen))
            pids, kps = rng.choice(unseen, n, replace=False), rng.choice(free, n, replace=False)
        else:  # anything, repeats included
            pids, kps = rng.choice(live, n), rng.integers(0, N_KP, n)
        m.add_observations(kf_id, pids, kps)
    elif op == "unobserve" and len(live):
        pid = int(rng.choice(live))
        if m.observations[pid]:
            m.remove_observation(pid, int(rng.choice(list(m.observations[pid]))))
    elif op == "remove_landmark" and len(live):
        m.remove_landmark(int(rng.choice(live)))
    elif op == "merge" and len(live) >= 2:
        a, b = rng.choice(live, 2, replace=False).tolist()
        m.merge_landmarks(a, b)
    elif op == "remove_keyframe" and len(kfs) >= 2:
        m.remove_keyframe(int(rng.choice(kfs)))
    elif op == "similarity":
        chosen = rng.choice(kfs, int(rng.integers(1, len(kfs) + 1)), replace=False).tolist()
        sims = {}
        for k in chosen:
            s = np.eye(4)
            s[:3, :3] = float(rng.uniform(0.5, 2.0)) * so3_exp(rng.normal(0, 0.2, 3))
            s[:3, 3] = rng.normal(0, 1, 3)
            sims[int(k)] = s
        m.transform_by_similarity(sims)
    elif op == "bundle" and len(live):
        _apply_bundle(m, rng)
    elif op == "update" and len(live):
        m.update_landmarks(live)


def _apply_bundle(m: Map, rng: np.random.Generator) -> None:
    """A bundle result with moved poses and points and random outlier observations (a result is plain data)."""
    kf_ids = np.array(sorted(m.keyframes), dtype=np.int64)
    point_ids = m.live_ids()
    rows, kfs, kps = m.observation_arrays(point_ids)
    index = {int(k): i for i, k in enumerate(kf_ids)}
    obs_kf = np.array([index[int(k)] for k in kfs], dtype=np.int64)
    poses = np.stack([m.keyframes[int(k)].cam_from_world for k in kf_ids])
    problem = BundleProblem((500.0, 500.0, 320.0, 240.0), kf_ids, poses, rng.random(len(kf_ids)) < 0.3, point_ids,
                            m.positions[point_ids].copy(), obs_kf, rows, np.zeros((len(rows), 2)),
                            np.ones(len(rows)), epoch=m.epoch)
    moved = np.stack([_pose(rng) @ p for p in poses])
    result = BundleResult(kf_ids, moved, point_ids, problem.points + rng.normal(0, 0.1, problem.points.shape),
                          rng.random(len(rows)) > 0.2, 1.0, 0.5)
    m.apply_bundle(problem, result)


def _check(m: Map) -> None:
    live = set(m.live_ids().tolist())
    assert set(m.observations) == live
    # observations both ways
    for pid, obs in m.observations.items():
        for kf_id, kp in obs.items():
            assert m.keyframes[kf_id].point_ids[kp] == pid
    seen_by: dict[int, set[int]] = {}
    for kf_id, kf in m.keyframes.items():
        ids = kf.point_ids[kf.point_ids >= 0].tolist()
        assert len(ids) == len(set(ids)), "a landmark at two keypoints of one keyframe"
        for kp in np.flatnonzero(kf.point_ids >= 0).tolist():
            pid = int(kf.point_ids[kp])
            assert pid in live, "a dead landmark is still observed"
            assert m.observations[pid][kf_id] == kp
            seen_by.setdefault(kf_id, set()).add(pid)
    # the keyframe-side gathers agree with the landmark-side observations
    some = np.array(sorted(live)[::2], dtype=np.int64)
    kf_ids = sorted(m.keyframes)
    rows, kfs, kps = m.observations_in(kf_ids, some)
    assert sorted(zip(some[rows].tolist(), kfs.tolist(), kps.tolist(), strict=True)) == sorted(
        (p, k, kp) for p in some.tolist() for k, kp in m.observations[p].items())
    np.testing.assert_array_equal(m.count_seen(kf_ids, some), [np.isin(m.keyframes[k].point_ids, some).sum()
                                                                for k in kf_ids])
    # covisibility: symmetric, no zero weights, equal to a count from scratch
    for a, kf in m.keyframes.items():
        for b, w in kf.covisibility.items():
            assert w > 0 and m.keyframes[b].covisibility[a] == w
        for b in m.keyframes:
            if b != a:
                shared = len(seen_by.get(a, set()) & seen_by.get(b, set()))
                assert kf.covisibility.get(b, 0) == shared, (a, b)
    # spanning tree: one root, parents exist, children mirror parents, every keyframe reaches the root
    assert set(m.parent) == set(m.keyframes) == set(m.children)
    roots = [k for k, p in m.parent.items() if p is None]
    assert len(roots) == (1 if m.keyframes else 0)
    for k, p in m.parent.items():
        if p is not None:
            assert p in m.keyframes and k in m.children[p]
        for c in m.children[k]:
            assert m.parent[c] == k
        steps, node = 0, k
        while m.parent[node] is not None:
            node = m.parent[node]
            steps += 1
            assert steps <= len(m.keyframes), "cycle in the spanning tree"
        assert node == roots[0]


def _check_snapshot(m: Map) -> None:
    snap = m.snapshot()
    assert snap.version == m.version
    np.testing.assert_array_equal(snap.kf_ids, sorted(m.keyframes))
    np.testing.assert_array_equal(snap.point_ids, m.live_ids())
    np.testing.assert_array_equal(snap.point_positions, m.positions[m.live_ids()])
    edges = {(int(a), int(b)): int(w) for (a, b), w in zip(snap.covisibility_edges, snap.covisibility_weights,
                                                         strict=True)}
    assert edges == {(a, b): w for a, kf in m.keyframes.items() for b, w in kf.covisibility.items() if a < b}
    assert len(snap.tree_edges) == max(0, len(m.keyframes) - 1)
    assert not np.shares_memory(snap.point_positions, m.positions)
    for kf in m.keyframes.values():
        assert not np.shares_memory(snap.kf_cam_from_world, kf.cam_from_world)


@settings(max_examples=60, deadline=None)
@given(st.lists(st.tuples(st.sampled_from(OPS), st.integers(0, 2**31)), min_size=1, max_size=40))
def test_map_invariants_hold_after_every_change(ops: list[tuple[str, int]]) -> None:
    m = Map(1.2, 8, covisibility_min_weight=2)
    for op, seed in ops:
        before = m.version
        snap = m.snapshot()
        frozen = (snap.kf_cam_from_world.copy(), snap.point_positions.copy(), snap.covisibility_weights.copy())
        _apply(m, op, np.random.default_rng(seed))
        _check(m)
        assert m.version >= before
        # a snapshot taken before the change does not see it
        np.testing.assert_array_equal(snap.kf_cam_from_world, frozen[0])
        np.testing.assert_array_equal(snap.point_positions, frozen[1])
        np.testing.assert_array_equal(snap.covisibility_weights, frozen[2])
    _check_snapshot(m)


def test_similarity_correction_moves_keyframes_and_landmarks_rigidly() -> None:
    """A whole map corrected by one similarity: poses and points map exactly, reprojections are unchanged."""
    rng = np.random.default_rng(3)
    m = Map(1.2, 8)
    pts = rng.normal(0, 1, (N_KP, 3)) + [0, 0, 6]
    ids = m.add_landmarks(pts, rng.integers(0, 256, (N_KP, 32), dtype=np.uint8), 0)
    poses = [make_pose(so3_exp(rng.normal(0, 0.05, 3)), rng.normal(0, 0.2, 3)) for _ in range(3)]
    for k, pose in enumerate(poses):
        m.insert_keyframe(k, float(k), _features(rng), pose, ids)
    sim = np.eye(4)
    sim[:3, :3] = 2.5 * so3_exp(np.array([0.3, -0.2, 0.1]))
    sim[:3, 3] = [1.0, -2.0, 0.5]
    epoch = m.epoch
    scales = m.transform_by_similarity({k: sim for k in m.keyframes})
    assert m.epoch == epoch + 1
    assert scales == pytest.approx({k: 2.5 for k in m.keyframes}) and m.keyframes[0].scale == pytest.approx(2.5)
    # the viewing geometry moved with the landmarks: what a recomputation from the observations gives
    moved = (m.normals[ids].copy(), m.min_distance[ids].copy(), m.max_distance[ids].copy())
    m.update_landmarks(ids)
    for got, want in zip(moved, (m.normals[ids], m.min_distance[ids], m.max_distance[ids]), strict=True):
        np.testing.assert_allclose(got, want, rtol=1e-9, atol=1e-12)
    np.testing.assert_allclose(m.positions[ids], pts @ sim[:3, :3].T + sim[:3, 3], atol=1e-12)
    for k, pose in enumerate(poses):
        new = m.keyframes[k].cam_from_world
        np.testing.assert_allclose(new[:3, :3] @ new[:3, :3].T, np.eye(3), atol=1e-12)
        before = pts @ pose[:3, :3].T + pose[:3, 3]
        after = m.positions[ids] @ new[:3, :3].T + new[:3, 3]
        np.testing.assert_allclose(after, 2.5 * before, atol=1e-9)  # the same rays, the depth scaled by s


def test_spanning_tree_reattaches_children_to_the_strongest_covisible() -> None:
    """Keyframe 1 sees every landmark; 2 shares 10 with it and 5 with 0; 3 shares 11 with 1 and 3 with 2. Both
    hang under 1. Removing 1 puts 2 under 0 (its strongest edge to the tree) and then 3 under 2 (it shares
    nothing with 0): not both under the removed keyframe's parent."""
    rng = np.random.default_rng(0)
    m = Map(1.2, 8)
    ids = m.add_landmarks(rng.normal(0, 1, (N_KP, 3)), rng.integers(0, 256, (N_KP, 32), dtype=np.uint8), 0)

    def matches(sel: range) -> np.ndarray:
        out = np.full(N_KP, -1, dtype=np.int64)
        out[list(sel)] = ids[list(sel)]
        return out

    m.insert_keyframe(0, 0.0, _features(rng), np.eye(4), matches(range(0, 10)))
    m.insert_keyframe(1, 1.0, _features(rng), np.eye(4), matches(range(0, 30)))
    m.insert_keyframe(2, 2.0, _features(rng), np.eye(4), matches(range(5, 15)))
    m.insert_keyframe(3, 3.0, _features(rng), np.eye(4), matches(range(12, 23)))
    assert m.parent == {0: None, 1: 0, 2: 1, 3: 1}
    m.remove_keyframe(1)
    _check(m)
    assert m.parent == {0: None, 2: 0, 3: 2}
    assert m.keyframes[2].covisibility == {0: 5, 3: 3}


def test_set_tree_rejects_what_is_not_a_tree() -> None:
    """A saved map's spanning tree is set as given; two parents, a cycle or an unknown keyframe are refused."""
    m = Map(1.2, 8)
    empty = Features(np.zeros((0, 2)), np.zeros((0, 2)), np.zeros(0, np.int64), np.zeros(0, np.float32),
                     np.zeros((0, 32), np.uint8))
    ids = [m.insert_keyframe(i, float(i), empty, np.eye(4), np.zeros(0, np.int64)).id for i in range(4)]
    m.set_tree(np.array([[ids[0], ids[2]], [ids[2], ids[1]], [ids[0], ids[3]]]))
    assert m.parent == {ids[0]: None, ids[1]: ids[2], ids[2]: ids[0], ids[3]: ids[0]}
    assert m.children[ids[0]] == {ids[2], ids[3]} and m.children[ids[2]] == {ids[1]}
    for bad in ([[ids[0], ids[1]], [ids[2], ids[1]]], [[ids[1], ids[2]], [ids[2], ids[1]]], [[ids[0], 99]]):
        with pytest.raises(ValueError):
            m.set_tree(np.array(bad))


@settings(max_examples=40, deadline=None)
@given(st.lists(st.integers(1, 40), min_size=1, max_size=30), st.integers(0, 2**31), st.booleans())
def test_representative_descriptor_has_the_smallest_median_distance(counts: list[int], seed: int,
                                                                    near: bool) -> None:
    """Against a plain per-landmark median: ties go to the first observation (``near`` makes many ties: the
    descriptors of a landmark differ from one base in a few bits)."""
    rng = np.random.default_rng(seed)
    c = np.array(counts, dtype=np.int64)
    starts = np.concatenate([[0], np.cumsum(c)[:-1]])
    descs = rng.integers(0, 256, (int(c.sum()), 32), dtype=np.uint8)
    if near:
        base = np.repeat(rng.integers(0, 256, (len(c), 32), dtype=np.uint8), c, axis=0)
        flips = rng.random((len(descs), 32, 8)) < 0.02
        descs = base ^ np.packbits(flips, axis=2)[..., 0]
    got = representative_descriptors(descs, starts, c)
    bits = np.unpackbits(descs, axis=1)
    for i, (s0, n) in enumerate(zip(starts.tolist(), c.tolist(), strict=True)):
        if n <= 2:
            want = s0
        else:
            d = (bits[s0:s0 + n, None, :] != bits[None, s0:s0 + n, :]).sum(2)
            want = s0 + int(np.argmin(np.median(d, axis=1)))
        np.testing.assert_array_equal(got[i], descs[want])


@settings(max_examples=50, deadline=None)
@given(st.lists(st.integers(1, 6), min_size=1, max_size=8), st.integers(0, 2**32 - 1))
def test_ray_spans_are_the_largest_angle_between_each_landmarks_rays(counts: list[int], seed: int) -> None:
    rng = np.random.default_rng(seed)
    units = rng.normal(size=(sum(counts), 3))
    units /= np.linalg.norm(units, axis=1, keepdims=True)
    starts = np.concatenate([[0], np.cumsum(counts)[:-1]]).astype(np.int64)
    spans = ray_spans(units, starts, np.array(counts))
    at = 0
    for i, c in enumerate(counts):
        u = units[at:at + c]
        at += c
        expected = max((np.arccos(np.clip(a @ b, -1, 1)) for a in u for b in u), default=0.0)
        assert spans[i] == pytest.approx(expected, abs=1e-6)  # arccos near 1: sqrt(eps)


def test_descriptors_left_for_later_are_those_of_an_update_at_once() -> None:
    """Keyframes inserted with their landmarks' descriptors left for later (as beside tracking) keep the old
    descriptors until :meth:`Map.refresh_descriptors`, which then gives what an update at once gives; the other
    attributes are updated at once either way. A landmark removed meanwhile is skipped."""
    maps = []
    for later in (False, True):
        rng = np.random.default_rng(5)
        m = Map(1.2, 8)
        ids = m.add_landmarks(rng.normal(0, 1, (N_KP, 3)) + [0, 0, 6],
                              rng.integers(0, 256, (N_KP, 32), dtype=np.uint8), 0)
        first = m.descriptors[ids].copy()
        for k in range(4):
            pose = make_pose(so3_exp(rng.normal(0, 0.05, 3)), rng.normal(0, 0.2, 3))
            m.insert_keyframe(k, float(k), _features(rng), pose, ids, descriptors_later=later)
        assert m.stale_descriptors == later
        if later:  # four observations each: the representative is some keyframe's, not the landmark's first
            np.testing.assert_array_equal(m.descriptors[ids], first)
            m.remove_landmark(int(ids[0]))
            m.refresh_descriptors()
            assert not m.stale_descriptors
        else:
            m.remove_landmark(int(ids[0]))
            assert not (m.descriptors[ids] == first).all(axis=1).any()
        maps.append(m)
    at_once, refreshed = maps
    live = at_once.live_ids()
    np.testing.assert_array_equal(refreshed.live_ids(), live)
    for name in ("descriptors", "normals", "min_distance", "max_distance"):
        np.testing.assert_array_equal(getattr(refreshed, name)[live], getattr(at_once, name)[live])
