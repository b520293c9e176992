"""``vslam view DIR``: a saved map (``DIR/map/`` of a run's output folder, or a map folder) in the browser, with
a keyframe slider replaying its growth; serves until Ctrl-C. Exit codes: 0 stopped by Ctrl-C, 2 bad input."""

from __future__ import annotations

import argparse
import logging
import time

log = logging.getLogger(__name__)


def add_viewer_arguments(parser: argparse.ArgumentParser, default_host: str = "127.0.0.1") -> None:
    """``--host`` and ``--port`` (shared with ``vslam run --viewer``)."""
    parser.add_argument("--host", default=default_host, help=f"address to serve on (default {default_host})")
    parser.add_argument("--port", type=int, default=8080, metavar="N",
                        help="port (default 8080; the next free one when it is taken)")


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Options of ``vslam view``."""
    parser.add_argument("dir", metavar="DIR", help="output folder of a run (its map/ folder) or a map folder")
    add_viewer_arguments(parser)


def main(args: argparse.Namespace) -> int:
    """Serve the map until Ctrl-C."""
    from vslam.mapio import find_map_dir, load_map
    from vslam.viewer.saved import SavedMapViewer, trajectory_beside

    folder = find_map_dir(args.dir)
    saved = load_map(folder)
    traj = trajectory_beside(folder)
    viewer = SavedMapViewer(saved, None if traj is None else traj[0], None if traj is None else traj[1],
                            host=args.host, port=args.port)
    try:  # the line inside: a Ctrl-C right after it stops the viewer, and the command exits 0
        print(f"viewer: {viewer.url} ({saved.n_keyframes} keyframes, {saved.n_landmarks} landmarks; Ctrl-C stops)",
              flush=True)
        while True:
            time.sleep(0.5)
    except KeyboardInterrupt:
        return 0
    finally:
        viewer.stop()
