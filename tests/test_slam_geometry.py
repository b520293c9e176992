"""Synthetic scenes with exact answers: triangulation, pose-only optimization, matching helpers."""

from __future__ import annotations

import numpy as np
import pytest

from vslam.slam.geometry import camera_center, optimize_pose, project, triangulate, triangulate_checked
from vslam.slam.map import Map
from vslam.slam.matching import (
    PixelGrid,
    best_matches,
    hamming,
    hamming_matrix,
    hamming_pairs,
    mutual_best_pairs,
    rotation_consistent,
)
from vslam.transforms import invert_pose, make_pose, orthonormalize_pose, so3_exp

K = np.array([[500.0, 0, 320], [0, 500.0, 240], [0, 0, 1]])


def _scene(seed: int = 0, n: int = 300) -> tuple[np.ndarray, np.ndarray]:
    rng = np.random.default_rng(seed)
    pts = rng.uniform([-2, -1.5, 3], [2, 1.5, 8], (n, 3))
    pose = make_pose(so3_exp(rng.normal(0, 0.1, 3)), rng.normal(0, 0.3, 3))
    return pts, pose


def test_triangulate_exact() -> None:
    pts, pose2 = _scene()
    uv1, _ = project(K, np.eye(4), pts)
    uv2, _ = project(K, pose2, pts)
    np.testing.assert_allclose(triangulate(K, np.eye(4), pose2, uv1, uv2), pts, atol=1e-8)


def test_triangulation_with_a_second_camera_per_pair_is_exact_and_agrees_with_one_camera_at_a_time() -> None:
    """Pairs of several second cameras at once (one ``(N, 4, 4)`` pose per pair): the exact points, and the
    same points, checks and parallax as each camera's pairs triangulated on their own."""
    rng = np.random.default_rng(7)
    pts = rng.uniform([-2, -1.5, 3], [2, 1.5, 8], (240, 3))
    cams = [make_pose(so3_exp(rng.normal(0, 0.1, 3)), rng.normal(0, 0.3, 3)) for _ in range(3)]
    which = rng.integers(0, 3, len(pts))
    poses = np.stack(cams)[which]
    uv1, _ = project(K, np.eye(4), pts)
    uv2, _ = project(K, poses, pts)
    uv2[:10] += 5.0  # pairs off their epipolar lines: some fail the reprojection test
    np.testing.assert_allclose(camera_center(poses), [camera_center(c) for c in poses], atol=1e-12)
    np.testing.assert_allclose(triangulate(K, np.eye(4), poses[10:], uv1[10:], uv2[10:]), pts[10:], atol=1e-8)
    s1, s2 = np.ones(len(pts)), np.full(len(pts), 1.44)
    batched = triangulate_checked(K, np.eye(4), poses, uv1, uv2, s1, s2, 0.9998)
    for k, cam in enumerate(cams):
        at = np.flatnonzero(which == k)
        alone = triangulate_checked(K, np.eye(4), cam, uv1[at], uv2[at], s1[at], s2[at], 0.9998)
        for got, want in zip(batched, alone, strict=True):
            np.testing.assert_allclose(got[at], want, atol=1e-9)
    assert batched[1][10:].all() and not batched[1][:10].all()


def test_triangulate_noisy_pixels_and_parallel_rays() -> None:
    pts, pose2 = _scene(3)
    rng = np.random.default_rng(4)
    uv1 = project(K, np.eye(4), pts)[0] + rng.normal(0, 0.5, (len(pts), 2))
    uv2 = project(K, pose2, pts)[0] + rng.normal(0, 0.5, (len(pts), 2))
    est = triangulate(K, np.eye(4), pose2, uv1, uv2)
    # half a pixel of noise at 3-8 m and a ~0.5 m baseline: centimetres, not metres
    assert np.median(np.linalg.norm(est - pts, axis=1)) < 0.1
    # the same pixel from two cameras shifted sideways: parallel rays, no finite point
    shifted = make_pose(np.eye(3), [0.5, 0.0, 0.0])
    centre = np.array([[K[0, 2], K[1, 2]]])
    assert not np.isfinite(triangulate(K, np.eye(4), shifted, centre, centre)).all()


def test_optimize_pose_recovers_truth_and_rejects_outliers() -> None:
    pts, truth = _scene(1)
    uv, _ = project(K, truth, pts)
    rng = np.random.default_rng(2)
    bad = rng.choice(len(pts), 30, replace=False)
    uv[bad] += rng.uniform(20, 60, (30, 2))
    start = make_pose(so3_exp([0.02, -0.03, 0.01]), [0.05, -0.04, 0.08]) @ truth
    est = optimize_pose(K, start, pts, uv, np.ones(len(pts)))
    np.testing.assert_allclose(est.cam_from_world, truth, atol=1e-7)
    assert not est.inliers[bad].any()
    assert est.inliers.sum() == len(pts) - 30


def test_hamming_agrees_with_bit_count() -> None:
    rng = np.random.default_rng(3)
    a = rng.integers(0, 256, (20, 32), dtype=np.uint8)
    b = rng.integers(0, 256, (25, 32), dtype=np.uint8)
    expected = np.array([[sum(bin(x ^ y).count("1") for x, y in zip(r, s, strict=True)) for s in b] for r in a])
    np.testing.assert_array_equal(hamming_matrix(a, b), expected)
    np.testing.assert_array_equal(hamming(a, b[:20]), np.diag(expected[:, :20]))
    ia, ib = rng.integers(0, 20, 60), rng.integers(0, 25, 60)
    np.testing.assert_array_equal(hamming_pairs(a, b, ia, ib), expected[ia, ib])
    big_a, big_b = np.repeat(a, 5, axis=0), np.repeat(b, 5, axis=0)  # 100 x 125: the bit-matrix path
    np.testing.assert_array_equal(hamming_matrix(big_a, big_b), np.repeat(np.repeat(expected, 5, 0), 5, 1))


def test_mutual_best_pairs_agree_with_the_dense_masked_matrix() -> None:
    rng = np.random.default_rng(8)
    for trial in range(20):
        nq, npt = rng.integers(2, 40, 2)
        dense = rng.integers(0, 120, (nq, npt))
        mask = rng.random((nq, npt)) < 0.3
        masked = np.where(mask, dense, 256)
        qi, pi = np.nonzero(mask)
        got_q, got_p = mutual_best_pairs(qi, pi, dense[qi, pi], 50, 0.6)
        part = np.sort(masked, axis=1)
        best = masked.argmin(1)
        ok = (part[:, 0] <= 50) & (part[:, 0] < 0.6 * part[:, 1]) & (masked.argmin(0)[best] == np.arange(nq))
        np.testing.assert_array_equal(got_q, np.flatnonzero(ok), err_msg=f"trial {trial}")
        np.testing.assert_array_equal(got_p, best[ok], err_msg=f"trial {trial}")


@pytest.mark.parametrize("ratio", [None, 0.8])
def test_best_matches_agree_with_the_dense_masked_matrix(ratio: float | None) -> None:
    """Each query's best candidate (ties: its first pair), kept under ``max_dist`` and the ratio to its second
    best; each point then to its closest query (ties: the lowest). The same from pairs grouped by query (no sort,
    as PixelGrid returns them) and from the query groups in another order (sorted first)."""
    rng = np.random.default_rng(9)
    big = np.iinfo(np.int32).max
    for trial in range(40):
        nq, npt = rng.integers(2, 40, 2)
        dense = rng.integers(0, 60, (nq, npt)).astype(np.int32)  # small range: many ties
        mask = rng.random((nq, npt)) < 0.3
        masked = np.where(mask, dense, big).astype(np.int64)
        qi, pi = np.nonzero(mask)
        best = masked.argmin(1)  # the first of equal minima: the pair order
        part = np.sort(masked, axis=1)
        ok = part[:, 0] <= 40
        if ratio is not None:
            ok &= part[:, 0] < ratio * part[:, 1]
        want: dict[int, tuple[int, int]] = {}  # point -> (distance, query), the closest, then the lowest query
        for q in np.flatnonzero(ok).tolist():
            cand = (int(part[q, 0]), q)
            want[int(best[q])] = min(want.get(int(best[q]), cand), cand)
        want_pairs = sorted((q, p) for p, (_, q) in want.items())
        blocks = np.argsort(rng.permutation(nq)[qi], kind="stable")  # query groups shuffled, inside kept
        for order in (np.arange(len(qi)), blocks):
            got_q, got_p, got_d = best_matches(qi[order], pi[order], dense[qi, pi][order], 40, ratio)
            assert sorted(zip(got_q.tolist(), got_p.tolist(), strict=True)) == want_pairs, f"trial {trial}"
            np.testing.assert_array_equal(got_d, dense[got_q, got_p])


@pytest.mark.parametrize("dense", [True, False])
def test_pixel_grid_pairs_match_brute_force(dense: bool, monkeypatch: pytest.MonkeyPatch) -> None:
    if not dense:  # points spread over more cells than the dense table holds: the sorted cell ids are searched
        monkeypatch.setattr(PixelGrid, "DENSE_CELLS", 10)
    rng = np.random.default_rng(4)
    pts = rng.uniform(0, 640, (500, 2))
    q = rng.uniform(-100, 740, (200, 2))  # some beyond the points' extent
    d = np.linalg.norm(q[:, None] - pts[None], axis=2)
    # radii within one cell, and up to five cells (the search then reaches further rings of cells)
    for cell, high in ((20.0, 20.0), (8.0, 40.0)):
        radius = rng.uniform(2, high, 200)
        qi, pi = PixelGrid(pts, cell).pairs_within(q, radius)
        got = list(zip(qi.tolist(), pi.tolist(), strict=True))
        assert len(got) == len(set(got))
        want = set(zip(*np.nonzero(d <= radius[:, None]), strict=True))
        assert set(got) == {(int(a), int(b)) for a, b in want}
        assert (np.diff(qi) >= 0).all()  # by query
        # with levels: only the points within the window of each query's level
        levels = rng.integers(0, 8, len(pts))
        query_levels = rng.integers(0, 8, len(q))
        for window in (0, 1, 2):
            qi, pi = PixelGrid(pts, cell, levels).pairs_within(q, radius, query_levels, window)
            got = list(zip(qi.tolist(), pi.tolist(), strict=True))
            assert len(got) == len(set(got)) and (np.diff(qi) >= 0).all()
            near = (d <= radius[:, None]) & (np.abs(query_levels[:, None] - levels[None, :]) <= window)
            assert set(got) == {(int(a), int(b)) for a, b in zip(*np.nonzero(near), strict=True)}
        qi, pi = PixelGrid(pts, cell, levels).pairs_within(q, radius)  # no window: every level
        assert set(zip(qi.tolist(), pi.tolist(), strict=True)) == {(int(a), int(b)) for a, b in want}


def test_rotation_consistency_keeps_the_dominant_rotation() -> None:
    rng = np.random.default_rng(5)
    a = rng.uniform(0, 360, 100)
    b = a + 30.0 + rng.normal(0, 1, 100)
    b[:10] = rng.uniform(0, 360, 10) + 180
    keep = rotation_consistent(a, b)
    assert keep[10:].all()


def test_orthonormalize_pose_keeps_rigid_poses_and_repairs_drifted_ones() -> None:
    rng = np.random.default_rng(3)
    pose = make_pose(so3_exp(rng.normal(size=3)), rng.normal(size=3))
    np.testing.assert_allclose(orthonormalize_pose(pose), pose, atol=1e-12)
    drifted = pose.copy()
    drifted[:3, :3] += 1e-3 * rng.normal(size=(3, 3))
    fixed = orthonormalize_pose(drifted)
    r = fixed[:3, :3]
    np.testing.assert_allclose(r @ r.T, np.eye(3), atol=1e-12)
    assert np.linalg.det(r) > 0
    assert np.abs(r - pose[:3, :3]).max() < 5e-3  # the nearest rotation, not another one
    np.testing.assert_array_equal(fixed[:3, 3], pose[:3, 3])
    # chaining with the inverse (a velocity) stays rigid after many steps
    velocity = make_pose(so3_exp(np.array([0.01, -0.02, 0.03])), np.array([0.05, 0.0, 0.01]))
    chained = pose
    for _ in range(500):
        step = orthonormalize_pose(velocity @ chained @ invert_pose(chained))
        chained = orthonormalize_pose(step @ chained)
    np.testing.assert_allclose(chained[:3, :3] @ chained[:3, :3].T, np.eye(3), atol=1e-12)


def test_map_resolve_follows_fusions() -> None:
    m = Map(1.2, 8)
    ids = m.add_landmarks(np.zeros((4, 3)), np.zeros((4, 32), np.uint8), 0)
    m.merge_landmarks(int(ids[0]), int(ids[1]))  # 0 fused into 1
    m.merge_landmarks(int(ids[1]), int(ids[2]))  # 1 fused into 2
    m.remove_landmark(int(ids[3]))
    np.testing.assert_array_equal(m.resolve(np.array([ids[0], ids[1], ids[2], ids[3], -1])), [2, 2, 2, -1, -1])
