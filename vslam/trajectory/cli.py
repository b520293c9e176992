"""``vslam eval GROUND_TRUTH ESTIMATE``: ATE / RPE (and the KITTI metric) of a trajectory file."""

from __future__ import annotations

import argparse
import json
import logging
from pathlib import Path

from vslam.errors import InputError
from vslam.trajectory.align import ALIGN_METHODS
from vslam.trajectory.associate import DEFAULT_MAX_DT
from vslam.trajectory.evaluate import EvalOptions, evaluate_files
from vslam.trajectory.io import FORMATS, detect_format

log = logging.getLogger(__name__)


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Options of ``vslam eval``."""
    parser.add_argument(
        "ground_truth", metavar="GROUND_TRUTH", help="ground-truth trajectory (TUM, KITTI, EuRoC csv)"
    )
    parser.add_argument("estimate", metavar="ESTIMATE", help="estimated trajectory (TUM, KITTI, EuRoC csv)")
    parser.add_argument(
        "--align",
        choices=ALIGN_METHODS,
        default="sim3",
        help="alignment of the estimate: sim3 (monocular, default), se3 or none",
    )
    parser.add_argument(
        "--align-first",
        type=int,
        metavar="N",
        help="estimate the alignment from the first N matched poses only",
    )
    parser.add_argument(
        "--max-dt",
        type=float,
        default=DEFAULT_MAX_DT,
        metavar="S",
        help=f"largest timestamp difference of a matched pair, seconds (default {DEFAULT_MAX_DT})",
    )
    parser.add_argument(
        "--interpolate", action="store_true", help="interpolate the ground truth at the estimated timestamps"
    )
    parser.add_argument(
        "--one-to-one", action="store_true", help="each ground-truth pose matches at most one estimated pose"
    )
    parser.add_argument(
        "--format", choices=FORMATS, help="format of both files (default: from content/extension)"
    )
    parser.add_argument(
        "--ref-format", choices=FORMATS, help="format of the ground truth (overrides --format)"
    )
    parser.add_argument("--est-format", choices=FORMATS, help="format of the estimate (overrides --format)")
    parser.add_argument("--ref-times", metavar="FILE", help="times.txt of a KITTI ground truth")
    parser.add_argument("--est-times", metavar="FILE", help="times.txt of a KITTI estimate")
    parser.add_argument(
        "--allow-duplicates", action="store_true", help="keep poses whose timestamp repeats the previous one"
    )
    parser.add_argument("--rpe-delta", type=float, default=1.0, help="RPE pair distance (default 1)")
    parser.add_argument("--rpe-unit", choices=("frames", "m"), default="frames", help="unit of --rpe-delta")
    parser.add_argument("--rpe-all-pairs", action="store_true", help="every pose starts an RPE pair")
    parser.add_argument(
        "--kitti",
        action=argparse.BooleanOptionalAction,
        default=None,
        help="KITTI odometry metric over 100..800 m segments (default: when the ground truth is KITTI)",
    )
    parser.add_argument(
        "--frames", type=int, metavar="N", help="frames of the sequence, for the tracked fraction"
    )
    parser.add_argument("--json", metavar="FILE", help="write the results as JSON")
    parser.add_argument("--plot", metavar="FILE.png", help="write a PNG: top view and error over time")


def main(args: argparse.Namespace) -> int:
    """Run ``vslam eval``; prints the summary, returns 0."""
    ref_format = args.ref_format or args.format
    est_format = args.est_format or args.format
    kitti = args.kitti
    if kitti is None:
        kitti = (ref_format or detect_format(args.ground_truth)) == "kitti"
    if args.max_dt < 0:
        raise InputError(f"--max-dt must not be negative, got {args.max_dt}")
    options = EvalOptions(
        align=args.align,
        max_dt=args.max_dt,
        interpolate=args.interpolate,
        one_to_one=args.one_to_one,
        align_first=args.align_first,
        rpe_delta=args.rpe_delta,
        rpe_unit=args.rpe_unit,
        rpe_all_pairs=args.rpe_all_pairs,
        kitti=kitti,
        frames=args.frames,
    )
    result = evaluate_files(
        args.ground_truth,
        args.estimate,
        options,
        reference_format=ref_format,
        estimate_format=est_format,
        reference_times=args.ref_times,
        estimate_times=args.est_times,
        allow_duplicates=args.allow_duplicates,
    )
    for line in result.summary_lines():
        print(line)
    if args.json:
        from vslam.outputs import write_text

        write_text(Path(args.json), json.dumps(result.to_json(), indent=2) + "\n")
        print(f"wrote {args.json}")
    if args.plot:
        from vslam.trajectory.plot import plot_evaluation

        plot_evaluation(
            result, args.plot, title=f"{Path(args.estimate).name} vs {Path(args.ground_truth).name}"
        )
        print(f"wrote {args.plot}")
    return 0


