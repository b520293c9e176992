"""Frame-to-map tracking: motion-model search, reference-keyframe fallback, local-map search, pose optimization.

The functions here read the map and return matches and poses; they never modify the map (the system applies
visibility counters and keyframe decisions).
"""

from __future__ import annotations

import logging
from dataclasses import dataclass

import numpy as np
import pycolmap

from vslam.camera import Camera
from vslam.slam import depth
from vslam.slam.config import SlamConfig
from vslam.slam.features import Features, scale_sigma2
from vslam.slam.geometry import PoseEstimate, camera_center, optimize_pose, project
from vslam.slam.map import KeyFrame, Map
from vslam.slam.matching import PixelGrid, match_brute_force, match_by_radius, rotation_consistent

log = logging.getLogger(__name__)


MOTION_SEARCH_MAX_PX = 48.0
"""Largest search radius of the motion-model search (coarse pyramid levels), pixels."""
LOCAL_SEARCH_MAX_PX = 16.0
"""Largest search radius of the local-map search, pixels."""
GRID_CELL_PX = 32.0
"""Cell of the keypoint grid that both searches use (the grid keeps each pyramid level apart, so a cell holds
few keypoints of one level and can be larger than the search radius)."""


@dataclass(frozen=True)
class TrackResult:
    """Pose and landmark matches of one frame."""

    cam_from_world: np.ndarray
    """``(4, 4)`` estimated pose."""
    point_ids: np.ndarray
    """``(N,)`` landmark id per keypoint after outlier rejection, -1 where none."""
    n_inliers: int
    """Number of inlier landmark matches."""


class FrameTracker:
    """Matching and pose estimation of a frame against the map (stateless apart from its settings)."""

    def __init__(self, camera: Camera, config: SlamConfig) -> None:
        self.camera = camera
        self.config = config
        self.K = camera.K
        self._pc_cam = pycolmap.Camera(model="PINHOLE", width=camera.width, height=camera.height,
                                       params=[camera.fx, camera.fy, camera.cx, camera.cy])
        self._pnp = pycolmap.AbsolutePoseEstimationOptions()
        self._pnp.ransac.max_error = 4.0
        self._pnp.ransac.random_seed = config.seed

    # ----------------------------------------------------------------- search
    def search_projection(
        self,
        the_map: Map,
        features: Features,
        grid: PixelGrid,
        cam_from_world: np.ndarray,
        point_ids: np.ndarray,
        taken: np.ndarray,
        radius_px: float,
        max_dist: int,
        ratio: float | None,
        use_view_angle: bool,
        max_radius_px: float,
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Match landmarks ``point_ids`` projected with a pose to free keypoints (``taken`` marks used ones).

        Landmarks must project inside the image in front of the camera, within their scale-invariance distance
        range and (with ``use_view_angle``) less than 60 degrees from their mean viewing direction. The radius
        grows with the predicted pyramid level, up to ``max_radius_px``. Returns ``(matched landmark ids, keypoint
        indices, ids of all landmarks predicted visible)``.
        """
        empty = np.zeros(0, np.int64)
        if len(point_ids) == 0:
            return empty, empty, empty
        pos = the_map.positions[point_ids]
        uv, z = project(self.K, cam_from_world, pos)
        center = camera_center(cam_from_world)
        ray = pos - center
        dist = np.linalg.norm(ray, axis=1)
        ok = (z > 0) & self.camera.in_image(np.nan_to_num(uv, nan=-1.0))
        ok &= (dist >= 0.8 * the_map.min_distance[point_ids]) & (dist <= 1.2 * the_map.max_distance[point_ids])
        view_cos = (ray * the_map.normals[point_ids]).sum(1) / np.maximum(dist, 1e-12)
        if use_view_angle:
            ok &= view_cos > 0.5
        ids = point_ids[ok]
        if len(ids) == 0:
            return empty, empty, empty
        level = the_map.predict_levels(ids, dist[ok])
        radius = radius_px * self.config.scale_factor**level
        if use_view_angle:
            radius = np.where(view_cos[ok] > 0.998, radius * 0.625, radius)
        radius = np.minimum(radius, max_radius_px)
        qi, pi, _ = match_by_radius(uv[ok], the_map.descriptors[ids], radius, grid, features.descriptors,
                                    max_dist, ratio, point_allowed=~taken, query_level=level,
                                    point_level=features.octaves, level_window=1)
        return ids[qi], pi, ids

    def optimize(self, features: Features, cam_from_world: np.ndarray, the_map: Map,
                 point_ids: np.ndarray) -> tuple[PoseEstimate, np.ndarray]:
        """Pose-only optimization on the matched keypoints; returns the estimate and inlier-only point ids."""
        kp = np.flatnonzero(point_ids >= 0)
        if features.depth is not None:  # RGB-D: (u, v, u_R) where the keypoint has depth
            est = depth.optimize_pose_depth(self.K, depth.bf(self.camera), cam_from_world,
                                            the_map.positions[point_ids[kp]], features.undistorted[kp],
                                            depth.observation_rights(features, kp, self.camera),
                                            scale_sigma2(self.config, features.octaves[kp]))
        else:
            est = optimize_pose(self.K, cam_from_world, the_map.positions[point_ids[kp]], features.undistorted[kp],
                                scale_sigma2(self.config, features.octaves[kp]))
        out = point_ids.copy()
        out[kp[~est.inliers]] = -1
        return est, out

    # ---------------------------------------------------------------- stages
    def track_motion_model(self, the_map: Map, features: Features, grid: PixelGrid, predicted: np.ndarray,
                           last_ids: np.ndarray, last_angles: np.ndarray) -> TrackResult | None:
        """Search the last frame's landmarks (``last_ids`` per keypoint, keypoint angles ``last_angles``) around
        the predicted pose, keeping matches with a consistent keypoint rotation, then optimize."""
        cfg = self.config
        kp_last = np.flatnonzero(last_ids >= 0)
        kp_last = kp_last[the_map.alive[last_ids[kp_last]]]
        ids = last_ids[kp_last]
        by_id = np.argsort(ids, kind="stable")  # each landmark's angle: its last keypoint's, should it have two
        sorted_ids, sorted_angles = ids[by_id], last_angles[kp_last][by_id].astype(np.float64)
        for radius in (cfg.search_radius_px, 2 * cfg.search_radius_px):
            point_ids = np.full(len(features), -1, dtype=np.int64)
            pid, kp, _ = self.search_projection(the_map, features, grid, predicted, ids,
                                                np.zeros(len(features), bool), radius, cfg.match_threshold_high,
                                                None, use_view_angle=False, max_radius_px=MOTION_SEARCH_MAX_PX)
            angles = sorted_angles[np.searchsorted(sorted_ids, pid, side="right") - 1]
            keep = rotation_consistent(angles, features.angles[kp])
            point_ids[kp[keep]] = pid[keep]
            if keep.sum() >= 20:
                break
        if (point_ids >= 0).sum() < 20:
            return None
        est, point_ids = self.optimize(features, predicted, the_map, point_ids)
        if est.n_inliers < 10:
            return None
        return TrackResult(est.cam_from_world, point_ids, est.n_inliers)

    def track_keyframe(self, the_map: Map, features: Features, kf: KeyFrame) -> TrackResult | None:
        """Match the descriptors of a keyframe's keypoints that see landmarks (the keyframe's own view of them:
        closer to a frame near it than the landmarks' representative descriptors) with the frame's, and
        estimate the pose by RANSAC PnP. The mutual best match must pass a ratio test against every other
        keypoint of the frame, a far larger set than a search by vocabulary node or by projection compares with,
        hence the looser ``keyframe_match_ratio``; RANSAC then sorts out the wrong ones."""
        has = np.flatnonzero(kf.point_ids >= 0)
        pids = kf.point_ids[has]
        alive = the_map.alive[pids]
        has, pids = has[alive], pids[alive]
        if len(pids) < 15:
            return None
        ia, ib, _ = match_brute_force(kf.features.descriptors[has], features.descriptors,
                                      self.config.match_threshold_high, self.config.keyframe_match_ratio)
        if len(ia) < 15:
            return None
        ans = pycolmap.estimate_and_refine_absolute_pose(features.undistorted[ib], the_map.positions[pids[ia]],
                                                         self._pc_cam, self._pnp)
        if ans is None or ans["num_inliers"] < 15:
            return None
        pose = np.eye(4)
        pose[:3] = ans["cam_from_world"].matrix()
        point_ids = np.full(len(features), -1, dtype=np.int64)
        inl = np.asarray(ans["inlier_mask"], dtype=bool)
        point_ids[ib[inl]] = pids[ia[inl]]
        est, point_ids = self.optimize(features, pose, the_map, point_ids)
        if est.n_inliers < 10:
            return None
        return TrackResult(est.cam_from_world, point_ids, est.n_inliers)

    def local_keyframes(self, the_map: Map, counts: dict[int, int]) -> list[int]:
        """The local map's keyframes: those sharing landmarks with the frame (``counts``: keyframe id -> shared
        landmarks), best first, then for each of them its best covisible keyframe not chosen yet."""
        ranked = sorted(counts, key=lambda k: (-counts[k], -k))[: self.config.local_keyframes]
        chosen = list(ranked)
        seen = set(chosen)
        for kf_id in ranked:
            if len(chosen) >= 2 * self.config.local_keyframes:
                break
            for n in the_map.keyframes[kf_id].best_covisible(5):
                if n not in seen:
                    seen.add(n)
                    chosen.append(n)
                    break
        return chosen

    def track_local_map(self, the_map: Map, features: Features, grid: PixelGrid, result: TrackResult,
                        local_kfs: list[int], radius_scale: float = 1.0) -> tuple[TrackResult, np.ndarray]:
        """Search the local map's landmarks not yet matched (``radius_scale`` times the usual radius: a coarse
        search around a pose that may be a few pixels off), then optimize; returns the result and the ids
        predicted visible (for the landmarks' visibility counters)."""
        cfg = self.config
        matched = result.point_ids
        free = the_map.landmarks_of(local_kfs, exclude=matched)
        pid, kp, in_view = self.search_projection(the_map, features, grid, result.cam_from_world, free,
                                                  matched >= 0,
                                                  radius_scale * cfg.local_map_radius_px, cfg.match_threshold_high,
                                                  0.8, use_view_angle=True,
                                                  max_radius_px=radius_scale * LOCAL_SEARCH_MAX_PX)
        point_ids = matched.copy()
        point_ids[kp] = pid
        est, point_ids = self.optimize(features, result.cam_from_world, the_map, point_ids)
        visible = np.concatenate([matched[matched >= 0], in_view])
        return TrackResult(est.cam_from_world, point_ids, est.n_inliers), visible
