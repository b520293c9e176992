"""Micro-benchmark of the back end's per-keyframe work: the mapping job (triangulation, fusion, words) and the
local bundle adjustment, replayed on the jobs of a real run.

A synchronous run (``vslam.run(..., asynchronous=False)``) of the first ``--frames`` frames records every job the
back end is given; each mapping job and bundle adjustment is then run again ``--repeats`` times in this process,
and its fastest time kept (the other runs are the machine's noise). Prints the median and p95 over the jobs per
kind, and the per-keyframe sum. Compare revisions by running the tool in each checkout, alternately.

    python tools/bench_mapping.py --sequence ../shared/data/kitti_07/sequences/07 --camera calib/kitti_04-12.yaml
"""

from __future__ import annotations

import argparse
import logging
import time
from pathlib import Path

import numpy as np

import vslam
from vslam.slam import backend as backend_module
from vslam.slam.bundle import BundleProblem
from vslam.slam.keyframe_mapping import MappingJob


def record_jobs(sequence: Path, camera: Path | None, frames: int, seed: int) -> list[object]:
    """The jobs the back end runs in a synchronous run of the first ``frames`` frames."""
    jobs: list[object] = []
    original = backend_module.run_job

    def recording(job, *args, **kwargs):  # type: ignore[no-untyped-def]
        jobs.append(job)
        return original(job, *args, **kwargs)

    backend_module.run_job = recording  # type: ignore[assignment]
    try:
        vslam.run(sequence, camera=camera, mode="mono", asynchronous=False, max_frames=frames, seed=seed)
    finally:
        backend_module.run_job = original  # type: ignore[assignment]
    return jobs


def time_jobs(jobs: list[object], repeats: int) -> dict[str, np.ndarray]:
    """Fastest of ``repeats`` runs of each mapping job and bundle adjustment, ms, by kind."""
    vocabularies = backend_module.Vocabularies()
    times: dict[str, list[float]] = {"mapping": [], "local BA": []}
    for job in jobs:
        kind = "mapping" if isinstance(job, MappingJob) else "local BA" if isinstance(job, BundleProblem) else None
        if kind is None:
            continue
        best = float("inf")
        for _ in range(repeats):
            t0 = time.perf_counter()
            backend_module.run_job(job, vocabularies)  # type: ignore[arg-type]
            best = min(best, time.perf_counter() - t0)
        times[kind].append(1000 * best)
    return {k: np.array(v) for k, v in times.items()}


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--sequence", type=Path, default=Path("datasets/tum_fr3_teddy_sample"))
    parser.add_argument("--camera", type=Path, default=None, help="camera file (default: the sequence's)")
    parser.add_argument("--frames", type=int, default=80, help="frames of the recorded run")
    parser.add_argument("--repeats", type=int, default=3, help="runs of each job; the fastest counts")
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args(argv)
    logging.basicConfig(level=logging.WARNING)
    jobs = record_jobs(args.sequence, args.camera, args.frames, args.seed)
    times = time_jobs(jobs, args.repeats)
    print(f"{args.sequence}: {args.frames} frames, fastest of {args.repeats} runs per job")
    for kind, ms in times.items():
        if len(ms):
            p95 = np.percentile(ms, 95)
            print(f"  {kind:9s} {len(ms):4d} jobs  median {np.median(ms):6.1f} ms  p95 {p95:6.1f} ms  "
                  f"total {ms.sum() / 1000:.2f} s")


if __name__ == "__main__":
    main()
