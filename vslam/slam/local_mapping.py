"""Local mapping around a new keyframe: landmark culling, triangulation with neighbours, fusion of duplicates,
and the local bundle-adjustment problem (solved by :mod:`vslam.slam.bundle`, possibly in a worker process).
"""

from __future__ import annotations

import logging

import numpy as np

from vslam.camera import Camera
from vslam.slam.bundle import BundleProblem, BundleResult
from vslam.slam.config import SlamConfig
from vslam.slam.features import scale_sigma2
from vslam.slam.geometry import CHI2_2DOF, parallax_cos, project, triangulate
from vslam.slam.map import KeyFrame, Map
from vslam.slam.matching import PixelGrid, hamming_pairs, match_by_radius, mutual_best_pairs
from vslam.transforms import invert_pose, orthonormalize_pose, skew

log = logging.getLogger(__name__)

CHI2_1DOF = 3.841
"""95 % quantile of the chi-square distribution with 1 degree of freedom (epipolar distance test)."""


class LocalMapper:
    """The map-building steps run for each new keyframe."""

    def __init__(self, camera: Camera, config: SlamConfig) -> None:
        self.camera = camera
        self.K = camera.K
        self.config = config
        self._recent: list[int] = []

    # --------------------------------------------------------------- culling
    def cull_landmarks(self, the_map: Map, current_kf: int) -> int:
        """Remove recently created landmarks that are rarely found or seen by too few keyframes."""
        ids = np.asarray(self._recent, dtype=np.int64)
        ids = ids[the_map.alive[ids]] if len(ids) else ids
        removed = 0
        keep = []
        for pid in ids:
            pid = int(pid)
            age = current_kf - int(the_map.first_kf[pid])
            ratio = the_map.found[pid] / max(the_map.visible[pid], 1)
            n_obs = len(the_map.observations[pid])
            if ratio < 0.25 or (age >= 2 and n_obs <= 2):
                the_map.remove_landmark(pid)
                removed += 1
            elif age < 3:
                keep.append(pid)
        self._recent = keep
        return removed

    # --------------------------------------------------------- triangulation
    def triangulate(self, the_map: Map, kf: KeyFrame) -> int:
        """Create landmarks from unmatched keypoints of ``kf`` and its best covisible keyframes."""
        cfg = self.config
        neighbours = kf.best_covisible(cfg.covisible_keyframes)
        created = 0
        f1 = kf.features
        sig1 = scale_sigma2(cfg, f1.octaves)
        c1 = kf.center
        kinv = np.linalg.inv(self.K)
        for nid in neighbours:
            other = the_map.keyframes[nid]
            c2 = other.center
            free1 = np.flatnonzero(kf.point_ids < 0)
            free2 = np.flatnonzero(other.point_ids < 0)
            if len(free1) == 0 or len(free2) < 2:
                continue
            ids = other.point_ids[other.point_ids >= 0]
            if len(ids):
                depths = project(self.K, other.cam_from_world, the_map.positions[ids])[1]
                median_depth = float(np.median(depths))
                if np.linalg.norm(c2 - c1) / max(median_depth, 1e-9) < 0.01:
                    continue
            f2 = other.features
            # fundamental matrix mapping kf pixels to epipolar lines in the other keyframe
            rel = other.cam_from_world @ np.linalg.inv(kf.cam_from_world)
            e = skew(rel[:3, 3]) @ rel[:3, :3]
            fmat = kinv.T @ e @ kinv
            x1 = np.c_[f1.undistorted[free1], np.ones(len(free1))]
            x2 = np.c_[f2.undistorted[free2], np.ones(len(free2))]
            lines = x1 @ fmat.T  # (n1, 3) lines in image 2, scaled so that line . x2 is a distance in pixels
            lines /= np.maximum(np.hypot(lines[:, 0], lines[:, 1]), 1e-12)[:, None]
            band = np.sqrt(CHI2_1DOF * scale_sigma2(cfg, f2.octaves[free2]))
            # candidate pairs near the epipolar line (float32: a distance of a few pixels needs no more)
            dist_px = lines.astype(np.float32) @ x2.T.astype(np.float32)
            near = np.less(np.abs(dist_px, out=dist_px), band.astype(np.float32)[None, :]).ravel()
            qa, qb = np.divmod(np.flatnonzero(near), len(free2))  # (np.nonzero of the 2-D mask is slower)
            dist = hamming_pairs(f1.descriptors[free1], f2.descriptors[free2], qa, qb)
            a, b = mutual_best_pairs(qa, qb, dist, cfg.match_threshold_low, 0.6)
            i1 = free1[a]
            i2 = free2[b]
            if len(i1) == 0:
                continue
            pts = triangulate(self.K, kf.cam_from_world, other.cam_from_world, f1.undistorted[i1],
                              f2.undistorted[i2])
            good = np.isfinite(pts).all(1)
            pts = np.where(good[:, None], pts, 0.0)
            p1, z1 = project(self.K, kf.cam_from_world, pts)
            p2, z2 = project(self.K, other.cam_from_world, pts)
            e1 = ((p1 - f1.undistorted[i1]) ** 2).sum(1) / sig1[i1]
            e2 = ((p2 - f2.undistorted[i2]) ** 2).sum(1) / scale_sigma2(cfg, f2.octaves[i2])
            cos_par = parallax_cos(c1, c2, pts)
            dist1 = np.linalg.norm(pts - c1, axis=1)
            dist2 = np.linalg.norm(pts - c2, axis=1)
            ratio_dist = dist2 / np.maximum(dist1, 1e-12)
            ratio_oct = cfg.scale_factor ** (f1.octaves[i1] - f2.octaves[i2]).astype(float)
            good &= (z1 > 0) & (z2 > 0) & (e1 < CHI2_2DOF) & (e2 < CHI2_2DOF) & (cos_par < 0.9998)
            good &= (ratio_dist * 1.5 > ratio_oct) & (ratio_dist < ratio_oct * 1.5)
            # earlier neighbours may have claimed some keypoints already in this loop
            good &= (kf.point_ids[i1] < 0) & (other.point_ids[i2] < 0)
            if not good.any():
                continue
            i1, i2, pts = i1[good], i2[good], pts[good]
            new = the_map.add_landmarks(pts, f1.descriptors[i1], kf.id)
            for pid, a, b in zip(new, i1, i2, strict=True):
                the_map.add_observation(int(pid), kf.id, int(a))
                the_map.add_observation(int(pid), nid, int(b))
            the_map.update_landmarks(new)
            self._recent.extend(int(p) for p in new)
            created += len(new)
        return created

    # ---------------------------------------------------------------- fusion
    def fuse(self, the_map: Map, kf: KeyFrame) -> int:
        """Project landmarks between ``kf`` and its neighbours; merge duplicates, add missing observations."""
        cfg = self.config
        neighbours = kf.best_covisible(cfg.covisible_keyframes)
        second = set()
        for n in neighbours:
            second.update(the_map.keyframes[n].best_covisible(5))
        targets = list(dict.fromkeys(neighbours + [k for k in second if k != kf.id]))
        fused = 0
        own = kf.point_ids[kf.point_ids >= 0]
        for t in targets:
            fused += self._fuse_into(the_map, the_map.keyframes[t], own[the_map.alive[own]])
        cand = the_map.landmarks_of(targets)
        fused += self._fuse_into(the_map, kf, cand)
        return fused

    def _fuse_into(self, the_map: Map, kf: KeyFrame, ids: np.ndarray) -> int:
        cfg = self.config
        ids = ids[the_map.alive[ids]]
        ids = np.setdiff1d(ids, kf.point_ids[kf.point_ids >= 0])
        if len(ids) == 0:
            return 0
        feats = kf.features
        pos = the_map.positions[ids]
        uv, z = project(self.K, kf.cam_from_world, pos)
        dist = np.linalg.norm(pos - kf.center, axis=1)
        ray_cos = ((pos - kf.center) * the_map.normals[ids]).sum(1) / np.maximum(dist, 1e-12)
        ok = (z > 0) & self.camera.in_image(np.nan_to_num(uv, nan=-1.0))
        ok &= (dist >= 0.8 * the_map.min_distance[ids]) & (dist <= 1.2 * the_map.max_distance[ids])
        ok &= ray_cos > 0.5
        ids, uv = ids[ok], uv[ok]
        if len(ids) == 0:
            return 0
        level = the_map.predict_levels(ids, dist[ok])
        radius = 3.0 * cfg.scale_factor**level
        grid = PixelGrid(feats.undistorted, float(radius.max()))
        qi, pi, _ = match_by_radius(uv, the_map.descriptors[ids], radius, grid, feats.descriptors,
                                    cfg.match_threshold_low, None, query_level=level, point_level=feats.octaves,
                                    level_window=1)
        err = ((uv[qi] - feats.undistorted[pi]) ** 2).sum(1) / scale_sigma2(cfg, feats.octaves[pi])
        keep = err < CHI2_2DOF
        n = 0
        for q, p in zip(qi[keep], pi[keep], strict=True):
            pid = int(ids[q])
            if not the_map.alive[pid] or kf.id in the_map.observations[pid]:
                continue
            existing = int(kf.point_ids[p])
            if existing >= 0 and the_map.alive[existing]:
                if len(the_map.observations[existing]) >= len(the_map.observations[pid]):
                    the_map.replace_landmark(pid, existing)
                else:
                    the_map.replace_landmark(existing, pid)
            else:
                the_map.add_observation(pid, kf.id, int(p))
            n += 1
        return n

    # ------------------------------------------------------- keyframe culling
    def redundant_keyframes(self, the_map: Map, kf: KeyFrame, protected: set[int]) -> list[int]:
        """Covisible keyframes of ``kf`` whose landmarks are nearly all seen well by other keyframes.

        A landmark counts as redundant for a keyframe when at least three other keyframes observe it at the
        same or a finer pyramid level (one level of slack); a keyframe with more than
        ``config.keyframe_redundancy`` of its landmarks redundant adds little and is culled, unless one of its
        landmarks has only two observations (culling never destroys a landmark). Keyframes in ``protected``
        are kept.
        """
        out = []
        for k in kf.best_covisible(self.config.covisible_keyframes):
            if k in protected:
                continue
            cand = the_map.keyframes[k]
            kps = np.flatnonzero(cand.point_ids >= 0)
            if len(kps) == 0:
                continue
            octaves = cand.features.octaves
            redundant = 0
            sole = False
            for kp in kps:
                obs = the_map.observations[int(cand.point_ids[kp])]
                if len(obs) <= 2:
                    sole = True  # removing the keyframe would destroy this landmark
                    break
                if len(obs) <= 3:
                    continue
                level = octaves[kp]
                seen = 0
                for other, okp in obs.items():
                    if other != k and the_map.keyframes[other].features.octaves[okp] <= level + 1:
                        seen += 1
                        if seen >= 3:
                            redundant += 1
                            break
            if not sole and redundant > self.config.keyframe_redundancy * len(kps):
                out.append(k)
        return out

    # -------------------------------------------------------------------- BA
    def local_problem(self, the_map: Map, kf: KeyFrame, max_fixed: int = 20) -> BundleProblem | None:
        """The local BA problem: ``kf`` and its covisible keyframes free, other observers fixed."""
        local = [kf.id] + kf.best_covisible(self.config.ba_keyframes)
        point_ids = the_map.landmarks_of(local)
        if len(point_ids) == 0:
            return None
        local_set = set(local)
        fixed_counts: dict[int, int] = {}
        for pid in point_ids:
            for k in the_map.observations[int(pid)]:
                if k not in local_set:
                    fixed_counts[k] = fixed_counts.get(k, 0) + 1
        fixed = sorted(fixed_counts, key=lambda k: -fixed_counts[k])[:max_fixed]
        if len(fixed) < 2:
            # gauge of a monocular map: position, orientation and scale; two fixed keyframes hold all three
            # (with one, the solver is free to shrink a low-parallax map towards it)
            oldest = sorted(local)[: 2 - len(fixed)]
            fixed += oldest
            local = [k for k in local if k not in oldest]
        if not local:
            return None
        return self.build_problem(the_map, local, fixed, point_ids, self.config.ba_iterations)

    def build_problem(self, the_map: Map, free: list[int], fixed: list[int], point_ids: np.ndarray,
                      iterations: int, remove_outliers: bool = True) -> BundleProblem:
        """A :class:`BundleProblem` over the given keyframes and landmarks (observations in those keyframes)."""
        kf_ids = np.array(free + fixed, dtype=np.int64)
        kf_index = {int(k): i for i, k in enumerate(kf_ids)}
        pt_index = {int(p): i for i, p in enumerate(point_ids)}
        obs_kf, obs_pt, obs_kp = [], [], []
        for pid in point_ids:
            for k, kp in the_map.observations[int(pid)].items():
                i = kf_index.get(k)
                if i is not None:
                    obs_kf.append(i)
                    obs_pt.append(pt_index[int(pid)])
                    obs_kp.append(kp)
        obs_kf_a = np.array(obs_kf, dtype=np.int64)
        obs_kp_a = np.array(obs_kp, dtype=np.int64)
        uv = np.zeros((len(obs_kf_a), 2))
        octaves = np.zeros(len(obs_kf_a), dtype=int)
        for i, k in enumerate(kf_ids):
            sel = obs_kf_a == i
            f = the_map.keyframes[int(k)].features
            uv[sel] = f.undistorted[obs_kp_a[sel]]
            octaves[sel] = f.octaves[obs_kp_a[sel]]
        fixed_mask = np.zeros(len(kf_ids), dtype=bool)
        fixed_mask[len(free):] = True
        return BundleProblem(
            intrinsics=(self.K[0, 0], self.K[1, 1], self.K[0, 2], self.K[1, 2]),
            kf_ids=kf_ids,
            cam_from_world=np.stack([the_map.keyframes[int(k)].cam_from_world for k in kf_ids]),
            fixed=fixed_mask,
            point_ids=np.asarray(point_ids, dtype=np.int64),
            points=the_map.positions[point_ids].copy(),
            obs_kf=obs_kf_a,
            obs_point=np.array(obs_pt, dtype=np.int64),
            obs_uv=uv,
            obs_sigma=np.sqrt(scale_sigma2(self.config, octaves)),
            iterations=iterations,
            remove_outliers=remove_outliers,
        )


def apply_bundle_result(the_map: Map, problem: BundleProblem, result: BundleResult) -> None:
    """Write optimized poses and positions back (for what still exists) and drop outlier observations.

    A result that comes back from the worker finds keyframes and landmarks made while it ran; they were placed
    relative to the newest keyframe of the problem, and move with it (rigidly) so that the map stays consistent.
    """
    _carry_newer(the_map, problem, result)
    for i, kf_id in enumerate(result.kf_ids):
        kf = the_map.keyframes.get(int(kf_id))
        if kf is not None and not problem.fixed[i]:
            kf.cam_from_world = result.cam_from_world[i].copy()
    alive = the_map.alive[result.point_ids]
    the_map.positions[result.point_ids[alive]] = result.points[alive]
    bad = np.flatnonzero(~result.obs_inlier)
    touched_kfs: set[int] = set()
    touched_pts: list[int] = []
    for m in bad:
        kf_id = int(result.kf_ids[problem.obs_kf[m]])
        pid = int(result.point_ids[problem.obs_point[m]])
        if the_map.alive[pid]:
            the_map.remove_observation(pid, kf_id)
            touched_kfs.add(kf_id)
            touched_pts.append(pid)
    for kf_id in touched_kfs:
        if kf_id in the_map.keyframes:
            the_map.update_covisibility(kf_id)
    pts = np.array(touched_pts, dtype=np.int64)
    the_map.update_landmarks(pts[the_map.alive[pts]] if len(pts) else pts)


def _carry_newer(the_map: Map, problem: BundleProblem, result: BundleResult) -> None:
    """Move the keyframes newer than ``problem``'s newest free keyframe, and the landmarks they created, by
    that keyframe's correction."""
    free = ~problem.fixed
    if not free.any():
        return
    i = int(np.argmax(np.where(free, problem.kf_ids, -1)))
    newest = int(problem.kf_ids[i])
    later = [k for k in the_map.keyframes if k > newest]
    if not later:
        return
    old, new = problem.cam_from_world[i], result.cam_from_world[i]
    kf_correction = invert_pose(old) @ new  # cam_from_world <- cam_from_world @ correction
    for k in later:
        kf = the_map.keyframes[k]
        kf.cam_from_world = orthonormalize_pose(kf.cam_from_world @ kf_correction)
    ids = the_map.live_ids()
    in_problem = np.zeros(len(the_map.alive), dtype=bool)
    in_problem[problem.point_ids] = True
    ids = ids[(the_map.first_kf[ids] > newest) & ~in_problem[ids]]
    if len(ids):
        world_correction = invert_pose(new) @ old  # new_world_from_old_world
        the_map.positions[ids] = the_map.positions[ids] @ world_correction[:3, :3].T + world_correction[:3, 3]
