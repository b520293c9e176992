"""Acceptance benchmarks of the pose-graph back end (``vslam.graph``); prints and saves a Markdown table.

1. chi2 against gtsam's own batch Levenberg-Marquardt (``gtsam.readG2o`` + a prior on the first pose) on
   generated Manhattan 2-D and sphere 3-D graphs, and ATE of the optimized poses against the odometry chain.
2. GNC with 10 % of the loop edges replaced by wrong ones: ATE against the outlier-free optimum.
3. Speed: a 10 000-pose Manhattan graph with 1 000 loop edges, Levenberg-Marquardt.
4. iSAM2 fed one pose at a time against batch LM on the sphere graph.

Usage::

    python tools/bench_pose_graph.py                 # writes docs/benchmarks_pose_graph.md
    python tools/bench_pose_graph.py --quick --no-write
"""

from __future__ import annotations

import argparse
import os
import platform
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import gtsam
import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "tools"))

from make_pose_graphs import GeneratedGraph, ate_rmse, inject_outliers, manhattan_2d, sphere_3d  # noqa: E402

from vslam.graph.g2o import read_g2o, to_pose_graph, write_g2o  # noqa: E402


def gtsam_batch_chi2(path: Path, is3d: bool, first: int, tight: bool) -> tuple[float, int]:
    """chi2 (``2 * error`` of the between factors) after gtsam LM on ``readG2o(path)``, prior on ``first``.

    ``tight``: relative / absolute error tolerances 1e-10 (as ``PoseGraph.optimize``), else gtsam defaults.
    """
    graph, initial = gtsam.readG2o(str(path), is3d)
    with_prior = gtsam.NonlinearFactorGraph(graph)
    if is3d:
        noise = gtsam.noiseModel.Diagonal.Variances(np.full(6, 1e-6))
        with_prior.add(gtsam.PriorFactorPose3(first, initial.atPose3(first), noise))
    else:
        noise = gtsam.noiseModel.Diagonal.Variances(np.full(3, 1e-6))
        with_prior.add(gtsam.PriorFactorPose2(first, initial.atPose2(first), noise))
    params = gtsam.LevenbergMarquardtParams()
    if tight:
        params.setRelativeErrorTol(1e-10)
        params.setAbsoluteErrorTol(1e-10)
    opt = gtsam.LevenbergMarquardtOptimizer(with_prior, initial, params)
    result = opt.optimize()
    return 2.0 * graph.error(result), int(opt.iterations())


def chi2_and_ate(name: str, gen: GeneratedGraph, tmp: Path) -> dict[str, object]:
    path = tmp / f"{name}.g2o"
    write_g2o(gen.graph, path)
    pg = to_pose_graph(read_g2o(path))
    ate_odometry = ate_rmse(pg.estimates(), gen.truth)
    res = pg.optimize()
    ref_default, it_default = gtsam_batch_chi2(path, gen.graph.kind == "se3", gen.graph.vertices[0].id, False)
    ref_tight, it_tight = gtsam_batch_chi2(path, gen.graph.kind == "se3", gen.graph.vertices[0].id, True)
    return {
        "graph": name, "poses": res.num_poses, "edges": res.num_edges, "chi2_initial": res.chi2_initial,
        "chi2": res.chi2_final, "iterations": res.iterations, "time": res.time_s,
        "gtsam_default": ref_default, "gtsam_default_it": it_default,
        "gtsam_tight": ref_tight, "gtsam_tight_it": it_tight,
        "rel_default": abs(res.chi2_final - ref_default) / ref_default,
        "rel_tight": abs(res.chi2_final - ref_tight) / ref_tight,
        "ate_odometry": ate_odometry, "ate_optimized": ate_rmse(pg.estimates(), gen.truth),
    }


def outlier_rows(name: str, gen: GeneratedGraph, seed: int) -> list[dict[str, object]]:
    clean = gen.pose_graph()
    clean.optimize()
    ate_clean = ate_rmse(clean.estimates(), gen.truth)
    bad = inject_outliers(gen, 0.10, seed=seed)
    rows: list[dict[str, object]] = [{"graph": name, "setting": "no outliers, LM", "ate": ate_clean,
                                      "ratio": 1.0, "time": 0.0, "rejected": "-"}]
    settings = [("10 % wrong loops, LM", None, None), ("10 % wrong loops, Huber", "huber", None),
                ("10 % wrong loops, Cauchy", "cauchy", None),
                ("10 % wrong loops, GNC", "gnc", None),
                ("10 % wrong loops, GNC, odometry known inliers", "gnc", "odometry")]
    truth_out = set(bad.outlier_edges)
    for label, robust, known in settings:
        pg = bad.pose_graph()
        res = pg.optimize(robust=robust, known_inliers=known)  # type: ignore[arg-type]
        ate = ate_rmse(pg.estimates(), bad.truth)
        rejected = "-"
        if robust == "gnc":
            hit = len(set(res.outlier_edges) & truth_out)
            rejected = f"{len(res.outlier_edges)} ({hit} of {len(truth_out)} wrong)"
        rows.append({"graph": name, "setting": label, "ate": ate, "ratio": ate / ate_clean,
                     "time": res.time_s, "rejected": rejected})
    return rows


def isam2_row(name: str, gen: GeneratedGraph) -> dict[str, object]:
    """iSAM2 (poses fed one at a time) against batch LM on the same graph."""
    batch = gen.pose_graph()
    ref = batch.optimize()
    inc = gen.pose_graph()
    res = inc.optimize("isam2")
    est, best = inc.estimates(), batch.estimates()
    diff = max(float(np.abs(_position(est[k]) - _position(best[k])).max()) for k in est)
    return {"graph": name, "batch_chi2": ref.chi2_final, "isam2_chi2": res.chi2_final,
            "rel": abs(res.chi2_final - ref.chi2_final) / ref.chi2_final, "max_diff": diff,
            "updates": res.iterations, "time": res.time_s, "batch_time": ref.time_s}


def _position(p: np.ndarray) -> np.ndarray:
    return p[:2] if p.shape == (3,) else p[:3, 3]


def timing(num_poses: int, num_loops: int, repeats: int, tmp: Path) -> dict[str, object]:
    gen = manhattan_2d(num_poses, num_loops, seed=0)
    path = tmp / "big.g2o"
    write_g2o(gen.graph, path)
    loads, opts, totals = [], [], []
    res = None
    for _ in range(repeats):
        t0 = time.perf_counter()
        pg = to_pose_graph(read_g2o(path))
        t1 = time.perf_counter()
        res = pg.optimize()
        t2 = time.perf_counter()
        loads.append(t1 - t0)
        opts.append(t2 - t1)
        totals.append(t2 - t0)
    assert res is not None
    return {"poses": num_poses, "edges": res.num_edges, "loops": num_loops,
            "load": statistics.median(loads), "optimize": statistics.median(opts),
            "total": statistics.median(totals), "iterations": res.iterations,
            "chi2_initial": res.chi2_initial, "chi2": res.chi2_final, "repeats": repeats}


def _gtsam_version() -> str:
    from importlib.metadata import PackageNotFoundError, version

    try:
        return version("gtsam")
    except PackageNotFoundError:
        return "unknown"


def _commit() -> str:
    try:
        def git(*cmd: str) -> str:
            return subprocess.run(["git", *cmd], cwd=ROOT, capture_output=True, text=True, check=True).stdout

        sha = git("rev-parse", "--short", "HEAD").strip()
        dirty = git("status", "--porcelain", "--", "vslam/graph", "tools/bench_pose_graph.py",
                    "tools/make_pose_graphs.py").strip()
        return sha + (" (with uncommitted changes to the graph files)" if dirty else "")
    except (OSError, subprocess.CalledProcessError):
        return "unknown"


def markdown(chi2_rows: list[dict[str, object]], gnc: list[dict[str, object]], speed: dict[str, object],
             isam: dict[str, object], command: str) -> str:
    lines = [
        "# Pose-graph back end benchmarks (`vslam.graph`)",
        "",
        f"Commit {_commit()}; {platform.platform()}, {os.cpu_count()} CPUs, "
        f"Python {platform.python_version()}, gtsam {_gtsam_version()}.",
        f"Command: `{command}`. Graphs from `tools/make_pose_graphs.py` (seeded); ATE = position RMSE after",
        "the best rigid alignment to the true poses.",
        "",
        "## chi2 against gtsam's own batch Levenberg-Marquardt",
        "",
        "Reference: `gtsam.readG2o` of the same file, a prior on the first pose,",
        "`LevenbergMarquardtOptimizer` with gtsam's default parameters and with the tolerances of",
        "`PoseGraph.optimize` (1e-10).",
        "",
        "| graph | poses | edges | chi2 initial | chi2 vslam | chi2 gtsam (default) | rel. diff | "
        "chi2 gtsam (1e-10) | rel. diff | iterations | time s | ATE odometry | ATE optimized |",
        "|---|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|",
    ]
    for r in chi2_rows:
        lines.append(
            f"| {r['graph']} | {r['poses']} | {r['edges']} | {r['chi2_initial']:.6g} | {r['chi2']:.10g} | "
            f"{r['gtsam_default']:.10g} | {r['rel_default']:.2e} | "
            f"{r['gtsam_tight']:.10g} | {r['rel_tight']:.2e} | "
            f"{r['iterations']} | {r['time']:.2f} | {r['ate_odometry']:.4f} | {r['ate_optimized']:.4f} |"
        )
    lines += [
        "",
        "## Wrong loop edges (10 % of the loop edges joined to random far-apart poses)",
        "",
        "| graph | setting | ATE | ratio to outlier-free | GNC rejected edges | time s |",
        "|---|---|---:|---:|---|---:|",
    ]
    for r in gnc:
        lines.append(f"| {r['graph']} | {r['setting']} | {r['ate']:.4f} | {r['ratio']:.3f} | "
                     f"{r['rejected']} | {r['time']:.2f} |")
    lines += [
        "",
        "## Speed",
        "",
        "| poses | edges | loop edges | read + build s | optimize s (LM) | total s | iterations | "
        "chi2 initial | chi2 final |",
        "|---:|---:|---:|---:|---:|---:|---:|---:|---:|",
        f"| {speed['poses']} | {speed['edges']} | {speed['loops']} | {speed['load']:.2f} | "
        f"{speed['optimize']:.2f} | {speed['total']:.2f} | {speed['iterations']} | "
        f"{speed['chi2_initial']:.6g} | {speed['chi2']:.10g} |",
        "",
        f"Median of {speed['repeats']} runs. Acceptance: optimize <= 5 s.",
        "",
        "## Incremental (iSAM2, one pose per update, relinearize threshold 0.01) against batch LM",
        "",
        "| graph | chi2 batch | chi2 iSAM2 | rel. diff | max position diff | updates | time s iSAM2 | "
        "time s batch |",
        "|---|---:|---:|---:|---:|---:|---:|---:|",
        f"| {isam['graph']} | {isam['batch_chi2']:.10g} | {isam['isam2_chi2']:.10g} | {isam['rel']:.2e} | "
        f"{isam['max_diff']:.2e} | {isam['updates']} | {isam['time']:.2f} | {isam['batch_time']:.2f} |",
        "",
    ]
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--quick", action="store_true", help="smaller graphs (smoke run, not the acceptance)")
    parser.add_argument("--no-write", action="store_true", help="print only, do not write the Markdown file")
    parser.add_argument("--out", type=Path, default=ROOT / "docs" / "benchmarks_pose_graph.md")
    args = parser.parse_args(argv)
    n2d, rings, per_ring = (800, 10, 20) if args.quick else (3500, 25, 40)
    big = (2000, 200) if args.quick else (10000, 1000)
    with tempfile.TemporaryDirectory() as tmp_name:
        tmp = Path(tmp_name)
        manhattan = manhattan_2d(n2d, seed=0)
        sphere = sphere_3d(rings, per_ring, seed=0)
        chi2_rows = [chi2_and_ate(f"manhattan-{n2d}", manhattan, tmp),
                     chi2_and_ate(f"sphere-{rings}x{per_ring}", sphere, tmp)]
        gnc = outlier_rows(f"manhattan-{n2d}", manhattan, seed=1) + outlier_rows(
            f"sphere-{rings}x{per_ring}", sphere, seed=1)
        speed = timing(*big, repeats=1 if args.quick else 3, tmp=tmp)
        isam = isam2_row(f"sphere-{rings}x{per_ring}", sphere)
    command = "python tools/bench_pose_graph.py" + (" --quick" if args.quick else "")
    text = markdown(chi2_rows, gnc, speed, isam, command)
    print(text)
    if not args.no_write:
        args.out.parent.mkdir(parents=True, exist_ok=True)
        args.out.write_text(text, encoding="utf-8")
        print(f"wrote {args.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
