"""Where along a run a trajectory's error and scale drift are: per segment of matched poses, after one alignment
of the whole run.

For each estimate (ours, or the peer's ``traj_full_tum.txt``) against the ground truth: the run's ATE, then per
segment of ``--segment`` matched poses (in time order, numbered by the first pose's index in the ground truth)
the ATE RMSE of its poses under the whole-run alignment, and the path-length ratio ground truth / estimate over
the segment relative to its median over the segments after ``--settled`` (1: the segment has the map's usual
scale; above 1: the map was smaller there). The table of ``docs/profile.md`` ("KITTI 07: where our ATE differs
from ORB-SLAM3's") was made with it::

    python tools/segment_errors.py ../shared/data/kitti_07/poses/07.txt out/bench/kitti_07/run1/trajectory.tum \\
        --ref-times ../shared/data/kitti_07/sequences/07/times.txt --segment 20
"""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np

from vslam.trajectory.evaluate import EvalOptions, evaluate_files


def segments(reference_positions: np.ndarray, aligned_positions: np.ndarray, first_index: np.ndarray,
             size: int, settled: int) -> list[tuple[int, float, float]]:
    """``(first ground-truth index, ATE RMSE, relative scale)`` of each segment of ``size`` matched poses;
    positions ``(M, 3)`` in the ground truth's frame, ``first_index`` ``(M,)`` the poses' ground-truth indices."""
    steps_gt = np.linalg.norm(np.diff(reference_positions, axis=0), axis=1)
    steps_est = np.linalg.norm(np.diff(aligned_positions, axis=0), axis=1)
    errors = np.linalg.norm(reference_positions - aligned_positions, axis=1)
    out = []
    for start in range(0, len(errors), size):
        part = slice(start, start + size)
        steps = slice(start, min(start + size, len(steps_gt)))
        est = float(steps_est[steps].sum())
        ratio = float(steps_gt[steps].sum()) / est if est > 0 else float("nan")
        out.append((int(first_index[start]), float(np.sqrt(np.mean(errors[part] ** 2))), ratio))
    later = [r for i, _, r in out if i >= settled and np.isfinite(r)]
    norm = float(np.median(later)) if later else 1.0
    return [(i, e, r / norm) for i, e, r in out]


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("groundtruth", type=Path)
    parser.add_argument("estimates", type=Path, nargs="+")
    parser.add_argument("--ref-times", type=Path, default=None, help="times.txt of a KITTI ground truth")
    parser.add_argument("--align", default="sim3", choices=("sim3", "se3", "none"))
    parser.add_argument("--segment", type=int, default=20, help="matched poses per segment")
    parser.add_argument("--settled", type=int, default=50,
                        help="segments from this ground-truth index on give the reference scale")
    args = parser.parse_args(argv)
    for path in args.estimates:
        ev = evaluate_files(args.groundtruth, path, EvalOptions(align=args.align), reference_times=args.ref_times)
        asc = ev.association
        rows = segments(asc.reference.positions, ev.aligned.positions, asc.reference_indices, args.segment,
                        args.settled)
        print(f"{path}: ATE {ev.ate.stats.rmse:.4f} over {asc.matched} poses")
        print("  segment from | ATE rmse | scale (gt / est path, relative)")
        for first, err, scale in rows:
            print(f"  {first:12d} | {err:8.4f} | {scale:.3f}")


if __name__ == "__main__":
    main()
