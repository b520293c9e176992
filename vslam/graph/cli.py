"""``vslam graph``: pose-graph tools. ``vslam graph optimize IN.g2o --out OUT.g2o`` optimizes a g2o file.

The output keeps the input's edges and FIX lines exactly and replaces the vertices by the optimized poses.
Without FIX lines the first vertex is held fixed (gauge), which is printed.
"""

from __future__ import annotations

import argparse
import logging
from pathlib import Path

from vslam.errors import InputError
from vslam.graph.g2o import read_g2o, to_pose_graph, write_g2o

logger = logging.getLogger(__name__)


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Register the ``optimize`` sub-command on the ``vslam graph`` parser."""
    sub = parser.add_subparsers(dest="graph_command", metavar="SUBCOMMAND", required=True)
    opt = sub.add_parser(
        "optimize",
        help="optimize a g2o pose graph (VERTEX_SE2/EDGE_SE2 or VERTEX_SE3:QUAT/EDGE_SE3:QUAT)",
        description="Optimize a g2o pose graph with gtsam and write the optimized graph.",
    )
    opt.add_argument("input", type=Path, metavar="IN.g2o", help="input g2o file")
    opt.add_argument("--out", type=Path, required=True, metavar="OUT.g2o", help="output g2o file")
    opt.add_argument("--robust", choices=["huber", "cauchy", "gnc"], default=None, help="robust loop edges")
    opt.add_argument("--method", choices=["lm", "gn", "isam2"], default="lm", help="optimizer (default lm)")
    opt.add_argument("--max-iterations", type=int, default=100, metavar="N", help="default 100")
    opt.add_argument("--robust-scale", type=float, default=None, metavar="K",
                     help="huber/cauchy width on the whitened residual norm (default sqrt of the 95%% chi2 "
                          "quantile of the pose dimension)")
    opt.add_argument("--gnc-all-edges", action="store_true",
                     help="GNC may reject any edge (default: edges between consecutive ids are kept)")
    opt.add_argument("--plot", type=Path, default=None, metavar="FILE.png", help="picture before / after")


def main(args: argparse.Namespace) -> int:
    """Run ``vslam graph optimize``; returns the exit code."""
    if args.graph_command != "optimize":  # pragma: no cover - argparse allows only optimize
        raise InputError(f"unknown graph command {args.graph_command!r}")
    if args.max_iterations < 1:
        raise InputError(f"--max-iterations must be at least 1, got {args.max_iterations}")
    if args.robust == "gnc" and args.method == "isam2":
        raise InputError("--robust gnc works with --method lm or gn, not isam2")
    if args.robust_scale is not None and not args.robust_scale > 0:
        raise InputError(f"--robust-scale must be positive, got {args.robust_scale}")
    g2o = read_g2o(args.input)
    graph = to_pose_graph(g2o)
    before = graph.estimates()
    known = None if (args.robust != "gnc" or args.gnc_all_edges) else "odometry"
    try:
        result = graph.optimize(args.method, args.robust, args.max_iterations, robust_scale=args.robust_scale,
                                known_inliers=known)
    except RuntimeError as exc:  # gtsam: e.g. an indeterminant linear system
        raise InputError(f"optimization failed: {exc}".splitlines()[0], path=args.input) from None
    try:
        write_g2o(g2o.replace_poses(graph.estimates()), args.out)
    except OSError as exc:
        raise InputError(f"cannot write: {exc.strerror}", path=args.out) from None
    print(f"graph       {args.input}: {g2o.kind.upper()}, {result.num_poses} poses, {result.num_edges} edges")
    if result.gauge_fixed:
        ids = ", ".join(map(str, result.gauge_fixed_ids))
        print(f"gauge       fixed pose(s) {ids} (no FIX in its component)")
    print(f"method      {result.method}, robust: {result.robust or 'none'}")
    print(f"chi2        initial {result.chi2_initial:.10g}  final {result.chi2_final:.10g}")
    if result.robust == "gnc":
        print(f"outliers    {len(result.outlier_edges)} edges rejected by GNC; "
              f"chi2 of the kept edges {result.chi2_inliers:.10g}")
    print(f"iterations  {result.iterations}")
    print(f"time        {result.time_s:.3f} s")
    print(f"wrote       {args.out}")
    if args.plot is not None:
        from vslam.graph.plot import plot_before_after

        edges = [(e.i, e.j) for e in g2o.edges]
        try:
            plot_before_after(before, graph.estimates(), edges, args.plot, outliers=result.outlier_edges,
                              titles=(f"initial, chi2 {result.chi2_initial:.6g}",
                                      f"optimized, chi2 {result.chi2_final:.6g}"))
        except OSError as exc:
            raise InputError(f"cannot write: {exc.strerror}", path=args.plot) from None
        print(f"plot        {args.plot}")
    return 0
