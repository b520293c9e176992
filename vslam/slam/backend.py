"""The back end: frozen jobs run in line, in a thread or in a worker process, results handed back in order.

A job is a frozen message (:class:`~vslam.slam.keyframe_mapping.MappingJob`,
:class:`~vslam.slam.bundle.BundleProblem`); :func:`run_job` is a pure function of it. Every backend returns the
results in submission order, so the map's owner applies them in the order it asked for them. ``inline`` runs each
job when it is submitted (deterministic, what ``--sync`` uses); ``thread`` and ``process`` run them one at a time
beside tracking. Measured on the two-core machine in ``docs/backend.md``: gtsam and the Python parts of mapping
hold the GIL, so a thread slows tracking; the process is the default.

A bundle adjustment stops early (after its current Levenberg-Marquardt step) when a mapping job is submitted
after it, as ORB-SLAM aborts its local BA for a new keyframe: triangulating the new keyframe matters more to
tracking than the last steps of the previous adjustment. ``inline`` never stops early.

The process worker keeps the features of the keyframes it has seen (they never change), so a job carries the
features of a keyframe only the first time; :meth:`Backend.forget` drops them when the keyframe is removed.
"""

from __future__ import annotations

import logging
import multiprocessing
import queue
import threading
import time
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass, replace
from typing import Any

from vslam.bow.vocabulary import Vocabulary, load_any
from vslam.slam.bundle import BundleProblem, BundleResult, solve_any
from vslam.slam.essential_graph import EssentialGraphJob, EssentialGraphResult, optimize_essential_graph
from vslam.slam.initializer import InitJob, InitOutcome, attempt_initialization, with_words
from vslam.slam.keyframe_mapping import KeyframeView, MappingJob, MappingResult, map_keyframe
from vslam.slam.loop_closing import LoopJob, LoopOutcome, verify_loop
from vslam.slam.worker import serve

log = logging.getLogger(__name__)

Job = MappingJob | BundleProblem | InitJob | LoopJob | EssentialGraphJob
Result = MappingResult | BundleResult | InitOutcome | LoopOutcome | EssentialGraphResult
ViewJobs = (MappingJob, LoopJob)
"""Jobs that carry keyframe views (whose features travel to the worker once)."""
BACKENDS: tuple[str, ...] = ("inline", "thread", "process")


class Vocabularies:
    """The vocabularies of the jobs, each loaded once (by whoever runs the jobs: the worker, or the owner's
    backend in line), by :attr:`SlamConfig.vocabulary`."""

    def __init__(self) -> None:
        self._loaded: dict[str | None, Vocabulary | None] = {}

    def get(self, path: str | None) -> Vocabulary | None:
        """The vocabulary of ``path`` (``None``: the default one; ``""``: no vocabulary)."""
        if path not in self._loaded:
            if path is None:
                from vslam.bow import default_vocabulary

                self._loaded[path] = default_vocabulary()
            else:
                self._loaded[path] = None if path == "" else load_any(path)
        return self._loaded[path]


def run_job(job: Job, vocabularies: Vocabularies, should_stop: Callable[[], bool] | None = None) -> Result:
    """Run one job; a bundle adjustment ends early once ``should_stop()`` is true."""
    if isinstance(job, MappingJob):
        return map_keyframe(job, vocabularies.get(job.config.vocabulary))
    if isinstance(job, InitJob):
        return with_words(attempt_initialization(job), vocabularies.get(job.config.vocabulary),
                          job.config.bow_direct_level)
    if isinstance(job, LoopJob):
        return verify_loop(job)
    if isinstance(job, EssentialGraphJob):
        return optimize_essential_graph(job)
    return solve_any(job, should_stop)


SPAWN_HINT = ("a script that runs vslam asynchronously must do so under `if __name__ == \"__main__\":`, for the "
              "back-end worker process is started with Python's spawn method, which runs the script's top level "
              "again in it")
"""What a worker that dies at its start most likely means (the message of :class:`WorkerStartError`)."""


class WorkerStartError(RuntimeError):
    """The back-end worker process did not start: most often a script without the ``__main__`` guard."""


def check_not_bootstrapping() -> None:
    """Raise :class:`WorkerStartError` when called while Python starts a spawned process, i.e. from a script's
    top level run again in the back-end worker: that copy would start a run of its own (and a worker, which
    multiprocessing refuses), instead of the worker serving its owner. The same test as multiprocessing's own
    (``spawn._check_not_importing_main``)."""
    if getattr(multiprocessing.current_process(), "_inheriting", False):
        raise WorkerStartError(f"vslam was started while Python was starting the back-end worker: {SPAWN_HINT}")


@dataclass(frozen=True)
class Envelope:
    """A job in transit to the worker."""

    job: Job
    """The job."""
    forget: tuple[int, ...]
    """Keyframes whose features the worker may drop."""
    mappings_before: int
    """Mapping jobs submitted before this one: a bundle adjustment stops early once more have been (a newer
    keyframe waits for the worker)."""


class _Counter:
    """A number shared with a worker thread (a process gets a ``multiprocessing.Value``)."""

    def __init__(self) -> None:
        self.value = 0


class Backend:
    """Runs jobs one at a time in submission order; see the module docstring for the kinds."""

    def __init__(self, kind: str = "inline", vocabulary: str | None = "",
                 vocabularies: Vocabularies | None = None) -> None:
        """``vocabulary``: the jobs' ``SlamConfig.vocabulary``, loaded by the worker before the first job;
        ``vocabularies``: the owner's loaded ones, used in line and by a thread (a process loads its own)."""
        if kind not in BACKENDS:
            raise ValueError(f"backend '{kind}' is not one of {', '.join(BACKENDS)}")
        self.kind = kind
        self._pending: deque[Job] = deque()
        self._done: deque[Result] = deque()
        self._forget: list[int] = []
        self._sent: set[int] = set()
        self._jobs: Any = None
        self._results: Any = None
        self._worker: Any = None
        self._mappings: Any = _Counter()
        self._vocabularies = vocabularies or Vocabularies()
        self._ready: Any = None
        if kind == "thread":
            self._jobs, self._results, self._ready = queue.Queue(), queue.Queue(), threading.Event()
            self._worker = threading.Thread(target=serve,
                                            args=(self._jobs, self._results, False, self._mappings, vocabulary,
                                                  self._ready, self._vocabularies),
                                            daemon=True, name="vslam-backend")
            self._worker.start()
        elif kind == "process":
            check_not_bootstrapping()
            ctx = multiprocessing.get_context("spawn")
            self._jobs, self._results = ctx.Queue(), ctx.Queue()
            self._mappings = ctx.Value("q", 0, lock=False)
            self._ready = ctx.Event()
            self._worker = ctx.Process(target=serve,
                                       args=(self._jobs, self._results, True, self._mappings, vocabulary,
                                             self._ready),
                                       daemon=True, name="vslam-backend")
            self._worker.start()

    # ------------------------------------------------------------------- API
    @property
    def ready(self) -> bool:
        """Whether the worker has started and loaded what it needs (a job submitted before waits for that;
        ``inline``: always)."""
        return self._ready is None or self._ready.is_set()

    def wait_ready(self, timeout_s: float) -> bool:
        """Wait until :attr:`ready`, at most ``timeout_s`` seconds; returns whether it is. A worker process that
        exits before it is ready raises :class:`WorkerStartError` at once."""
        if self._ready is None:
            return True
        deadline = time.monotonic() + timeout_s
        while not self._ready.wait(min(0.1, max(deadline - time.monotonic(), 0.0))):
            if self.kind == "process" and not self._worker.is_alive():
                raise WorkerStartError(f"the back-end worker process exited before it started (exit code "
                                       f"{self._worker.exitcode}); {SPAWN_HINT}")
            if time.monotonic() >= deadline:
                return False
        return True

    @property
    def pending(self) -> tuple[Job, ...]:
        """Jobs submitted whose results have not been collected yet, oldest first."""
        return tuple(self._pending)

    def submit(self, job: Job) -> None:
        """Queue a job (``inline``: run it now)."""
        self._pending.append(job)
        if self.kind == "inline":
            self._done.append(run_job(job, self._vocabularies))
            return
        send = job
        if self.kind == "process" and isinstance(job, ViewJobs):
            send = job.with_views(self._strip(job.kf), tuple(self._strip(v) for v in job.views))
        before = self._mappings.value
        if isinstance(job, MappingJob):
            self._mappings.value = before + 1  # a bundle adjustment running now stops at its next step
        self._jobs.put(Envelope(send, tuple(self._forget), before))
        self._forget.clear()

    def poll(self, wait: bool = False, limit: int | None = None) -> list[tuple[Job, Result]]:
        """Finished ``(job, result)`` pairs in submission order (at most ``limit``; the others wait for the next
        call); with ``wait``, the next one at least (when any job is pending)."""
        if self.kind != "inline":
            # a blocking wait wakes up now and then to notice a dead worker
            block = wait and bool(self._pending) and not self._done
            while self._receive(1.0 if block else None):
                block = False
        out = []
        while self._done and (limit is None or len(out) < limit):
            out.append((self._pending.popleft(), self._done.popleft()))
        return out

    def wait_any(self, timeout_s: float) -> bool:
        """Wait at most ``timeout_s`` seconds for a pending job to finish (its result is then taken by the next
        :meth:`poll`); returns whether a result is ready. ``inline``: every result is ready at once."""
        if self._done or not self._pending or self.kind == "inline":
            return bool(self._done)
        return self._receive(max(timeout_s, 0.0))

    def _receive(self, timeout_s: float | None) -> bool:
        """Move one result from the worker to the finished ones, waiting at most ``timeout_s`` seconds for it
        (``None``: not at all); returns whether one came. A worker's exception, or its process found dead with
        jobs pending, raises."""
        try:
            item = self._results.get(block=timeout_s is not None, timeout=timeout_s)
        except queue.Empty:
            if self.kind == "process" and self._pending and not self._worker.is_alive():
                code = self._worker.exitcode
                raise RuntimeError(f"the back-end worker process died (exit code {code})") from None
            return False
        if isinstance(item, BaseException):
            raise RuntimeError("the back-end worker failed") from item
        self._done.append(item)
        return True

    def drain(self) -> list[tuple[Job, Result]]:
        """Wait for every pending job."""
        out = []
        while self._pending:
            out += self.poll(wait=True)
        return out

    def forget(self, kf_id: int) -> None:
        """The keyframe was removed: the worker may drop its features."""
        if kf_id in self._sent:
            self._sent.discard(kf_id)
            self._forget.append(kf_id)

    def close(self) -> None:
        """Stop the worker (pending jobs are abandoned)."""
        if self._worker is None:
            return
        self._jobs.put(None)
        self._worker.join(timeout=5.0)
        if self.kind == "process" and self._worker.is_alive():
            self._worker.terminate()
        self._worker = None

    # --------------------------------------------------------------- helpers
    def _strip(self, view: KeyframeView) -> KeyframeView:
        if view.id in self._sent:
            return replace(view, features=None)
        self._sent.add(view.id)
        return view
