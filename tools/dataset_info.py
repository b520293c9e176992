"""Print what :func:`vslam.sources.open_sequence` finds for a path: layout, camera, frames, ground truth.

Usage::

    python tools/dataset_info.py datasets/tum_fr3_teddy_sample
    python tools/dataset_info.py ../shared/data/kitti_07/sequences/07 --read
    python tools/dataset_info.py my_images/ --camera calib/tum_fr3.yaml --fps 30

``--read`` decodes every frame and reports how many were skipped. A user mistake (missing path, bad file, ...)
is printed as one line and the exit code is 2.
"""

from __future__ import annotations

import argparse
import logging
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from vslam.camera import Camera  # noqa: E402
from vslam.errors import InputError  # noqa: E402
from vslam.sources import FileSequence, Sequence, open_sequence  # noqa: E402


def describe(sequence: Sequence, read: bool = False) -> list[str]:
    """Report lines for a sequence; ``read`` decodes every frame to count the skipped ones."""
    info = sequence.info
    cam = info.camera
    lines = [
        f"name:         {info.name}",
        f"layout:       {info.layout}",
        f"path:         {info.path}",
        f"frames:       {info.num_frames}" + (" (container estimate)" if info.layout == "video" else ""),
        f"depth:        {'yes' if info.has_depth else 'no'}",
        f"camera:       {cam.model} {cam.width}x{cam.height} fx {cam.fx} fy {cam.fy} cx {cam.cx} "
        f"cy {cam.cy}" + (f" distortion {list(cam.distortion)}" if cam.distortion else " no distortion"),
    ]
    if cam.fps is not None:
        lines.append(f"camera fps:   {cam.fps:g}")
    if cam.cam1_from_cam0 is not None:
        lines.append(f"stereo:       baseline {sum(v * v for v in cam.cam1_from_cam0[3:12:4]) ** 0.5:.4f} m")
    if isinstance(sequence, FileSequence) and sequence.refs:
        t = sequence.timestamps
        span = t[-1] - t[0]
        rate = (len(t) - 1) / span if span > 0 else float("nan")
        lines.append(f"timestamps:   {t[0]:.6f} .. {t[-1]:.6f} s ({span:.3f} s, {rate:.2f} Hz)")
    gt = info.groundtruth
    if gt is None:
        lines.append("ground truth: none")
    else:
        lines.append(
            f"ground truth: {len(gt)} poses, {gt.timestamps[0]:.6f} .. {gt.timestamps[-1]:.6f} s, "
            f"path length {gt.path_length():.3f} m"
        )
    if read:
        count = sum(1 for _ in sequence)
        lines.append(f"read:         {count} frames decoded, {sequence.skipped} skipped")
    return lines


def main(argv: list[str] | None = None) -> int:
    """Entry point; returns the exit code."""
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("path", help="image folder, video file, TUM / EuRoC / KITTI sequence folder")
    parser.add_argument("--camera", help="camera YAML file (overrides the dataset's)")
    parser.add_argument("--fps", type=float, help="frame rate of an image folder or a video")
    parser.add_argument("--max-frames", type=int, help="look at the first N frames only")
    parser.add_argument("--read", action="store_true", help="decode every frame and count skipped ones")
    args = parser.parse_args(argv)
    logging.basicConfig(level=logging.WARNING, format="%(levelname)s %(name)s: %(message)s")
    try:
        camera = Camera.load(args.camera) if args.camera else None
        sequence = open_sequence(args.path, camera=camera, fps=args.fps, max_frames=args.max_frames)
        for line in describe(sequence, args.read):
            print(line)
    except InputError as exc:
        print(f"dataset_info: error: {exc}", file=sys.stderr)
        return 2
    return 0


if __name__ == "__main__":
    sys.exit(main())
