"""One SLAM run over a sequence: open it, track every frame, refine, evaluate, write the output folder.

:func:`run` is the Python API behind ``vslam run``::

    import vslam

    result = vslam.run("datasets/tum_fr3_teddy_sample", out="out/demo", asynchronous=False, seed=3)
    print(result.summary["frames_tracked"], result.ate_rmse_m)

The camera is ``camera`` (a :class:`~vslam.camera.Camera` or a camera YAML file) when given, else the
sequence's own. The SLAM settings are ``SlamConfig.for_image(width, height, seed=seed)``. In synchronous mode
(``asynchronous=False``) the same input and seed give identical trajectory files.

A first Ctrl-C (SIGINT) stops feeding frames after the current one; the run then finishes (final bundle
adjustment), evaluates and writes its outputs for the frames done so far, and :attr:`RunResult.interrupted`
is true. A second Ctrl-C stops at once (the final bundle adjustment is skipped; the outputs are still
written). The SIGINT handler is only installed while frames are fed, and only when :func:`run` is called from
the main thread with Python's default handler. SIGINT is blocked while a frame is tracked (it takes effect
after the frame), which also keeps it from the bundle adjustment worker process that the frame may start.

Live-camera mode (``realtime=True``, ``vslam run --realtime``): frames are fed at the sequence's rate, as a
camera would deliver them (:class:`vslam.pacing.Pacer`): frame ``i`` arrives at wall time ``start + (t_i - t_0)``;
when the tracker is free it takes the newest frame that has arrived, sleeping until the next arrival when none is
waiting. A frame that arrived while the tracker was busy and was superseded by a newer one before the tracker
became free is dropped: never decoded (image files; a video's frames are decoded and dropped), never given to
``Slam.track``, and counted in ``frames_dropped``. An image that has not arrived yet is decoded while waiting for
it. While the tracker waits for a frame it applies the back end's finished results (``Slam.idle``), so that
the next frame does not begin with them; a frame that has time to spare before the next one arrives first waits
for the keyframe being mapped (``Slam.settle``), so that it is tracked against that keyframe's new landmarks.
Without ``realtime`` every frame is fed as soon as the tracker takes it, after waiting for the keyframe being
mapped at most as long as a camera at the sequence's rate would leave (``Slam.settle`` with the frame period;
``flat_out=True``, ``vslam run --flat-out``: never).

``summary.json`` (:attr:`RunResult.summary`) holds at least ``frames`` (frames fed to the tracker, i.e. given to
``Slam.track``), ``frames_listed`` (frames of the sequence's list), ``frames_arrived`` (frames the run went through:
fed, dropped or unreadable; ``frames_listed`` unless interrupted), ``frames_dropped`` (live-camera mode; 0
otherwise), ``realtime``, ``idle_map_s`` (live-camera mode: seconds spent applying back-end results between frames),
``settle_s`` (seconds frames waited, before being tracked, for the keyframe being mapped: ``Slam.settle``),
``flat_out``, ``intrinsics`` (monocular, one map: the final refinement's verdict on the camera, its refined focal
length and radial terms and whether the map took them, :mod:`vslam.slam.self_calibration`; ``null`` when not tried),
``camera_field`` (the same for the correction field after it, :mod:`vslam.slam.camera_field`),
``keyframes_deferred`` (live-camera mode: keyframes that late frames wanted and left to a later frame,
``Slam.settle``), ``frames_tracked`` (poses in ``trajectory.tum``), ``initialized_at_frame`` (0-based, counted in
frames fed; ``null`` when never initialized), ``keyframes``, ``landmarks``, ``lost_events``, ``relocalizations``
(lost frames that found their place again in the map), ``scale_collapses`` (monocular: scale collapses seen while
mapping, :mod:`vslam.slam.scale_monitor`), ``loops_closed``, ``loop_checks`` (keyframes whose loop candidates were
verified geometrically), ``loop_step_ms_max`` (the longest step of loop closing on the tracking thread),
``maps_merged`` (older maps merged into the current one when it found their places, :mod:`vslam.slam.map_merger`),
``merge_step_ms_max`` (the longest step of merging on the tracking thread, ``null`` without one), ``loop_closure``,
``maps`` (a new map starts when tracking stays lost; the maps left after merging; the outputs describe the one with
the most frames, ``maps/<k>/trajectory.tum`` each map's frames when there are several), ``map_frames`` (frames of
each), ``frames_tracked_all_maps``, ``wall_s`` (the whole run: opening, feeding, final refinement) and ``fps``
(frames / wall_s), ``feed_s`` (wall time from the first frame fed to the return of the last track call) and
``feed_fps`` (frames / feed_s), ``finish_s`` (the final refinement, ``Slam.finish``), ``track_ms_median``,
``track_ms_p95``, ``track_ms_max``, ``mapping_ms_median``, ``frame_ms_median``, ``frame_ms_p95``, ``frame_ms_max``
(tracking plus the mapping work done in line), ``peak_rss_mb``, ``skipped_frames`` (unreadable images; RGB-D and
stereo frames without a usable depth or right image), ``states`` (frames per tracking state) and, against ground
truth, ``ate_rmse_m``, ``ate_matched``, ``scale`` and the early map's ``early_scale_ratio`` and
``early_error_ratio`` (:mod:`vslam.trajectory.early_map`; ``null`` without ground truth). It also has ``lost_runs``
(``[first frame, length]``, in frames fed, of each run of frames not tracked after the first tracked one:
:mod:`vslam.lost_runs`), ``relocalization_frames_max`` (the longest of those runs after which tracking came back in
the same map; ``null`` if none did) and ``edit`` (:meth:`SequenceEdit.to_json`, ``null`` without an edit).

Sequence edits (``edit``, ``vslam run --reverse / --palindrome / --jump-back A:B / --blackout START:COUNT``;
:mod:`vslam.sources.edit`) re-order, re-time or black out the frames of the opened sequence (after
``max_frames``); the ground truth of the run (``groundtruth.tum``, the ATE) is then the edited one, a pose per
frame of the edited sequence at its new timestamp.
"""

from __future__ import annotations

import contextlib
import logging
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from vslam.camera import Camera
from vslam.errors import InputError
from vslam.mapio.model import take_map
from vslam.run_feed import Feed, Progress, StopRequest, peak_rss_mb, sigint_deferred, sigint_stops
from vslam.trajectory.io import Trajectory
from vslam.transforms import invert_pose

if TYPE_CHECKING:
    from vslam.mapio import CheckpointWriter
    from vslam.slam.map import Map
    from vslam.slam.system import FrameResult
    from vslam.sources.edit import SequenceEdit
    from vslam.trajectory.evaluate import Evaluation
    from vslam.viewer.live import LiveViewer

log = logging.getLogger(__name__)

MODES: tuple[str, ...] = ("mono", "rgbd", "stereo")
#: ``--mode`` values: a sensor mode, or ``auto`` (:func:`resolve_mode`)
MODE_CHOICES: tuple[str, ...] = ("auto", *MODES)
#: the map folder inside the output folder
MAP_DIR = "map"
#: alignment of the evaluation against ground truth: a monocular trajectory's scale is free, an RGB-D one's metric
EVAL_ALIGN = "sim3"
EVAL_ALIGN_BY_MODE: dict[str, str] = {"mono": "sim3", "rgbd": "se3", "stereo": "se3"}


def resolve_mode(mode: str, path: Path) -> str:
    """The sensor mode of ``mode`` for a sequence: ``auto`` is ``rgbd`` for a TUM folder with ``depth.txt``,
    ``stereo`` for a KITTI sequence with ``image_1/`` and for an EuRoC ``mav0`` with ``cam0/`` and ``cam1/``,
    else ``mono``."""
    if mode != "auto":
        return mode
    from vslam.sources import detect_layout
    from vslam.sources.euroc import euroc_root, is_euroc_stereo
    from vslam.sources.kitti import is_kitti_stereo

    layout = detect_layout(path)
    if layout == "tum" and (path / "depth.txt").is_file():
        return "rgbd"
    if (layout == "kitti" and is_kitti_stereo(path)) or (layout == "euroc" and is_euroc_stereo(euroc_root(path))):
        return "stereo"
    return "mono"


@dataclass(frozen=True)
class RunConfig:
    """What to run: the arguments of :func:`run` (and of ``vslam run``)."""

    path: Path
    """The sequence: an image folder, a video file or a dataset folder (TUM, EuRoC, KITTI)."""
    camera: Camera | Path | None = None
    """The camera, or a camera YAML file to load; ``None``: the sequence's own camera."""
    fps: float | None = None
    """Frame rate for image folders and videos (datasets with timestamps ignore it)."""
    out: Path | None = None
    """Output folder for the files of :mod:`vslam.outputs`; ``None``: write nothing."""
    max_frames: int | None = None
    """Read only the first ``max_frames`` frames of the sequence."""
    seed: int = 0
    """Seed of every random choice of the SLAM (``SlamConfig.seed``)."""
    asynchronous: bool = True
    """Local mapping and bundle adjustment beside tracking (``False``: in line, deterministic for a seed)."""
    backend: str | None = None
    """Where the asynchronous back end runs: ``process`` (the default) or ``thread``; ``inline`` is the same as
    ``asynchronous=False``."""
    progress: bool = False
    """Show a tqdm progress bar on stderr (it turns itself off when stderr is not a terminal)."""
    mode: str = "mono"
    """Sensor mode: ``"mono"`` (monocular), ``"rgbd"`` (colour and registered depth images: a TUM folder with
    ``depth.txt``; frames without a usable depth image are skipped and counted in ``skipped_frames``),
    ``"stereo"`` (a rectified pair: a KITTI sequence with ``image_1/`` or an EuRoC ``mav0`` with ``cam1/``,
    :mod:`vslam.sources.stereo`; frames without a usable right image are skipped and counted likewise) or
    ``"auto"`` (:func:`resolve_mode`)."""
    realtime: bool = False
    """Live-camera mode: feed frames at the sequence's rate, dropping the ones that arrive while the tracker is
    busy and are superseded before it is free (see the module docstring)."""
    flat_out: bool = False
    """Without :attr:`realtime`: feed every frame as soon as the tracker is free, never waiting for the mapper.
    By default a frame first waits for the keyframe being mapped, at most as long as a camera at the sequence's
    rate would leave it (``Slam.settle``): the map gets the keyframes the motion calls for, and the run is fed
    no slower than the camera on that account."""
    checkpoint_every: int | None = None
    """Write the map folder ``out/map`` every this many new keyframes while the run goes on (on a writer
    thread; ``None``: only at the end)."""
    save_map: bool = True
    """Write the map folder ``out/map`` at the end of the run (:func:`vslam.mapio.save_map`)."""
    vocabulary: Path | None = None
    """Bag-of-words vocabulary file (our ``.npz`` or ORB-SLAM's DBoW2 ``ORBvoc.txt``); ``None``: the one shipped
    with vslam."""
    map: Path | None = None
    """A map folder of an earlier run (``OUT/map``, or ``OUT``): tracking starts by relocalizing in it, and
    mapping continues into it (the extended map is what this run saves)."""
    localize: bool = False
    """With :attr:`map`: localization mode, tracking against the map without adding keyframes or changing it."""
    loop_closure: bool = True
    """Detect revisited places and correct the map by them (``SlamConfig.loop_closure``)."""
    refine_intrinsics: bool = True
    """Monocular: let the final refinement refine the camera's focal length and radial terms when the map asks
    for it (``SlamConfig.refine_intrinsics``); ``summary.json``'s ``intrinsics`` says what it found."""
    edit: SequenceEdit | None = None
    """Play the sequence reversed, as a palindrome, with a jump back or a blackout (:mod:`vslam.sources.edit`);
    the run's ground truth is then the edited sequence's, and frame indices (``RunResult.frame_indices``, the
    progress) are positions in the edited order. In live-camera mode the edited frames are decoded in order, the
    superseded ones decoded and dropped (as a video's). ``None``: as it is."""


@dataclass(frozen=True, eq=False)
class RunResult:
    """What :func:`run` returns."""

    config: RunConfig
    """The run's arguments."""
    summary: dict[str, Any]
    """The contents of ``summary.json`` (see the module docstring)."""
    trajectory: Trajectory
    """Final ``world_from_cam`` poses of every tracked frame (``trajectory.tum``)."""
    frame_indices: np.ndarray
    """``(T,)`` int: the sequence's frame index (:attr:`vslam.sources.Frame.index`) of each pose."""
    keyframes: Trajectory
    """Final ``world_from_cam`` poses of the keyframes (``keyframes.tum``)."""
    landmarks: np.ndarray
    """``(P, 3)`` world positions of the live landmarks (``points.ply``)."""
    evaluation: Evaluation | None
    """The :class:`vslam.trajectory.evaluate.Evaluation` against the ground truth (Sim3 alignment), or
    ``None`` without ground truth or when too few poses match it."""
    groundtruth: Trajectory | None
    """The ground truth over the time span of the frames fed, ±1 s (``groundtruth.tum``), or ``None``."""
    frames: tuple[FrameResult, ...]
    """The :class:`vslam.slam.system.FrameResult` of every frame fed, in order."""
    interrupted: bool
    """Whether Ctrl-C stopped the run before the end of the sequence."""
    written: tuple[Path, ...] = field(default=())
    """The files written (empty when ``config.out`` is ``None``)."""

    @property
    def ate_rmse_m(self) -> float | None:
        """ATE RMSE after Sim3 alignment, metres (``None`` without an evaluation)."""
        return None if self.evaluation is None else float(self.evaluation.ate.stats.rmse)


def run(
    path: str | Path,
    camera: Camera | str | Path | None = None,
    fps: float | None = None,
    out: str | Path | None = None,
    max_frames: int | None = None,
    seed: int = 0,
    asynchronous: bool = True,
    progress: bool = False,
    mode: str = "mono",
    realtime: bool = False,
    flat_out: bool = False,
    backend: str | None = None,
    checkpoint_every: int | None = None,
    vocabulary: str | Path | None = None,
    map: str | Path | None = None,  # noqa: A002 - the option's name
    localize: bool = False,
    loop_closure: bool = True,
    refine_intrinsics: bool = True,
    edit: SequenceEdit | None = None,
) -> RunResult:
    """Run SLAM on a sequence; see the module docstring and :class:`RunConfig` for the arguments.

    Raises:
        InputError: a missing path, an empty folder, a bad camera file, an image size that differs from the
            camera's, timestamps that do not increase, an output folder that cannot be written.
    """
    cam = camera if camera is None or isinstance(camera, Camera) else Path(camera)
    config = RunConfig(
        path=Path(path),
        camera=cam,
        fps=fps,
        out=None if out is None else Path(out),
        max_frames=max_frames,
        seed=seed,
        asynchronous=asynchronous,
        progress=progress,
        mode=mode,
        realtime=realtime,
        flat_out=flat_out,
        backend=backend,
        checkpoint_every=checkpoint_every,
        vocabulary=None if vocabulary is None else Path(vocabulary),
        map=None if map is None else Path(map),
        localize=localize,
        loop_closure=loop_closure,
        refine_intrinsics=refine_intrinsics,
        edit=edit,
    )
    return run_config(config)


# --------------------------------------------------------------------------------------------- helpers


def _percentile(values: list[float], q: float) -> float | None:
    return float(np.percentile(values, q)) if values else None


def _initial_map(config: RunConfig, camera: Camera) -> Map | None:
    """The map of ``config.map`` rebuilt (checked: readable, of the same image size), or None."""
    if config.map is None:
        if config.localize:
            raise InputError("--localize needs the map to localize in: --map DIR")
        return None
    from vslam.mapio import find_map_dir, load_map

    saved = load_map(config.map)
    size, ours = (saved.camera.width, saved.camera.height), (camera.width, camera.height)
    if size != ours:
        raise InputError(f"the map was made with {size[0]}x{size[1]} images, the sequence has {ours[0]}x{ours[1]}",
                         path=find_map_dir(config.map))
    log.info("loaded the map %s: %d keyframes, %d landmarks", config.map, saved.n_keyframes, saved.n_landmarks)
    return saved.to_map()


def _load_camera(camera: Camera | Path | None) -> Camera | None:
    if camera is None or isinstance(camera, Camera):
        return camera
    return Camera.load(camera)


def _world_from_cam(timestamps: np.ndarray, cam_from_world: np.ndarray,
                    cam_from_output: np.ndarray | None = None) -> Trajectory:
    """The trajectory ``world_from_cam`` of poses ``cam_from_world`` ``(T, 4, 4)``; with ``cam_from_output``
    ``(4, 4)``, of the camera at that pose in the tracked one (stereo: the original left camera in the rectified
    one): ``world_from_cam @ cam_from_output``."""
    if len(timestamps) == 0:
        return Trajectory(np.zeros(0), np.zeros((0, 4, 4)))
    world_from_cam = invert_pose(cam_from_world)
    if cam_from_output is not None:
        world_from_cam = world_from_cam @ cam_from_output
    return Trajectory(np.asarray(timestamps, dtype=float), world_from_cam)


def _evaluate(groundtruth: Trajectory, estimate: Trajectory, frames: int, align: str = EVAL_ALIGN
              ) -> Evaluation | None:
    """Evaluation with the project's evaluator (Sim3 alignment, SE3 for RGB-D); ``None`` (logged) when too few
    poses match."""
    from vslam.trajectory.evaluate import EvalOptions, evaluate

    try:
        return evaluate(groundtruth, estimate, EvalOptions(align=align, frames=frames or None),  # type: ignore[arg-type]
                        names=("ground truth", "trajectory"))
    except InputError as exc:
        log.warning("no ATE: %s", exc)
        return None


# ------------------------------------------------------------------------------------------------- run


def run_config(config: RunConfig, viewer: LiveViewer | None = None) -> RunResult:
    """Run SLAM as ``config`` says; see :func:`run`. With a ``viewer``, a map snapshot is handed to it after a
    frame at most every ``viewer.interval_s``, and the loop waits while the viewer is paused. The output folder
    is held for the run (:func:`vslam.outputs.claim_out_dir`)."""
    with contextlib.ExitStack() as held:
        return _run_config(config, viewer, held)


def _run_config(config: RunConfig, viewer: LiveViewer | None, held: contextlib.ExitStack) -> RunResult:
    from vslam.slam.config import SlamConfig
    from vslam.slam.system import Slam, TrackingState
    from vslam.sources import open_sequence

    if config.asynchronous:
        from vslam.slam.backend import check_not_bootstrapping

        check_not_bootstrapping()  # a script's top level run again in its worker: stop before any work
    if config.mode not in MODE_CHOICES:
        raise InputError(f"mode '{config.mode}' is not supported (choose from {', '.join(MODE_CHOICES)})")
    start = time.perf_counter()
    mode = resolve_mode(config.mode, config.path.expanduser())
    rgbd, stereo = mode == "rgbd", mode == "stereo"
    sequence = open_sequence(config.path, _load_camera(config.camera), config.fps, config.max_frames,
                             with_depth=rgbd, stereo=stereo)
    if config.edit is not None:
        from vslam.sources.edit import edit_sequence

        sequence = edit_sequence(sequence, config.edit)
    camera = sequence.camera
    if rgbd and not sequence.info.has_depth:
        raise InputError("--mode rgbd needs depth images (a TUM folder with depth.txt and depth/)",
                         path=sequence.info.path)
    align = EVAL_ALIGN_BY_MODE[mode]
    if config.out is not None:
        from vslam.outputs import claim_out_dir

        held.enter_context(claim_out_dir(config.out))  # fail before the run, not after it
    slam_config = SlamConfig.for_image(camera.width, camera.height, seed=config.seed,
                                       vocabulary=None if config.vocabulary is None else str(config.vocabulary),
                                       loop_closure=config.loop_closure,
                                       refine_intrinsics=config.refine_intrinsics,
                                       **({"sensor": mode} if rgbd or stereo else {}))
    without_depth = 0  # RGB-D frames skipped for want of a depth image, stereo frames for want of a right image
    log.info("running %r (%s, seed %d)", sequence, "asynchronous" if config.asynchronous else "synchronous",
             config.seed)
    results: list[FrameResult] = []
    dataset_index: list[int] = []
    fed_stamps: list[float] = []
    stop = StopRequest()
    interrupted = False
    feed = Feed(sequence, config.realtime, lambda: stop.requested)
    feed_start: float | None = None
    feed_end: float | None = None
    finish_s: float | None = None
    slam = Slam(camera, slam_config, asynchronous=config.asynchronous, backend=config.backend,
                initial_map=_initial_map(config, camera), localize=config.localize, live=config.realtime)
    feed.idle = slam.idle  # a paced feed's waits for the camera apply the back end's results
    if not slam.wait_ready():  # the worker's start (about 0.5 s), before the first frame rather than during them
        log.warning("the back-end worker has not started after 60 s: initialization attempts run in line")
    image_paths: dict[int, str] = {}  # feed index -> image file (KeyFrame.frame_index is a feed index)
    # images rectified here (EuRoC stereo): the map's camera and keypoints are the rectified images', which are
    # not on disk, so the map names no image file (exports then say which images they lack) rather than the raw ones
    remapped = sequence.info.stereo is not None and sequence.info.stereo.maps is not None
    if remapped:
        log.info("%s: the images are rectified in memory; the map names no image files", sequence.name)
    writer: CheckpointWriter | None = None
    take_ms: list[float] = []
    snapshot_ms: list[float] = []
    kf_at_checkpoint = 0
    if config.checkpoint_every and config.out is not None:
        from vslam.mapio import CheckpointWriter

        writer = CheckpointWriter(config.out / MAP_DIR)
    try:
        bar = Progress(config.progress, len(sequence), sequence.name)
        previous: float | None = None
        try:
            with sigint_stops(stop):
                for frame in feed:
                    if stop.requested:  # Ctrl-C while waiting for the frame
                        break
                    if previous is not None and not frame.timestamp > previous:
                        raise InputError(
                            f"timestamp {frame.timestamp!r} of frame {frame.index} does not increase "
                            f"(previous {previous!r})",
                            path=frame.path,
                        )
                    period = None if previous is None else frame.timestamp - previous
                    previous = frame.timestamp
                    if rgbd and frame.depth is None:
                        without_depth += 1
                        log.info("skipping frame %d: no depth image (none within 20 ms, unreadable or of "
                                 "another size)", frame.index)
                        continue
                    if stereo and frame.right is None:
                        without_depth += 1
                        log.info("skipping frame %d: no right image (missing, unreadable or of another size)",
                                 frame.index)
                        continue
                    if viewer is not None:
                        viewer.gate(lambda: stop.requested)
                    if frame.path and not remapped:
                        image_paths[len(dataset_index)] = str(frame.path)
                    dataset_index.append(frame.index)  # before track: its index counts even if it fails
                    fed_stamps.append(frame.timestamp)
                    if feed_start is None:
                        feed_start = time.perf_counter()
                    with sigint_deferred():
                        if feed.next_arrival is not None:  # a live camera: the time to the next frame
                            slam.settle(feed.next_arrival - time.perf_counter())
                        elif period is not None and not config.realtime and not config.flat_out:
                            slam.settle(period, live=False)  # as long as a camera would leave it
                        result = slam.track(frame.image, frame.timestamp, frame.depth, frame.right)
                    feed_end = time.perf_counter()
                    results.append(result)
                    bar.update(frame.index, result.state.value, len(slam.map.keyframes), slam.map.n_landmarks)
                    n_kf_made = slam.map.next_keyframe_id  # ids increase over the run's maps: keyframes so far
                    if writer is not None and config.checkpoint_every and \
                            n_kf_made - kf_at_checkpoint >= config.checkpoint_every:
                        kf_at_checkpoint = n_kf_made
                        t0 = time.perf_counter()
                        copy = take_map(slam, image_paths=image_paths)
                        take_ms.append(1e3 * (time.perf_counter() - t0))
                        writer.submit(copy)
                    if viewer is not None and viewer.due():
                        t0 = time.perf_counter()
                        snap = slam.snapshot()
                        snapshot_ms.append(1e3 * (time.perf_counter() - t0))
                        elapsed = feed_end - (feed_start or feed_end)
                        viewer.publish(snap, frame.image, state=result.state.value, frame=frame.index,
                                       fps=f"{len(results) / elapsed:.1f}" if elapsed > 0 else "-",
                                       loops=slam.loops_closed)
                    if stop.requested:
                        break
        except KeyboardInterrupt:
            stop.requested = True
        except InputError:
            raise
        except Exception as exc:  # e.g. a broken BA worker: a terminal's Ctrl-C reaches it too
            if not stop.requested:
                raise
            log.warning("stopped after Ctrl-C: %s", exc or type(exc).__name__)
        finally:
            bar.close()
        interrupted = stop.requested
        if without_depth:
            log.warning("%s: skipped %d frames without a usable %s image", sequence.name, without_depth,
                        "right" if stereo else "depth")
        if interrupted:
            log.warning("interrupted after %d frames: finishing the map, writing the outputs", len(results))
        finish_start = time.perf_counter()
        try:
            slam.finish()
            finish_s = time.perf_counter() - finish_start
        except (Exception, KeyboardInterrupt) as exc:  # Ctrl-C reached the BA worker: keep the poses
            if not interrupted:
                raise
            log.warning("final bundle adjustment skipped: %s", exc or type(exc).__name__)
    finally:
        slam.close()
        if writer is not None:
            writer.close()
        if viewer is not None:
            viewer.close_updates()
    wall = time.perf_counter() - start

    # stereo: the run's camera is the rectified left one; the outputs are of the original left camera
    out_from_cam = None if sequence.info.stereo is None else sequence.info.stereo.rect_from_cam0
    feed_idx, stamps, cam_from_world = slam.trajectory()
    trajectory = _world_from_cam(stamps, cam_from_world, out_from_cam)
    kf_stamps, kf_cam_from_world = slam.keyframe_poses()
    keyframes = _world_from_cam(kf_stamps, kf_cam_from_world, out_from_cam)
    main_map = slam.main_map
    live = main_map.live_ids()
    landmarks = np.array(main_map.positions[live], dtype=float).reshape(-1, 3)
    per_map = slam.map_trajectories()
    map_trajectories = [_world_from_cam(t, poses, out_from_cam) for _, t, poses in per_map]
    frame_indices = np.array([dataset_index[i] for i in feed_idx], dtype=int)

    groundtruth = None
    evaluation = None
    if sequence.groundtruth is not None and fed_stamps:
        from vslam.outputs import groundtruth_span

        groundtruth = groundtruth_span(sequence.groundtruth, fed_stamps[0], fed_stamps[-1])
        evaluation = _evaluate(groundtruth, trajectory, slam.n_frames, align)

    n_fed = slam.n_frames  # frames given to the tracker (a second Ctrl-C may lose the last FrameResult)
    feed_s = None if feed_start is None or feed_end is None else feed_end - feed_start
    track_ms = [r.track_ms for r in results]
    mapping_ms = [r.mapping_ms for r in results]
    frame_ms = [r.track_ms + r.mapping_ms for r in results]
    states = {s.value: sum(1 for r in results if r.state == s) for s in TrackingState}
    from vslam.lost_runs import lost_runs, relocalization_frames_max

    lost = lost_runs([r.state == TrackingState.OK for r in results])
    map_of = slam.frame_maps()  # the map each frame was tracked in (a merged map's frames keep theirs)
    ev = evaluation
    summary: dict[str, Any] = {
        "sequence": sequence.name,
        "layout": sequence.layout,
        "path": str(sequence.info.path),
        "mode": mode,
        "seed": config.seed,
        "asynchronous": config.asynchronous,
        "backend": slam.backend.kind,
        "frames": n_fed,
        "frames_listed": len(sequence),
        "frames_arrived": n_fed + feed.dropped + feed.skipped + without_depth,
        "frames_dropped": feed.dropped,
        "realtime": config.realtime,
        "flat_out": config.flat_out,
        "intrinsics": None if slam.intrinsics is None else slam.intrinsics.to_json(),
        "camera_field": None if slam.camera_field is None else slam.camera_field.to_json(),
        "idle_map_s": round(slam.idle_map_s, 3),
        "settle_s": round(slam.settle_s, 3),
        "keyframes_deferred": slam.keyframes_deferred,
        "skipped_frames": feed.skipped + without_depth,
        "frames_tracked": len(trajectory),
        # frames with a pose in any map (an initialization attempt that succeeds in the worker makes its frame a
        # keyframe after that frame's result was returned as not initialized)
        "frames_tracked_after_init": None if slam.initialized_at_frame is None else int(
            sum(int((idx >= slam.initialized_at_frame).sum()) for idx, _, _ in per_map)),
        "tracked_fraction": len(trajectory) / n_fed if n_fed else None,
        "initialized_at_frame": slam.initialized_at_frame,
        "keyframes": len(keyframes),
        "landmarks": int(len(landmarks)),
        "lost_events": slam.lost_events,
        "relocalizations": slam.relocalizations,
        "loops_closed": slam.loops_closed,
        "scale_collapses": slam.scale_monitor.collapses,
        "loop_checks": slam.loop_stats()[1],
        "loop_step_ms_max": slam.loop_stats()[2],
        "maps_merged": slam.maps_merged,
        "merge_step_ms_max": max(slam.merger.owner_ms, default=None),
        "loop_closure": config.loop_closure,
        "localize": config.localize,
        "map_loaded": None if config.map is None else str(config.map),
        "maps": slam.n_maps,
        "map_frames": [len(t) for t in map_trajectories],
        "frames_tracked_all_maps": sum(len(t) for t in map_trajectories),
        "states": states,
        "interrupted": interrupted,
        "wall_s": wall,
        "fps": n_fed / wall if wall > 0 else None,
        "feed_s": feed_s,
        "feed_fps": n_fed / feed_s if feed_s else None,
        "finish_s": finish_s,
        "track_ms_median": _percentile(track_ms, 50),
        "track_ms_p95": _percentile(track_ms, 95),
        "track_ms_max": max(track_ms, default=None),
        "mapping_ms_median": _percentile(mapping_ms, 50),
        "mapping_ms_p95": _percentile(mapping_ms, 95),
        "frame_ms_median": _percentile(frame_ms, 50),
        "frame_ms_p95": _percentile(frame_ms, 95),
        "frame_ms_max": max(frame_ms, default=None),
        "peak_rss_mb": peak_rss_mb(),
        "groundtruth": groundtruth is not None,
        "align": align,
        "ate_rmse_m": None if ev is None else float(ev.ate.stats.rmse),
        "ate_matched": None if ev is None else int(ev.association.matched),
        "scale": None if ev is None else float(ev.alignment.scale),
        "early_scale_ratio": None if ev is None or ev.early is None else ev.early.scale_ratio,
        "early_error_ratio": None if ev is None or ev.early is None else ev.early.error_ratio,
    }
    summary.update({
        "map_checkpoints": None if writer is None else writer.written,
        "map_checkpoints_skipped": None if writer is None else writer.skipped,
        "map_take_ms_median": _percentile(take_ms, 50),
        "map_take_ms_max": max(take_ms, default=None),
        "map_write_s_median": None if writer is None else _percentile(writer.write_s, 50),
        "viewer_snapshot_ms_median": _percentile(snapshot_ms, 50),
        "viewer_snapshot_ms_max": max(snapshot_ms, default=None),
        "viewer_snapshots": None if viewer is None else viewer.published,
        "viewer_drawn": None if viewer is None else viewer.drawn,
        "viewer_thread_cpu_s": None if viewer is None else viewer.cpu_s,
        "lost_runs": [[start, length] for start, length in lost],
        "relocalization_frames_max": relocalization_frames_max(lost, len(results), map_of),
        "edit": None if config.edit is None else config.edit.to_json(),
    })
    if ev is not None:
        log.info("ATE %.4f m (%s, %d poses)", ev.ate.stats.rmse, align, ev.association.matched)

    written: list[Path] = []
    if config.out is not None:
        from vslam.outputs import write_outputs

        written = write_outputs(config.out, trajectory, keyframes, landmarks, summary, groundtruth,
                                map_trajectories if len(map_trajectories) > 1 else [])
        if config.save_map:
            from vslam.mapio import save_map

            written.append(save_map(take_map(slam, image_paths=image_paths), config.out / MAP_DIR))
    if viewer is not None:
        viewer.show_final(_final_view(slam, trajectory, summary))
    return RunResult(
        config=config,
        summary=summary,
        trajectory=trajectory,
        frame_indices=frame_indices,
        keyframes=keyframes,
        landmarks=landmarks,
        evaluation=evaluation,
        groundtruth=groundtruth,
        frames=tuple(results),
        interrupted=interrupted,
        written=tuple(written),
    )


def _final_view(slam: Any, trajectory: Trajectory, summary: dict[str, Any]) -> Any:
    """The finished map as :class:`~vslam.viewer.scene.ViewData` (refined trajectory, final landmarks)."""
    from vslam.viewer.scene import ViewData

    snap = slam.snapshot()
    return ViewData(
        kf_ids=snap.kf_ids, kf_cam_from_world=snap.kf_cam_from_world, point_positions=snap.point_positions,
        point_colors=snap.point_colors, covisibility_edges=snap.covisibility_edges,
        loop_edges=snap.loop_edges, trajectory_centers=trajectory.positions,
        current_cam_from_world=snap.current_cam_from_world,
        stats={"state": "finished", "fps": _fmt(summary.get("feed_fps")), "keyframes": len(snap.kf_ids),
               "landmarks": len(snap.point_ids), "loops": summary.get("loops_closed", 0),
               "ATE m": _fmt(summary.get("ate_rmse_m"), ".4f")})


def _fmt(value: Any, spec: str = ".1f") -> str:
    return "-" if value is None else format(value, spec)
