"""The run loop's plumbing for :func:`vslam.pipeline.run_config`: the frames to feed (in order, read ahead on a
reader thread, or paced as a live camera), Ctrl-C handling while frames are fed, the progress bar, peak memory."""

from __future__ import annotations

import logging
import queue
import resource
import signal
import sys
import threading
import time
from collections.abc import Callable, Iterator
from concurrent.futures import ThreadPoolExecutor
from contextlib import ExitStack, contextmanager
from types import FrameType
from typing import TYPE_CHECKING, Any

from vslam.pacing import Pacer

if TYPE_CHECKING:
    from vslam.sources import Frame, Sequence
    from vslam.sources.base import FrameRef

log = logging.getLogger(__name__)


class StopRequest:
    """Set by the first SIGINT while frames are fed; a second SIGINT raises KeyboardInterrupt."""

    def __init__(self) -> None:
        self.requested = False

    def handle(self, signum: int, frame: FrameType | None) -> None:
        if self.requested:
            raise KeyboardInterrupt
        self.requested = True
        log.warning("interrupted: stopping after this frame and writing the outputs (Ctrl-C again: at once)")


@contextmanager
def sigint_stops(stop: StopRequest) -> Iterator[None]:
    """Route SIGINT to ``stop`` for the duration (main thread with the default handler only)."""
    installed = False
    if threading.current_thread() is threading.main_thread():
        installed = signal.getsignal(signal.SIGINT) is signal.default_int_handler
    if installed:
        signal.signal(signal.SIGINT, stop.handle)
    try:
        yield
    finally:
        if installed:
            signal.signal(signal.SIGINT, signal.default_int_handler)


@contextmanager
def sigint_deferred() -> Iterator[None]:
    """Block SIGINT in this thread for the duration; a Ctrl-C meanwhile is delivered at the end.

    Frames are tracked inside this, so a Ctrl-C never lands in the middle of a map update, and the bundle
    adjustment worker process that :class:`~vslam.slam.system.Slam` spawns during a frame inherits the
    blocked signal: a terminal's Ctrl-C (sent to the whole process group) then does not kill it.
    """
    if not hasattr(signal, "pthread_sigmask"):
        yield
        return
    old = signal.pthread_sigmask(signal.SIG_BLOCK, {signal.SIGINT})
    try:
        yield
    finally:
        signal.pthread_sigmask(signal.SIG_SETMASK, old)


def peak_rss_mb() -> float:
    """Peak resident memory of this process plus the largest finished child (the BA worker), MB."""
    unit = 1.0 if sys.platform == "darwin" else 1024.0  # ru_maxrss: bytes on macOS, KiB on Linux
    own = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    children = resource.getrusage(resource.RUSAGE_CHILDREN).ru_maxrss
    return (own + children) * unit / (1024.0 * 1024.0)


#: longest single sleep while waiting for a frame to arrive, seconds (a Ctrl-C is noticed within it)
_NAP_S = 0.05

READ_AHEAD_FRAMES = 4
"""Frames the reader thread decodes ahead of the tracker when frames are fed flat out. Decoding a 640 x 480 PNG
takes about 7 ms here, a quarter of a tracked frame; on the reader thread it overlaps tracking (the decoder
releases the interpreter lock). Four frames of 640 x 480 are about 1.5 MB."""


def read_ahead(frames: Iterator[Frame], depth: int, should_stop: Callable[[], bool]) -> Iterator[Frame]:
    """``frames`` in the same order, produced by a reader thread up to ``depth`` frames ahead of the consumer.

    An exception of the source (an unreadable sequence file, an image of another size) is raised here, at the
    frame where the source raised it. Closing the generator (the consumer stops early) stops the reader."""
    slots: queue.Queue[tuple[str, Any]] = queue.Queue(maxsize=depth)
    closed = threading.Event()

    def put(item: tuple[str, Any]) -> bool:
        while not closed.is_set():
            try:
                slots.put(item, timeout=_NAP_S)
                return True
            except queue.Full:
                continue
        return False

    def produce() -> None:
        try:
            for frame in frames:
                if not put(("frame", frame)):
                    return
            put(("end", None))
        except BaseException as exc:  # handed to the consumer, raised there
            put(("error", exc))

    reader = threading.Thread(target=produce, name="vslam-reader", daemon=True)
    reader.start()
    try:
        while True:
            try:
                kind, item = slots.get(timeout=_NAP_S)
            except queue.Empty:
                if should_stop():
                    return
                continue
            if kind == "end":
                return
            if kind == "error":
                raise item
            yield item
    finally:
        closed.set()
        reader.join(timeout=10.0)  # at most one frame's decoding to finish


class Feed:
    """The frames to feed: all of them in order (read ahead: :func:`read_ahead`), or, in live-camera mode, paced by
    a :class:`Pacer`.

    Iterating yields the frames to give to the tracker. ``skipped`` counts unreadable images, ``dropped`` the
    frames the pacer dropped (0 without pacing)."""

    def __init__(self, sequence: Sequence, realtime: bool, should_stop: Callable[[], bool]) -> None:
        self._sequence = sequence
        self._realtime = realtime
        self._should_stop = should_stop
        self._pacer: Pacer[Any, Any] | None = None
        self._skipped = 0
        self.idle: Callable[[float], bool] | None = None
        """Paced: the consumer's work between frames (:class:`Pacer`'s ``idle``), e.g. :meth:`Slam.idle`."""

    @property
    def dropped(self) -> int:
        return 0 if self._pacer is None else self._pacer.dropped

    @property
    def next_arrival(self) -> float | None:
        """Paced: the ``time.perf_counter()`` time at which the frame after the one handed out arrives (None when
        not known: not paced, a video, the last frame)."""
        return None if self._pacer is None else self._pacer.next_arrival

    @property
    def skipped(self) -> int:
        from vslam.sources import FileSequence

        own = self._realtime and isinstance(self._sequence, FileSequence)
        return self._skipped if own else self._sequence.skipped

    def _decode(self, ref: FrameRef) -> Frame | str:
        """One listed image file as a frame (as :meth:`FileSequence.frames` reads it), or why it is unreadable.
        (It may run on the prefetch thread, for a frame that is then dropped: the consumer counts the skips.)"""
        from vslam.sources import Frame
        from vslam.sources.base import check_size, decode_gray, read_depth

        image, reason = decode_gray(ref.path)
        if image is None:
            return f"{ref.path}: {reason}"
        camera = self._sequence.camera
        check_size(camera, image.shape[1], image.shape[0], ref.path)
        depth = read_depth(ref, camera.depth_scale or 5000.0, image.shape) if self._sequence.with_depth else None
        right = None
        if self._sequence.info.stereo is not None:
            image, right = self._sequence.info.stereo.pair(ref, image)
        return Frame(ref.index, ref.timestamp, image, str(ref.path), depth, right)

    def __iter__(self) -> Iterator[Frame]:
        from vslam.sources import FileSequence

        if not self._realtime:
            yield from read_ahead(iter(self._sequence), READ_AHEAD_FRAMES, self._should_stop)
            return
        sequence = self._sequence
        if not isinstance(sequence, FileSequence):  # a video: decoded in order, superseded frames dropped after
            self._pacer = Pacer(iter(sequence), lambda f: f.timestamp, lambda f: f, sleep=_nap,
                                should_stop=self._should_stop, idle=self._idle)
            yield from (frame for _, frame in self._pacer)
            return
        # timestamps known up front: superseded images are never read (but for a prefetched one)
        with ThreadPoolExecutor(1, thread_name_prefix="vslam-decode") as pool:
            self._pacer = Pacer(sequence.refs, lambda r: r.timestamp, self._decode, sleep=_nap,
                                should_stop=self._should_stop, idle=self._idle, prefetch=pool.submit, peek=True)
            for ref, frame in self._pacer:
                if isinstance(frame, str):
                    self._skipped += 1
                    log.warning("skipping frame %d: %s", ref.index, frame)
                else:
                    yield frame

    def _idle(self, seconds: float) -> bool:
        return self.idle is not None and self.idle(min(seconds, _NAP_S))


def _nap(seconds: float) -> None:
    time.sleep(min(seconds, _NAP_S))


class Progress:
    """A tqdm bar on stderr with the state, keyframes and landmarks; a no-op when disabled."""

    def __init__(self, enabled: bool, total: int, name: str) -> None:
        self._bar = None
        self._stack = ExitStack()
        if enabled:
            from tqdm import tqdm
            from tqdm.contrib.logging import logging_redirect_tqdm

            self._bar = tqdm(total=total, desc=name, unit="frame", file=sys.stderr, disable=None,
                             dynamic_ncols=True, leave=True)
            if not self._bar.disable:  # log lines above the bar instead of through it
                self._stack.enter_context(logging_redirect_tqdm())

    def update(self, position: int, state: str, keyframes: int, landmarks: int) -> None:
        """Frames up to list position ``position`` done (skipped frames count as done)."""
        if self._bar is not None:
            postfix = {"state": state, "KFs": keyframes, "landmarks": landmarks}
            self._bar.set_postfix(ordered_dict=postfix, refresh=False)
            self._bar.update(max(0, position + 1 - self._bar.n))

    def close(self) -> None:
        self._stack.close()
        if self._bar is not None:
            self._bar.close()
