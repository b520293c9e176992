"""Generate the synthetic stress suite: rendered sequences with exact ground truth, in the TUM layout.

Usage (from the repository root)::

    python tools/make_stress_suite.py --out out/stress          # the six scenarios, full size (~5 min)
    vslam bench tools/suites/stress.yaml                        # run and evaluate them
    vslam run out/stress/car_turn --camera out/stress/car_turn/camera.yaml --out out/car_turn

    python tools/make_stress_suite.py --small                   # small versions (out/stress_small), seconds
    python tools/make_stress_suite.py --only car_turn highway --seed 3

Each scenario folder holds ``rgb/`` PNGs, ``rgb.txt``, ``groundtruth.txt`` (TUM, world_from_cam: the camera's
optical centre and orientation, world z up), ``camera.yaml`` (vslam's camera format) and ``scenario.json``
(settings, claimed motion segments, statistics). The scenarios (``tools/synthetic/scenarios.py``):

* ``car_turn``: 1241x376 at 10 Hz, 200 frames: a street, ~6 m/s straight, a 90-degree left turn at 3.3-3.8
  degrees per frame, then acceleration to 8 m/s;
* ``desk_plane``: 752x480 at 30 Hz, 300 frames: hand-held over a desk that fills most of the view, 1.1-1.9 cm per
  frame with slow rotation, radial distortion k1 = -0.3, k2 = 0.1;
* ``highway``: 1241x376 at 10 Hz, 60 frames at 25 m/s, most of the view far away;
* ``walk_rotation``: 640x480 at 30 Hz, 240 frames: a courtyard walk with a 40-50 degree turn on the spot (the
  camera centre fixed) in the middle;
* ``shake``: 640x480 at 30 Hz, 200 frames: the walk with 10 frames of fast shake (3x the motion), motion blur;
* ``room_loop``: 640x480 at 30 Hz, 420 frames: a furnished room circled twice, looking forward and outward.

Textures are real photos from ``../shared/data`` (TUM teddy and KITTI 07 frames, chessboard calibration images),
read in place; the renderer (``tools/synthetic/render.py``) maps them onto the faces exactly (ray-plane
intersection per pixel, a z-buffer, mip-mapped sampling, near-plane clipping, distortion by an exact inverse
map), adds seeded Gaussian noise and, for ``shake``, motion blur. The same seed gives identical files.
"""

from __future__ import annotations

import argparse
import logging
import sys
import time
from pathlib import Path

TOOLS = Path(__file__).resolve().parent
ROOT = TOOLS.parent
if str(TOOLS) not in sys.path:
    sys.path.insert(0, str(TOOLS))

from synthetic.scenarios import SCENARIOS, build  # noqa: E402
from synthetic.writer import write_scenario  # noqa: E402


def parse_args(argv: list[str] | None) -> argparse.Namespace:
    """The command line."""
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--out", type=Path, help="output folder (default out/stress, with --small out/stress_small)")
    parser.add_argument("--small", action="store_true", help="small versions: a window of 24-40 frames, 1/4 size")
    parser.add_argument("--seed", type=int, default=0, help="seed of trajectories, worlds, textures, noise")
    parser.add_argument("--only", nargs="+", choices=sorted(SCENARIOS), metavar="NAME", help="these scenarios only")
    parser.add_argument("--data", type=Path, default=ROOT.parent / "shared" / "data", help="photos for textures")
    parser.add_argument("--max-frames", type=int, help="write only the first N frames of each scenario")
    parser.add_argument(
        "--supersample", type=int, help="render samples per pixel per axis (default 1; 2: smoother edges)"
    )
    parser.add_argument("-v", "--verbose", action="store_true", help="log progress")
    return parser.parse_args(argv)


def main(argv: list[str] | None = None) -> int:
    """Generate the scenarios; prints one summary line each."""
    args = parse_args(argv)
    logging.basicConfig(level=logging.INFO if args.verbose else logging.WARNING, format="%(levelname)s %(message)s")
    out = args.out or Path("out") / ("stress_small" if args.small else "stress")
    for name in args.only or list(SCENARIOS):
        start = time.perf_counter()
        scenario = build(name, args.seed, small=args.small, data_root=args.data, supersample=args.supersample)
        summary = write_scenario(scenario, out / name, args.max_frames)
        print(
            f"{name}: {summary['frames']} frames {summary['width']}x{summary['height']} @ {summary['fps']:g} Hz, "
            f"path {summary['path_length_m']:.2f} m, speed {summary['speed_mps'].get('min', 0):.2f}-"
            f"{summary['speed_mps'].get('max', 0):.2f} m/s -> {out / name} ({time.perf_counter() - start:.0f} s)"
        )
    return 0


if __name__ == "__main__":
    sys.exit(main())
