"""``vslam export DIR``: a saved map (``DIR/map/`` or a map folder) as a PLY point cloud, a COLMAP model, a
nerfstudio ``transforms.json``, or TUM / KITTI trajectories. Exit codes: 0 done, 2 bad input."""

from __future__ import annotations

import argparse
from pathlib import Path


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Options of ``vslam export``."""
    parser.add_argument("dir", metavar="DIR", help="output folder of a run (its map/ folder) or a map folder")
    parser.add_argument("--ply", metavar="FILE", help="coloured landmarks as a PLY file")
    parser.add_argument("--ascii", action="store_true", help="PLY and COLMAP as text (default binary)")
    parser.add_argument("--colmap", metavar="DIR", help="COLMAP model (cameras, images, points3D) with pycolmap")
    parser.add_argument("--nerfstudio", metavar="DIR", help="nerfstudio transforms.json (and sparse_pc.ply)")
    parser.add_argument("--tum", metavar="FILE", help="trajectory as TUM (the run's trajectory.tum when beside "
                        "the map, else the keyframes)")
    parser.add_argument("--kitti", metavar="FILE", help="the same trajectory as KITTI poses (3x4 per line)")
    parser.add_argument("--keyframes-only", action="store_true", help="--tum / --kitti: the keyframes only")


def main(args: argparse.Namespace) -> int:
    """Write the requested exports; prints one line per file."""
    from vslam.errors import InputError
    from vslam.mapio import find_map_dir, load_map
    from vslam.mapio.export import (
        export_colmap,
        export_nerfstudio,
        keyframe_trajectory,
        write_ply_points,
        write_trajectory_file,
    )

    if not any((args.ply, args.colmap, args.nerfstudio, args.tum, args.kitti)):
        raise InputError("nothing to export: give --ply, --colmap, --nerfstudio, --tum or --kitti")
    folder = find_map_dir(args.dir)
    saved = load_map(folder)
    if args.ply:
        write_ply_points(args.ply, saved.point_positions, saved.point_colors, binary=not args.ascii)
        print(f"wrote {args.ply}: {saved.n_landmarks} landmarks")
    if args.colmap:
        export_colmap(saved, args.colmap, binary=not args.ascii)
        print(f"wrote {args.colmap}: COLMAP model, {saved.n_keyframes} images, {saved.n_landmarks} points")
    if args.nerfstudio:
        path = export_nerfstudio(saved, args.nerfstudio)
        missing = int(sum(1 for p in saved.kf_image_paths if not str(p)))
        note = f" ({missing} without a known image file: images/<name>)" if missing else ""
        print(f"wrote {path}: {saved.n_keyframes} frames{note}")
    if args.tum or args.kitti:
        traj = keyframe_trajectory(saved)
        beside = Path(folder).parent / "trajectory.tum"
        if not args.keyframes_only and beside.is_file():
            from vslam.trajectory.io import read_trajectory

            traj = read_trajectory(beside)
        for path, fmt in ((args.tum, "tum"), (args.kitti, "kitti")):
            if path:
                write_trajectory_file(path, traj, fmt)
                print(f"wrote {path}: {len(traj)} poses ({fmt})")
    return 0
