"""The back-end worker loop (kept free of heavy imports: in a spawned process it runs before gtsam loads)."""

from __future__ import annotations

import os
import signal
import sys
from typing import Any


def serve(jobs: Any, results: Any, in_process: bool, mappings: Any, vocabulary: str | None = "",
          ready: Any = None, vocabularies: Any = None) -> None:
    """Run the jobs of queue ``jobs`` until ``None`` arrives, putting each result on ``results``; an exception is
    put there instead and ends the loop (the owner raises it). ``mappings.value`` counts the mapping jobs
    submitted so far: a bundle adjustment stops early once it exceeds its envelope's ``mappings_before``.
    ``vocabulary`` (a ``SlamConfig.vocabulary``) is loaded before the first job (into ``vocabularies``, a
    thread's share of the owner's :class:`~vslam.slam.backend.Vocabularies`; a process makes its own); then
    ``ready`` (an event) is set."""
    if in_process:
        _prepare_process()
    from dataclasses import replace

    from vslam.slam.backend import ViewJobs, Vocabularies, run_job
    from vslam.slam.keyframe_mapping import KeyframeView

    features: dict[int, Any] = {}
    vocabularies = vocabularies or Vocabularies()
    vocabularies.get(vocabulary)
    if ready is not None:
        ready.set()

    def restore(view: KeyframeView) -> KeyframeView:
        if view.features is None:
            return replace(view, features=features[view.id])
        features[view.id] = view.features
        return view

    while True:
        envelope = jobs.get()
        if envelope is None:
            return
        try:
            for kf_id in envelope.forget:
                features.pop(kf_id, None)
            job = envelope.job
            if in_process and isinstance(job, ViewJobs):
                job = job.with_views(restore(job.kf), tuple(restore(v) for v in job.views))
            stop = lambda before=envelope.mappings_before: bool(mappings.value > before)  # noqa: E731
            results.put(run_job(job, vocabularies, stop))
        except BaseException as exc:  # noqa: BLE001 - reported to the owner, which raises it
            results.put(exc)
            return


def _prepare_process() -> None:
    """A freshly spawned worker: Ctrl-C belongs to the main process (which finishes the run and writes the
    outputs); one thread for the maths libraries, so that the worker takes one core and leaves the others to
    tracking. The worker is not pinned to a CPU: runs that share a machine (a batch, the tests' workers) would
    all pin theirs to the same one, and their mapping then fell behind their tracking (two flat-out runs of the
    stress room at once: 11 of 16 runs lost their map's scale pinned, none of 16 unpinned; docs/profile.md).

    Spawning re-imports the main module of the owner's process first: a script that imports numpy or OpenCV at
    its top has started their thread pools here before this runs. Their pools are therefore cut to one thread
    here too; otherwise their spinning threads share the tracking core (tracking took twice as long, measured on
    teddy from a script that imports cv2)."""
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    for name in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
        os.environ[name] = "1"
    from threadpoolctl import threadpool_limits

    threadpool_limits(limits=1)  # kept for the process's life
    if "cv2" in sys.modules:
        sys.modules["cv2"].setNumThreads(1)
