"""Monocular initialization from two frames.

Matches between a reference frame and the current frame are searched in a window that follows the motion (around
where each reference keypoint was matched last). A homography and an essential matrix are estimated and scored on
every match (:mod:`vslam.slam.two_view`); the winner is decomposed (a homography into up to four poses, of which
the one that triangulates the matches wins, unless a second one does nearly as well); inlier matches are
triangulated with cheirality, parallax and reprojection checks; a pose is dropped when a translation direction far
from its own explains the matches better (:mod:`vslam.slam.two_view_direction`); and the pair is accepted only
when enough points with enough parallax result and independent RANSAC runs agree. The map scale is then set so
that the median scene depth in the first frame is 1.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass, replace
from typing import TYPE_CHECKING

import numpy as np
import pycolmap

from vslam.camera import Camera
from vslam.slam import bundle, two_view
from vslam.slam.config import SlamConfig
from vslam.slam.features import Features, scale_sigma2
from vslam.slam.geometry import triangulate_checked
from vslam.slam.matching import PixelGrid, match_by_radius
from vslam.slam.two_view_direction import direction_profile
from vslam.transforms import rotation_angle

if TYPE_CHECKING:
    from vslam.bow.vocabulary import Vocabulary

log = logging.getLogger(__name__)


def _pose_difference_deg(a: np.ndarray, b: np.ndarray) -> float:
    """Larger of the rotation angle and the translation-direction angle between two ``(4, 4)`` relative poses
    with unit translations, degrees."""
    rotation = float(rotation_angle(a[:3, :3] @ b[:3, :3].T))
    direction = float(np.arctan2(np.linalg.norm(np.cross(a[:3, 3], b[:3, 3])), a[:3, 3] @ b[:3, 3]))
    return float(np.degrees(max(rotation, direction)))


def _ranked_parallax_deg(candidate: _Reconstruction, config: SlamConfig) -> float:
    """Parallax of the ``init_parallax_rank``-th best-triangulated good point of a candidate, degrees."""
    good = candidate.cos_parallax[candidate.good]
    parallax = np.sort(np.degrees(np.arccos(np.clip(good, -1, 1))))[::-1]
    return float(parallax[min(config.init_parallax_rank, len(parallax)) - 1])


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
    """The two-view model: ``essential`` (a general scene) or ``homography`` (a plane)."""


def _pycolmap_camera(camera: Camera) -> pycolmap.Camera:
    return pycolmap.Camera(model="PINHOLE", width=camera.width, height=camera.height,
                           params=[camera.fx, camera.fy, camera.cx, camera.cy])


AMBIGUOUS_SHARE = 0.75
"""A homography's best decomposition is ambiguous when the second best triangulates more than this share of its
good points (the criterion of the ORB-SLAM paper's planar reconstruction); the pair then waits for parallax."""


@dataclass(frozen=True)
class _Reconstruction:
    """One relative pose with its inlier matches triangulated."""

    kind: str
    """``homography`` or ``essential``."""
    cam2_from_cam1: np.ndarray
    """``(4, 4)`` with unit translation."""
    inliers: np.ndarray
    """``(I,)`` indices into the matches."""
    points: np.ndarray
    """``(I, 3)`` triangulated in camera 1 (zeros where triangulation failed)."""
    good: np.ndarray
    """``(I,)`` bool: in front of both cameras, within the reprojection threshold, with some parallax."""
    cos_parallax: np.ndarray
    """``(I,)`` cosine of each point's parallax angle."""
    direction_margin: float = float("nan")
    """:meth:`DirectionProfile.margin_per_match` of the pose, once checked."""


class Initializer:
    """Tries to initialize the map between a fixed reference frame and later frames."""

    window_px: float = 100.0
    """Radius of the matching window around where a reference keypoint was matched last, pixels."""

    def __init__(self, camera: Camera, config: SlamConfig) -> None:
        self.camera = camera
        self.config = config
        self._cam = _pycolmap_camera(camera)
        self._options = [self._make_options(config.seed + k) for k in range(max(1, config.init_consensus_runs))]

    @staticmethod
    def _make_options(seed: int) -> pycolmap.RANSACOptions:
        options = pycolmap.RANSACOptions()
        options.max_error = 2.0
        options.random_seed = seed
        options.min_num_trials = 200
        options.num_threads = 1
        return options

    def match(self, f1: Features, f2: Features, centres: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
        """Keypoint matches ``(i1, i2)`` for initialization: within :attr:`window_px` of ``centres`` ``(N1, 2)``
        (where each keypoint of ``f1`` is expected in ``f2``; default: where it is in ``f1``), same pyramid
        level +-1."""
        grid = PixelGrid(f2.undistorted, self.window_px, f2.octaves)  # 3 x 3 cells of each level in the window
        where = f1.undistorted if centres is None else centres
        qi, pi, _ = match_by_radius(where, f1.descriptors, self.window_px, grid, f2.descriptors,
                                    self.config.match_threshold_low, 0.9, query_level=f1.octaves,
                                    point_level=f2.octaves, level_window=1)
        return qi, pi

    def _reconstruct(self, uv1: np.ndarray, uv2: np.ndarray, s1: np.ndarray, s2: np.ndarray,
                     options: pycolmap.RANSACOptions, min_parallax_deg: float | None = None,
                     checked: np.ndarray | None = None) -> _Reconstruction | None:
        """The chosen two-view model's pose with its inliers triangulated, or None (no model, no candidate with
        enough well-triangulated points of enough parallax, a pose whose translation direction the matches do
        not determine, or an ambiguous planar decomposition).

        The candidates (the essential matrix's pose, or a homography's decompositions) are tried by the number
        of points they triangulate well; a candidate is dropped when a translation direction far from its own
        explains the matches better (:mod:`vslam.slam.two_view_direction`): under forward motion, the sideways
        decomposition of a homography triangulates more points (it has parallax everywhere, the true one none
        near the epipole) but does not explain the points off the plane, and the essential matrix's RANSAC can
        stop in the sideways optimum when the matches are distant. That check (the costly one) is made last,
        and not again for a pose within ``init_consensus_deg`` of ``checked`` ``(4, 4)``, one that passed it."""
        cfg = self.config
        sigma2 = np.maximum(s1, s2)
        model = two_view.select(uv1, uv2, sigma2, self._cam, self.camera.K, options)
        if model is None:
            log.debug("init: no two-view model")
            return None
        inl = np.flatnonzero(model.inliers)
        found = sorted((self._triangulate(model.kind, pose, inl, uv1, uv2, s1, s2) for pose in model.poses),
                       key=lambda r: -int(r.good.sum()))
        kept: list[_Reconstruction] = []
        for candidate in found:
            if not candidate.good.any() or kept and candidate.good.sum() <= AMBIGUOUS_SHARE * kept[0].good.sum():
                break  # too few points to make the choice ambiguous: its direction need not be checked
            if not self._enough_parallax(candidate, min_parallax_deg):
                continue
            if checked is not None and _pose_difference_deg(checked, candidate.cam2_from_cam1) <= \
                    cfg.init_consensus_deg:
                kept.append(candidate)
                continue
            margin = self._direction_margin(candidate, uv1, uv2, sigma2)
            if margin < cfg.init_direction_margin:
                log.debug("init: %s pose dropped: a translation direction %.0f deg or more away explains the "
                          "matches %.2f per match better", model.kind, cfg.init_direction_min_angle_deg, -margin)
                continue
            kept.append(replace(candidate, direction_margin=margin))
        if len(kept) > 1:
            log.debug("init: homography decompositions ambiguous (%d and %d good points)", kept[0].good.sum(),
                      kept[1].good.sum())
            return None
        return kept[0] if kept else None

    def _enough_parallax(self, candidate: _Reconstruction, min_parallax_deg: float | None) -> bool:
        """Whether a candidate triangulates ``init_min_triangulated`` points well and its
        ``init_parallax_rank``-th point's parallax reaches ``min_parallax_deg`` (by default the config's)."""
        cfg = self.config
        n_ok = int(candidate.good.sum())
        if n_ok < cfg.init_min_triangulated:
            log.debug("init: %s model, %d good points of %d inliers, too few", candidate.kind, n_ok,
                      len(candidate.inliers))
            return False
        ranked = _ranked_parallax_deg(candidate, cfg)
        if ranked < (cfg.init_min_parallax_deg if min_parallax_deg is None else min_parallax_deg):
            log.debug("init: parallax of point %d is %.2f deg, too small", cfg.init_parallax_rank, ranked)
            return False
        return True

    def _direction_margin(self, candidate: _Reconstruction, uv1: np.ndarray, uv2: np.ndarray, sigma2: np.ndarray
                          ) -> float:
        """:meth:`DirectionProfile.margin_per_match` of a candidate pose (infinite for a pure rotation)."""
        if not np.any(candidate.cam2_from_cam1[:3, 3]):
            return float("inf")
        profile = direction_profile(uv1, uv2, sigma2, self.camera.K, candidate.cam2_from_cam1,
                                    self.config.init_direction_min_angle_deg)
        return profile.margin_per_match()

    def _triangulate(self, kind: str, rel: np.ndarray, inl: np.ndarray, uv1: np.ndarray, uv2: np.ndarray,
                     s1: np.ndarray, s2: np.ndarray) -> _Reconstruction:
        pts, ok, cos_par = triangulate_checked(self.camera.K, np.eye(4), rel, uv1[inl], uv2[inl], s1[inl], s2[inl],
                                               0.99998)
        return _Reconstruction(kind, rel, inl, pts, ok, cos_par)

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
        s1 = scale_sigma2(cfg, f1.octaves[i1])
        s2 = scale_sigma2(cfg, f2.octaves[i2])
        found = self._reconstruct(uv1, uv2, s1, s2, self._options[0], min_parallax_deg)
        if found is None:
            return None
        ok, inl = found.good, found.inliers
        rel = found.cam2_from_cam1.copy()
        # the other RANSAC runs must find the same pose (only asked of a pair that passed everything else)
        for options in self._options[1:]:
            other = self._reconstruct(uv1, uv2, s1, s2, options, min_parallax_deg, checked=rel)
            if other is None or other.kind != found.kind:
                log.debug("init: RANSAC runs disagree on the model")
                return None
            spread = _pose_difference_deg(rel, other.cam2_from_cam1)
            if spread > cfg.init_consensus_deg:
                log.debug("init: RANSAC runs disagree by %.1f deg, two-view pose ill-conditioned", spread)
                return None
        pts = found.points[ok]
        scale = 1.0 / float(np.median(pts[:, 2]))
        rel[:3, 3] *= scale
        parallax = np.degrees(np.arccos(np.clip(found.cos_parallax[ok], -1, 1)))
        log.info("initialized with the %s model: %d points of %d matches (%d inliers), median parallax %.1f deg, "
                 "parallax of point %d %.1f deg, direction margin %.2f per match", found.kind, int(ok.sum()), len(i1),
                 len(inl), float(np.median(parallax)), cfg.init_parallax_rank, _ranked_parallax_deg(found, cfg),
                 found.direction_margin)
        return TwoViewInit(rel, i1[inl][ok], i2[inl][ok], pts * scale, found.kind)


@dataclass(frozen=True, eq=False)
class InitialMap:
    """A verified two-frame initialization, ready to be written into an empty map."""

    frames: tuple[tuple[int, float, Features], tuple[int, float, Features]]
    """``(frame index, timestamp, features)`` of the first and the second frame."""
    cam_from_world: tuple[np.ndarray, np.ndarray]
    """``(4, 4)`` poses of the two frames (the first is the identity; median depth 1 there)."""
    points: np.ndarray
    """``(P, 3)`` landmark positions, world frame."""
    keypoints: tuple[np.ndarray, np.ndarray]
    """``(P,)`` keypoint of each landmark in the first and the second frame."""
    words: tuple[tuple[np.ndarray, np.ndarray], tuple[np.ndarray, np.ndarray]] | None = None
    """``(words (N,), direct-index nodes (N,))`` of the keypoints of the first and the second frame, when the
    attempt ran where a vocabulary was loaded (:func:`with_words`): the owner then need not compute them."""


InitFrame = tuple[int, float, Features]
"""``(frame index, timestamp, features)`` of a frame in initialization."""


@dataclass(frozen=True, eq=False)
class InitJob:
    """One initialization attempt of a frame against the reference frame, for the back end (idle until there
    is a map): the attempt runs while the tracking thread extracts the next frame's features."""

    reference: InitFrame
    """The reference frame."""
    current: InitFrame
    """The frame tried against it."""
    centres: np.ndarray
    """``(N_ref, 2)`` where each reference keypoint is expected in the current frame (the matching window's
    centre), undistorted pixels."""
    camera: Camera
    """The camera."""
    config: SlamConfig
    """The run's settings."""


@dataclass(frozen=True, eq=False)
class InitOutcome:
    """What an :class:`InitJob` found."""

    matches: tuple[np.ndarray, np.ndarray]
    """``(M,)`` keypoint indices of the matches in the reference and the current frame."""
    initial: InitialMap | None
    """The initial map, or None when the pair does not support one."""
    rejected_after_ba: bool
    """A two-view model was found but did not survive the bundle adjustment of its map."""


def attempt_initialization(job: InitJob) -> InitOutcome:
    """Match the two frames and try to initialize from them (a pure function of the job)."""
    cfg = job.config
    initializer = Initializer(job.camera, cfg)
    (ref_index, ref_ts, f1), (index, timestamp, f2) = job.reference, job.current
    patient = timestamp - ref_ts < cfg.init_patience_s
    matches = initializer.match(f1, f2, job.centres)
    init = initializer.try_initialize(f1, f2, cfg.init_good_parallax_deg if patient else cfg.init_min_parallax_deg,
                                      matches)
    if init is None:
        return InitOutcome(matches, None, False)
    refined = refine_initial(job.camera, cfg, init.points, init.idx1, init.idx2, f1, f2, init.cam2_from_cam1)
    if refined is None:
        log.info("initialization rejected after bundle adjustment")
        return InitOutcome(matches, None, True)
    points, kp1, kp2, pose2 = refined
    initial = InitialMap(((ref_index, ref_ts, f1), (index, timestamp, f2)), (np.eye(4), pose2), points, (kp1, kp2))
    return InitOutcome(matches, initial, False)


def with_words(outcome: InitOutcome, vocabulary: Vocabulary | None, direct_level: int) -> InitOutcome:
    """A successful outcome with the vocabulary words and direct-index nodes of its two frames' keypoints
    (:attr:`InitialMap.words`); other outcomes, or without a vocabulary, unchanged."""
    if outcome.initial is None or vocabulary is None:
        return outcome
    (_, _, f1), (_, _, f2) = outcome.initial.frames
    words = (vocabulary.transform(f1.descriptors, direct_level), vocabulary.transform(f2.descriptors, direct_level))
    return replace(outcome, initial=replace(outcome.initial, words=words))


def refine_initial(camera: Camera, config: SlamConfig, points: np.ndarray, kp1: np.ndarray, kp2: np.ndarray,
                   f1: Features, f2: Features, pose2: np.ndarray
                   ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray] | None:
    """Bundle-adjust a two-view map (``points (P, 3)`` in the first camera, seen at keypoints ``kp1``, ``kp2``)
    with the first frame fixed; drop points with an outlier observation; rescale to median depth 1. Returns
    ``(points, kp1, kp2, cam2_from_cam1)``, or None when too few points are left or the depth is not positive."""
    n = len(points)
    K = camera.K  # noqa: N806
    problem = bundle.BundleProblem(
        intrinsics=(K[0, 0], K[1, 1], K[0, 2], K[1, 2]),
        kf_ids=np.array([1, 0]),
        cam_from_world=np.stack([pose2, np.eye(4)]),
        fixed=np.array([False, True]),
        point_ids=np.arange(n),
        points=points,
        obs_kf=np.r_[np.zeros(n, np.int64), np.ones(n, np.int64)],  # index 0: the second frame
        obs_point=np.r_[np.arange(n), np.arange(n)],
        obs_uv=np.r_[f2.undistorted[kp2], f1.undistorted[kp1]],
        obs_sigma=np.sqrt(scale_sigma2(config, np.r_[f2.octaves[kp2], f1.octaves[kp1]])),
        iterations=20,
        solver=config.ba_solver,
    )
    result = bundle.solve_any(problem)
    keep = result.obs_inlier[:n] & result.obs_inlier[n:]
    pts = result.points[keep]
    depth = pts[:, 2]
    median = float(np.median(depth)) if len(depth) else 0.0
    if median <= 0 or len(pts) < config.init_min_triangulated // 2:
        return None
    pose = result.cam_from_world[0].copy()
    pose[:3, 3] /= median
    return pts / median, kp1[keep], kp2[keep], pose
