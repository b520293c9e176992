"""The SLAM system: a thin facade over the tracker, the local mapper, the back end and the map.

:class:`Slam` is the map's owner: each :meth:`Slam.track` call first applies the back-end results that have
come in (between frames, so the tracker never sees a half-applied change), then tracks the frame, and makes a
keyframe when the tracker wants one and the local mapper can take it (a mapper still busy with the previous
keyframe's triangulation means no new keyframe, as in ORB-SLAM, so a fast camera never builds a backlog).
Triangulation, fusion and local bundle adjustment run in the back end: a worker process by default, in line
with ``asynchronous=False`` (then a run is deterministic for a seed).
"""

from __future__ import annotations

import contextlib
import dataclasses
import logging
import time
from collections import deque
from collections.abc import Callable, Iterator
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass

import cv2
import numpy as np
from threadpoolctl import ThreadpoolController

from vslam.camera import Camera
from vslam.slam import backfill, bundle, stereo
from vslam.slam import depth as rgbd
from vslam.slam.backend import Backend, Vocabularies
from vslam.slam.bundle import BundleProblem, BundleResult
from vslam.slam.camera_field import FieldRefinement, refine_field
from vslam.slam.clock import StageClock
from vslam.slam.config import SlamConfig
from vslam.slam.features import Features, OrbExtractor
from vslam.slam.initializer import InitFrame, InitialMap
from vslam.slam.local_mapper import LocalMapper, build_problem
from vslam.slam.map import KeyFrame, Map
from vslam.slam.map_merger import MapMerger
from vslam.slam.monocular_start import FrameInput, MonocularStart, Started
from vslam.slam.records import FrameRecords
from vslam.slam.scale_monitor import ScaleMonitor
from vslam.slam.self_calibration import IntrinsicsRefinement, refine_intrinsics
from vslam.slam.snapshot import MapSnapshot
from vslam.slam.tracker import Tracked, Tracker, TrackingState
from vslam.transforms import invert_pose

log = logging.getLogger(__name__)

SLOW_FRAME_S = 0.1
"""A frame that keeps the tracking thread longer than this is logged (``-v``) with where its time went."""

SETTLE_HISTORY = 20
"""Frames whose tracking-thread times :meth:`Slam.settle` looks at (fewer at the start of a run: those there are)."""
SETTLE_MARGIN_S = 0.005
"""Time :meth:`Slam.settle` leaves free beyond what the next frame is expected to take, seconds."""

__all__ = ["FrameResult", "Slam", "TrackingState"]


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
    """Time of the map work done on the tracking thread for this frame: applying back-end results, inserting
    a keyframe and queueing its jobs (with ``inline``, the jobs themselves)."""


@dataclass(frozen=True)
class _Step:
    """What tracking one frame against the map did."""

    pose: np.ndarray | None
    """``(4, 4)`` cam_from_world, None when lost."""
    inliers: int
    """Pose inliers."""
    keyframe: bool
    """Whether the frame became a keyframe."""
    map_s: float
    """Seconds of map work on the tracking thread (waiting for the mapper, keyframe insertion)."""


class Slam:
    """Visual SLAM, monocular, RGB-D or stereo (``config.sensor``). Feed frames in time order with :meth:`track`; call
    :meth:`finish` at the end."""

    def __init__(self, camera: Camera, config: SlamConfig | None = None, asynchronous: bool = False,
                 backend: str | None = None, initial_map: Map | None = None, localize: bool = False,
                 init_in_order: bool = False, live: bool = False) -> None:
        """``backend``: ``inline``, ``thread`` or ``process`` (default: ``process`` when ``asynchronous``).
        ``initial_map``: a map made before (e.g. :meth:`vslam.mapio.SavedMap.to_map`): the first frame
        relocalizes in it, and mapping continues into it; with ``localize`` the map is only tracked against
        (localization mode: no keyframe is added, nothing of the map changes, a lost frame relocalizes).
        ``init_in_order``: each frame waits for the previous frame's monocular initialization attempt in the
        worker, so that every frame is tried, in order, as in line; by default an attempt holds up a frame only
        once several have come during it, and with ``live`` (a live camera, or frames paced as one: ``vslam run
        --realtime``) never (:mod:`vslam.slam.monocular_start`)."""
        self.camera = camera
        self.config = config or SlamConfig.for_image(camera.width, camera.height)
        cfg = self.config
        self.extractor = OrbExtractor(camera, cfg)
        self.right_extractor: OrbExtractor | None = None
        """Stereo: the extractor of the right images (the same settings as the left's)."""
        self._right_pool: ThreadPoolExecutor | None = None
        """Stereo: the thread extracting the right image's features beside the left's (OpenCV frees the GIL)."""
        if cfg.sensor == "stereo":
            if camera.stereo_baseline is None or camera.is_distorted:
                raise ValueError("stereo needs a rectified camera: no distortion and a stereo_baseline")
            self.right_extractor = OrbExtractor(camera, cfg)
            self._right_pool = ThreadPoolExecutor(1, thread_name_prefix="vslam-right")
        vocabularies = Vocabularies()  # one load of the file, shared with a back end in this process
        self._loops_before = (0, 0, 0.0)
        """Loops closed, loop checks and the longest loop-closing step (ms) of the maps left behind."""
        self.tracker = Tracker(camera, cfg, vocabularies.get(cfg.vocabulary))
        self.backend = Backend(backend or ("process" if asynchronous else "inline"), cfg.vocabulary, vocabularies)
        self._done_maps: list[tuple[Map, FrameRecords]] = []
        """The maps left behind when tracking stayed lost, with their frame records, oldest first (a map merged
        into the current one leaves the list)."""
        self._maps_started = 0
        """Maps started so far: the next one's number (:attr:`FrameRecord.map_number`)."""
        self.scale_monitor = ScaleMonitor()
        """Scale collapses of the monocular maps, logged as they happen."""
        self.merger = MapMerger(camera, cfg, self.backend, self._done_maps)
        """Map merging: the older maps join the current one where it finds their places."""
        self._start_map(Map(cfg.scale_factor, cfg.n_levels, cfg.covisibility_min_weight))
        self._n_frames = 0
        self._last_record = -1
        self._last_pose: np.ndarray | None = None
        self._finished = False
        self._blas = ThreadpoolController()
        self._waited_s = 0.0
        self._behind = False
        """Whether the live camera's frame about to be tracked comes too late to be done before the next one
        arrives (set by :meth:`settle`, for the next frame only)."""
        self.keyframes_deferred = 0
        """Keyframes a live camera's late frames wanted, left to a later frame (:meth:`settle`)."""
        self._frame_s: deque[float] = deque(maxlen=SETTLE_HISTORY)
        """Tracking-thread seconds of the last frames (what :meth:`settle` expects the next one to take)."""
        self.settle_s = 0.0
        """Time spent in :meth:`settle` waiting for and applying mapping results, seconds."""
        self.intrinsics: IntrinsicsRefinement | None = None
        """What the final refinement made of the camera (:mod:`vslam.slam.self_calibration`; None: not tried)."""
        self.camera_field: FieldRefinement | None = None
        """What the final refinement made of a correction field (:mod:`vslam.slam.camera_field`; None: not
        tried)."""
        self._settled_s = 0.0
        """:meth:`settle`'s time before the next frame: map work of that frame."""
        self.idle_map_s = 0.0
        """Time spent applying back-end results between frames (:meth:`idle`), seconds."""
        self.start = MonocularStart(self.tracker, self.backend, cfg, init_in_order, live)
        """The frames and attempts of a monocular initialization."""
        self._init_backlog: tuple[int, int, tuple[InitFrame, ...]] | None = None
        """Attempts beside tracking: the initial keyframes ``(first id, second id, frames between them)`` whose
        indexing and in-between poses wait for the first wait between frames, or else the next frame's map work
        (:meth:`_clear_init_backlog`)."""
        self._lost_since: float | None = None
        """Timestamp of the first frame of the current run of lost frames."""
        self.localize = localize
        """Localization mode: track against :attr:`map` without changing it."""
        if localize and initial_map is None:
            raise ValueError("localization needs a map (initial_map)")
        if initial_map is not None:
            self._use_map(initial_map)

    # ------------------------------------------------------------------ API
    @property
    def n_frames(self) -> int:
        """Frames given so far."""
        return self._n_frames

    @property
    def state(self) -> TrackingState:
        """Tracking state after the last frame."""
        return self.tracker.state

    @property
    def initialized_at_frame(self) -> int | None:
        """Index of the frame at which the map was initialized."""
        return self.tracker.initialized_at_frame

    @property
    def lost_events(self) -> int:
        """Times tracking was lost."""
        return self.tracker.lost_events

    @property
    def relocalizations(self) -> int:
        """Lost frames that found their place in the map again."""
        return self.tracker.relocalizations

    @property
    def loops_closed(self) -> int:
        """Loops closed over the run's maps."""
        return self.loop_stats()[0]

    def loop_stats(self) -> tuple[int, int, float]:
        """Over the run's maps: ``(loops closed, loop checks, longest loop-closing step on the tracking thread in
        ms)`` (see :attr:`vslam.slam.loop_closer.LoopCloser.owner_ms`)."""
        closer = self.mapper.loops
        closed, checks, longest = self._loops_before
        return closed + closer.loops_closed, checks + closer.checks, max([longest, *closer.owner_ms])

    def track(self, image: np.ndarray, timestamp: float, depth: np.ndarray | None = None,
              right: np.ndarray | None = None) -> FrameResult:
        """Track one ``(H, W)`` uint8 gray image taken at ``timestamp`` seconds. RGB-D (``config.sensor ==
        "rgbd"``): ``depth`` is the ``(H, W)`` depth image registered to it, float metres, 0 where none (a frame
        without one is tracked from its image alone, and cannot start a map). Stereo (``config.sensor ==
        "stereo"``, a rectified camera with ``stereo_baseline``): ``right`` is the ``(H, W)`` uint8 right image of
        the rectified pair, ``image`` the left (a frame without one is tracked as monocular)."""
        for name, other in (("depth", depth), ("right", right)):
            if other is not None and other.shape[:2] != image.shape[:2]:
                raise ValueError(f"{name} image is {other.shape[1]}x{other.shape[0]}, the image "
                                 f"{image.shape[1]}x{image.shape[0]}")
        with self._one_blas_thread(), self._one_opencv_thread():
            return self._track(image, timestamp, depth if self.config.sensor == "rgbd" else None,
                               right if self.config.sensor == "stereo" else None)

    def idle(self, timeout_s: float) -> bool:
        """Map work between frames, for a caller that waits for its next frame (a live camera's, :class:`Pacer`):
        runs the chores of the keyframes mapped so far (:meth:`LocalMapper.run_chores`), or else waits at most
        ``timeout_s`` seconds for a back-end result and applies the one that came, so that the next frame does not
        begin with it. Returns whether there was any work to do or wait for (False: the caller may sleep).
        The applying may run past ``timeout_s``; its time is summed in :attr:`idle_map_s`."""
        if self._finished or self.tracker.state == TrackingState.NOT_INITIALIZED or self.backend.kind == "inline":
            return False
        if self._init_backlog is not None or self.mapper.has_chores:
            self.idle_map_s += self._timed_map_work(self._run_chores)
            return True
        if not self.backend.pending:
            return False
        if self.backend.wait_any(timeout_s):
            self.idle_map_s += self._timed_map_work(lambda: self._apply_backend(wait=False))
        return True

    def settle(self, seconds_to_next: float, live: bool = True) -> None:
        """Before tracking a live camera's frame, with ``seconds_to_next`` until the next frame arrives: when a
        keyframe is being mapped and the frame can afford it (the time left beyond what the last frames took,
        their 90th percentile plus :data:`SETTLE_MARGIN_S`; early in a run, where the kept frames of a slow
        initialization attempt can make a keyframe by the tenth frame, the frames there are), wait that long at
        most for the mapping result and apply it, so that the frame is tracked against the keyframe's new
        landmarks, as the next frame would be in line (``--sync``). Tracked without them, the frame still finds
        the old landmarks it shares with the keyframe, asks for no keyframe, and the map gets fewer keyframes
        than the camera's motion calls for (KITTI 07 at 10 Hz, docs/profile.md). A camera whose frames leave no
        time to spare never waits. The time counts as the frame's map work (its ``map_ms``, stage "waiting for
        the mapper before the frame").

        A frame with less time to the next one than the last frames' median is late: done at its usual cost,
        the next frame starts late too, and when that piles up to a frame period, a frame is dropped. Such a
        frame makes no keyframe unless it is running out of map (:attr:`Tracked.urgent`): a keyframe costs the
        tracking thread its insertion now and, over the next frames, its mapping and bundle-adjustment results,
        about as much as a frame (``docs/profile.md``). A later frame that is on time takes it. Nor does it run
        the mapped keyframes' chores (:meth:`LocalMapper.run_chores`), left to a wait between frames or a later
        frame.

        ``live=False``: a frame read from a file (``vslam run`` without ``--realtime``), with the sequence's
        frame period as ``seconds_to_next``: it waits as a camera at that rate would let it, so that the map gets
        the keyframes the live camera's would, and the waits never make the feed slower than the camera; flat out,
        KITTI 07 got about 50 keyframes instead of 80-100, and 0.35-0.41 m instead of 0.32-0.39 (``docs/
        profile.md``). Its next frame waits for it, so it is never late."""
        self._behind = live and bool(self._frame_s) and seconds_to_next < float(np.median(self._frame_s))
        if self._finished or self.backend.kind == "inline" or not self.mapper.mapping_pending \
                or self.tracker.state == TrackingState.NOT_INITIALIZED or not self._frame_s:
            return
        deadline = time.perf_counter() + seconds_to_next - float(np.percentile(self._frame_s, 90)) - SETTLE_MARGIN_S

        def apply_until_deadline() -> None:
            while self.mapper.mapping_pending and self.backend.wait_any(deadline - time.perf_counter()):
                self._apply_backend(wait=False)

        spent = self._timed_map_work(apply_until_deadline)
        self._settled_s += spent
        self.settle_s += spent

    def _run_chores(self) -> None:
        self._clear_init_backlog()
        self.mapper.run_chores()

    def _timed_map_work(self, work: Callable[[], None]) -> float:
        """Run map work outside a frame's tracking (between frames, or before one), on one BLAS thread; returns
        its seconds."""
        t0 = time.perf_counter()
        with self._one_blas_thread():
            work()
        return time.perf_counter() - t0

    def _one_blas_thread(self) -> contextlib.AbstractContextManager[object]:
        """BLAS on one thread while the system works: its products are small and the second core belongs to the
        back end; a multi-threaded BLAS is many times slower here (docs/benchmarks_bundle.md)."""
        return self._blas.limit(limits=1, user_api="blas")

    @contextlib.contextmanager
    def _one_opencv_thread(self) -> Iterator[None]:
        """OpenCV on one thread while a frame is tracked beside the back-end process (restored after it). Split
        over both cores, an image operation waits for its half on the core the worker keeps busy: flat-out teddy
        frames took 5-10 % longer, and paced teddy dropped 28-38 frames against 17-25 (docs/profile.md). In line
        the second core is free; with the back end on a thread of this process, whose OpenCV calls share the
        setting, it is left alone."""
        before = cv2.getNumThreads()
        if self.backend.kind != "process" or before == 1:
            yield
            return
        cv2.setNumThreads(1)
        try:
            yield
        finally:
            cv2.setNumThreads(before)

    def _track(self, image: np.ndarray, timestamp: float, depth: np.ndarray | None = None,
               right: np.ndarray | None = None) -> FrameResult:
        index = self._n_frames
        self._n_frames += 1
        clock = StageClock()
        t0 = time.perf_counter()
        if self.tracker.state != TrackingState.NOT_INITIALIZED:
            with clock.stage("back-end results"):
                self._clear_init_backlog()  # unless a wait between frames did it (a live camera's)
                self._apply_backend(wait=False, chores=not self._behind)  # a late frame leaves them for later
        t1 = time.perf_counter()
        with clock.stage("extraction"):
            if right is not None and self.right_extractor is not None:
                features = self._stereo_features(image, right, clock)
            else:
                features = self.extractor(image)
            if depth is not None:
                features = rgbd.with_depth(features, depth)
            colors = _colors_at(image, features.pixels)
        map_s = t1 - t0
        settled_s, self._settled_s = self._settled_s, 0.0
        if settled_s:
            clock.add("waiting for the mapper before the frame", settled_s)
        if self.tracker.state == TrackingState.NOT_INITIALIZED:
            with clock.stage("initialization"):
                step = self._initialize(FrameInput(index, timestamp, features, colors))
        else:
            step = self._track_frame(FrameInput(index, timestamp, features, colors), clock)
        self._behind = False  # settle's word holds for one frame
        if step is None:
            step = _Step(None, 0, False, 0.0)
        pose, inliers, keyframe = step.pose, step.inliers, step.keyframe
        track_s, map_s = time.perf_counter() - t1 - step.map_s, map_s + step.map_s
        if pose is not None:
            self._last_pose = pose
        self._frame_s.append(track_s + map_s)  # the frame's own work (settle's wait would feed on itself)
        map_s += settled_s
        if track_s + map_s > SLOW_FRAME_S:
            log.info("frame %d took %.0f ms: %s", index, 1000 * (track_s + map_s), clock.describe())
        return FrameResult(index, timestamp, self.tracker.state, None if pose is None else pose.copy(), inliers,
                           keyframe, track_s * 1000, map_s * 1000)

    def _stereo_features(self, left: np.ndarray, right: np.ndarray, clock: StageClock) -> Features:
        """The left image's features with depths from their matches in the right image."""
        assert self.right_extractor is not None and self._right_pool is not None
        pending = self._right_pool.submit(self.right_extractor.extract, right)
        features, left_levels = self.extractor.extract(left)
        right_features, right_levels = pending.result()
        with clock.stage("stereo matching"):
            return stereo.with_stereo(features, left_levels, right_features, right_levels, self.camera, self.config)

    def _track_frame(self, frame: FrameInput, clock: StageClock) -> _Step:
        """Track a frame against the map (and make it a keyframe when it should be one)."""
        self._waited_s = 0.0
        tracked = self.tracker.track(self.map, frame.index, frame.features, self._wait_for_map, clock)
        map_s = self._waited_s
        clock.add("waiting for the mapper", self._waited_s)
        if tracked is None:
            return self._after_lost(frame) or _Step(None, 0, False, map_s)
        self._lost_since = None
        t0 = time.perf_counter()
        with clock.stage("keyframe" if tracked.wants_keyframe else "bookkeeping"):
            keyframe = self._after_tracking(frame.index, frame.timestamp, frame.features, frame.colors, tracked)
        return _Step(tracked.result.cam_from_world, tracked.result.n_inliers, keyframe,
                     map_s + time.perf_counter() - t0)

    def _initialize(self, frame: FrameInput) -> _Step | None:
        """The next frame of a monocular initialization (:mod:`vslam.slam.monocular_start`); returns what became
        of it once there is a map (None while there is none). RGB-D: the map starts from the frame itself when it
        has enough keypoints with depth (:meth:`_initialize_from_depth`)."""
        if self.config.has_depth:
            return self._initialize_from_depth(frame)
        started = self.start.offer(frame)
        if started is None:
            return None
        pose, inliers = self._begin_map(started)
        if started.current_is_second:
            return _Step(pose, inliers, True, 0.0)
        return self._track_frame(frame, StageClock())

    def _begin_map(self, started: Started) -> tuple[np.ndarray, int]:
        """Write a successful attempt's initial map, then track the frames kept meanwhile (attempts beside
        tracking), in order, as frames fed flat out: each may become a keyframe, and the back end's results are
        applied between them. (Tracked for their poses alone, the kept frames of a slow attempt left the newest
        frame far from the two initial keyframes: on the sample an attempt of 0.55 s kept 24 frames, and tracking
        was lost 24 frames after the map began, docs/profile.md.) Returns ``(pose, landmarks)`` of the second
        initial keyframe."""
        made = self._write_initial_map(started.initial, started.colors, started.between)
        for f in started.kept:
            if self.tracker.state == TrackingState.NOT_INITIALIZED:
                break
            self._apply_backend(wait=False)
            self._track_frame(f, StageClock())
        return made

    def wait_ready(self, timeout_s: float = 60.0) -> bool:
        """Wait until the back-end worker has started (at most ``timeout_s``); returns whether it has. Until then
        the initialization attempts run on the tracking thread: a caller that feeds frames flat out waits first."""
        return self.backend.wait_ready(timeout_s)

    def _initialize_from_depth(self, frame: FrameInput) -> _Step | None:
        """RGB-D: the first keyframe at the origin with a landmark at every keypoint with depth (no two-view
        initialization); None when the frame has too few."""
        kps = rgbd.initial_keypoints(frame.features, self.config)
        if kps is None:
            return None
        m = self.map
        kf = m.insert_keyframe(frame.index, frame.timestamp, frame.features, np.eye(4),
                               np.full(len(frame.features), -1, np.int64), frame.colors)
        ids = rgbd.add_depth_landmarks(m, kf.id, self.camera, self.config, kps)
        self._last_record = self.records.add(frame.index, frame.timestamp, kf.id, np.eye(4))
        self._index_words(m, [kf])
        self.tracker.initialized(frame.index, frame.index, frame.features, kf.id, kf.cam_from_world, kf.point_ids)
        log.info("map started from frame %d: %d landmarks from depth", frame.index, len(ids))
        return _Step(kf.cam_from_world, len(ids), True, 0.0)

    def finish(self, final_ba: bool = True) -> None:
        """Wait for background work, then refine all keyframes and landmarks with a global bundle adjustment."""
        if self._finished:
            return
        with self._one_blas_thread():
            self._finish(final_ba)

    def _finish(self, final_ba: bool) -> None:
        if self.tracker.state == TrackingState.NOT_INITIALIZED:
            started = self.start.finish()  # the last attempt (it may still initialize)
            if started is not None:
                self._begin_map(started)
        self._clear_init_backlog()
        self._apply_backend(wait=True)
        self.backend.close()
        if self.localize:  # the map stays as it was: only the frames are refined on it
            self.records.refine(self.map)
        elif final_ba and self.config.final_ba_iterations > 0:
            for the_map, records in self._maps():
                if len(the_map.keyframes) < 2:
                    continue
                problem, result = self._final_adjustment(the_map)
                if self._refines_intrinsics():
                    self.intrinsics = refine_intrinsics(problem, result, self.camera)
                    if self.intrinsics.accepted:  # the whole map again (the refinement saw a subset)
                        self._take_camera(self.intrinsics.camera)
                        problem, result = self._final_adjustment(the_map)
                    if self.intrinsics.accepted and self.config.refine_camera_field:  # the file shown off
                        self.camera_field = refine_field(problem, result, self.camera, self.config.seed)
                        if self.camera_field.accepted:
                            self._take_camera(self.camera_field.camera)
                            self._final_adjustment(the_map)
                records.refine(the_map)
        self._finished = True

    def _final_adjustment(self, the_map: Map) -> tuple[BundleProblem, BundleResult]:
        """The final global BA of ``the_map`` with the current camera, applied; its problem and result. The first
        keyframe is fixed, as in ORB-SLAM's global BA: a monocular map's scale is left to the damping. Fixing the
        second one too (5 degrees of freedom beyond the gauge) froze the error of its pose relative to the first
        (the stress highway, --sync: 0.134 -> 0.085 m with one; docs/profile.md)."""
        kf_ids = sorted(the_map.keyframes)
        problem = build_problem(the_map, self.camera, self.config, kf_ids[1:], kf_ids[:1], the_map.live_ids(),
                                self.config.final_ba_iterations)
        result = bundle.solve_any(problem)
        the_map.apply_bundle(problem, result)
        return problem, result

    def _refines_intrinsics(self) -> bool:
        """Whether the final refinement refines the camera (:mod:`vslam.slam.self_calibration`): a monocular run
        of one map (several maps share the camera, and each has its own scale)."""
        return self.config.refine_intrinsics and not self.config.has_depth and self.n_maps == 1

    def _take_camera(self, camera: Camera) -> None:
        """Use ``camera`` from now on: every keyframe's and frame's keypoints are undistorted again with it."""
        old = self.camera
        for the_map, records in self._maps():
            for kf in the_map.keyframes.values():
                kf.features = dataclasses.replace(kf.features, undistorted=camera.undistort_pixels(kf.features.pixels))
            records.take_camera(old, camera)
        self.camera = camera

    def close(self) -> None:
        """Stop the back-end worker without a final bundle adjustment."""
        self.backend.close()
        if self._right_pool is not None:
            self._right_pool.shutdown()

    @property
    def n_maps(self) -> int:
        """Maps of the run: a new one is started when tracking stays lost (``SlamConfig.new_map_after_s``), and
        an older one merged into the current one when it is found again (:attr:`maps_merged`)."""
        return len(self._done_maps) + 1

    @property
    def maps_merged(self) -> int:
        """Older maps merged into the current one (:mod:`vslam.slam.map_merger`)."""
        return self.merger.maps_merged

    def frame_maps(self) -> dict[int, int]:
        """Frame index -> the map each tracked frame was tracked in (numbered as the maps were started; a merged
        map's frames keep their number)."""
        return {r.index: r.map_number for _, records in self._maps() for r in records.records}

    @property
    def main_map(self) -> Map:
        """The map with the most tracked frames (the one the outputs describe)."""
        return self._main()[0]

    def trajectory(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Every tracked frame of the main map (:attr:`main_map`): ``(frame indices (T,), timestamps (T,),
        cam_from_world (T, 4, 4))``.

        Each frame's pose is stored relative to its reference keyframe, so the returned poses include all
        keyframe refinements made since the frame was tracked.
        """
        the_map, records = self._main()
        return records.trajectory(the_map)

    def map_trajectories(self) -> list[tuple[np.ndarray, np.ndarray, np.ndarray]]:
        """:meth:`trajectory` of every map, in the order the maps were started (each in its own frame)."""
        return [records.trajectory(the_map) for the_map, records in self._maps()]

    def keyframe_poses(self) -> tuple[np.ndarray, np.ndarray]:
        """``(timestamps (K,), cam_from_world (K, 4, 4))`` of the main map's keyframes in time order."""
        the_map = self.main_map
        kfs = [the_map.keyframes[k] for k in sorted(the_map.keyframes)]
        if not kfs:
            return np.zeros(0), np.zeros((0, 4, 4))
        return np.array([k.timestamp for k in kfs]), np.stack([k.cam_from_world for k in kfs])

    def snapshot(self) -> MapSnapshot:
        """A frozen copy of the map and the latest pose, for readers on other threads (call it from the thread
        that calls :meth:`track`, e.g. between frames, and hand the snapshot over)."""
        return self.map.snapshot(self._last_pose)

    # -------------------------------------------------------------- helpers
    def _use_map(self, the_map: Map) -> None:
        """Start on a map made before: its keyframes join the keyframe database (from their words, or their
        descriptors), and the tracker relocalizes in it."""
        self._index_words(the_map, list(the_map.keyframes.values()))
        self._maps_started = 0  # it replaces the empty first map
        self._start_map(the_map)
        self.tracker.start_lost(0)

    def _start_map(self, the_map: Map) -> None:
        """Make ``the_map`` the one tracked and mapped into, with new frame records and a local mapper."""
        if hasattr(self, "mapper"):
            self._run_chores()  # the old map's last keyframes join its database
            self._loops_before = self.loop_stats()
        self.map = the_map
        self.records = FrameRecords(self.camera, self.config, self._maps_started)
        self._maps_started += 1
        self.scale_monitor.forget()
        self.mapper = LocalMapper(self.camera, self.config, the_map, self.backend, self._remove_keyframe,
                                  None if self.config.has_depth else self.scale_monitor)
        self.merger.start_map(self.mapper, self.records)

    def _index_words(self, the_map: Map, kfs: list[KeyFrame]) -> None:
        """Put keyframes in the map's keyframe database, from their words (computed from their descriptors where
        they have none yet); local mapping does it for every other keyframe."""
        vocabulary = self.tracker.vocabulary
        if vocabulary is None:
            return
        for kf in kfs:
            words, nodes = kf.words, kf.nodes
            if words is None or nodes is None:
                words, nodes = vocabulary.transform(kf.features.descriptors, self.config.bow_direct_level)
            the_map.set_words(kf.id, words, nodes, vocabulary.bow_from_words(words))

    def _maps(self) -> list[tuple[Map, FrameRecords]]:
        return [*self._done_maps, (self.map, self.records)]

    def _main(self) -> tuple[Map, FrameRecords]:
        """The map with the most tracked frames (the latest of equals) and its records."""
        maps = self._maps()
        return max(reversed(maps), key=lambda mr: len(mr[1].records))

    def _after_lost(self, frame: FrameInput) -> _Step | None:
        """Tracking failed on ``frame``: after ``new_map_after_s`` of failed relocalization, start a new map
        (the old one is kept, its pending jobs applied first) and try ``frame`` as its first frame."""
        if self._lost_since is None:
            self._lost_since = frame.timestamp
        if self.localize or frame.timestamp - self._lost_since < self.config.new_map_after_s:
            return None
        self._apply_backend(wait=True)
        old = self.map
        log.info("tracking lost for %.1f s at frame %d: map %d kept (%d keyframes, %d frames), a new map starts",
                 frame.timestamp - self._lost_since, frame.index, self.n_maps - 1, len(old.keyframes),
                 len(self.records.records))
        for kf_id in old.keyframes:
            self.backend.forget(kf_id)
        self._done_maps.append((old, self.records))
        cfg = self.config
        self._start_map(Map(cfg.scale_factor, cfg.n_levels, cfg.covisibility_min_weight, old.next_keyframe_id))
        self.tracker.reset()
        self._last_record = -1
        self._lost_since = None
        return self._initialize(frame)

    def _write_initial_map(self, initial: InitialMap, colors: np.ndarray, between: tuple[InitFrame, ...]
                           ) -> tuple[np.ndarray, int]:
        m = self.map
        (i0, t0, f0), (i1, t1, f1) = initial.frames
        kp0, kp1 = initial.keypoints
        kf0 = m.insert_keyframe(i0, t0, f0, initial.cam_from_world[0], np.full(len(f0), -1, np.int64))
        ids = m.add_landmarks(initial.points, f0.descriptors[kp0], kf0.id, colors[kp1])
        m.add_observations(kf0.id, ids, kp0)
        point_ids = np.full(len(f1), -1, np.int64)
        point_ids[kp1] = ids
        kf1 = m.insert_keyframe(i1, t1, f1, initial.cam_from_world[1], point_ids, colors)
        self.records.add(i0, t0, kf0.id, np.eye(4))
        self._last_record = self.records.add(i1, t1, kf1.id, np.eye(4))
        if initial.words is not None:  # the attempt's worker computed them
            for kf, (words, nodes) in zip((kf0, kf1), initial.words, strict=True):
                m.set_words(kf.id, words, nodes)
        self._init_backlog = (kf0.id, kf1.id, between)
        if self.start.in_order or self.backend.kind == "inline":  # else the kept frames are due first
            self._clear_init_backlog()
        self.tracker.initialized(i1, i0, f1, kf1.id, kf1.cam_from_world, kf1.point_ids)
        return kf1.cam_from_world, len(ids)

    def _clear_init_backlog(self) -> None:
        """Index the initial keyframes in the keyframe database and record the poses of the frames between them
        (none of which tracking needs at once: the frames kept during the attempt are due first)."""
        if self._init_backlog is None:
            return
        k0, k1, between = self._init_backlog
        self._init_backlog = None
        kf0, kf1 = self.map.keyframes.get(k0), self.map.keyframes.get(k1)
        self._index_words(self.map, [kf for kf in (kf0, kf1) if kf is not None])
        if kf0 is not None and kf1 is not None:
            self._track_between(kf0, kf1, between)
        elif between:
            log.info("frames %s between the initial keyframes left untracked: a keyframe was culled first",
                     [f[0] for f in between])

    def _track_between(self, kf0: KeyFrame, kf1: KeyFrame, between: tuple[InitFrame, ...]) -> None:
        """Record the poses of the frames ``between`` the two initial keyframes (:mod:`vslam.slam.backfill`),
        each relative to the nearer keyframe in time."""
        for done in backfill.track_between(self.tracker.stages, self.map, kf0, kf1, list(between),
                                           self.config.min_tracked):
            ref = kf0 if done.timestamp - kf0.timestamp <= kf1.timestamp - done.timestamp else kf1
            self.records.add(done.index, done.timestamp, ref.id,
                             done.result.cam_from_world @ invert_pose(ref.cam_from_world),
                             (done.features, done.result.point_ids))

    def _after_tracking(self, index: int, timestamp: float, features: Features, colors: np.ndarray,
                        tracked: Tracked) -> bool:
        m = self.map
        r = tracked.result
        if not self.localize:
            m.count_tracking(tracked.visible, r.point_ids[r.point_ids >= 0])
        if tracked.wants_keyframe and self._behind and not tracked.urgent and not self.localize:
            self.keyframes_deferred += 1  # a late live frame: a keyframe's map work would make later ones late
        elif tracked.wants_keyframe and not self.localize and self.mapper.mapping_pending < self.config.mapping_queue:
            kf = m.insert_keyframe(index, timestamp, features, r.cam_from_world, r.point_ids, colors,
                                   descriptors_later=self.mapper.descriptors_later)
            if self.config.has_depth:  # close keypoints make landmarks at once (tracked from the next frame)
                self.mapper.add_recent(rgbd.add_depth_landmarks(m, kf.id, self.camera, self.config))
            self._last_record = self.records.add(index, timestamp, kf.id, np.eye(4))
            self.tracker.keyframe_made(index, features, kf.id, kf.cam_from_world, kf.point_ids)
            self.mapper.add_keyframe(kf)
            if self.backend.kind == "inline":
                self._apply_backend(wait=True)
            return True
        ref_pose = m.keyframes[tracked.reference].cam_from_world
        i = self.records.add(index, timestamp, tracked.reference, r.cam_from_world @ invert_pose(ref_pose),
                             (features, r.point_ids))
        if not tracked.weak:
            self._last_record = i
        self.tracker.frame_done(features, tracked)
        return False

    def _wait_for_map(self) -> bool:
        """Wait for the keyframes being mapped and apply them (the tracker runs out of map); returns whether
        there were any. The time counts as map work of the frame."""
        if not self.mapper.mapping_pending:
            return False
        t0 = time.perf_counter()
        self.mapper.wait_for_mapping(self._protected())
        self._reanchor_last()
        self._waited_s += time.perf_counter() - t0
        return True

    def _apply_backend(self, wait: bool, chores: bool = True) -> None:
        if self.mapper.step(self._protected(), wait=wait, chores=chores):
            self._reanchor_last()

    def _protected(self) -> set[int]:
        """Keyframes that culling must keep: the tracker's reference."""
        ref = self.tracker.reference_keyframe
        return set() if ref is None else {ref}

    def _reanchor_last(self) -> None:
        """The keyframes moved: the tracker's last frame follows its record's reference keyframe (and, after a
        loop correction, the frame records and the motion model follow the keyframes' new scales)."""
        scales = self.mapper.loops.corrected_scales
        if scales:
            self.records.rescale(scales)
            ref = self.records.records[self._last_record].ref_kf if self._last_record >= 0 else None
            if ref in scales:
                self.tracker.rescale_motion(scales[ref])
            scales.clear()
        anchored = self.records.pose(self.map, self._last_record) if self._last_record >= 0 else None
        if anchored is not None:
            self.tracker.reanchor_last(self.map, *anchored)

    def _remove_keyframe(self, kf_id: int) -> None:
        """Remove a culled keyframe, moving the frames anchored to it to a neighbour."""
        self.records.reanchor(self.map, kf_id)
        self.map.remove_keyframe(kf_id)


def _colors_at(image: np.ndarray, pixels: np.ndarray) -> np.ndarray:
    """``(N, 3)`` uint8 RGB colours of a gray ``(H, W)`` or RGB ``(H, W, 3)`` image at pixels ``(N, 2)``."""
    if len(pixels) == 0:
        return np.zeros((0, 3), np.uint8)
    h, w = image.shape[:2]
    x = np.clip(pixels[:, 0].astype(np.int64), 0, w - 1)
    y = np.clip(pixels[:, 1].astype(np.int64), 0, h - 1)
    values = image[y, x]
    return np.repeat(values[:, None], 3, axis=1) if values.ndim == 1 else values[:, :3].astype(np.uint8)
