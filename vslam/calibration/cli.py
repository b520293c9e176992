"""``vslam calibrate``: calibrate a camera or a stereo pair from board images; camera file and report.

Examples::

    vslam calibrate left*.jpg --board chessboard:9x6:0.025 --fix-aspect-ratio --out camera.yaml --report rep/
    vslam calibrate --stereo left*.jpg --right right*.jpg --board chessboard:9x6:0.025 --out stereo.yaml
    vslam calibrate imgs/ --board charuco:7x5:0.04:0.03:DICT_5X5_100 --model fisheye \
        --export kalibr:chain.yaml
    vslam calibrate calib.mp4 --board chessboard:9x6:0.025 --max-views 40 --report rep/   # a video
    vslam calibrate frames/ --sequence --every 3 --board chessboard:9x6:0.025              # a frame folder

A video (or ``--sequence``, or more images than ``--max-views``) is a sequence: frames are sampled, blurred
and redundant ones dropped and at most ``--max-views`` chosen (:mod:`vslam.calibration.sequence`). Every
calibration reports its projection uncertainty (:mod:`vslam.calibration.uncertainty`) in the report and in
the camera YAML's ``report`` section, with a warning when an image corner exceeds 1 px.
"""

from __future__ import annotations

import argparse
import logging
import sys
from dataclasses import replace
from pathlib import Path
from typing import Any

from vslam.calibration.boards import parse_board
from vslam.calibration.calibrate import (
    MODELS,
    CalibrationOptions,
    CalibrationResult,
    SplitHalfCheck,
    calibrate,
    split_half,
)
from vslam.calibration.detect import Detection, DetectionSet, detect_views
from vslam.calibration.formats import FORMATS, write_cameras
from vslam.calibration.sequence import SequenceOptions, SequenceViews, is_video, sequence_views
from vslam.calibration.uncertainty import UncertaintyMap, uncertainty_map, uncertainty_warnings
from vslam.camera import Camera
from vslam.errors import InputError
from vslam.sources.base import natural_key

log = logging.getLogger(__name__)

IMAGE_SUFFIXES = (".png", ".jpg", ".jpeg", ".bmp", ".tif", ".tiff", ".pgm", ".ppm")


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Options of ``vslam calibrate``."""
    parser.add_argument("images", nargs="*",
                        help="board images (or folders of images), or one video; left images with --stereo")
    parser.add_argument("--board", required=True,
                        help="chessboard:COLSxROWS:SQUARE_M (inner corners) or "
                             "charuco:COLSxROWS:SQUARE_M:MARKER_M:DICT (squares), sizes in metres")
    parser.add_argument("--model", choices=MODELS, default="pinhole-radtan", help="camera model")
    parser.add_argument("--out", default="camera.yaml", help="camera YAML to write (vslam run --camera)")
    parser.add_argument("--report", metavar="DIR", help="write report.md and PNG figures into DIR")
    parser.add_argument("--stereo", nargs="*", metavar="LEFT", default=None,
                        help="stereo calibration: the left images (or give them as positional images)")
    parser.add_argument("--right", nargs="+", metavar="RIGHT", default=None,
                        help="stereo: the right images, in the same order as the left ones")
    parser.add_argument("--export", action="append", default=[], metavar="FORMAT:PATH",
                        help=f"also write the cameras as FORMAT ({', '.join(FORMATS)}); repeatable")
    g = parser.add_argument_group("model options (pinhole-radtan)")
    g.add_argument("--fix-aspect-ratio", action="store_true", help="one focal length (fx = fy)")
    g.add_argument("--fix-k3", action="store_true", help="keep k3 = 0")
    g.add_argument("--rational", action="store_true", help="rational model: 8 coefficients")
    g.add_argument("--zero-tangent", action="store_true", help="keep p1 = p2 = 0")
    g.add_argument("--fix-principal-point", action="store_true", help="principal point at the image centre")
    g = parser.add_argument_group("detection and outliers")
    g.add_argument("--legacy", action="store_true",
                   help="ChArUco board printed with the pre-OpenCV-4.6 pattern (even number of rows)")
    g.add_argument("--subpix-window", type=int, default=0, metavar="PX",
                   help="cornerSubPix half-window; 0 (default) sizes it from the corner spacing")
    g.add_argument("--keep-outliers", action="store_true", help="flag outlier views but keep them")
    g.add_argument("--outlier-factor", type=float, default=3.0,
                   help="a view is an outlier above max(FACTOR x median RMS, median + 0.5 px) (default 3)")
    g.add_argument("--min-views", type=int, default=5, help="fewest usable views (default 5)")
    g = parser.add_argument_group("sequences (a video, or image folders of many frames)")
    g.add_argument("--sequence", action="store_true",
                   help="treat the images as the frames of a sequence (implied for a video and for more "
                        "images than --max-views)")
    g.add_argument("--every", type=int, default=0, metavar="N",
                   help="examine every N-th frame (default: about 5 per second of a video, every image)")
    g.add_argument("--max-views", type=int, default=40, help="most views chosen from a sequence (default 40)")
    g.add_argument("--max-edge-width", type=float, default=0.0, metavar="PX",
                   help="frames whose board edges are wider are blurred (default: from the sequence, "
                        "max(1.5 x, +1 px) of its sharp frames)")
    g = parser.add_argument_group("projection uncertainty")
    g.add_argument("--uncertainty-distance", type=float, default=2.0, metavar="D",
                   help="distance of the points whose projection uncertainty is mapped, in the unit of "
                        "the --board square size (default 2: 2 m for a board given in metres)")


def _expand(items: list[str], natural: bool = False) -> list[str]:
    out: list[str] = []
    for item in items:
        p = Path(item)
        if p.is_dir():
            found = sorted((str(f) for f in p.iterdir() if f.suffix.lower() in IMAGE_SUFFIXES),
                           key=natural_key if natural else None)
            if not found:
                raise InputError("no images in the folder", path=p)
            out += found
        else:
            out.append(item)
    return out


def _options(args: argparse.Namespace) -> CalibrationOptions:
    if args.min_views < 3:
        raise InputError("--min-views must be at least 3")
    return CalibrationOptions(
        model=args.model, fix_aspect_ratio=args.fix_aspect_ratio, fix_k3=args.fix_k3, rational=args.rational,
        zero_tangent=args.zero_tangent, fix_principal_point=args.fix_principal_point,
        drop_outliers=not args.keep_outliers, outlier_factor=args.outlier_factor, min_views=args.min_views)


def _exports(specs: list[str]) -> list[tuple[str, str]]:
    out = []
    for spec in specs:
        fmt, sep, path = spec.partition(":")
        if not sep or not path or fmt not in FORMATS:
            raise InputError(f"--export: expected FORMAT:PATH with FORMAT one of {', '.join(FORMATS)}, "
                             f"got '{spec}'")
        out.append((fmt, path))
    return out


def _detect(paths: list[str], args: argparse.Namespace, what: str) -> DetectionSet:
    board = parse_board(args.board, legacy=args.legacy)
    found = detect_views(paths, board, subpix_window=args.subpix_window)
    log.info("%s: board found in %d of %d images", what, len(found.detections), len(paths))
    if not found.detections:
        reasons = sorted(set(found.rejected.values()))
        raise InputError(f"0 of {len(paths)} {what + ' ' if what else ''}images usable ({board.describe()}): "
                         f"{'; '.join(reasons[:4])}; check --board")
    return found


def _summary(tag: str, r: CalibrationResult, total: int) -> list[str]:
    c = r.camera
    sd = r.std_intrinsics
    lines = [f"{tag}: {len(r.used_views)} of {total} views used, RMS {r.rms_px:.3f} px",
             f"  fx {c.fx:.3f} +- {sd['fx']:.3f}  fy {c.fy:.3f} +- {sd['fy']:.3f}  "
             f"cx {c.cx:.3f} +- {sd['cx']:.3f}  cy {c.cy:.3f} +- {sd['cy']:.3f}",
             f"  distortion ({c.model}) {', '.join(f'{v:.6g}' for v in c.distortion)}"]
    for name, why in r.rejected_views.items():
        lines.append(f"  not used: {Path(name).name}: {why}")
    for name in r.outlier_views:
        if name in r.used_views:
            lines.append(f"  outlier kept: {Path(name).name}: RMS {r.per_view_rms[name]:.3f} px")
    return lines


def _with_report(camera: Camera, result: CalibrationResult, umap: UncertaintyMap, unit: str) -> Camera:
    """The camera with its ``report`` section (RMS, views, projection uncertainty) for the YAML file."""
    section: dict[str, Any] = {"rms_px": round(result.rms_px, 5), "views": len(result.used_views),
                               "uncertainty": {**umap.summary(), "distance_unit": unit}}
    return replace(camera, extra={**camera.extra, "report": section})


def _uncertainty(tag: str, result: CalibrationResult, views: tuple[Detection, ...], distance: float,
                 unit: str) -> tuple[UncertaintyMap, str]:
    umap = uncertainty_map(result, views, distance)
    for message in uncertainty_warnings(umap, 1.0, unit):
        log.warning("%s: %s", tag, message)
    line = (f"{tag} projection uncertainty at {distance:g} {unit}: centre {umap.centre_px:.2f} px, worst corner "
            f"{umap.worst_corner_px:.2f} px ({umap.worst_corner}), {umap.share_under_half_px:.0%} of the image "
            "under 0.5 px")
    return umap, line


_HALF_VIEWS = 3


def _split(result: CalibrationResult, views: tuple[Detection, ...]) -> SplitHalfCheck | None:
    """The split-half check, or None when a half would have fewer than 3 views."""
    if len(result.used_views) < 2 * _HALF_VIEWS:
        log.info("split-half check skipped: %d views", len(result.used_views))
        return None
    return split_half(result, views)


def _sequence(inputs: list[str], args: argparse.Namespace) -> SequenceViews:
    opts = SequenceOptions(every=args.every, max_views=args.max_views, max_edge_width_px=args.max_edge_width,
                           subpix_window=args.subpix_window, progress=sys.stderr.isatty())
    seq = sequence_views(inputs, parse_board(args.board, legacy=args.legacy), opts)
    if len(seq.detections) < args.min_views:
        raise InputError(f"only {len(seq.detections)} usable views in the sequence, need at least "
                         f"{args.min_views} ({seq.summary()})", path=seq.source)
    return seq


def main(args: argparse.Namespace) -> int:
    """Run ``vslam calibrate``; returns the exit code."""
    options = _options(args)
    exports = _exports(args.export)
    stereo = args.stereo is not None or args.right is not None
    inputs = list(args.stereo or []) + list(args.images)
    video = len(inputs) == 1 and is_video(inputs[0])
    left = inputs if video else _expand(inputs, natural=args.sequence)
    if not left:
        raise InputError("no images given")
    board = parse_board(args.board, legacy=args.legacy)  # report a bad --board before reading images
    unit = "m"
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    lines: list[str] = []
    seq: SequenceViews | None = None
    umaps: dict[str, UncertaintyMap] = {}
    if stereo:
        from vslam.calibration.stereo import calibrate_stereo

        if video or args.sequence:
            raise InputError("sequences are mono: give a video or --sequence without --stereo / --right")
        if not args.right:
            raise InputError("--stereo needs --right RIGHT... images")
        right = _expand(list(args.right))
        ls, rs = _detect(left, args, "left"), _detect(right, args, "right")
        result = calibrate_stereo(left, right, ls, rs, options)
        checks = [_split(result.left, ls.detections), _split(result.right, rs.detections)]
        cam0, cam1 = result.cameras()
        for tag, res, det in (("left", result.left, ls), ("right", result.right, rs)):
            umaps[tag], line = _uncertainty(tag, res, det.detections, args.uncertainty_distance, unit)
            lines.append(line)
        cam0 = _with_report(cam0, result.left, umaps["left"], unit)
        cam1 = _with_report(cam1, result.right, umaps["right"], unit)
        cam0.save(out)
        right_path = out.with_name(out.stem + "_right" + out.suffix)
        cam1.save(right_path)
        written = [out, right_path]
        for fmt, path in exports:
            written += write_cameras(fmt, path, cam0, cam1)
        lines = (_summary("left", result.left, len(left)) + _summary("right", result.right, len(right))
                 + lines)
        lines.append(f"stereo: {len(result.pairs)} pairs, baseline {result.baseline_m * 1000:.2f} mm "
                     f"(split halves differ by {result.baseline_split_diff_pct:.2f} %), epipolar RMS "
                     f"{result.epipolar_rms_px:.3f} px")
        cams = [("left", result.left, checks[0]), ("right", result.right, checks[1])]
    else:
        if video or args.sequence or len(left) > args.max_views:
            if not (video or args.sequence):
                log.info("%d images, more than --max-views %d: treated as a sequence", len(left), args.max_views)
            seq = _sequence(left, args)
            views, size, total = seq.detections, seq.image_size, len(seq.detections)
            mono = calibrate(views, size, options)
        else:
            found = _detect(left, args, "")
            views, size, total = found.detections, found.image_size, len(left)
            mono = calibrate(views, size, options, found.rejected)
        checks = [_split(mono, views)]
        umaps["camera"], uline = _uncertainty("camera", mono, views, args.uncertainty_distance, unit)
        camera = _with_report(mono.camera, mono, umaps["camera"], unit)
        camera.save(out)
        written = [out]
        for fmt, path in exports:
            written += write_cameras(fmt, path, camera)
        if seq is not None:
            lines.append(f"sequence {seq.source}: {seq.summary()} (every {seq.every}th of {seq.total_frames} "
                         f"frames; blurred above {seq.edge_width_threshold_px:.2f} px edge width)")
        lines += _summary("camera", mono, total)
        lines.append(uline)
        cams = [("camera", mono, checks[0])]
        result = None
    for (tag, _, check) in cams:
        if check is None:
            lines.append(f"{tag} split-half: skipped (fewer than {2 * _HALF_VIEWS} views)")
            continue
        flag = "within" if check.within_3_sigma else "NOT within"
        sig = ", ".join(f"{k} {v:.1f}" for k, v in check.sigmas.items())
        lines.append(f"{tag} split-half: {flag} 3 sigma ({sig} sigma); largest projection difference "
                     f"{check.max_projection_diff_covered_px:.2f} px where corners were seen")
    if args.report:
        from vslam.calibration.report import write_report

        written.append(write_report(args.report, cams, stereo=result, uncertainty=umaps, sequence=seq,
                                    square_m=board.square_m))
    lines.append("wrote " + ", ".join(str(p) for p in written))
    print("\n".join(lines))
    return 0
