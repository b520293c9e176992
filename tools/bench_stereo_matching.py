"""Stereo matching time per frame (vslam/slam/stereo.py) on the pairs of a stereo sequence, and its accuracy when
the sequence has exact ground truth.

The sequence is opened as ``vslam run --mode stereo`` opens it (KITTI layout, or EuRoC rectified from its
sensor.yaml); both images of each pair are extracted with ``SlamConfig.for_image`` (2000 features at KITTI's
size), then the matching of the pair (row candidates, best Hamming, SAD refinement) is timed, the fastest of
``--repeats`` per frame. Prints the median and 95th percentile over the frames of the matching and of one image's
extraction, the matches per frame and, for the KITTI-layout output of ``tools/make_rgbd_sequence.py --stereo``
(``--exact SCENARIO``: rebuilt to get its depths), the disparity error against the exact depth.

Usage::

    python tools/make_rgbd_sequence.py --stereo --scenario highway --frames 20 --supersample 1 --baseline 0.54 \\
        --out out/stereo_highway                                       # 1241x376, KITTI's size and baseline
    .venv/bin/python tools/bench_stereo_matching.py out/stereo_highway/sequences/00 --exact highway
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "tools"))

from vslam.slam.config import SlamConfig  # noqa: E402
from vslam.slam.features import OrbExtractor  # noqa: E402
from vslam.slam.stereo import match_stereo  # noqa: E402
from vslam.sources import open_sequence  # noqa: E402


def main(argv: list[str] | None = None) -> int:
    """Time the matching; prints a few lines."""
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("sequence", type=Path, help="a KITTI sequence with image_1/ or an EuRoC folder")
    parser.add_argument("--frames", type=int, default=20, help="pairs to time (default 20)")
    parser.add_argument("--repeats", type=int, default=5, help="timings per pair, the fastest counts (default 5)")
    parser.add_argument("--exact", metavar="SCENARIO", help="the synthetic scenario (exact depths), e.g. highway")
    args = parser.parse_args(argv)
    seq = open_sequence(args.sequence, stereo=True, max_frames=args.frames)
    camera = seq.camera
    config = SlamConfig.for_image(camera.width, camera.height, sensor="stereo")
    extractor = OrbExtractor(camera, config)
    scenario = None
    if args.exact:
        import make_rgbd_sequence

        scenario = make_rgbd_sequence.build_rgbd(args.exact, 0, args.frames, 1.0, 0.0, ROOT.parent / "shared" / "data",
                                                 supersample=1)
    match_ms, extract_ms, counts, errors = [], [], [], []
    for k, frame in enumerate(seq):
        if frame.right is None:
            continue
        t0 = time.perf_counter()
        left, lv = extractor.extract(frame.image)
        extract_ms.append(1e3 * (time.perf_counter() - t0))
        right, rv = extractor.extract(frame.right)
        best = np.inf
        for _ in range(args.repeats):
            t0 = time.perf_counter()
            matches = match_stereo(left, lv, right, rv, camera, config)
            best = min(best, time.perf_counter() - t0)
        match_ms.append(1e3 * best)
        counts.append((len(matches), len(left)))
        if scenario is not None:
            exact = scenario.renderer.depth(scenario.world_from_cam(k))
            px = np.rint(left.pixels[matches.left]).astype(int)
            z = exact[px[:, 1], px[:, 0]]
            seen = z > 0
            bf = float(camera.stereo_baseline) * camera.fx
            errors.append(np.abs(matches.disparity[seen] - bf / z[seen]))
    print(f"{seq.name}: {len(match_ms)} pairs {camera.width}x{camera.height}, {config.n_features} features")
    print(f"matching ms median {np.median(match_ms):.2f} p95 {np.percentile(match_ms, 95):.2f}; one image's "
          f"extraction ms median {np.median(extract_ms):.2f}")
    m = np.array(counts)
    print(f"matched {np.median(m[:, 0]):.0f} of {np.median(m[:, 1]):.0f} left keypoints per pair (median)")
    if errors:
        e = np.concatenate(errors)
        print(f"disparity error vs exact depth: median {np.median(e):.3f} px, p99 {np.percentile(e, 99):.3f} px, "
              f"> 1 px {100 * (e > 1).mean():.2f} %")
    return 0


if __name__ == "__main__":
    sys.exit(main())
