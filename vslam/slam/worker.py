"""Start-up of the bundle-adjustment worker process (kept free of heavy imports: it runs before gtsam loads)."""

from __future__ import annotations

import os
import signal


def init_worker() -> None:
    """Prepare a freshly spawned worker.

    Ctrl-C belongs to the main process, which finishes the run and writes the outputs; the worker ignores it.
    The worker is pinned to one CPU (the last one the process may use) so that gtsam's thread pool, which sizes
    itself from the CPU affinity when it first loads, leaves the other cores to tracking.
    """
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    for name in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
        os.environ[name] = "1"
    if hasattr(os, "sched_getaffinity"):
        cpus = sorted(os.sched_getaffinity(0))
        if len(cpus) > 1:
            os.sched_setaffinity(0, {cpus[-1]})
