#!/usr/bin/env python3
"""Thread or process for the back end beside tracking: runs the same sequences with each, interleaved.

    python tools/bench_backend.py                      # teddy and KITTI 07 from ../shared/data, 3 runs each
    python tools/bench_backend.py --runs 1 --only tum_fr3_teddy

For every run it records the tracking thread's time per frame (track ms: extraction and tracking; frame ms: also
the map work done on the tracking thread), the feed rate (frames / time from the first frame to the last, final
refinement excluded), the keyframes made and the ATE, and writes the medians over runs to ``docs/backend.md``.
"""

from __future__ import annotations

import argparse
import statistics
import time
from pathlib import Path

import vslam
from vslam.bench.table import git_commit

ROOT = Path.cwd()
SEQUENCES = {
    "tum_fr3_teddy": ("../shared/data/tum_fr3_teddy", "calib/tum_fr3.yaml"),
    "kitti_07": ("../shared/data/kitti_07/sequences/07", "calib/kitti_04-12.yaml"),
}
BACKENDS = ("thread", "process")
COLUMNS = ("track_ms_median", "frame_ms_median", "frame_ms_p95", "feed_fps", "keyframes", "ate_rmse_m")


def _run(path: Path, camera: Path, backend: str, seed: int) -> dict[str, float]:
    result = vslam.run(path, camera=camera, seed=seed, asynchronous=True, backend=backend)
    return {k: float(result.summary[k]) if result.summary[k] is not None else float("nan") for k in COLUMNS}


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--runs", type=int, default=3, help="runs per sequence and backend (seeds 0..N-1)")
    parser.add_argument("--only", nargs="*", choices=sorted(SEQUENCES), help="sequences to run")
    parser.add_argument("--out", type=Path, default=ROOT / "docs" / "backend.md", help="table to write")
    args = parser.parse_args(argv)
    rows: list[str] = []
    for name in args.only or list(SEQUENCES):
        path, camera = (ROOT / p for p in SEQUENCES[name])
        if not path.exists():
            print(f"skipping {name}: {path} not found")
            continue
        runs: dict[str, list[dict[str, float]]] = {b: [] for b in BACKENDS}
        for seed in range(args.runs):
            for backend in BACKENDS:  # interleaved: machine noise hits both alike
                runs[backend].append(_run(path, camera, backend, seed))
                print(name, backend, seed, runs[backend][-1], flush=True)
        for backend in BACKENDS:
            med = {k: statistics.median(r[k] for r in runs[backend]) for k in COLUMNS}
            rows.append(f"| {name} | {backend} | {med['track_ms_median']:.1f} | {med['frame_ms_median']:.1f} / "
                        f"{med['frame_ms_p95']:.1f} | {med['feed_fps']:.1f} | {med['keyframes']:.0f} | "
                        f"{med['ate_rmse_m']:.4f} |")
    commit = git_commit(ROOT)
    text = "\n".join([
        "# Back end beside tracking: thread or process",
        "",
        f"Measured by `python tools/bench_backend.py --runs {args.runs}` on "
        f"{time.strftime('%Y-%m-%d %H:%M UTC', time.gmtime())}, "
        f"commit `{commit}`, two cores; frames fed flat out, medians over {args.runs} runs (seeds 0..{args.runs - 1}), "
        "the two backends interleaved.",
        "",
        "| sequence | backend | track ms median | frame ms median / p95 | feed fps | keyframes | ATE m |",
        "|---|---|---|---|---|---|---|",
        *rows,
        "",
    ])
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(text)
    print(text)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
