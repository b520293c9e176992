"""Timing of the three global bundle adjustment solvers on real final-BA problems: the Schur-complement numpy
solver (``vslam.slam.bundle_schur``), gtsam (``vslam.slam.bundle``) and pycolmap's Ceres
(``vslam.slam.bundle_colmap``); prints and saves a Markdown table.

Problems. ``capture`` runs SLAM on a sequence (synchronous, as ``vslam run --sync``) and pickles the global
bundle adjustment problem that ``Slam._finish`` builds at the end (all keyframes, the first two fixed, every live
landmark) just before it is solved: the real final BA, from the map the local BAs left. The run's map folder
(``OUT/map``, written after the final BA) gives a second, warm problem: ``build_problem`` over all its keyframes
as ``Slam._finish`` does, from the already refined values (``vslam.mapio.load_map(OUT/map).to_map()``).

Timing. Each solver runs ``--runs`` times per problem, interleaved (the order rotates), with BLAS limited to one
thread as the system limits it (``Slam._one_blas_thread``) and Ceres on one thread. Agreement: the cost of each
result under the same loss on all observations (``cost``), rotation differences (degrees) and camera-centre and
point differences relative to the scene scale (the median distance of the camera centres to their centroid; at
least the largest centre spread), after each solver's own run (no alignment: the fixed keyframes hold the gauge).

Usage::

    python tools/bench_global_ba.py capture /work/shared/data/tum_fr3_teddy --out /tmp/gba/teddy
    python tools/bench_global_ba.py bench teddy=/tmp/gba/teddy kitti_07=/tmp/gba/kitti  # docs/benchmarks_global_ba.md
"""

from __future__ import annotations

import argparse
import datetime
import importlib.metadata
import logging
import os
import pickle
import platform
import statistics
import subprocess
import sys
import time
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

if TYPE_CHECKING:
    from vslam.slam.bundle import BundleProblem, BundleResult

PROBLEM_FILE = "global_problem.pkl"


def capture(sequence: Path, out: Path, camera: Path | None, max_frames: int | None) -> Path:
    """Run SLAM on ``sequence`` (synchronously) and pickle the problem of its final global BA in ``out``."""
    from vslam.pipeline import RunConfig, run_config
    from vslam.slam import bundle, system

    captured: list[BundleProblem] = []
    original_finish = system.Slam._finish
    original_solve = bundle.solve_any

    def recording_solve(problem: BundleProblem, should_stop: Any = None) -> BundleResult:  # noqa: ANN401
        captured.append(problem)
        return original_solve(problem, should_stop)

    def finish(self: system.Slam, final_ba: bool) -> None:
        system.bundle.solve_any = recording_solve  # type: ignore[assignment]
        try:
            original_finish(self, final_ba)
        finally:
            system.bundle.solve_any = original_solve  # type: ignore[assignment]

    system.Slam._finish = finish  # type: ignore[method-assign]
    try:
        run_config(RunConfig(path=sequence, camera=camera, out=out, asynchronous=False, max_frames=max_frames))
    finally:
        system.Slam._finish = original_finish  # type: ignore[method-assign]
    if not captured:
        raise SystemExit(f"no final bundle adjustment in the run on {sequence}")
    path = out / PROBLEM_FILE
    with open(path, "wb") as fh:
        pickle.dump(max(captured, key=lambda p: len(p.kf_ids)), fh)  # the main map's
    return path


def warm_problem(map_dir: Path) -> BundleProblem:
    """The global BA of a saved map, built as ``Slam._finish`` builds it (all keyframes, the first two fixed, every
    live landmark, ``final_ba_iterations``), from the map's (already refined) values."""
    from vslam.mapio import load_map
    from vslam.slam.local_mapper import build_problem

    saved = load_map(map_dir)
    the_map, config = saved.to_map(), saved.slam_config()
    kf_ids = sorted(the_map.keyframes)
    n_fixed = 2 if len(kf_ids) > 2 else 1
    return build_problem(the_map, saved.camera, config, kf_ids[n_fixed:], kf_ids[:n_fixed], the_map.live_ids(),
                         config.final_ba_iterations)


SOLVERS = ("schur", "gtsam", "ceres", "ceres 1e-6")
"""``ceres 1e-6``: Ceres with a looser function tolerance than ``bundle_colmap.FUNCTION_TOLERANCE``."""


def _ceres_loose(problem: BundleProblem) -> BundleResult:
    from vslam.slam import bundle_colmap

    tolerance = bundle_colmap.FUNCTION_TOLERANCE
    bundle_colmap.FUNCTION_TOLERANCE = 1e-6
    try:
        return bundle_colmap.solve(problem)
    finally:
        bundle_colmap.FUNCTION_TOLERANCE = tolerance


def _solver(name: str) -> Any:  # noqa: ANN401
    from vslam.slam import bundle, bundle_colmap, bundle_schur

    return {"schur": bundle_schur.solve, "gtsam": bundle.solve, "ceres": bundle_colmap.solve,
            "ceres 1e-6": _ceres_loose}[name]


def _scale(problem: BundleProblem) -> float:
    """The scene scale: the median distance of the initial camera centres to their centroid."""
    from vslam.transforms import invert_pose

    centres = invert_pose(problem.cam_from_world)[:, :3, 3]
    return float(np.median(np.linalg.norm(centres - centres.mean(0), axis=1)))


def measure(name: str, problem: BundleProblem, runs: int) -> dict[str, Any]:
    """Median seconds of each solver over ``runs`` interleaved runs, and the agreement of the results with the
    Schur solver's."""
    from vslam.slam import bundle_colmap
    from vslam.slam.bundle_colmap import robust_cost
    from vslam.transforms import invert_pose, rotation_angle

    times: dict[str, list[float]] = {k: [] for k in SOLVERS}
    build: list[float] = []  # of the ceres runs: making the pycolmap.Reconstruction (Python calls)
    results: dict[str, BundleResult] = {}
    make = bundle_colmap._reconstruction

    def timed_make(*args: Any) -> Any:  # noqa: ANN401
        t0 = time.perf_counter()
        out = make(*args)
        build[-1] += time.perf_counter() - t0
        return out

    bundle_colmap._reconstruction = timed_make  # type: ignore[assignment]
    n = len(SOLVERS)
    try:
        for run in range(runs):
            for key in SOLVERS[run % n:] + SOLVERS[:run % n]:
                build.append(0.0)
                t0 = time.perf_counter()
                results[key] = _solver(key)(problem)
                times[key].append(time.perf_counter() - t0)
                print(f"  {name} {key} run {run + 1}: {times[key][-1]:.2f} s", flush=True)
    finally:
        bundle_colmap._reconstruction = make  # type: ignore[assignment]
    ceres_build = [b for b, k in zip(build, [k for run in range(runs) for k in SOLVERS[run % n:] + SOLVERS[:run % n]],
                                     strict=True) if k == "ceres"]
    scale = _scale(problem)
    ref = results["schur"]
    row: dict[str, Any] = {
        "name": name, "kf": len(problem.kf_ids), "fixed": int(problem.fixed.sum()), "points": len(problem.point_ids),
        "obs": len(problem.obs_kf), "iterations": problem.iterations, "scale": scale,
        "initial": robust_cost(problem, problem.cam_from_world, problem.points),
        "ceres_build_s": statistics.median(ceres_build),
    }
    for key in SOLVERS:
        r = results[key]
        rel = np.einsum("kji,kjl->kil", r.cam_from_world[:, :3, :3], ref.cam_from_world[:, :3, :3])
        d_pts = np.linalg.norm(r.points - ref.points, axis=1) / scale
        row[key] = {
            "s": statistics.median(times[key]), "runs": times[key],
            "cost": robust_cost(problem, r.cam_from_world, r.points),  # all observations, the same loss
            "cost_inliers": robust_cost(problem, r.cam_from_world, r.points, r.obs_inlier),
            "inliers": int(r.obs_inlier.sum()),
            "d_rot_deg": float(np.degrees(rotation_angle(rel)).max()),
            "d_centre": float(np.linalg.norm(invert_pose(r.cam_from_world)[:, :3, 3]
                                             - invert_pose(ref.cam_from_world)[:, :3, 3], axis=1).max() / scale),
            "d_pt_median": float(np.median(d_pts)), "d_pt_p99": float(np.percentile(d_pts, 99)),
            "d_inlier": int((r.obs_inlier != ref.obs_inlier).sum()),
        }
    return row


HEADER = ("| problem | keyframes (fixed) | points | observations | initial cost | solver | time s (median) | "
          "cost, all obs. | "
          "cost rel. to schur | inliers | max rotation diff deg | max centre diff / scale | "
          "point diff / scale, median | point diff / scale, 99 % | inlier flags differing |\n"
          "|---|---:|---:|---:|---:|---|---:|---:|---:|---:|---:|---:|---:|---:|---:|")


NOTES = """\
## Notes

- Same cost. `bundle_colmap` gives each distinct observation sigma (pyramid level) its own PINHOLE camera with the
  intrinsics divided by sigma, observing the pixels divided by sigma, all as sensors of one rig (identity
  `sensor_from_rig`, constant) whose frames are the keyframes: the pixel residual Ceres sees is the whitened
  residual, and `HUBER` with scale sqrt(5.991) makes Ceres' cost exactly the graph error of schur and gtsam (Ceres'
  own initial cost of the three final BA problems equals `robust_cost` to 1e-15 relative). pycolmap observations
  have no weight of their own; this is exact, not an approximation.
- Same schedule: the two passes (`iterations // 2`, outlier test, `iterations`), fixed keyframes constant. Not the
  same path: Ceres counts rejected steps as iterations, damps by the diagonal of `J^T J` within a trust region, and
  drops the step that meets its function tolerance (schur and gtsam keep it), so it needs a tighter tolerance to end
  at the same optimum: *ceres 1e-6* ends 4e-7 to 3e-6 above it on the final BA problems, with keyframes up to
  ~1e-2 degree and ~1e-2 of the scale apart; the default `FUNCTION_TOLERANCE` 1e-8 (*ceres*) reaches it. On the
  warm problems all variants agree to rounding.
- Ceres' time includes making the `pycolmap.Reconstruction` from Python (*building*: a Python call per point and per
  track element, 20-35 % of it) and Ceres' preprocessing; the first call in a process also imports pycolmap
  (~0.8 s, in the first of the runs, not in the median). gtsam is built without TBB (single-threaded).
- schur and gtsam follow the same Levenberg-Marquardt schedule and agree to ~1e-6 of the scale.
"""


def _rows(r: dict[str, Any]) -> list[str]:
    lines = []
    for n, key in enumerate(SOLVERS):
        v = r[key]
        head = (f"| {r['name']} | {r['kf']} ({r['fixed']}) | {r['points']} | {r['obs']} | {r['initial']:.6g} |"
                if n == 0 else "| | | | | |")
        rel = (v["cost"] - r["schur"]["cost"]) / r["schur"]["cost"]
        t = f"{v['s']:.2f}" + (f" ({r['ceres_build_s']:.2f} building)" if key == "ceres" else "")
        lines.append(f"{head} {key} | {t} | {v['cost']:.8g} | {rel:+.1e} | {v['inliers']} | "
                     f"{v['d_rot_deg']:.1e} | {v['d_centre']:.1e} | {v['d_pt_median']:.1e} | {v['d_pt_p99']:.1e} | "
                     f"{v['d_inlier']} |")
    return lines


def bench(specs: list[str], runs: int, out: Path | None, argv: list[str]) -> int:
    """Time the solvers on the captured and warm problems of ``NAME=DIR`` runs; write the Markdown table."""
    from threadpoolctl import threadpool_limits

    from vslam.bench.table import git_commit

    rows: list[dict[str, Any]] = []
    with threadpool_limits(limits=1, user_api="blas"):  # as Slam._one_blas_thread
        for spec in specs:
            name, _, folder = spec.partition("=")
            directory = Path(folder)
            with open(directory / PROBLEM_FILE, "rb") as fh:
                rows.append(measure(f"{name} final BA", pickle.load(fh), runs))
            for line in _rows(rows[-1]):
                print(line, flush=True)
            if (directory / "map").exists():
                rows.append(measure(f"{name} warm (saved map)", warm_problem(directory / "map"), runs))
                for line in _rows(rows[-1]):
                    print(line, flush=True)
    command = "python tools/bench_global_ba.py " + " ".join(argv)
    changed = subprocess.run(["git", "status", "--porcelain", "vslam/slam/bundle.py", "vslam/slam/bundle_schur.py",
                              "vslam/slam/bundle_colmap.py", "tools/bench_global_ba.py"], cwd=ROOT,
                             capture_output=True, text=True, check=False).stdout.strip()
    solvers_state = ("the solvers and this tool as committed" if not changed
                     else "uncommitted changes in the solvers or this tool")
    fastest = {r["name"]: min(SOLVERS, key=lambda k: r[k]["s"]) for r in rows}
    lines = [
        "# Global bundle adjustment benchmarks (schur, gtsam, Ceres via pycolmap)",
        "",
        f"Commit {git_commit(ROOT)} ({solvers_state}); {datetime.date.today().isoformat()}; {platform.platform()}, "
        f"{os.cpu_count()} CPUs "
        f"(load average {os.getloadavg()[0]:.1f} at the end: the machine is shared and was busy, the solvers ran "
        f"interleaved, so the times are noisy), Python {platform.python_version()}, numpy {np.__version__}, "
        f"gtsam {importlib.metadata.version('gtsam')}, pycolmap {importlib.metadata.version('pycolmap')}.",
        f"Command: `{command}`. BLAS on one thread (as `Slam._one_blas_thread`), Ceres on one thread "
        f"(`vslam.slam.bundle_colmap.NUM_THREADS`); median of {runs} runs per solver and problem.",
        "",
        "Problems: *final BA* is the problem `Slam._finish` solved at the end of a synchronous run (captured by "
        "`bench_global_ba.py capture`): all keyframes, the first two fixed (the gauge of the monocular map), every "
        "live landmark, `final_ba_iterations` iterations, from the map the local BAs left. *warm* is the same "
        "construction on the run's saved map (`load_map(OUT/map).to_map()`), i.e. after the final BA: nearly "
        "converged, it measures the fixed costs of a solver.",
        "",
        "Agreement, against the schur result: the cost of each result under the same loss on all observations "
        "(`bundle_colmap.robust_cost`, gtsam's graph error; a solver's own final error is over the observations "
        "it kept), the largest keyframe rotation difference, the largest camera-centre difference and the median "
        "and 99th percentile of the point differences, both over the scene scale (the median distance of the "
        "camera centres to their centroid); no alignment, the fixed keyframes hold the gauge.",
        "",
        HEADER,
    ]
    for r in rows:
        lines += _rows(r)
    lines += ["", "Scene scales: " + ", ".join(f"{r['name']} {r['scale']:.3g}" for r in rows) + ".", "",
              "Fastest: " + ", ".join(f"{k}: {v}" for k, v in fastest.items()) + ".", "",
              "## Summary", ""]
    for key in SOLVERS[1:]:
        ratio = [r[key]["s"] / r["schur"]["s"] for r in rows]
        worst = {m: max(abs(r[key][m]) for r in rows) for m in ("d_rot_deg", "d_centre", "d_pt_p99")}
        cost = max(abs(r[key]["cost"] - r["schur"]["cost"]) / r["schur"]["cost"] for r in rows)
        lines.append(f"- {key}: {min(ratio):.1f}-{max(ratio):.1f} times the schur time; against schur at most "
                     f"{cost:.1e} relative cost, {worst['d_rot_deg']:.1e} degree, {worst['d_centre']:.1e} of the "
                     f"scale in a camera centre, {worst['d_pt_p99']:.1e} of the scale for the 99th percentile point.")
    lines += ["", NOTES]
    text = "\n".join(lines) + "\n"
    if out is not None:
        out.write_text(text)
        print(f"wrote {out}")
    with open(ROOT / "out" / "bench_global_ba.pkl", "wb") as fh:
        pickle.dump(rows, fh)
    return 0


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    sub = parser.add_subparsers(dest="command", required=True)
    cap = sub.add_parser("capture", help="run SLAM and keep its final BA problem")
    cap.add_argument("sequence", type=Path)
    cap.add_argument("--out", type=Path, required=True)
    cap.add_argument("--camera", type=Path)
    cap.add_argument("--max-frames", type=int)
    ben = sub.add_parser("bench", help="time the three solvers on captured runs")
    ben.add_argument("runs_", nargs="+", metavar="NAME=DIR", help="a run captured into DIR")
    ben.add_argument("--runs", type=int, default=3, help="runs of each solver per problem (default 3)")
    ben.add_argument("--out", type=Path, default=ROOT / "docs" / "benchmarks_global_ba.md")
    ben.add_argument("--no-write", action="store_true", help="print the table only")
    args = parser.parse_args(argv)
    logging.basicConfig(level=logging.WARNING)
    if args.command == "capture":
        print(capture(args.sequence, args.out, args.camera, args.max_frames))
        return 0
    return bench(args.runs_, args.runs, None if args.no_write else args.out, argv)


if __name__ == "__main__":
    raise SystemExit(main())
