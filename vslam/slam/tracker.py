"""The tracker: the tracking state machine, the motion model, initialization and the keyframe decision.

It reads the map (on the owner's thread) and decides; the facade (:class:`vslam.slam.system.Slam`) makes the
changes through the map and the local mapper. The matching stages it chains are in :mod:`vslam.slam.tracking`.
"""

from __future__ import annotations

import enum
import logging
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from vslam.bow.vocabulary import Vocabulary
from vslam.camera import Camera
from vslam.slam import depth
from vslam.slam.clock import StageClock
from vslam.slam.config import SlamConfig
from vslam.slam.features import Features
from vslam.slam.initializer import InitialMap, InitJob, InitOutcome
from vslam.slam.map import Map
from vslam.slam.matching import PixelGrid, hamming_matrix
from vslam.slam.tracking import GRID_CELL_PX, FrameTracker, TrackResult
from vslam.transforms import interpolate_poses, invert_pose, orthonormalize_pose

log = logging.getLogger(__name__)


RELOCALIZATION_RADIUS_SCALE = 2.5
"""Widening of the first local-map search after a relocalization's PnP (whose pose rests on one keyframe's
landmarks and can be a few pixels off)."""

class TrackingState(enum.Enum):
    """State of the tracker after a frame."""

    NOT_INITIALIZED = "NOT_INITIALIZED"
    OK = "OK"
    LOST = "LOST"


@dataclass(frozen=True, eq=False)
class Tracked:
    """A frame tracked against the map."""

    result: TrackResult
    """Pose and landmark matches."""
    reference: int
    """The keyframe sharing most landmarks with the frame."""
    visible: np.ndarray
    """``(V,)`` landmark ids predicted in view (for the visibility counters)."""
    weak: bool
    """Tracked with few inliers: its pose is output but it does not drive the motion model."""
    wants_keyframe: bool
    """Whether the frame should become a keyframe (when the mapper can take one)."""
    urgent: bool = False
    """The frame is running out of map (:meth:`Tracker._running_out`): its keyframe must not wait."""


@dataclass
class _LastFrame:
    features: Features
    cam_from_world: np.ndarray
    point_ids: np.ndarray
    ref_kf: int
    is_keyframe: bool = False
    """The frame became keyframe ``ref_kf``: its matches grow with the keyframe's new landmarks."""


class Tracker:
    """Tracks frames against the map; see the module docstring."""

    def __init__(self, camera: Camera, config: SlamConfig, vocabulary: Vocabulary | None = None) -> None:
        """``vocabulary``: for relocalization through the map's keyframe database (None: descriptor votes)."""
        self.camera = camera
        self.config = config
        self.vocabulary = vocabulary
        self.stages = FrameTracker(camera, config)
        self.initialized_at_frame: int | None = None
        """The frame of the first initialization of the run."""
        self.lost_events = 0
        self.relocalizations = 0
        """Lost frames that found their place in the map again."""
        self.reset()

    def start_lost(self, index: int) -> None:
        """Track against a map made before (loaded): the first frame relocalizes in it; initialization counts as
        done at frame ``index``."""
        self.reset()
        self.state = TrackingState.LOST
        if self.initialized_at_frame is None:
            self.initialized_at_frame = index

    def reset(self) -> None:
        """Back to NOT_INITIALIZED, for a new map (the run's counters stay)."""
        self.state = TrackingState.NOT_INITIALIZED
        self._init_ref: tuple[int, float, Features] | None = None
        self._init_centres = np.zeros((0, 2))
        """``(N, 2)`` where each keypoint of the initialization reference was last matched, undistorted pixels."""
        self._init_centres_at = np.zeros(0, np.int64)
        """``(N,)`` index of the frame each of those was matched in (the reference's own, until matched)."""
        self._init_tried = -1
        """Index of the frame last tried against the reference."""
        self._last: _LastFrame | None = None
        self._velocity: np.ndarray | None = None
        self._weak = 0
        self._last_kf_frame = 0
        self._last_kf_inliers = 0
        self._relocalized_at: int | None = None
        """Frame index of the last relocalization."""

    @property
    def reference_keyframe(self) -> int | None:
        """The keyframe the last frame is anchored to."""
        return None if self._last is None else self._last.ref_kf

    # -------------------------------------------------------- initialization
    def init_job(self, index: int, timestamp: float, features: Features) -> InitJob | None:
        """The initialization attempt of a frame against the reference frame, or None when the frame becomes the
        reference (the first frame, or a reference with too few features).

        The matching window of each reference keypoint follows it: it is centred where the keypoint was matched
        in the last frame that matched it, so a motion larger than the window over several frames is followed.
        When the frames between are not tried (attempts beside tracking keep the frames that come during one), the
        centre is carried on at the keypoint's image velocity since the reference: over the 3-10 frames an
        attempt takes on KITTI 07 the windows lost the outer points (matches 1447 -> 112 -> 79), and the
        reference was taken again and again (initialized at frame 25-31 instead of 6-9)."""
        if self._init_ref is None or len(self._init_ref[2]) < self.config.init_min_matches:
            self._new_init_ref(index, timestamp, features)
            return None
        centres = self._init_centres.copy()
        ref_index = self._init_ref[0]
        if index - self._init_tried > 1:
            moved = np.flatnonzero(self._init_centres_at > ref_index)
            step = (index - ref_index) / (self._init_centres_at[moved] - ref_index)
            ref_px = self._init_ref[2].undistorted[moved]
            centres[moved] = ref_px + (centres[moved] - ref_px) * step[:, None]
        self._init_tried = index
        return InitJob(self._init_ref, (index, timestamp, features), centres, self.camera, self.config)

    def init_outcome(self, job: InitJob, outcome: InitOutcome) -> InitialMap | None:
        """Take the outcome of an attempt: the initial map, or None after choosing the next reference (the tried
        frame when the reference matches too little or is too old, else the same one with the window centres
        moved)."""
        if outcome.initial is not None:
            return outcome.initial
        cfg = self.config
        index, timestamp, features = job.current
        i1, i2 = outcome.matches
        if outcome.rejected_after_ba or len(i1) < cfg.init_min_matches or \
                index - job.reference[0] > cfg.init_max_frames_apart:
            self._new_init_ref(index, timestamp, features)
        else:
            self._init_centres[i1] = features.undistorted[i2]
            self._init_centres_at[i1] = index
        return None

    def _new_init_ref(self, index: int, timestamp: float, features: Features) -> None:
        self._init_ref = (index, timestamp, features)
        self._init_centres = features.undistorted.copy()
        self._init_centres_at = np.full(len(features), index, np.int64)

    def initialized(self, index: int, ref_index: int, features: Features, kf1_id: int,
                    cam_from_world: np.ndarray, point_ids: np.ndarray) -> None:
        """The initial map was written: the second keyframe is the last frame."""
        self.state = TrackingState.OK
        if self.initialized_at_frame is None:
            self.initialized_at_frame = index
        self._last = _LastFrame(features, cam_from_world.copy(), point_ids.copy(), kf1_id, True)
        self._last_kf_inliers = int((point_ids >= 0).sum())
        # the motion between the two frames, per frame, predicts the next one
        self._velocity = orthonormalize_pose(interpolate_poses(np.eye(4), cam_from_world,
                                                               1.0 / max(1, index - ref_index)))
        self._last_kf_frame = index

    # ------------------------------------------------------------- tracking
    def track(self, the_map: Map, index: int, features: Features,
              wait_for_map: Callable[[], bool] | None = None, clock: StageClock | None = None) -> Tracked | None:
        """Track a frame: the motion model (or the reference keyframe, or relocalization when lost), then the
        local map. None when lost.

        Tracking must not outrun the map: when the first stage is close to losing tracking (under
        ``tracking_margin`` times ``min_tracked`` matches), or the frame cannot be tracked at all,
        ``wait_for_map()`` (given by the map's owner) waits for the keyframes still being mapped and applies them;
        the frame is then tracked against their new landmarks (a failed frame is tried once more). A frame that
        merely runs out of map (:meth:`_running_out`) does not wait: it wants a keyframe. ``clock`` times the
        stages."""
        clock = clock or StageClock()
        tracked = self._attempt(the_map, features, wait_for_map, clock)
        if tracked is None and wait_for_map is not None and wait_for_map():
            tracked = self._attempt(the_map, features, None, clock)
        if tracked is None:
            self._set_lost(index)
            return None
        return self._decide(the_map, index, *tracked, features=features)

    def _attempt(self, the_map: Map, features: Features, wait_for_map: Callable[[], bool] | None,
                 clock: StageClock) -> tuple[TrackResult, dict[int, int], np.ndarray] | None:
        """``(result, landmarks shared per keyframe, landmarks predicted visible)``, or None; no state changes."""
        last = self._last
        grid = PixelGrid(features.undistorted, GRID_CELL_PX, features.octaves)
        result: TrackResult | None = None
        if self.state == TrackingState.OK and last is not None:
            predicted = last.cam_from_world
            if self._velocity is not None:
                predicted = np.linalg.matrix_power(self._velocity, self._weak + 1) @ last.cam_from_world
            with clock.stage("motion model"):
                result = self.stages.track_motion_model(the_map, features, grid, predicted, last.point_ids,
                                                        last.features.angles)
            if result is None and last.ref_kf in the_map.keyframes:
                with clock.stage("reference keyframe"):
                    result = self.stages.track_keyframe(the_map, features, the_map.keyframes[last.ref_kf])
        else:
            with clock.stage("relocalization"):
                return self._relocalize(the_map, features, grid, clock)
        if result is None:
            return None
        cfg = self.config
        result, counts, visible = self._local_map(the_map, features, grid, result, clock)
        if wait_for_map is not None and result.n_inliers < cfg.tracking_margin * cfg.min_tracked and wait_for_map():
            # close to losing tracking: searched again once the keyframes being mapped have their landmarks
            result = TrackResult(result.cam_from_world, the_map.resolve(result.point_ids), result.n_inliers)
            result, counts, visible = self._local_map(the_map, features, grid, result, clock)
        if result.n_inliers < cfg.min_tracked:
            return None
        return result, counts, visible

    def _relocalize(self, the_map: Map, features: Features, grid: PixelGrid,
                    clock: StageClock) -> tuple[TrackResult, dict[int, int], np.ndarray] | None:
        """A lost frame: PnP against each candidate keyframe, each pose then tracked against the local map; the
        candidate whose pose the local map supports best wins. A pose from one keyframe's landmarks alone can be
        off (fresh landmarks of a short baseline, all in one part of the image) while its own matches still fit
        it. The local map is searched coarsely first (``RELOCALIZATION_RADIUS_SCALE`` times the radius, as
        ORB-SLAM widens its search right after relocalizing), then as usual from the pose that gives."""
        best: tuple[TrackResult, dict[int, int], np.ndarray] | None = None
        best_kf = -1
        for kf_id in self._relocalization_candidates(the_map, features):
            first = self.stages.track_keyframe(the_map, features, the_map.keyframes[kf_id])
            if first is None:
                continue
            coarse = self._local_map(the_map, features, grid, first, clock, RELOCALIZATION_RADIUS_SCALE)
            tracked = self._local_map(the_map, features, grid, coarse[0], clock)
            log.debug("relocalization candidate %d: %d PnP inliers, %d with the local map", kf_id,
                      first.n_inliers, tracked[0].n_inliers)
            if best is None or tracked[0].n_inliers > best[0].n_inliers:
                best, best_kf = tracked, kf_id
        if best is None or best[0].n_inliers < self.config.min_tracked:
            return None
        log.info("relocalized against keyframe %d", best_kf)
        return best

    def _local_map(self, the_map: Map, features: Features, grid: PixelGrid, result: TrackResult,
                   clock: StageClock, radius_scale: float = 1.0) -> tuple[TrackResult, dict[int, int], np.ndarray]:
        """The local-map stage after a first pose: ``(result, landmarks shared per keyframe, landmarks predicted
        visible)``; ``radius_scale`` widens the search (see :meth:`FrameTracker.track_local_map`)."""
        counts = the_map.observer_counts(result.point_ids)
        last = self._last
        if not counts and last is not None and last.ref_kf in the_map.keyframes:
            counts[last.ref_kf] = 1
        with clock.stage("local map"):
            local = self.stages.local_keyframes(the_map, counts)
            result, visible = self.stages.track_local_map(the_map, features, grid, result, local, radius_scale)
        return result, counts, visible

    def _relocalization_candidates(self, the_map: Map, features: Features) -> list[int]:
        """Keyframes to try for relocalization, at most ``relocalization_candidates``: the keyframe database's
        best matches of the frame's bag of words, or without a vocabulary those that observe the most landmarks
        whose descriptors match a sample of the frame's (``relocalization_sample`` keypoints spread over the
        frame), most first."""
        cfg = self.config
        if self.vocabulary is not None and len(the_map.database) and len(features):
            found = the_map.database.query(self.vocabulary.bow_vector(features.descriptors),
                                           max_results=cfg.relocalization_candidates)
            ranked = [k for k, _ in found if k in the_map.keyframes]
            if ranked:
                return ranked
        ids = the_map.live_ids()
        if len(ids) == 0 or len(features) == 0:
            return []
        sample = np.unique(np.linspace(0, len(features) - 1, min(len(features), cfg.relocalization_sample)
                                       ).astype(int))
        dist = hamming_matrix(features.descriptors[sample], the_map.descriptors[ids])
        best = dist.argmin(axis=1)
        matched = ids[best[dist[np.arange(len(sample)), best] <= cfg.match_threshold_high]]
        votes = the_map.observer_counts(matched)
        return sorted(votes, key=lambda k: (-votes[k], -k))[: cfg.relocalization_candidates]

    def _running_out(self, n_matches: int) -> bool:
        """Whether a frame with ``n_matches`` is running out of map: under ``keyframe_urgent_ratio`` of what the
        last keyframe was made with, or under ``tracking_margin`` times ``min_tracked``."""
        cfg = self.config
        return n_matches < max(cfg.keyframe_urgent_ratio * self._last_kf_inliers, cfg.tracking_margin * cfg.min_tracked)

    def _decide(self, the_map: Map, index: int, result: TrackResult, counts: dict[int, int],
                visible: np.ndarray, features: Features | None = None) -> Tracked:
        """A tracked frame: the state, the motion model and the keyframe decision."""
        last = self._last
        cfg = self.config
        if self.state == TrackingState.LOST:
            self.relocalizations += 1
            self._relocalized_at = index
            log.info("frame %d: relocalized (%d inliers)", index, result.n_inliers)
        self.state = TrackingState.OK
        assert counts or last is not None, "a tracked frame shares landmarks with some keyframe"
        ref = max(counts, key=lambda k: (counts[k], k)) if counts else last.ref_kf  # type: ignore[union-attr]
        streak = self._weak
        weak = result.n_inliers < cfg.weak_inliers and streak < cfg.max_weak_frames
        if weak:
            self._weak += 1
        else:
            if streak == 0 and last is not None:
                self._velocity = orthonormalize_pose(result.cam_from_world @ invert_pose(last.cam_from_world))
            self._weak = 0
        # after a run of weak frames the matches are dwindling, not blurred away for a frame: a keyframe with
        # as few as min_tracked inliers brings new landmarks before tracking is lost
        floor = cfg.min_tracked if streak >= cfg.max_weak_frames else cfg.keyframe_min_inliers
        # a weak frame makes no keyframe (a blurred frame makes a poor one), unless the map is running out
        urgent = self._running_out(result.n_inliers)
        wants = (not weak or urgent) and self._need_keyframe(
            the_map, index, result, ref, cfg.min_tracked if weak else floor, features)
        return Tracked(result, ref, visible, weak, wants, urgent)

    def _set_lost(self, index: int) -> None:
        if self.state == TrackingState.OK:
            self.lost_events += 1
            log.info("tracking lost at frame %d", index)
        self.state = TrackingState.LOST
        self._velocity = None
        self._weak = 0

    def _need_keyframe(self, the_map: Map, index: int, result: TrackResult, ref: int, min_inliers: int,
                       features: Features | None = None) -> bool:
        """A keyframe is wanted when the frame tracks fewer than ``keyframe_tracked_ratio`` of the reference
        keyframe's well-observed landmarks, or fewer than ``keyframe_urgent_ratio`` of the landmarks the last
        keyframe was made with (the reference keyframe's landmarks lag while their observations are added), or
        (RGB-D, ``features`` with depth) when few of its close keypoints are tracked
        (:func:`vslam.slam.depth.needs_close_keyframe`)."""
        cfg = self.config
        kf = the_map.keyframes[ref]
        min_obs = 3 if len(the_map.keyframes) > 2 else 2
        ids = kf.point_ids[kf.point_ids >= 0]
        ref_tracked = int((the_map.n_observations(ids) >= min_obs).sum())
        since = index - self._last_kf_frame
        if since < self._min_interval() or result.n_inliers < min_inliers:
            return False
        if self._settling(index) and result.n_inliers >= 2 * cfg.min_tracked:
            return False
        return bool(result.n_inliers < cfg.keyframe_tracked_ratio * ref_tracked
                    or result.n_inliers < cfg.keyframe_urgent_ratio * self._last_kf_inliers
                    or (features is not None and depth.needs_close_keyframe(features, result.point_ids,
                                                                            self.camera, cfg)))

    def _settling(self, index: int) -> bool:
        """Whether frame ``index`` comes less than ``relocalization_keyframe_gap_s`` after a relocalization."""
        if self._relocalized_at is None:
            return False
        fps = self.camera.fps or 30.0
        return index - self._relocalized_at < self.config.relocalization_keyframe_gap_s * fps

    def _min_interval(self) -> int:
        if self.config.keyframe_min_interval > 0:
            return self.config.keyframe_min_interval
        fps = self.camera.fps or 30.0
        return max(1, int(round(fps / 10.0)))

    # ------------------------------------------------------ after a decision
    def keyframe_made(self, index: int, features: Features, kf_id: int, cam_from_world: np.ndarray,
                      point_ids: np.ndarray) -> None:
        """The frame became keyframe ``kf_id``: it is the last frame, anchored to itself."""
        self._last_kf_frame = index
        self._last_kf_inliers = int((point_ids >= 0).sum())
        self._last = _LastFrame(features, cam_from_world.copy(), point_ids.copy(), kf_id, True)

    def frame_done(self, features: Features, tracked: Tracked) -> None:
        """A tracked frame that is no keyframe: a strong one becomes the last frame."""
        if not tracked.weak:
            r = tracked.result
            self._last = _LastFrame(features, r.cam_from_world, r.point_ids.copy(), tracked.reference)

    def rescale_motion(self, scale: float) -> None:
        """A loop correction scaled the camera frame of the last frame's reference keyframe: so is the motion."""
        if self._velocity is not None:
            self._velocity = self._velocity.copy()
            self._velocity[:3, 3] *= scale

    def reanchor_last(self, the_map: Map, cam_from_ref: np.ndarray, ref_kf: int) -> None:
        """The keyframes moved: the last frame keeps its pose relative to keyframe ``ref_kf``, and its matches
        follow fusions (a removed reference keyframe is replaced by ``ref_kf``)."""
        last = self._last
        if last is None or ref_kf not in the_map.keyframes:
            return
        kf = the_map.keyframes[ref_kf]
        last.is_keyframe = last.is_keyframe and last.ref_kf == ref_kf
        last.ref_kf = ref_kf
        last.cam_from_world = cam_from_ref @ kf.cam_from_world
        last.point_ids = kf.point_ids.copy() if last.is_keyframe else the_map.resolve(last.point_ids)
