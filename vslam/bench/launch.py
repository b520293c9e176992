"""``python -m vslam.bench.launch [--set KEY=JSON]... [--parent-pid PID] run ARGS...``: one bench run, as
``vslam run ARGS...`` with two additions the bench needs.

``--set KEY=JSON`` sets a :class:`~vslam.slam.config.SlamConfig` field on top of the run's own settings (a
``vslam bench --sweep`` value): :meth:`SlamConfig.for_image`, which ``vslam run`` builds its settings with, is
wrapped for this process so that the field always takes that value. The settings reach the back-end worker
inside its jobs, so they hold there too; ``map/config.json`` records them.

``--parent-pid PID`` makes the run end with the process that started it (a Ray task's worker, see
:mod:`vslam.bench.ray_runner`): a thread checks every half second that the parent is still ``PID``, and when it
is not (the worker was killed: the run is orphaned), kills this process's group, the run and its back-end
worker process. The Ray task starts the run as the leader of a new process group for that.
"""

from __future__ import annotations

import argparse
import logging
import os
import signal
import threading
import time
from collections.abc import Iterator
from contextlib import contextmanager

from vslam.bench.sweep import Value, parse_settings
from vslam.errors import InputError
from vslam.slam.config import SlamConfig

log = logging.getLogger(__name__)

#: seconds between two checks of the parent process
PARENT_POLL_S = 0.5


@contextmanager
def slam_settings(values: dict[str, Value]) -> Iterator[None]:
    """Within the block, every :meth:`SlamConfig.for_image` of this process sets ``values`` over its defaults
    and overrides."""
    if not values:
        yield
        return
    original = SlamConfig.for_image

    def for_image(width: int, height: int, **overrides: object) -> SlamConfig:
        return original(width, height, **{**overrides, **values})

    SlamConfig.for_image = staticmethod(for_image)  # type: ignore[method-assign]
    try:
        yield
    finally:
        SlamConfig.for_image = staticmethod(original)  # type: ignore[method-assign]


def _end_when_orphaned(parent: int) -> None:
    """Kill this process's group (or this process, when it does not lead one) once the parent is not ``parent``."""
    while os.getppid() == parent:
        time.sleep(PARENT_POLL_S)
    log.warning("the parent process %d is gone: ending the run", parent)
    if os.getpgrp() == os.getpid():
        os.killpg(os.getpid(), signal.SIGKILL)
    os.kill(os.getpid(), signal.SIGKILL)


def main(argv: list[str] | None = None) -> int:
    """Run ``vslam ARGS...`` with the settings of ``--set``; returns its exit code (2 for a bad ``--set``)."""
    from vslam.cli import main as vslam_main

    parser = argparse.ArgumentParser(prog="python -m vslam.bench.launch", description=(__doc__ or "").split("\n")[0])
    parser.add_argument("--set", action="append", default=[], metavar="KEY=JSON", help="a SlamConfig field")
    parser.add_argument("--parent-pid", type=int, metavar="PID", help="end when this parent process is gone")
    parser.add_argument("command", nargs=argparse.REMAINDER, help="the vslam command and its arguments")
    args = parser.parse_args(argv)
    if args.parent_pid is not None:
        if os.getppid() != args.parent_pid:
            return 1  # the parent died before the run started
        threading.Thread(target=_end_when_orphaned, args=(args.parent_pid,), daemon=True,
                         name="vslam-parent-watch").start()
    try:
        values = parse_settings(args.set)
    except InputError as exc:
        parser.exit(2, f"{parser.prog}: error: {exc}\n")
    with slam_settings(values):
        return vslam_main(args.command)


if __name__ == "__main__":
    raise SystemExit(main())
