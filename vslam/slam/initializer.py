"""Monocular initialization from two frames.

Matches between a reference frame and the current frame feed COLMAP's two-view geometry estimator (through
pycolmap), which scores essential / fundamental against homography models and picks the planar or general case.
The relative pose is decomposed, inlier matches are triangulated with cheirality, parallax and reprojection checks,
and the pair is accepted only when enough points with enough parallax result. The map scale is then set so that the
median scene depth in the first frame is 1.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass

import numpy as np
import pycolmap

from vslam.camera import Camera
from vslam.slam.config import SlamConfig
from vslam.slam.features import Features, scale_sigma2
from vslam.slam.geometry import CHI2_2DOF, parallax_cos, project, triangulate
from vslam.slam.matching import PixelGrid, match_by_radius
from vslam.transforms import rotation_angle

log = logging.getLogger(__name__)


def _pose_difference_deg(a: np.ndarray, b: np.ndarray) -> float:
    """Larger of the rotation angle and the translation-direction angle between two ``(4, 4)`` relative poses
    with unit translations, degrees."""
    rotation = float(rotation_angle(a[:3, :3] @ b[:3, :3].T))
    direction = float(np.arctan2(np.linalg.norm(np.cross(a[:3, 3], b[:3, 3])), a[:3, 3] @ b[:3, 3]))
    return float(np.degrees(max(rotation, direction)))


@dataclass(frozen=True)
class TwoViewInit:
    """An accepted initialization."""

    cam2_from_cam1: np.ndarray
    """``(4, 4)`` pose of the second frame with the first at the origin; median depth 1."""
    idx1: np.ndarray
    """``(P,)`` keypoint indices in the first frame of the triangulated points."""
    idx2: np.ndarray
    """``(P,)`` keypoint indices in the second frame."""
    points: np.ndarray
    """``(P, 3)`` triangulated points in the first camera's frame."""
    model: str
    """Name of the two-view model COLMAP chose (e.g. ``CALIBRATED``, ``PLANAR``)."""


def _pycolmap_camera(camera: Camera) -> pycolmap.Camera:
    return pycolmap.Camera(model="PINHOLE", width=camera.width, height=camera.height,
                           params=[camera.fx, camera.fy, camera.cx, camera.cy])


class Initializer:
    """Tries to initialize the map between a fixed reference frame and later frames."""

    def __init__(self, camera: Camera, config: SlamConfig) -> None:
        self.camera = camera
        self.config = config
        self._cam = _pycolmap_camera(camera)
        self._options = [self._make_options(config.seed + k) for k in range(max(1, config.init_consensus_runs))]

    @staticmethod
    def _make_options(seed: int) -> pycolmap.TwoViewGeometryOptions:
        options = pycolmap.TwoViewGeometryOptions()
        options.ransac.max_error = 2.0
        options.ransac.random_seed = seed
        options.ransac.min_num_trials = 200
        options.ransac.num_threads = 1
        return options

    def match(self, f1: Features, f2: Features) -> tuple[np.ndarray, np.ndarray]:
        """Keypoint matches ``(i1, i2)`` for initialization: a 100-pixel window, same pyramid level +-1."""
        grid = PixelGrid(f2.undistorted, 25.0)  # 25 px cells: the 100 px window reaches 4 rings of them
        qi, pi, _ = match_by_radius(f1.undistorted, f1.descriptors, 100.0, grid, f2.descriptors,
                                    self.config.match_threshold_low, 0.9, query_level=f1.octaves,
                                    point_level=f2.octaves, level_window=1)
        return qi, pi

    def _two_view(self, uv1: np.ndarray, uv2: np.ndarray, options: pycolmap.TwoViewGeometryOptions
                  ) -> tuple[str, np.ndarray, np.ndarray] | None:
        """``(model name, (4, 4) cam2_from_cam1 with unit translation, inlier match indices)`` or None."""
        matches = np.stack([np.arange(len(uv1))] * 2, axis=1).astype(np.uint32)
        geom = pycolmap.estimate_calibrated_two_view_geometry(self._cam, uv1, self._cam, uv2, matches, options)
        name = pycolmap.TwoViewGeometryConfiguration(geom.config).name
        if name not in ("CALIBRATED", "PLANAR", "PLANAR_OR_PANORAMIC"):
            log.debug("init: two-view model %s rejected", name)
            return None
        if not pycolmap.estimate_two_view_geometry_pose(self._cam, uv1, self._cam, uv2, geom):
            return None
        rel = np.eye(4)
        rel[:3] = geom.cam2_from_cam1.matrix()
        norm = float(np.linalg.norm(rel[:3, 3]))
        if norm < 1e-9:
            return None
        rel[:3, 3] /= norm
        return name, rel, np.asarray(geom.inlier_matches)[:, 0].astype(int)

    def try_initialize(self, f1: Features, f2: Features, min_parallax_deg: float | None = None,
                       matches: tuple[np.ndarray, np.ndarray] | None = None) -> TwoViewInit | None:
        """An initialization from the two frames, or None when they do not support a good one (the
        ``init_parallax_rank``-th point's parallax must reach ``min_parallax_deg``, by default the config's).
        ``matches`` are those of :meth:`match` when the caller has them already."""
        cfg = self.config
        i1, i2 = self.match(f1, f2) if matches is None else matches
        if len(i1) < cfg.init_min_matches:
            log.debug("init: %d matches, too few", len(i1))
            return None
        uv1 = f1.undistorted[i1]
        uv2 = f2.undistorted[i2]
        estimates = []
        for options in self._options:
            estimate = self._two_view(uv1, uv2, options)
            if estimate is None:
                return None
            estimates.append(estimate)
        cfg_name, rel, inl = estimates[0]
        spread = max((_pose_difference_deg(rel, other[1]) for other in estimates[1:]), default=0.0)
        if spread > cfg.init_consensus_deg:
            log.debug("init: RANSAC runs disagree by %.1f deg, two-view pose ill-conditioned", spread)
            return None
        K = self.camera.K  # noqa: N806
        pts = triangulate(K, np.eye(4), rel, uv1[inl], uv2[inl])
        ok = np.isfinite(pts).all(1)
        pts = np.where(ok[:, None], pts, 0.0)
        p1, z1 = project(K, np.eye(4), pts)
        p2, z2 = project(K, rel, pts)
        s1 = scale_sigma2(cfg, f1.octaves[i1[inl]])
        s2 = scale_sigma2(cfg, f2.octaves[i2[inl]])
        e1 = ((p1 - uv1[inl]) ** 2).sum(1) / s1
        e2 = ((p2 - uv2[inl]) ** 2).sum(1) / s2
        cos_par = parallax_cos(np.zeros(3), -rel[:3, :3].T @ rel[:3, 3], pts)
        ok &= (z1 > 0) & (z2 > 0) & (e1 < CHI2_2DOF) & (e2 < CHI2_2DOF) & (cos_par < 0.99998)
        n_ok = int(ok.sum())
        if n_ok < cfg.init_min_triangulated:
            log.debug("init: %d good points of %d inliers, too few", n_ok, len(inl))
            return None
        parallax = np.sort(np.degrees(np.arccos(np.clip(cos_par[ok], -1, 1))))[::-1]
        ranked = float(parallax[min(cfg.init_parallax_rank, len(parallax)) - 1])
        median_parallax = float(np.median(parallax))
        if ranked < (cfg.init_min_parallax_deg if min_parallax_deg is None else min_parallax_deg):
            log.debug("init: parallax of point %d is %.2f deg, too small", cfg.init_parallax_rank, ranked)
            return None
        pts = pts[ok]
        scale = 1.0 / float(np.median(pts[:, 2]))
        rel[:3, 3] *= scale  # rel is this call's own array
        log.info("initialized with %s model: %d points of %d matches (%d inliers), median parallax %.1f deg, "
                 "parallax of point %d %.1f deg", cfg_name, n_ok, len(i1), len(inl), median_parallax,
                 cfg.init_parallax_rank, ranked)
        return TwoViewInit(rel, i1[inl][ok], i2[inl][ok], pts * scale, cfg_name)
