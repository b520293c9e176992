"""Timing of the two local bundle adjustment solvers: gtsam (``vslam.slam.bundle``) and the Schur-complement numpy
solver (``vslam.slam.bundle_schur``); prints and saves a Markdown table.

Problems: synthetic ones sized like a TUM teddy local BA (18 keyframes, 2 fixed, 1400 points, ~7700 observations)
and like a KITTI one (40 keyframes, 20 fixed, 5000 points, ~30000 observations), with 1 px noise times the level's
standard deviation, 2 % gross outliers and perturbed initial values; optionally real problems, a pickled list of
``BundleProblem`` (``--problems FILE``). Each solver runs ``--runs`` times per problem, interleaved (the order
alternates), in one thread (as in the back-end worker, ``vslam.slam.worker``), pinned to one CPU for steadier
times.

Usage::

    python tools/bench_bundle.py                                  # writes docs/benchmarks_bundle.md
    python tools/bench_bundle.py --problems /tmp/probs.pkl --no-write
"""

from __future__ import annotations

import os

for _name in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):  # before numpy loads, as the worker
    os.environ[_name] = "1"

import argparse  # noqa: E402
import datetime  # noqa: E402
import importlib.metadata  # noqa: E402
import pickle  # noqa: E402
import platform  # noqa: E402
import statistics  # noqa: E402
import sys  # noqa: E402
import time  # noqa: E402
from pathlib import Path  # noqa: E402
from typing import TYPE_CHECKING  # noqa: E402

import numpy as np  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from vslam.bench.table import git_commit  # noqa: E402
from vslam.transforms import invert_pose, look_at, make_pose, rotation_angle, so3_exp  # noqa: E402

if TYPE_CHECKING:  # the solvers (and gtsam) are imported in main, after the CPU pinning
    from vslam.slam.bundle import BundleProblem, BundleResult



def synthetic(kind: str, seed: int = 0) -> BundleProblem:
    """A seeded synthetic local BA: ``teddy`` (hand-held arc around an object) or ``kitti`` (forward drive)."""
    from vslam.slam.bundle import BundleProblem

    rng = np.random.default_rng(seed)
    if kind == "teddy":
        intr, size, n_kf, n_fixed, n_pts, track = (517.3, 516.5, 318.6, 255.3), (640, 480), 18, 2, 1400, 6.3
        target = np.array([0.0, 0.0, 1.5])
        poses = [look_at(target + 1.5 * np.array([np.sin(a), 0.1 * np.cos(3 * a), -np.cos(a)]),
                          target + rng.normal(0.0, 0.05, 3)) for a in np.radians(np.linspace(-40, 40, n_kf))]
        depth = (0.8, 2.5)
    else:
        intr, size, n_kf, n_fixed, n_pts, track = (718.856, 718.856, 607.19, 185.22), (1241, 376), 40, 20, 5000, 7.2
        poses = [make_pose(so3_exp([0.0, 0.02 * np.sin(k / 6), 0.0]), [0.0, 0.0, -1.2 * k]) for k in range(n_kf)]
        depth = (4.0, 40.0)
    poses = np.stack(poses)
    fx, fy, cx, cy = intr
    # each point is born in a keyframe at a random pixel and depth, and tracked over the following ones
    n_drawn = int(1.1 * n_pts)
    birth = rng.integers(0, n_kf, n_drawn)
    uv0 = rng.uniform([0, 0], size, (n_drawn, 2))
    z0 = rng.uniform(*depth, n_drawn)
    pc = np.c_[(uv0[:, 0] - cx) / fx * z0, (uv0[:, 1] - cy) / fy * z0, z0]
    world_from_cam = invert_pose(poses[birth])
    pts = np.einsum("pij,pj->pi", world_from_cam[:, :3, :3], pc) + world_from_cam[:, :3, 3]
    length = 2 + rng.poisson(track - 2.0, n_drawn)
    first = np.clip(birth - rng.integers(0, length), 0, None)
    obs_kf, obs_pt = [], []
    for k in range(n_kf):
        seen = np.flatnonzero((first <= k) & (k < first + length))
        pk = pts[seen] @ poses[k, :3, :3].T + poses[k, :3, 3]
        uv = np.c_[fx * pk[:, 0] / pk[:, 2] + cx, fy * pk[:, 1] / pk[:, 2] + cy]
        ok = (pk[:, 2] > 0.1) & (uv >= 0).all(1) & (uv < size).all(1)
        obs_kf.append(np.full(ok.sum(), k))
        obs_pt.append(seen[ok])
    obs_kf, obs_pt = np.concatenate(obs_kf), np.concatenate(obs_pt)
    # as in a map, every landmark has at least two observations: keep the first n_pts of those
    keep = np.flatnonzero(np.bincount(obs_pt, minlength=len(pts)) >= 2)[:n_pts]
    index = np.full(len(pts), -1)
    index[keep] = np.arange(len(keep))
    obs_kf, obs_pt, pts = obs_kf[index[obs_pt] >= 0], index[obs_pt][index[obs_pt] >= 0], pts[keep]
    pk = np.einsum("mij,mj->mi", poses[obs_kf, :3, :3], pts[obs_pt]) + poses[obs_kf, :3, 3]
    uv = np.c_[fx * pk[:, 0] / pk[:, 2] + cx, fy * pk[:, 1] / pk[:, 2] + cy]
    sigma = 1.2 ** np.minimum(rng.geometric(0.5, len(uv)) - 1, 7).astype(float)
    uv += sigma[:, None] * rng.normal(size=uv.shape)
    bad = rng.random(len(uv)) < 0.02
    angle = rng.uniform(0, 2 * np.pi, bad.sum())
    uv[bad] += rng.uniform(10.0, 50.0, bad.sum())[:, None] * np.c_[np.cos(angle), np.sin(angle)]
    fixed = np.arange(n_kf) < n_fixed
    start = poses.copy()
    for k in np.flatnonzero(~fixed):
        start[k] = make_pose(so3_exp(rng.normal(0.0, np.radians(0.3), 3)), rng.normal(0.0, 0.02, 3)) @ poses[k]
    start_pts = pts + rng.normal(size=pts.shape) * 0.01 * np.linalg.norm(pts - pts.mean(0), axis=1, keepdims=True)
    return BundleProblem(intr, np.arange(n_kf), start, fixed, np.arange(len(pts)), start_pts, obs_kf, obs_pt, uv,
                         sigma, 10, True)


def _time(solver, problem: BundleProblem) -> tuple[float, BundleResult]:  # noqa: ANN001
    t0 = time.perf_counter()
    result = solver(problem)
    return time.perf_counter() - t0, result


def measure(name: str, problem: BundleProblem, runs: int) -> dict:
    """Median ms of both solvers over ``runs`` interleaved runs, and the agreement of their results."""
    from vslam.slam import bundle, bundle_schur

    times: dict[str, list[float]] = {"gtsam": [], "schur": []}
    results: dict[str, BundleResult] = {}
    solvers = {"gtsam": bundle.solve, "schur": bundle_schur.solve}
    for run in range(runs):
        for key in (("gtsam", "schur") if run % 2 == 0 else ("schur", "gtsam")):
            t, results[key] = _time(solvers[key], problem)
            times[key].append(t)
    g, s = results["gtsam"], results["schur"]
    rel = np.einsum("kji,kjl->kil", g.cam_from_world[:, :3, :3], s.cam_from_world[:, :3, :3])
    return {
        "name": name, "kf": len(problem.kf_ids), "fixed": int(problem.fixed.sum()), "points": len(problem.point_ids),
        "obs": len(problem.obs_kf),
        "ms_gtsam": 1e3 * statistics.median(times["gtsam"]), "ms_schur": 1e3 * statistics.median(times["schur"]),
        "initial": g.initial_error, "err_gtsam": g.final_error, "err_schur": s.final_error,
        "rel_err": abs(s.final_error - g.final_error) / max(g.final_error, 1e-300),
        "d_pose": float(np.abs(g.cam_from_world - s.cam_from_world).max()),
        "d_center": float(np.abs(invert_pose(g.cam_from_world)[:, :3, 3]
                                 - invert_pose(s.cam_from_world)[:, :3, 3]).max()),
        "d_rot": float(rotation_angle(rel).max()),
        "d_inlier": int((g.obs_inlier != s.obs_inlier).sum()),
    }


def _row(r: dict) -> str:
    return (f"| {r['name']} | {r['kf']} ({r['fixed']}) | {r['points']} | {r['obs']} | {r['ms_gtsam']:.1f} | "
            f"{r['ms_schur']:.1f} | {r['ms_gtsam'] / r['ms_schur']:.1f} | {r['initial']:.6g} | {r['err_gtsam']:.6f} | "
            f"{r['err_schur']:.6f} | {r['rel_err']:.1e} | {r['d_pose']:.1e} | {r['d_center']:.1e} | "
            f"{r['d_rot']:.1e} | {r['d_inlier']} |")


HEADER = ("| problem | keyframes (fixed) | points | observations | gtsam ms | schur ms | speed-up | initial error | "
          "final error gtsam | final error schur | rel. diff | max abs pose diff | max centre diff m | "
          "max rotation diff rad | inlier flags differing |\n"
          "|---|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|")


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--problems", type=Path, help="pickled list of BundleProblem to time as well")
    parser.add_argument("--runs", type=int, default=5, help="runs of each solver per problem (default 5)")
    parser.add_argument("--no-pin", action="store_true", help="do not pin the process to one CPU")
    parser.add_argument("--out", type=Path, default=ROOT / "docs" / "benchmarks_bundle.md")
    parser.add_argument("--no-write", action="store_true", help="print the table only")
    args = parser.parse_args(argv)
    if not args.no_pin and hasattr(os, "sched_getaffinity"):
        os.sched_setaffinity(0, {sorted(os.sched_getaffinity(0))[-1]})
    from vslam.slam import bundle  # noqa: F401 - gtsam loads after the pinning: its thread pool sees one CPU

    rows = [measure(f"synthetic {kind}", synthetic(kind), args.runs) for kind in ("teddy", "kitti")]
    print(HEADER)
    for r in rows:
        print(_row(r), flush=True)
    real: list[dict] = []
    if args.problems is not None and args.problems.exists():
        with open(args.problems, "rb") as fh:
            problems = pickle.load(fh)
        for i, problem in enumerate(problems):
            real.append(measure(f"{args.problems.name} #{i}", problem, args.runs))
            print(_row(real[-1]), flush=True)
    command = "python tools/bench_bundle.py" + "".join(f" {a}" for a in (argv if argv is not None else sys.argv[1:]))
    lines = [
        "# Local bundle adjustment benchmarks (`vslam.slam.bundle` vs `vslam.slam.bundle_schur`)",
        "",
        f"Commit {git_commit(ROOT)}; {datetime.date.today().isoformat()}; {platform.platform()}, {os.cpu_count()} CPUs "
        f"(load average {os.getloadavg()[0]:.1f} at the end: the machine is shared, the solvers ran interleaved), "
        f"Python {platform.python_version()}, numpy {np.__version__}, gtsam {importlib.metadata.version('gtsam')}.",
        f"Command: `{command}`. One thread (as the back-end worker), pinned to one CPU; median of {args.runs} runs "
        "per solver and problem. Errors are gtsam's graph error (sum of the Huber losses); pose differences between "
        "the two solvers' results (`cam_from_world` entries, camera centres, rotation angle).",
        "",
        "## Synthetic problems",
        "",
        "1 px noise times the level's standard deviation (1.2^level), 2 % outliers moved 10-50 px, free poses "
        "perturbed by 2 cm / 0.3 degree, points by 1 % of their distance to the centroid (`synthetic()` in the tool).",
        "",
        HEADER,
        *(_row(r) for r in rows),
    ]
    lines += [
        "",
        "Both solvers minimize the same cost from the same start with the same stopping rule, but not along the same "
        "path: the pose retraction (gtsam: SE(3) exp on `world_from_cam`; here `exp(omega)` and `v` on "
        "`cam_from_world`) and the conditioning of the damped system differ (gtsam holds the fixed keyframes by a "
        "1e-6 prior and, on the KITTI-like problem, rejects its steps at small lambda before trying them, reported "
        "with cost inf by its SUMMARY verbosity; here they are solved and some are rejected on their cost, when "
        "far points with little parallax overshoot behind a camera). Where the first pass (5 iterations) ends far "
        "from convergence, the filter between the passes may then keep slightly different observations and the "
        "final optima differ accordingly (a few inlier flags).",
    ]
    if real:
        tot_g, tot_s = sum(r["ms_gtsam"] for r in real), sum(r["ms_schur"] for r in real)
        lines += ["", f"## Real problems (`{args.problems}`)", "",
                  f"Total over the {len(real)} problems: gtsam {tot_g:.0f} ms, schur {tot_s:.0f} ms "
                  f"(speed-up {tot_g / tot_s:.1f}).", "", HEADER, *(_row(r) for r in real)]
    text = "\n".join(lines) + "\n"
    if not args.no_write:
        args.out.write_text(text)
        print(f"wrote {args.out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
