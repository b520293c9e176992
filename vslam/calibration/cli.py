"""``vslam calibrate``: calibrate a camera or a stereo pair from board images; camera file and report.

Examples::

    vslam calibrate left*.jpg --board chessboard:9x6:0.025 --fix-aspect-ratio --out camera.yaml --report rep/
    vslam calibrate --stereo left*.jpg --right right*.jpg --board chessboard:9x6:0.025 --out stereo.yaml
    vslam calibrate imgs/ --board charuco:7x5:0.04:0.03:DICT_5X5_100 --model fisheye \
        --export kalibr:chain.yaml
"""

from __future__ import annotations

import argparse
import logging
from pathlib import Path

from vslam.calibration.boards import parse_board
from vslam.calibration.calibrate import MODELS, CalibrationOptions, CalibrationResult, calibrate, split_half
from vslam.calibration.detect import DetectionSet, detect_views
from vslam.calibration.formats import FORMATS, write_cameras
from vslam.errors import InputError

log = logging.getLogger(__name__)

IMAGE_SUFFIXES = (".png", ".jpg", ".jpeg", ".bmp", ".tif", ".tiff", ".pgm", ".ppm")


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Options of ``vslam calibrate``."""
    parser.add_argument("images", nargs="*",
                        help="board images (or folders of images); left images with --stereo")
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


def _expand(items: list[str]) -> list[str]:
    out: list[str] = []
    for item in items:
        p = Path(item)
        if p.is_dir():
            found = sorted(str(f) for f in p.iterdir() if f.suffix.lower() in IMAGE_SUFFIXES)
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


def main(args: argparse.Namespace) -> int:
    """Run ``vslam calibrate``; returns the exit code."""
    options = _options(args)
    exports = _exports(args.export)
    stereo = args.stereo is not None or args.right is not None
    left = _expand(list(args.stereo or []) + list(args.images))
    if not left:
        raise InputError("no images given")
    parse_board(args.board, legacy=args.legacy)  # report a bad --board before reading images
    out = Path(args.out)
    lines: list[str] = []
    if stereo:
        from vslam.calibration.stereo import calibrate_stereo

        if not args.right:
            raise InputError("--stereo needs --right RIGHT... images")
        right = _expand(list(args.right))
        ls, rs = _detect(left, args, "left"), _detect(right, args, "right")
        result = calibrate_stereo(left, right, ls, rs, options)
        checks = [split_half(result.left, ls.detections), split_half(result.right, rs.detections)]
        cam0, cam1 = result.cameras()
        cam0.save(out)
        right_path = out.with_name(out.stem + "_right" + out.suffix)
        cam1.save(right_path)
        written = [out, right_path]
        for fmt, path in exports:
            written += write_cameras(fmt, path, cam0, cam1)
        lines += _summary("left", result.left, len(left)) + _summary("right", result.right, len(right))
        lines.append(f"stereo: {len(result.pairs)} pairs, baseline {result.baseline_m * 1000:.2f} mm "
                     f"(split halves differ by {result.baseline_split_diff_pct:.2f} %), epipolar RMS "
                     f"{result.epipolar_rms_px:.3f} px")
        cams = [("left", result.left, checks[0]), ("right", result.right, checks[1])]
    else:
        found = _detect(left, args, "")
        mono = calibrate(found.detections, found.image_size, options, found.rejected)
        checks = [split_half(mono, found.detections)]
        mono.camera.save(out)
        written = [out]
        for fmt, path in exports:
            written += write_cameras(fmt, path, mono.camera)
        lines += _summary("camera", mono, len(left))
        cams = [("camera", mono, checks[0])]
        result = None
    for (tag, _, check) in cams:
        flag = "within" if check.within_3_sigma else "NOT within"
        sig = ", ".join(f"{k} {v:.1f}" for k, v in check.sigmas.items())
        lines.append(f"{tag} split-half: {flag} 3 sigma ({sig} sigma); largest projection difference "
                     f"{check.max_projection_diff_covered_px:.2f} px where corners were seen")
    if args.report:
        from vslam.calibration.report import write_report

        written.append(write_report(args.report, cams, stereo=result))
    lines.append("wrote " + ", ".join(str(p) for p in written))
    print("\n".join(lines))
    return 0
