"""``vslam run PATH``: monocular or RGB-D SLAM (``--mode``) on an image folder, a video or a dataset sequence.

Writes ``trajectory.tum``, ``keyframes.tum``, ``points.ply``, ``summary.json`` and (with ground truth)
``groundtruth.tum`` into ``--out`` (default ``out/<sequence folder name>``), prints a summary and, when the
sequence has ground truth, ends with its ATE. ``--realtime`` feeds the frames at the sequence's rate, as a live
camera would, and drops (and counts) the frames that the tracker is too busy to take (see
:mod:`vslam.pipeline`). ``--reverse``, ``--palindrome``, ``--jump-back A:B`` and ``--blackout START:COUNT`` edit the
sequence to stress tracking and relocalization (:mod:`vslam.sources.edit`). Exit codes: 0 done, 2 bad input (one
line on stderr), 130 interrupted by Ctrl-C (the outputs of the frames done so far are written).
"""

from __future__ import annotations

import argparse
import logging
from pathlib import Path
from typing import TYPE_CHECKING, Any

from vslam.pipeline import MODE_CHOICES, RunConfig, RunResult, run_config

if TYPE_CHECKING:
    from vslam.sources.edit import SequenceEdit

log = logging.getLogger(__name__)

#: exit code of a run stopped by Ctrl-C (128 + SIGINT)
EXIT_INTERRUPTED = 130


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Options of ``vslam run``."""
    parser.add_argument(
        "path", metavar="PATH", help="image folder, video file, or TUM / EuRoC / KITTI sequence"
    )
    parser.add_argument("--camera", metavar="FILE", help="camera YAML file (default: the dataset's own)")
    parser.add_argument("--fps", type=float, metavar="F", help="frame rate of an image folder or a video")
    parser.add_argument("--out", metavar="DIR", help="output folder (default: out/<sequence folder name>)")
    parser.add_argument("--max-frames", type=int, metavar="N", help="use only the first N frames")
    parser.add_argument("--seed", type=int, default=0, metavar="S", help="random seed (default 0)")
    parser.add_argument(
        "--mode",
        choices=MODE_CHOICES,
        default="auto",
        help="sensor mode: mono, rgbd (colour + registered depth), stereo (rectified pair) or auto (default: rgbd "
        "for a TUM folder with depth.txt, stereo for a KITTI sequence with image_1/ or an EuRoC mav0 with cam1/, "
        "else mono)",
    )
    parser.add_argument(
        "--sync",
        action="store_true",
        help="local mapping and bundle adjustment in line instead of beside tracking (slower, deterministic)",
    )
    parser.add_argument(
        "--backend",
        choices=("process", "thread"),
        help="where local mapping and bundle adjustment run beside tracking (default: process)",
    )
    parser.add_argument(
        "--realtime",
        action="store_true",
        help="live-camera mode: frame i becomes available at start + (t_i - t_0), the sequence's own rate; when "
        "the tracker is free it takes the newest frame that has arrived (waiting for the next one if none has), "
        "and frames superseded while it was busy are dropped, never tracked, and counted as frames_dropped in "
        "summary.json (default: every frame, fed as fast as the tracker takes it)",
    )
    parser.add_argument(
        "--flat-out",
        action="store_true",
        help="feed every frame as soon as the tracker is free (default: a frame first waits for the keyframe being "
        "mapped, at most as long as a camera at the sequence's rate would leave it, so that the map gets the "
        "keyframes the motion calls for; the run is fed no slower than that camera on this account)",
    )
    viewer = parser.add_mutually_exclusive_group()
    viewer.add_argument("--viewer", action="store_true",
                        help="serve the live map in the browser (viser) while the run goes on, and keep it up at "
                        "the end until Ctrl-C; the URL is printed")
    viewer.add_argument("--no-viewer", action="store_true", help="no browser viewer (the default)")
    parser.add_argument("--wait-for-browser", action="store_true",
                        help="with --viewer: start tracking only once a browser has opened the viewer (so that "
                        "it shows the run from its first frame); Ctrl-C gives up")
    from vslam.view_cli import add_viewer_arguments

    add_viewer_arguments(parser)
    parser.add_argument("--checkpoint-every", type=int, metavar="N",
                        help="also write the map folder OUT/map every N new keyframes during the run (on a writer "
                        "thread; a checkpoint due while the previous one is still being written is skipped)")
    parser.add_argument("--vocabulary", metavar="FILE",
                        help="bag-of-words vocabulary: a vslam .npz (vslam vocab train) or ORB-SLAM's DBoW2 "
                        "ORBvoc.txt (default: the one shipped with vslam)")
    parser.add_argument("--map", metavar="DIR", help="start on the map of an earlier run (its OUT or OUT/map "
                        "folder): relocalize in it, then keep mapping into it")
    parser.add_argument("--localize", action="store_true", help="with --map: localization mode, tracking against "
                        "the map without adding keyframes or changing it (lost frames relocalize)")
    parser.add_argument("--no-loop-closure", action="store_true",
                        help="do not detect revisited places or correct the map by them (for comparison)")
    parser.add_argument("--keep-intrinsics", action="store_true",
                        help="monocular: never refine the camera's focal length and radial distortion in the final "
                        "refinement (by default they are refined when the map's observations ask for it: see "
                        "summary.json's intrinsics)")
    edit = parser.add_argument_group(
        "sequence edits", "play the sequence (after --max-frames) edited, to stress tracking and relocalization; "
        "re-ordered frames are re-timed at the frame period and the ground truth (groundtruth.tum, ATE) follows "
        "them; one of --reverse / --palindrome / --jump-back, with or without --blackout")
    edit.add_argument("--reverse", action="store_true", help="play the frames in reverse order: n-1, ..., 0")
    edit.add_argument("--palindrome", action="store_true",
                      help="play forward, then backward: 0, ..., n-1, n-2, ..., 0 (as run_peer.py --palindrome)")
    edit.add_argument("--jump-back", metavar="A:B",
                      help="after frame A, feed the frames from B on again (A > B): 0, ..., A, B, ..., n-1")
    edit.add_argument("--blackout", metavar="START:COUNT",
                      help="replace COUNT frames from position START on (0-based, in the edited order) by black "
                      "images of the same size")
    parser.add_argument("--quiet", action="store_true", help="no progress bar; print only the last line")


def edit_from_args(args: argparse.Namespace) -> SequenceEdit | None:
    """The :class:`SequenceEdit` of the edit options (``None`` without one); :class:`InputError` naming the
    option for a bad value."""
    from vslam.errors import InputError
    from vslam.sources.edit import EditError, SequenceEdit, parse_pair

    order = [flag for flag, on in (("--reverse", args.reverse), ("--palindrome", args.palindrome),
                                   ("--jump-back", args.jump_back is not None)) if on]
    if len(order) > 1:
        raise InputError(f"{' and '.join(order)} exclude each other: choose one of --reverse, --palindrome, "
                         "--jump-back (--blackout goes with any)")
    if not order and args.blackout is None:
        return None
    jump = None if args.jump_back is None else parse_pair(args.jump_back, "--jump-back", ("A", "B"))
    blackout = None if args.blackout is None else parse_pair(args.blackout, "--blackout", ("START", "COUNT"))
    try:
        return SequenceEdit(reverse=args.reverse, palindrome=args.palindrome, jump_back=jump, blackout=blackout)
    except EditError as exc:
        flag = f"--{exc.field.replace('_', '-')}"
        raw = args.jump_back if exc.field == "jump_back" else args.blackout
        raise InputError(f"{flag} {raw}: {exc.problem}") from None


def config_from_args(args: argparse.Namespace) -> RunConfig:
    """The :class:`RunConfig` of parsed ``vslam run`` arguments (:class:`InputError` for bad edit options)."""
    path = Path(args.path)
    out = Path(args.out) if args.out else Path("out") / (path.resolve().name or "run")
    return RunConfig(
        path=path,
        camera=None if args.camera is None else Path(args.camera),
        fps=args.fps,
        out=out,
        max_frames=args.max_frames,
        seed=args.seed,
        asynchronous=not args.sync,
        backend="inline" if args.sync else args.backend,
        progress=not args.quiet,
        mode=args.mode,
        realtime=args.realtime,
        flat_out=args.flat_out,
        checkpoint_every=args.checkpoint_every,
        vocabulary=None if args.vocabulary is None else Path(args.vocabulary),
        map=None if args.map is None else Path(args.map),
        localize=args.localize,
        loop_closure=not args.no_loop_closure,
        refine_intrinsics=not args.keep_intrinsics,
        edit=edit_from_args(args),
    )


def _num(value: Any, fmt: str) -> str:
    return "-" if value is None else format(value, fmt)


def summary_lines(result: RunResult) -> list[str]:
    """The lines printed after a run; the last is the ATE when the sequence has ground truth."""
    s = result.summary
    init = s["initialized_at_frame"]
    skipped = f", {s['skipped_frames']} skipped" if s["skipped_frames"] else ""
    if s.get("realtime"):
        skipped += f", {s['frames_dropped']} of {s['frames_arrived']} dropped (live-camera pacing)"
    finish = "" if s.get("finish_s") is None else f", final refinement {s['finish_s']:.1f} s"
    lines = [
        f"{s['sequence']}: tracked {s['frames_tracked']} of {s['frames']} frames{skipped}, "
        + ("never initialized" if init is None else f"initialized at frame {init}")
        + f", {s['lost_events']} lost event{'s' if s['lost_events'] != 1 else ''}"
        + f", {s['relocalizations']} relocalization{'s' if s['relocalizations'] != 1 else ''}"
        + f", {s['loops_closed']} loop{'s' if s['loops_closed'] != 1 else ''} closed"
        + (f", {s['maps_merged']} map{'s' if s['maps_merged'] != 1 else ''} merged" if s.get("maps_merged") else ""),
        f"{s['keyframes']} keyframes, {s['landmarks']} landmarks",
        f"feed {_num(s.get('feed_fps'), '.1f')} frames/s{finish}; "
        f"wall {s['wall_s']:.1f} s ({_num(s['fps'], '.1f')} frames/s), track ms median "
        f"{_num(s['track_ms_median'], '.1f')} p95 {_num(s['track_ms_p95'], '.1f')}, mapping ms median "
        f"{_num(s['mapping_ms_median'], '.1f')}, peak RSS {s['peak_rss_mb']:.0f} MB",
    ]
    runs = s.get("lost_runs") or []
    if result.config.edit is not None or runs:
        edit = "" if result.config.edit is None else f"edit: {result.config.edit.describe()}; "
        shown = ", ".join(f"{a}+{n}" for a, n in runs[:10]) + (", ..." if len(runs) > 10 else "")
        reloc = s.get("relocalization_frames_max")
        lines.insert(1, edit + (f"lost runs (first frame+length): {shown}; longest before tracking came back: "
                                f"{'-' if reloc is None else reloc} frames" if runs else "no frame lost"))
    cam = s.get("intrinsics")
    if cam and cam.get("accepted"):
        lines.append(f"camera refined by the final bundle adjustment: fx {cam['fx_before']:.2f} -> "
                     f"{cam['fx_after']:.2f}, k1 {cam['k1']:.5f}, k2 {cam['k2']:.5f} (the saved map has it; "
                     "--keep-intrinsics keeps the file's)")
    field = s.get("camera_field")
    if field and field.get("accepted"):
        lines.append(f"and a correction field of {field['coefficients']} terms (rays moved up to "
                     f"{field['max_px']:.1f} px at the border; held-out z {field['z']:.2f})")
    if result.interrupted:
        lines.append("interrupted: outputs cover the frames done so far")
    if result.written:
        lines.append(f"wrote {result.written[0].parent}: {' '.join(p.name for p in result.written)}")
        if any(p.name == "map" and p.is_dir() for p in result.written):
            lines.append(f"view the map: vslam view {result.written[0].parent}")
    if result.evaluation is not None:
        align = {"sim3": "Sim3", "se3": "SE3"}.get(str(s.get("align")), str(s.get("align")))
        lines.append(f"ATE {s['ate_rmse_m']:.4f} m ({align}, {s['ate_matched']} poses)")
    elif s["groundtruth"]:
        lines.append("ATE: not available (too few tracked poses match the ground truth)")
    return lines


def main(args: argparse.Namespace) -> int:
    """Run ``vslam run``; returns 0, or 130 when interrupted. With ``--viewer`` the viewer stays up after the
    run until Ctrl-C."""
    from vslam.errors import InputError

    if args.checkpoint_every is not None and args.checkpoint_every < 1:
        raise InputError(f"--checkpoint-every must be at least 1, got {args.checkpoint_every}")
    config = config_from_args(args)
    viewer = None
    if args.viewer:
        from vslam.sources import open_sequence
        from vslam.viewer.live import LiveViewer

        camera = open_sequence(config.path, None if config.camera is None else _camera(config.camera),
                               config.fps, 1).camera
        viewer = LiveViewer(camera, host=args.host, port=args.port)
        print(f"viewer: {viewer.url}", flush=True)
        if args.wait_for_browser:
            print(f"viewer: waiting for a browser to open {viewer.url} (Ctrl-C gives up)", flush=True)
            try:
                viewer.wait_for_browser()
            except KeyboardInterrupt:
                viewer.stop()
                return EXIT_INTERRUPTED
    elif args.wait_for_browser:
        raise InputError("--wait-for-browser needs --viewer")
    try:
        result = run_config(config, viewer=viewer)
    except BaseException:
        if viewer is not None:
            viewer.stop()
        raise
    lines = summary_lines(result)
    for line in lines[-1:] if args.quiet else lines:
        print(line, flush=True)
    if viewer is not None:
        viewer.serve_until_interrupt(f"viewer: {viewer.url} shows the finished map; Ctrl-C stops it")
    return EXIT_INTERRUPTED if result.interrupted else 0


def _camera(path: Any) -> Any:
    from vslam.camera import Camera

    return Camera.load(path)
