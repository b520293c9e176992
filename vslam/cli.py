"""The ``vslam`` command line: one sub-command per module, imported only when used.

Each sub-command module provides ``add_arguments(parser: argparse.ArgumentParser) -> None`` and
``main(args: argparse.Namespace) -> int``. User mistakes raise :class:`vslam.errors.InputError`, which is printed as
one line with exit code 2.
"""

from __future__ import annotations

import argparse
import importlib
import logging
import sys

from vslam.errors import InputError

#: sub-command -> (module, one-line help)
COMMANDS: dict[str, tuple[str, str]] = {
    "run": ("vslam.run_cli", "run SLAM on an image folder, a video or a dataset sequence"),
    "eval": ("vslam.trajectory.cli", "evaluate a trajectory against ground truth (ATE / RPE)"),
    "bench": ("vslam.bench.cli", "run the benchmark suite and print its Markdown table"),
    "graph": ("vslam.graph.cli", "pose-graph tools (optimize g2o files)"),
    "calibrate": ("vslam.calibration.cli", "calibrate a camera from chessboard / ChArUco images or a video"),
    "camera": ("vslam.calibration.camera_cli", "camera files: convert between formats, show, undistort images"),
    "view": ("vslam.view_cli", "show a saved map (a run's output folder) in the browser"),
    "export": ("vslam.export_cli", "export a saved map: PLY, COLMAP, nerfstudio, TUM / KITTI trajectories"),
    "vocab": ("vslam.bow.cli", "bag-of-words vocabulary: train one from images, describe a file"),
    "revisits": ("vslam.bow.revisits", "the image pairs of a folder that show the same place (BoW + geometry)"),
}


def _top_help() -> str:
    width = max(len(n) for n in COMMANDS)
    lines = ["usage: vslam COMMAND [options]", "", "commands:"]
    lines += [f"  {name:<{width}}  {text}" for name, (_, text) in COMMANDS.items()]
    lines += ["", "Run 'vslam COMMAND --help' for the options of a command."]
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    """Entry point of the ``vslam`` console script; returns the process exit code."""
    argv = list(sys.argv[1:] if argv is None else argv)
    if not argv or argv[0] in ("-h", "--help"):
        print(_top_help())
        return 0 if argv else 2
    if argv[0] == "--version":
        from vslam import __version__

        print(__version__)
        return 0
    name = argv[0]
    if name not in COMMANDS:
        print(f"vslam: error: unknown command '{name}' (choose from {', '.join(COMMANDS)})", file=sys.stderr)
        return 2
    module_name, text = COMMANDS[name]
    module = importlib.import_module(module_name)
    parser = argparse.ArgumentParser(prog=f"vslam {name}", description=text)
    parser.add_argument("-v", "--verbose", action="count", default=0, help="more log output (-vv: debug)")
    module.add_arguments(parser)
    args = parser.parse_args(argv[1:])
    level = logging.WARNING - 10 * min(args.verbose, 2)
    logging.basicConfig(level=level, format="%(levelname)s %(name)s: %(message)s")
    try:
        return int(module.main(args) or 0)
    except InputError as exc:
        print(f"vslam {name}: error: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print(f"vslam {name}: interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":
    sys.exit(main())
