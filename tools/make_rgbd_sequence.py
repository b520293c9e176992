"""Generate a synthetic RGB-D sequence (TUM RGB-D layout) or rectified stereo sequence (KITTI layout, ``--stereo``)
with exact ground truth.

Usage (from the repository root)::

    python tools/make_rgbd_sequence.py --out out/rgbd_desk                 # desk_plane, 752x480, 120 frames
    vslam run out/rgbd_desk --camera out/rgbd_desk/camera.yaml --mode rgbd --out out/rgbd_desk_run
    python tools/make_rgbd_sequence.py --small --out out/rgbd_small        # 30 frames, no supersampling (tests)
    python tools/make_rgbd_sequence.py --scenario room_loop --out out/rgbd_room   # a room, 1-4 m away

A scenario of the stress suite (``tools/synthetic/scenarios.py``; default ``desk_plane``, hand-held over a desk
0.4-1 m away) with an ideal camera (the scenario's distortion dropped), rendered without image noise unless
``--noise``: ``rgb/`` 8-bit gray PNGs,
``depth/`` 16-bit depth PNGs registered to the colour camera (the exact camera-frame depth of every pixel
centre's ray, :meth:`synthetic.render.Renderer.depth`, times ``--depth-scale``, default TUM's 5000 per metre),
``rgb.txt``, ``depth.txt`` (the same timestamps), ``groundtruth.txt`` (TUM, world_from_cam), ``camera.yaml``
(with ``depth_scale`` and ``rgbd_baseline``) and ``scenario.json``. Seeded (``--seed``): the same seed gives
identical files.

``--stereo`` writes a rectified stereo pair instead (``tools/synthetic/stereo_writer.py``): the same renderer seen
from the camera and from the camera moved ``--baseline`` metres along its x axis, in the KITTI odometry layout
(``sequences/00/{image_0, image_1, calib.txt, times.txt, camera.yaml}``, ``poses/00.txt`` exact)::

    python tools/make_rgbd_sequence.py --stereo --small --out out/stereo_small
    vslam run out/stereo_small/sequences/00 --mode stereo --out out/stereo_small_run   # auto picks stereo too
"""

from __future__ import annotations

import argparse
import logging
import sys
from dataclasses import replace
from pathlib import Path

TOOLS = Path(__file__).resolve().parent
ROOT = TOOLS.parent
if str(TOOLS) not in sys.path:
    sys.path.insert(0, str(TOOLS))

from synthetic.scenarios import SCENARIOS, Scenario  # noqa: E402
from synthetic.stereo_writer import write_stereo_scenario  # noqa: E402
from synthetic.writer import write_scenario  # noqa: E402


def parse_args(argv: list[str] | None) -> argparse.Namespace:
    """The command line."""
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--out", type=Path, default=Path("out") / "rgbd_synthetic", help="output folder")
    parser.add_argument("--scenario", default="desk_plane", choices=sorted(SCENARIOS), help="which world and motion")
    parser.add_argument("--frames", type=int, default=120, help="frames from the scenario's start (default 120)")
    parser.add_argument("--scale", type=float, default=1.0, help="image scale of the scenario's camera (default 1)")
    parser.add_argument("--small", action="store_true", help="the test size: --frames 30 --supersample 1")
    parser.add_argument("--noise", type=float, default=0.0, help="image noise sigma, gray levels (default 0)")
    parser.add_argument("--depth-scale", type=float, default=5000.0, help="depth PNG value per metre (TUM: 5000)")
    parser.add_argument("--baseline", type=float, default=0.08,
                        help="rgbd_baseline of camera.yaml, or with --stereo the stereo baseline, metres")
    parser.add_argument("--stereo", action="store_true", help="a rectified stereo pair in the KITTI layout")
    parser.add_argument("--supersample", type=int, default=2, help="render samples per pixel per axis (default 2)")
    parser.add_argument("--seed", type=int, default=0, help="seed of trajectory, world, textures and noise")
    parser.add_argument("--data", type=Path, default=ROOT.parent / "shared" / "data", help="photos for textures")
    parser.add_argument("-v", "--verbose", action="store_true", help="log progress")
    args = parser.parse_args(argv)
    if args.small:
        args.frames, args.supersample = 30, 1
    if args.frames <= 0 or not args.scale > 0 or not args.depth_scale > 0 or not args.baseline > 0:
        parser.error("--frames, --scale, --depth-scale and --baseline must be positive")
    return args


def build_rgbd(name: str, seed: int, frames: int, scale: float, noise: float, data_root: Path,
               supersample: int = 2) -> Scenario:
    """The scenario ``name`` cut to its first ``frames`` frames, its camera scaled by ``scale`` and without
    distortion (the depth image is registered to an ideal camera), with image noise ``noise`` and
    ``supersample`` render samples per pixel per axis (no motion blur: the depth image is of the frame's own
    pose)."""
    settings, _, _ = SCENARIOS[name]
    full = settings.frames
    camera = replace(settings.camera, distortion=())
    chosen = replace(settings, camera=camera.scaled(scale) if scale != 1.0 else camera, frames=min(frames, full),
                     first=0, noise_sigma=noise, blur_samples=1, supersample=supersample)
    return Scenario(chosen, seed, data_root, full)


def main(argv: list[str] | None = None) -> int:
    """Generate the sequence; prints one summary line."""
    args = parse_args(argv)
    logging.basicConfig(level=logging.INFO if args.verbose else logging.WARNING, format="%(levelname)s %(message)s")
    scenario = build_rgbd(args.scenario, args.seed, args.frames, args.scale, args.noise, args.data, args.supersample)
    if args.stereo:
        summary = write_stereo_scenario(scenario, args.out, args.baseline)
        print(f"{args.scenario}: {summary['frames']} stereo frames {summary['width']}x{summary['height']}, baseline "
              f"{args.baseline:g} m, path {summary['path_length_m']:.2f} m -> {args.out / summary['sequence']}")
        return 0
    summary = write_scenario(scenario, args.out, depth_scale=args.depth_scale, rgbd_baseline=args.baseline)
    print(f"{args.scenario}: {summary['frames']} frames {summary['width']}x{summary['height']} with depth, path "
          f"{summary['path_length_m']:.2f} m -> {args.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
