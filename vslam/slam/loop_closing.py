"""Geometric verification of a loop candidate, as a pure function of a frozen :class:`LoopJob` (back end).

The map's owner detects candidates with the keyframe database (:mod:`vslam.slam.loop_detector`) and packs the
current keyframe, the candidates, the current keyframe's covisible neighbours and the landmarks they need into a
job. :func:`verify_loop` tries the candidates in order:

1. matches between the current keyframe's landmarks and the candidate's, by vocabulary node (the direct index),
   mutual best with a ratio test and a consistent keypoint rotation;
2. a similarity ``S12`` (candidate camera -> current camera) by RANSAC on those 3-D matches
   (:func:`vslam.slam.sim3.ransac_sim3`);
3. a guided search: each keyframe's landmarks projected into the other with ``S12``; the pairs found in both
   directions join the matches, and ``S12`` is refined on the two-sided reprojection errors;
4. the landmarks of the candidate's covisible group projected into the current keyframe with the corrected pose
   ``S12 T_cand_from_world``: enough matches in all confirm the loop.

A map merge (:mod:`vslam.slam.map_merger`) is verified by the same steps, its candidates in an older map of the
run (:attr:`LoopJob.merge_map`), without the drift check.

The accepted loop comes back as a :class:`LoopOutcome` with the fusion operations (the current keyframe's and its
neighbours' keypoints matched to the loop group's landmarks, in the corrected poses), in the operation format of
:mod:`vslam.slam.keyframe_mapping`; every decision is in :attr:`LoopOutcome.notes` for the owner to log.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from vslam.camera import Camera
from vslam.slam.config import SlamConfig
from vslam.slam.features import Features, scale_sigma2
from vslam.slam.geometry import CHI2_2DOF, project
from vslam.slam.keyframe_mapping import MERGE, OBSERVE, KeyframeView, LandmarkTable
from vslam.slam.matching import (
    PixelGrid,
    hamming_pairs,
    match_brute_force,
    match_by_radius,
    mutual_best_pairs,
    rotation_consistent,
    same_node_pairs,
)
from vslam.slam.sim3 import Sim3Matches, invert_similarity, ransac_sim3, refine_sim3
from vslam.transforms import invert_pose, rotation_angle

MIN_BOW_MATCHES = 20
"""Fewest matches by vocabulary node for a candidate to be tried."""
MIN_SIM3_INLIERS = 20
"""Fewest inliers of the refined similarity."""
MIN_LOOP_MATCHES = 40
"""Fewest matches of the current keyframe with the loop group's landmarks in the corrected pose."""
SIM3_SEARCH_RADIUS_PX = 7.5
"""Radius of the guided search with the similarity, pixels at level 0 (scaled by the level)."""
GROUP_SEARCH_RADIUS_PX = 10.0
"""Radius of the search of the loop group's landmarks in the corrected pose (level 0)."""
FUSE_RADIUS_PX = 4.0
"""Radius of the fusion search in the corrected poses (level 0)."""


@dataclass(frozen=True, eq=False)
class LoopJob:
    """Verify the loop candidates of keyframe ``kf``."""

    kf: KeyframeView
    """The current keyframe."""
    views: tuple[KeyframeView, ...]
    """The candidates and the current keyframe's covisible neighbours."""
    candidates: tuple[int, ...]
    """Ids of the candidate keyframes (in :attr:`views`), best first."""
    groups: tuple[np.ndarray, ...]
    """Per candidate, the ids ``(G,)`` of the landmarks of its covisible group (itself and its neighbours)."""
    connected: tuple[int, ...]
    """Ids of the current keyframe's covisible neighbours (in :attr:`views`), corrected with it."""
    landmarks: LandmarkTable
    """Every landmark of the views and groups."""
    camera: Camera
    """The camera (ideal pinhole pixels with its K)."""
    config: SlamConfig
    """The run's settings."""
    merge_map: int = -1
    """For a map merge (:mod:`vslam.slam.map_merger`): the number of the older map the candidates belong to (their
    poses and landmarks in its frame, their landmark ids offset by
    :data:`~vslam.slam.map_merger.MERGE_ID_BASE`); -1 for a loop in the current map. A merge has no drift check:
    the two maps' frames differ by any similarity."""

    def with_views(self, kf: KeyframeView, views: tuple[KeyframeView, ...]) -> LoopJob:
        """The same job with other views (features stripped or restored in transit)."""
        return LoopJob(kf, views, self.candidates, self.groups, self.connected, self.landmarks, self.camera,
                       self.config, self.merge_map)


@dataclass(frozen=True, eq=False)
class LoopOutcome:
    """What the verification of a :class:`LoopJob` found."""

    kf_id: int
    """The current keyframe."""
    loop_kf_id: int
    """The accepted candidate, -1 when none passed."""
    cur_from_loop: np.ndarray
    """``(4, 4)`` similarity from the loop keyframe's camera frame to the current one's (identity when none)."""
    inliers: int
    """Inliers of the refined similarity."""
    group_matches: int
    """Matches of the current keyframe with the loop group's landmarks in the corrected pose."""
    ops: np.ndarray
    """``(F, 4)`` fusion operations ``(kind, a, b, c)`` (:data:`~vslam.slam.keyframe_mapping.OBSERVE`,
    :data:`~vslam.slam.keyframe_mapping.MERGE`: the current side's landmark ``a`` merged into the loop's ``b``)."""
    notes: tuple[str, ...]
    """Each decision, for the owner's log."""

    @property
    def accepted(self) -> bool:
        """Whether a loop was found."""
        return self.loop_kf_id >= 0


class _Table:
    """Row lookup into a job's landmark table."""

    def __init__(self, table: LandmarkTable) -> None:
        self.t = table

    def rows(self, ids: np.ndarray) -> np.ndarray:
        if len(ids) == 0:
            return np.zeros(0, np.int64)
        rows = np.searchsorted(self.t.ids, ids)
        rows = np.minimum(rows, len(self.t.ids) - 1)
        assert np.array_equal(self.t.ids[rows], ids), "landmark missing from the loop job"
        return rows


def bow_matches(a: KeyframeView, b: KeyframeView, cfg: SlamConfig) -> tuple[np.ndarray, np.ndarray]:
    """Keypoint pairs ``(ka, kb)`` ``(M,)`` of landmarks of keyframes ``a`` and ``b`` alike by descriptor: same
    vocabulary node (all pairs without nodes), mutual best within ``match_threshold_low`` with a 0.75 ratio
    test, and a consistent keypoint rotation."""
    fa, fb = _features(a), _features(b)
    ka, kb = np.flatnonzero(a.point_ids >= 0), np.flatnonzero(b.point_ids >= 0)
    if a.nodes is not None and b.nodes is not None:
        ia, ib = same_node_pairs(a.nodes[ka], b.nodes[kb])
        dist = hamming_pairs(fa.descriptors[ka], fb.descriptors[kb], ia, ib)
        qa, qb = mutual_best_pairs(ia, ib, dist, cfg.match_threshold_low, 0.75)
    else:
        qa, qb, _ = match_brute_force(fa.descriptors[ka], fb.descriptors[kb], cfg.match_threshold_low, 0.75)
    ka, kb = ka[qa], kb[qb]
    keep = rotation_consistent(fa.angles[ka], fb.angles[kb])
    return ka[keep], kb[keep]


def _features(view: KeyframeView) -> Features:
    assert view.features is not None, f"features of keyframe {view.id} missing from the loop job"
    return view.features


def _transform(pose: np.ndarray, points: np.ndarray) -> np.ndarray:
    return points @ pose[:3, :3].T + pose[:3, 3]


def rigid_from_similarity(cam_from_world: np.ndarray) -> np.ndarray:
    """The rigid pose ``[R | t / s]`` of a similarity camera pose ``[s R | t]``: same projections, same centre."""
    s = float(np.cbrt(np.linalg.det(cam_from_world[:3, :3])))
    out = np.eye(4)
    out[:3, :3] = cam_from_world[:3, :3] / s
    out[:3, 3] = cam_from_world[:3, 3] / s
    return out


def _search(k: np.ndarray, camera: Camera, cfg: SlamConfig, points_cam: np.ndarray, descriptors: np.ndarray,
            distances: np.ndarray, max_distance: np.ndarray, min_distance: np.ndarray, feats: Features,
            allowed: np.ndarray, radius_px: float, max_dist: int) -> tuple[np.ndarray, np.ndarray]:
    """Match landmarks seen at ``points_cam`` ``(P, 3)`` in a camera (at ``distances`` in their own units) to its
    free keypoints (``allowed``) within the level-scaled radius. Returns ``(landmark index, keypoint)``."""
    z = points_cam[:, 2]
    iz = 1.0 / np.where(z > 1e-9, z, 1.0)
    uv = np.stack([k[0, 0] * points_cam[:, 0] * iz + k[0, 2], k[1, 1] * points_cam[:, 1] * iz + k[1, 2]], 1)
    ok = (z > 1e-9) & camera.in_image(uv)
    ok &= (distances >= 0.8 * min_distance) & (distances <= 1.2 * max_distance)
    sel = np.flatnonzero(ok)
    empty = np.zeros(0, np.int64)
    if len(sel) == 0 or not allowed.any():
        return empty, empty
    ratio = max_distance[sel] / np.maximum(distances[sel], 1e-9)
    level = np.clip(np.ceil(np.log(np.maximum(ratio, 1e-9)) / np.log(cfg.scale_factor)), 0, cfg.n_levels - 1)
    level = level.astype(int)
    radius = radius_px * cfg.scale_factor**level
    grid = PixelGrid(feats.undistorted, float(radius.max()), feats.octaves)
    qi, pi, _ = match_by_radius(uv[sel], descriptors[sel], radius, grid, feats.descriptors, max_dist, None,
                                point_allowed=allowed, query_level=level, point_level=feats.octaves,
                                level_window=1)
    return sel[qi], pi


class _Verifier:
    """The steps of :func:`verify_loop` for one job."""

    def __init__(self, job: LoopJob) -> None:
        self.job = job
        self.cfg = job.config
        self.k = job.camera.K
        self.views = {v.id: v for v in (job.kf, *job.views)}
        self.table = _Table(job.landmarks)
        self.notes: list[str] = []

    def landmarks_of(self, view: KeyframeView) -> tuple[np.ndarray, np.ndarray]:
        """``(keypoints, table rows)`` of a view's landmarks."""
        kps = np.flatnonzero(view.point_ids >= 0)
        return kps, self.table.rows(view.point_ids[kps])

    def matches(self, cur: KeyframeView, cand: KeyframeView, kc: np.ndarray, kl: np.ndarray) -> Sim3Matches:
        fc, fl = _features(cur), _features(cand)
        pos = self.job.landmarks.positions
        p1 = _transform(cur.cam_from_world, pos[self.table.rows(cur.point_ids[kc])])
        p2 = _transform(cand.cam_from_world, pos[self.table.rows(cand.point_ids[kl])])
        return Sim3Matches(p1, p2, fc.undistorted[kc], fl.undistorted[kl], scale_sigma2(self.cfg, fc.octaves[kc]),
                           scale_sigma2(self.cfg, fl.octaves[kl]))

    def guided(self, cur: KeyframeView, cand: KeyframeView, s12: np.ndarray, kc: np.ndarray,
               kl: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """More pairs by projecting each side's landmarks into the other with ``S12``, kept when both directions
        agree; returns all pairs ``(current keypoints, candidate keypoints)``."""
        t = self.job.landmarks
        s21 = invert_similarity(s12)
        scale = float(np.cbrt(np.linalg.det(s12[:3, :3])))  # current units per candidate unit
        fc, fl = _features(cur), _features(cand)
        taken_c = np.zeros(len(fc), bool)
        taken_c[kc] = True
        taken_l = np.zeros(len(fl), bool)
        taken_l[kl] = True
        lk, lrows = self.landmarks_of(cand)
        free_l = ~taken_l[lk]
        p2 = _transform(cand.cam_from_world, t.positions[lrows[free_l]])
        q = _transform(s12, p2)  # in camera 1, current units; distances in the landmark's (candidate) units
        li, ci = _search(self.k, self.job.camera, self.cfg, q, t.descriptors[lrows[free_l]],
                         np.linalg.norm(q, axis=1) / scale, t.max_distance[lrows[free_l]],
                         t.min_distance[lrows[free_l]], fc, ~taken_c, SIM3_SEARCH_RADIUS_PX,
                         self.cfg.match_threshold_high)
        forward = dict(zip(lk[free_l][li].tolist(), ci.tolist(), strict=True))  # cand kp -> cur kp
        ck, crows = self.landmarks_of(cur)
        free_c = ~taken_c[ck]
        p1 = _transform(cur.cam_from_world, t.positions[crows[free_c]])
        q = _transform(s21, p1)  # in camera 2, candidate units; distances in the landmark's (current) units
        ci2, li2 = _search(self.k, self.job.camera, self.cfg, q, t.descriptors[crows[free_c]],
                           np.linalg.norm(q, axis=1) * scale, t.max_distance[crows[free_c]],
                           t.min_distance[crows[free_c]], fl, ~taken_l, SIM3_SEARCH_RADIUS_PX,
                           self.cfg.match_threshold_high)
        agreed = [(c, lkp) for c, lkp in zip(ck[free_c][ci2].tolist(), li2.tolist(), strict=True)
                  if forward.get(lkp) == c]
        if not agreed:
            return kc, kl
        extra = np.array(agreed, dtype=np.int64)
        return np.concatenate([kc, extra[:, 0]]), np.concatenate([kl, extra[:, 1]])

    def group_search(self, view: KeyframeView, cam_from_world: np.ndarray, group: np.ndarray,
                     radius_px: float) -> tuple[np.ndarray, np.ndarray]:
        """Match the loop group's landmarks not yet seen by ``view`` to its keypoints, with the corrected rigid
        pose ``cam_from_world``: ``(landmark ids, keypoints)`` (keypoints with a landmark included)."""
        t = self.job.landmarks
        ids = np.setdiff1d(group, view.point_ids[view.point_ids >= 0])
        rows = self.table.rows(ids)
        pos = t.positions[rows]
        pc = _transform(cam_from_world, pos)
        center = -cam_from_world[:3, :3].T @ cam_from_world[:3, 3]
        ray = pos - center
        dist = np.linalg.norm(ray, axis=1)
        facing = (ray * t.normals[rows]).sum(1) > 0.5 * dist
        feats = _features(view)
        allowed = np.ones(len(feats), bool)
        li, kp = _search(self.k, self.job.camera, self.cfg, pc[facing], t.descriptors[rows[facing]], dist[facing],
                         t.max_distance[rows[facing]], t.min_distance[rows[facing]], feats, allowed, radius_px,
                         self.cfg.match_threshold_low)
        uv_err = self._chi2(cam_from_world, pos[facing][li], feats, kp)
        keep = uv_err < CHI2_2DOF
        return ids[facing][li[keep]], kp[keep]

    def _chi2(self, pose: np.ndarray, pos: np.ndarray, feats: Features, kp: np.ndarray) -> np.ndarray:
        """Reprojection chi-square of matched points (in front of the camera: ``_search`` kept only those)."""
        uv, _ = project(self.k, pose, pos)
        return ((uv - feats.undistorted[kp]) ** 2).sum(1) / scale_sigma2(self.cfg, feats.octaves[kp])

    def try_candidate(self, index: int) -> tuple[np.ndarray, int, int] | None:
        """``(S12, inliers, group matches)`` of candidate ``index``, or None (with a note why)."""
        job = self.job
        cur = job.kf
        cand = self.views[job.candidates[index]]
        kc, kl = bow_matches(cur, cand, self.cfg)
        if len(kc) < MIN_BOW_MATCHES:
            self.notes.append(f"candidate {cand.id}: {len(kc)} matches by vocabulary node (< {MIN_BOW_MATCHES})")
            return None
        rng = np.random.default_rng([self.cfg.seed, cur.id, cand.id])
        metric = self.cfg.sensor != "mono"  # a metric map's loops are rigid (SE(3))
        found = ransac_sim3(self.matches(cur, cand, kc, kl), self.k, rng, min_inliers=MIN_SIM3_INLIERS,
                            with_scale=not metric)
        if found is None:
            self.notes.append(f"candidate {cand.id}: no similarity with {MIN_SIM3_INLIERS} inliers "
                              f"among {len(kc)} matches")
            return None
        s12, mask = found
        found_scale, found_inliers = float(np.cbrt(np.linalg.det(s12[:3, :3]))), int(mask.sum())
        kc, kl = self.guided(cur, cand, s12, kc[mask], kl[mask])
        s12, mask = refine_sim3(s12, self.matches(cur, cand, kc, kl), self.k, with_scale=not metric)
        inliers = int(mask.sum())
        self.notes.append(f"candidate {cand.id}: RANSAC scale {found_scale:.3f} with {found_inliers} inliers, "
                          f"{len(kc)} guided matches, refined scale "
                          f"{float(np.cbrt(np.linalg.det(s12[:3, :3]))):.3f} with {inliers} inliers")
        if inliers < MIN_SIM3_INLIERS:
            self.notes.append(f"candidate {cand.id}: {inliers} inliers after refinement (< {MIN_SIM3_INLIERS})")
            return None
        pose = rigid_from_similarity(s12 @ cand.cam_from_world)
        turn = float(np.degrees(rotation_angle((pose @ invert_pose(cur.cam_from_world))[:3, :3])))
        merge = job.merge_map >= 0
        if turn > self.cfg.loop_max_rotation_deg and not merge:
            self.notes.append(f"candidate {cand.id}: the loop would turn the keyframe by {turn:.0f} degrees "
                              f"(> {self.cfg.loop_max_rotation_deg:.0f}: not drift, a look-alike place)")
            return None
        ids, _ = self.group_search(cur, pose, job.groups[index], GROUP_SEARCH_RADIUS_PX)
        total = len(ids) + inliers
        if total < MIN_LOOP_MATCHES:
            self.notes.append(f"candidate {cand.id}: {total} matches with its group (< {MIN_LOOP_MATCHES})")
            return None
        scale = float(np.cbrt(np.linalg.det(s12[:3, :3])))
        self.notes.append(f"candidate {cand.id}: {'merge' if merge else 'loop'} accepted, {inliers} similarity "
                          f"inliers, {total} group matches, scale {scale:.3f}, rotation {turn:.1f} degrees")
        return s12, inliers, total

    def fusion_ops(self, s_cur_from_world: np.ndarray, group: np.ndarray) -> np.ndarray:
        """Fusion of the loop group's landmarks into the current keyframe and its neighbours, posed by the
        correction (their poses relative to the current keyframe kept): ``(F, 4)`` operations."""
        job = self.job
        cur_pose = rigid_from_similarity(s_cur_from_world)
        ops: list[tuple[int, int, int, int]] = []
        merged: dict[int, int] = {}
        for kf_id in (job.kf.id, *job.connected):
            view = self.views[kf_id]
            rel = view.cam_from_world @ np.linalg.inv(job.kf.cam_from_world)  # view_from_cur, rigid
            pose = rel @ cur_pose
            ids, kps = self.group_search(view, pose, group, FUSE_RADIUS_PX)
            for pid, kp in zip(ids.tolist(), kps.tolist(), strict=True):
                existing = int(view.point_ids[kp])
                if existing >= 0:
                    existing = merged.get(existing, existing)
                    if existing != pid and existing not in merged:
                        merged[existing] = pid
                        ops.append((MERGE, existing, pid, 0))
                else:
                    ops.append((OBSERVE, pid, kf_id, kp))
        return np.array(ops, dtype=np.int64).reshape(-1, 4)


def verify_loop(job: LoopJob) -> LoopOutcome:
    """Try the job's candidates in order; the first that passes every check is the loop."""
    v = _Verifier(job)
    for i, cand_id in enumerate(job.candidates):
        found = v.try_candidate(i)
        if found is None:
            continue
        s12, inliers, total = found
        s_cur_from_world = s12 @ v.views[cand_id].cam_from_world
        ops = v.fusion_ops(s_cur_from_world, job.groups[i])
        return LoopOutcome(job.kf.id, cand_id, s12, inliers, total, ops, tuple(v.notes))
    return LoopOutcome(job.kf.id, -1, np.eye(4), 0, 0, np.zeros((0, 4), np.int64), tuple(v.notes))
