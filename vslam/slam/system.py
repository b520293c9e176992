"""The SLAM system: owns the map, tracks frames, inserts keyframes and runs local mapping.

Local bundle adjustment is a pure function of a frozen :class:`~vslam.slam.bundle.BundleProblem`; in asynchronous
mode it runs in a worker process (gtsam holds the GIL, so a thread would stall tracking) and its result is applied
at the start of a later frame. In synchronous mode it runs in line, which makes a run deterministic for a seed.
"""

from __future__ import annotations

import enum
import logging
import multiprocessing
import time
from concurrent.futures import Future, ProcessPoolExecutor
from dataclasses import dataclass

import numpy as np

from vslam.camera import Camera
from vslam.slam import bundle
from vslam.slam.config import SlamConfig
from vslam.slam.features import Features, OrbExtractor, scale_sigma2
from vslam.slam.geometry import optimize_pose
from vslam.slam.initializer import Initializer
from vslam.slam.local_mapping import LocalMapper, apply_bundle_result
from vslam.slam.map import Map
from vslam.slam.matching import PixelGrid
from vslam.slam.tracking import FrameTracker, TrackResult
from vslam.slam.worker import init_worker
from vslam.transforms import interpolate_poses, invert_pose, orthonormalize_pose

log = logging.getLogger(__name__)


class TrackingState(enum.Enum):
    """State of the tracker after a frame."""

    NOT_INITIALIZED = "NOT_INITIALIZED"
    OK = "OK"
    LOST = "LOST"


@dataclass(frozen=True)
class FrameResult:
    """What :meth:`Slam.track` returns for one frame."""

    index: int
    """Index of the frame in the order it was given."""
    timestamp: float
    """Time of the frame, seconds."""
    state: TrackingState
    """Tracking state after this frame."""
    cam_from_world: np.ndarray | None
    """``(4, 4)`` pose estimated online (None unless tracked); the final trajectory is refined later."""
    n_inliers: int
    """Landmark matches that passed pose optimization."""
    keyframe: bool
    """Whether a keyframe was made from this frame."""
    track_ms: float
    """Time of feature extraction and tracking, milliseconds."""
    mapping_ms: float
    """Time of local-mapping work done in line for this frame (keyframe insertion, triangulation, fusion)."""


@dataclass
class _Record:
    """A tracked frame: its pose relative to a reference keyframe, and its landmark matches (None for the
    frame a keyframe was made from, whose pose is the keyframe's)."""

    index: int
    timestamp: float
    ref_kf: int
    cam_from_ref: np.ndarray
    point_ids: np.ndarray | None = None
    """``(M,)`` matched landmark ids."""
    uv: np.ndarray | None = None
    """``(M, 2)`` their keypoints, ideal pixels."""
    sigma2: np.ndarray | None = None
    """``(M,)`` keypoint variances, pixels^2."""


@dataclass
class _LastFrame:
    features: Features
    cam_from_world: np.ndarray
    point_ids: np.ndarray
    ref_kf: int


class Slam:
    """Monocular visual SLAM. Feed frames in time order with :meth:`track`; call :meth:`finish` at the end."""

    def __init__(self, camera: Camera, config: SlamConfig | None = None, asynchronous: bool = False) -> None:
        self.camera = camera
        self.config = config or SlamConfig.for_image(camera.width, camera.height)
        self.map = Map(self.config.scale_factor, self.config.n_levels)
        self.extractor = OrbExtractor(camera, self.config)
        self.initializer = Initializer(camera, self.config)
        self.tracker = FrameTracker(camera, self.config)
        self.mapper = LocalMapper(camera, self.config)
        self.state = TrackingState.NOT_INITIALIZED
        self.initialized_at_frame: int | None = None
        self.lost_events = 0
        self._records: list[_Record] = []
        self._kf_records: dict[int, list[int]] = {}
        self._n_frames = 0
        self._init_ref: tuple[int, float, Features] | None = None
        self._last: _LastFrame | None = None
        self._velocity: np.ndarray | None = None
        self._weak = 0
        self._last_record = -1
        self._last_kf_frame = 0
        self._executor: ProcessPoolExecutor | None = None
        if asynchronous:
            self._executor = ProcessPoolExecutor(max_workers=1, mp_context=multiprocessing.get_context("spawn"),
                                                 initializer=init_worker)
            self._executor.submit(bundle.warm_up)  # load gtsam in the worker before the first keyframe
        self._pending: tuple[bundle.BundleProblem, Future[bundle.BundleResult]] | None = None
        self._ba_due = False
        self._finished = False

    # ------------------------------------------------------------------ API
    @property
    def n_frames(self) -> int:
        """Frames given so far."""
        return self._n_frames

    def track(self, image: np.ndarray, timestamp: float) -> FrameResult:
        """Track one ``(H, W)`` uint8 gray image taken at ``timestamp`` seconds."""
        index = self._n_frames
        self._n_frames += 1
        self._collect_bundle(wait=False)
        t0 = time.perf_counter()
        features = self.extractor(image)
        keyframe = False
        inliers = 0
        pose: np.ndarray | None = None
        mapping_ms = 0.0
        if self.state == TrackingState.NOT_INITIALIZED:
            ok = self._initialize(index, timestamp, features)
            track_ms = (time.perf_counter() - t0) * 1000
            if ok:
                keyframe = True
                assert self._last is not None
                pose = self._last.cam_from_world
                inliers = int((self._last.point_ids >= 0).sum())
        else:
            result = self._track_frame(features)
            track_ms = (time.perf_counter() - t0) * 1000
            if result is not None:
                pose, inliers = result.cam_from_world, result.n_inliers
                t1 = time.perf_counter()
                keyframe = self._after_tracking(index, timestamp, features, result)
                mapping_ms = (time.perf_counter() - t1) * 1000
        return FrameResult(index, timestamp, self.state, None if pose is None else pose.copy(), inliers, keyframe,
                           track_ms, mapping_ms)

    def finish(self, final_ba: bool = True) -> None:
        """Wait for background work, then refine all keyframes and landmarks with a global bundle adjustment."""
        if self._finished:
            return
        self._collect_bundle(wait=True)
        if self._executor is not None:
            self._executor.shutdown(wait=True)
            self._executor = None
        if final_ba and self.config.final_ba_iterations > 0 and len(self.map.keyframes) >= 2:
            kf_ids = sorted(self.map.keyframes)
            n_fixed = 2 if len(kf_ids) > 2 else 1  # two fix the scale of a monocular map too
            problem = self.mapper.build_problem(self.map, kf_ids[n_fixed:], kf_ids[:n_fixed],
                                                self.map.live_ids(), self.config.final_ba_iterations)
            apply_bundle_result(self.map, problem, bundle.solve(problem))
            self._refine_frames()
        self._finished = True

    def close(self) -> None:
        """Stop the worker process without a final bundle adjustment."""
        if self._executor is not None:
            self._executor.shutdown(wait=False, cancel_futures=True)
            self._executor = None

    def trajectory(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Every tracked frame: ``(frame indices (T,), timestamps (T,), cam_from_world (T, 4, 4))``.

        Each frame's pose is stored relative to its reference keyframe, so the returned poses include all
        keyframe refinements made since the frame was tracked.
        """
        idx, ts, poses = [], [], []
        for r in self._records:
            kf = self.map.keyframes.get(r.ref_kf)
            if kf is None:
                continue
            idx.append(r.index)
            ts.append(r.timestamp)
            poses.append(r.cam_from_ref @ kf.cam_from_world)
        if not poses:
            return np.zeros(0, int), np.zeros(0), np.zeros((0, 4, 4))
        return np.array(idx), np.array(ts), np.stack(poses)

    def keyframe_poses(self) -> tuple[np.ndarray, np.ndarray]:
        """``(timestamps (K,), cam_from_world (K, 4, 4))`` of the keyframes in time order."""
        kfs = [self.map.keyframes[k] for k in sorted(self.map.keyframes)]
        if not kfs:
            return np.zeros(0), np.zeros((0, 4, 4))
        return np.array([k.timestamp for k in kfs]), np.stack([k.cam_from_world for k in kfs])

    # -------------------------------------------------------- initialization
    def _initialize(self, index: int, timestamp: float, features: Features) -> bool:
        cfg = self.config
        if self._init_ref is None or len(self._init_ref[2]) < cfg.init_min_matches:
            self._init_ref = (index, timestamp, features)
            return False
        ref_index, ref_ts, ref_features = self._init_ref
        patient = timestamp - ref_ts < cfg.init_patience_s
        matches = self.initializer.match(ref_features, features)
        init = self.initializer.try_initialize(
            ref_features, features, cfg.init_good_parallax_deg if patient else cfg.init_min_parallax_deg, matches)
        if init is None:
            if len(matches[0]) < cfg.init_min_matches or index - ref_index > cfg.init_max_frames_apart:
                self._init_ref = (index, timestamp, features)
            return False
        m = self.map
        ids = m.add_landmarks(init.points, ref_features.descriptors[init.idx1], 0)
        kf0 = m.add_keyframe(ref_index, ref_ts, ref_features, np.eye(4), np.full(len(ref_features), -1))
        kf1 = m.add_keyframe(index, timestamp, features, init.cam2_from_cam1, np.full(len(features), -1))
        for pid, a, b in zip(ids, init.idx1, init.idx2, strict=True):
            m.add_observation(int(pid), kf0.id, int(a))
            m.add_observation(int(pid), kf1.id, int(b))
        m.update_covisibility(kf0.id)
        m.update_landmarks(ids)
        problem = self.mapper.build_problem(m, [kf1.id], [kf0.id], ids, 20)
        apply_bundle_result(m, problem, bundle.solve(problem))
        live = m.live_ids()
        depth = (m.positions[live] @ kf0.cam_from_world[:3, :3].T + kf0.cam_from_world[:3, 3])[:, 2]
        median = float(np.median(depth)) if len(depth) else 0.0
        if median <= 0 or len(live) < cfg.init_min_triangulated // 2:
            log.info("initialization rejected after bundle adjustment (%d points)", len(live))
            self.map = Map(cfg.scale_factor, cfg.n_levels)
            self.mapper = LocalMapper(self.camera, cfg)
            self._init_ref = (index, timestamp, features)
            return False
        m.positions[live] /= median
        kf1.cam_from_world[:3, 3] /= median
        m.update_landmarks(live)
        self.state = TrackingState.OK
        self.initialized_at_frame = index
        self._add_record(_Record(ref_index, ref_ts, kf0.id, np.eye(4)))
        self._last_record = self._add_record(_Record(index, timestamp, kf1.id, np.eye(4)))
        self._last = _LastFrame(features, kf1.cam_from_world.copy(), kf1.point_ids.copy(), kf1.id)
        # the motion between the two frames, per frame, predicts the next one
        self._velocity = orthonormalize_pose(interpolate_poses(np.eye(4), kf1.cam_from_world,
                                                               1.0 / max(1, index - ref_index)))
        self._last_kf_frame = index
        return True

    # ------------------------------------------------------------- tracking
    def _track_frame(self, features: Features) -> TrackResult | None:
        m = self.map
        last = self._last
        assert last is not None
        coarse = PixelGrid(features.undistorted, 48.0)
        result: TrackResult | None = None
        if self.state == TrackingState.OK:
            predicted = last.cam_from_world
            if self._velocity is not None:
                predicted = np.linalg.matrix_power(self._velocity, self._weak + 1) @ last.cam_from_world
            result = self.tracker.track_motion_model(m, features, coarse, predicted, last.point_ids,
                                                     last.features.angles)
            if result is None and last.ref_kf in m.keyframes:
                result = self.tracker.track_keyframe(m, features, m.keyframes[last.ref_kf])
        else:
            # relocalization: every keyframe, newest first (a place-recognition index would rank them instead)
            for kf_id in sorted(m.keyframes, reverse=True):
                result = self.tracker.track_keyframe(m, features, m.keyframes[kf_id])
                if result is not None:
                    log.info("relocalized against keyframe %d", kf_id)
                    break
        if result is None:
            self._set_lost()
            return None
        local = self.tracker.local_keyframes(m, result.point_ids, last.ref_kf)
        fine = PixelGrid(features.undistorted, 16.0)
        result, visible = self.tracker.track_local_map(m, features, fine, result, local)
        if result.n_inliers < self.config.min_tracked:
            self._set_lost()
            return None
        m.visible[visible] += 1
        matched = result.point_ids[result.point_ids >= 0]
        m.found[matched] += 1
        self.state = TrackingState.OK
        return result

    def _set_lost(self) -> None:
        if self.state == TrackingState.OK:
            self.lost_events += 1
            log.info("tracking lost at frame %d", self._n_frames - 1)
        self.state = TrackingState.LOST
        self._velocity = None
        self._weak = 0

    def _after_tracking(self, index: int, timestamp: float, features: Features, result: TrackResult) -> bool:
        m = self.map
        last = self._last
        assert last is not None
        counts: dict[int, int] = {}
        for pid in result.point_ids[result.point_ids >= 0]:
            for kf_id in m.observations[int(pid)]:
                counts[kf_id] = counts.get(kf_id, 0) + 1
        ref = max(counts, key=lambda k: counts[k]) if counts else last.ref_kf
        streak = self._weak
        weak = result.n_inliers < self.config.weak_inliers and streak < self.config.max_weak_frames
        if weak:
            self._weak += 1
        else:
            if streak == 0:
                self._velocity = orthonormalize_pose(result.cam_from_world @ invert_pose(last.cam_from_world))
            self._weak = 0
        # after a run of weak frames the matches are dwindling, not blurred away for a frame: a keyframe with
        # as few as min_tracked inliers brings new landmarks before tracking is lost
        floor = self.config.min_tracked if streak >= self.config.max_weak_frames else self.config.keyframe_min_inliers
        keyframe = not weak and self._need_keyframe(index, result, ref, floor)
        if keyframe:
            kf = m.add_keyframe(index, timestamp, features, result.cam_from_world, result.point_ids)
            self._last_kf_frame = index
            self._last_record = self._add_record(_Record(index, timestamp, kf.id, np.eye(4)))
            self._last = _LastFrame(features, kf.cam_from_world.copy(), kf.point_ids.copy(), kf.id)
            self._local_mapping(kf.id)  # may move the keyframe: the last frame follows it
            self._last.point_ids = kf.point_ids.copy()
        else:
            ref_pose = m.keyframes[ref].cam_from_world
            rec = _Record(index, timestamp, ref, result.cam_from_world @ invert_pose(ref_pose))
            index_of_record = self._add_record(self._with_matches(rec, features, result.point_ids))
            if not weak:
                self._last = _LastFrame(features, result.cam_from_world, result.point_ids.copy(), ref)
                self._last_record = index_of_record
        return keyframe

    def _need_keyframe(self, index: int, result: TrackResult, ref: int, min_inliers: int) -> bool:
        cfg = self.config
        m = self.map
        kf = m.keyframes[ref]
        min_obs = 3 if len(m.keyframes) > 2 else 2
        ids = kf.point_ids[kf.point_ids >= 0]
        ref_tracked = sum(1 for p in ids if m.alive[p] and len(m.observations[int(p)]) >= min_obs)
        since = index - self._last_kf_frame
        # triangulation and fusion run in line, so the map is never behind the tracker; only bundle adjustment
        # runs in the worker, and a keyframe made while it is busy is adjusted with the next one
        c1 = since >= self._min_interval()
        c2 = min_inliers <= result.n_inliers < cfg.keyframe_tracked_ratio * ref_tracked
        return bool(c1 and c2)

    def _min_interval(self) -> int:
        if self.config.keyframe_min_interval > 0:
            return self.config.keyframe_min_interval
        fps = self.camera.fps or 30.0
        return max(1, int(round(fps / 10.0)))

    # -------------------------------------------------------- local mapping
    def _local_mapping(self, kf_id: int) -> None:
        m = self.map
        kf = m.keyframes[kf_id]
        self.mapper.cull_landmarks(m, kf_id)
        self.mapper.triangulate(m, kf)
        self.mapper.fuse(m, kf)
        m.update_covisibility(kf_id)
        for n in kf.best_covisible(self.config.covisible_keyframes):
            m.update_covisibility(n)
        if self._executor is None:
            problem = self.mapper.local_problem(m, kf)
            if problem is not None:
                apply_bundle_result(m, problem, bundle.solve(problem))
                self._cull_keyframes(problem)
                self._refresh_last()
        elif self._pending is None:
            problem = self.mapper.local_problem(m, kf)
            if problem is not None:
                self._pending = (problem, self._executor.submit(bundle.solve, problem))
        else:
            self._ba_due = True

    def _collect_bundle(self, wait: bool) -> None:
        while self._pending is not None:
            problem, future = self._pending
            if not wait and not future.done():
                return
            apply_bundle_result(self.map, problem, future.result())
            self._pending = None
            self._cull_keyframes(problem)
            self._refresh_last()
            if self._ba_due and self._executor is not None and self.map.keyframes:
                self._ba_due = False
                latest = self.map.keyframes[max(self.map.keyframes)]
                nxt = self.mapper.local_problem(self.map, latest)
                if nxt is not None:
                    self._pending = (nxt, self._executor.submit(bundle.solve, nxt))
            if not wait:
                return

    def _refresh_last(self) -> None:
        """Re-anchor the last frame on its reference keyframe after the keyframes moved."""
        last = self._last
        if last is None or self._last_record < 0:
            return
        rec = self._records[self._last_record]
        kf = self.map.keyframes.get(rec.ref_kf)
        if kf is not None:
            last.cam_from_world = rec.cam_from_ref @ kf.cam_from_world

    # ----------------------------------------------------- keyframe culling
    def _cull_keyframes(self, problem: bundle.BundleProblem) -> None:
        """After a bundle adjustment: remove the free keyframes it left with too few observations, and the
        redundant neighbours of the newest keyframe. The first keyframe and the newest are never removed."""
        m = self.map
        if len(m.keyframes) <= 2:
            return
        newest = max(m.keyframes)
        protected = {min(m.keyframes), newest}
        if self._last is not None:
            protected.add(self._last.ref_kf)
        doomed = []
        for i, kf_id in enumerate(problem.kf_ids):
            kf = m.keyframes.get(int(kf_id))
            if kf is None or problem.fixed[i] or kf.id in protected:
                continue
            if int((kf.point_ids >= 0).sum()) < self.config.keyframe_min_observations:
                doomed.append(kf.id)
        if newest == int(problem.kf_ids[0]):
            # young keyframes still gather the observations of their new landmarks: never culled as redundant
            young = set(sorted(m.keyframes)[-self.config.keyframe_cull_age:])
            doomed += [k for k in self.mapper.redundant_keyframes(m, m.keyframes[newest], protected | young)
                       if k not in doomed]
        for kf_id in doomed:
            self._remove_keyframe(kf_id)
        if doomed:
            log.debug("culled keyframes %s", doomed)

    def _remove_keyframe(self, kf_id: int) -> None:
        """Remove a keyframe, re-anchoring the frames that refer to it on a neighbour keyframe."""
        m = self.map
        kf = m.keyframes[kf_id]
        others = [k for k in kf.best_covisible(5) if k in m.keyframes]
        if not others:
            others = [min(m.keyframes, key=lambda k: abs(k - kf_id) if k != kf_id else 1 << 60)]
        new_ref = m.keyframes[others[0]]
        ref_from_new = kf.cam_from_world @ invert_pose(new_ref.cam_from_world)
        moved = self._kf_records.pop(kf_id, [])
        for i in moved:
            rec = self._records[i]
            if rec.point_ids is None:  # the keyframe's own frame: keep its matches for the final refinement
                self._with_matches(rec, kf.features, kf.point_ids)
            rec.cam_from_ref = rec.cam_from_ref @ ref_from_new
            rec.ref_kf = new_ref.id
        self._kf_records.setdefault(new_ref.id, []).extend(moved)
        if self._last is not None and self._last.ref_kf == kf_id:
            self._last.ref_kf = new_ref.id
        m.remove_keyframe(kf_id)

    def _with_matches(self, rec: _Record, features: Features, point_ids: np.ndarray) -> _Record:
        """``rec`` given the landmark matches ``point_ids`` (per keypoint, -1 for none) of its frame."""
        kp = np.flatnonzero(point_ids >= 0)
        rec.point_ids = point_ids[kp].copy()
        rec.uv = features.undistorted[kp]
        rec.sigma2 = scale_sigma2(self.config, features.octaves[kp])
        return rec

    def _add_record(self, rec: _Record) -> int:
        """Append a frame record; returns its index."""
        self._kf_records.setdefault(rec.ref_kf, []).append(len(self._records))
        self._records.append(rec)
        return len(self._records) - 1

    def _refine_frames(self) -> None:
        """Re-optimize the pose of every frame that is not a keyframe on its own matches in the final map."""
        m = self.map
        refined = 0
        for rec in self._records:
            kf = m.keyframes.get(rec.ref_kf)
            if rec.point_ids is None or kf is None:
                continue
            ids = m.resolve(rec.point_ids)
            ok = ids >= 0
            if ok.sum() < self.config.min_tracked:
                continue
            assert rec.uv is not None and rec.sigma2 is not None
            start = rec.cam_from_ref @ kf.cam_from_world
            est = optimize_pose(self.camera.K, start, m.positions[ids[ok]], rec.uv[ok], rec.sigma2[ok])
            if est.n_inliers >= self.config.min_tracked:
                rec.cam_from_ref = est.cam_from_world @ invert_pose(kf.cam_from_world)
                refined += 1
        log.debug("refined %d frame poses on the final map", refined)
