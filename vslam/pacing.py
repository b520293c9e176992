"""Live-camera pacing: hand out the frames of a recorded sequence as a camera would deliver them.

Frame ``i`` (timestamp ``t_i``) *arrives* at wall time ``start + (t_i - t_0)``, where ``start`` is the moment the
first frame is asked for. Each time the consumer (the tracker) asks for a frame, :class:`Pacer` gives it the
newest frame that has arrived; when none is waiting it sleeps until the next one arrives. The frames that arrived
while the consumer was busy and were superseded by a newer one before it asked again are *dropped*: counted in
:attr:`Pacer.dropped` and never loaded (unless prefetched, below). The last frame of the sequence is never
dropped.

Loading (reading and decoding an image) happens on the consumer's thread, so it is placed where it costs least:
a frame that has not arrived yet is loaded *before* the sleep until its arrival (the wait hides the decoding);
when the consumer is late, the pacer first skips over the frames that have already been superseded, looking only
at their timestamps (``stamp``), and then loads only the one it hands out. With ``prefetch`` (a thread beside the
consumer), a consumer that is behind does not wait for that load either: after handing out a late frame the
pacer starts loading the next one, which has usually arrived by the time the consumer asks. When the items cannot
be looked at without decoding (a video), the items are the decoded frames themselves and the superseded ones are
decoded and dropped.

The clock and the sleep are injected, so that the schedule can be tested with made-up timings::

    pacer = Pacer(refs, stamp=lambda r: r.timestamp, load=decode)
    for ref, frame in pacer:
        slam.track(frame.image, frame.timestamp)
    print(pacer.taken, pacer.dropped)
"""

from __future__ import annotations

import time
from collections.abc import Callable, Iterable, Iterator
from concurrent.futures import Future
from typing import Generic, TypeVar

T = TypeVar("T")
R = TypeVar("R")

_END = object()


class Pacer(Generic[T, R]):
    """Iterate ``(item, load(item))`` over ``items`` at the pace of their timestamps, dropping the superseded.

    Args:
        items: the frames (or cheap references to them), in time order.
        stamp: the timestamp of an item, seconds, without loading it.
        load: loads an item (reads its image); called once for every item handed out, never for a dropped one.
        clock: monotonic wall clock, seconds (default :func:`time.perf_counter`).
        sleep: sleeps about the given seconds (default :func:`time.sleep`); it may return early, the pacer
            sleeps again until the arrival time.
        should_stop: polled while waiting; when it returns true the iteration ends (Ctrl-C during a long gap).
        idle: work the consumer can do between frames, called while waiting for a frame with the seconds left
            until it arrives: it waits at most about that long for something to do and does it (it may run past
            the arrival: the frame is then taken late, and dropped only if a newer one has arrived meanwhile);
            returns False when there is nothing to wait for, and the pacer sleeps instead.
        prefetch: runs a load beside the consumer (e.g. a one-thread ``ThreadPoolExecutor.submit``): after
            handing out a frame that came late, the pacer starts loading the next frame at once, so that when
            the consumer asks again (that frame arrived meanwhile: it is behind) the frame is ready instead of
            being loaded then; if a newer frame has arrived by then, the prefetched one is dropped all the same
            (the only case in which a dropped frame was loaded: :attr:`prefetch_wasted`).
        peek: the items are cheap to look at (references with timestamps): the next one is taken from
            ``items`` before an item is handed out, so that :attr:`next_arrival` is always known.
    """

    def __init__(
        self,
        items: Iterable[T],
        stamp: Callable[[T], float],
        load: Callable[[T], R],
        clock: Callable[[], float] = time.perf_counter,
        sleep: Callable[[float], None] = time.sleep,
        should_stop: Callable[[], bool] | None = None,
        idle: Callable[[float], bool] | None = None,
        prefetch: Callable[[Callable[[T], R], T], Future[R]] | None = None,
        peek: bool = False,
    ) -> None:
        self._items = items
        self._stamp = stamp
        self._load = load
        self._clock = clock
        self._sleep = sleep
        self._should_stop = should_stop
        self._idle = idle
        self._prefetch = prefetch
        self._peek = peek
        self.prefetched: int = 0
        """Frames loaded beside the consumer (``prefetch``)."""
        self.prefetch_wasted: int = 0
        """Prefetched frames that were dropped (superseded before the consumer asked)."""
        self.taken: int = 0
        """Items handed out so far."""
        self.dropped: int = 0
        """Items superseded by a newer arrived one before the consumer asked: never handed out or loaded."""
        self.waited_s: float = 0.0
        """Total time slept waiting for frames to arrive, seconds."""
        self.start: float | None = None
        """Clock time of the first frame's arrival (``None`` before the first one)."""
        self.next_arrival: float | None = None
        """While the consumer has an item: the clock time at which the next one arrives (``None`` after the last
        one, or when the items cannot be looked at without loading them: ``peek`` off), so that the consumer
        knows how long it has."""
        self._t0 = 0.0

    def arrival(self, item: T) -> float:
        """Clock time at which ``item`` arrives (after the first item was asked for)."""
        assert self.start is not None
        return self.start + (self._stamp(item) - self._t0)

    def _wait_until(self, when: float) -> bool:
        """Sleep until clock time ``when``; False when ``should_stop`` cut the wait short."""
        while True:
            if self._should_stop is not None and self._should_stop():
                return False
            now = self._clock()
            if now >= when:
                return True
            if self._idle is not None and self._idle(when - now):
                continue
            self._sleep(when - now)
            self.waited_s += max(0.0, min(self._clock(), when) - now)

    def _take(self, item: T, ahead: tuple[T, Future[R]] | None) -> R:
        """``item`` loaded: the prefetched load when it is that item, otherwise a load now."""
        if ahead is not None:
            if ahead[0] is item:
                return ahead[1].result()
            self.prefetch_wasted += 1
        return self._load(item)

    def __iter__(self) -> Iterator[tuple[T, R]]:
        it = iter(self._items)
        held: object = next(it, _END)  # the oldest item not handed out or dropped yet
        ahead: tuple[T, Future[R]] | None = None  # the item being loaded beside the consumer
        while held is not _END:
            pending: T = held  # type: ignore[assignment]
            held = _END
            if self.start is None:
                self.start, self._t0 = self._clock(), self._stamp(pending)
            arrival = self.arrival(pending)
            late = arrival <= self._clock()
            if not late:  # early: load it while waiting for it
                chosen, loaded = pending, self._take(pending, ahead)
                if not self._wait_until(arrival):
                    return
            else:  # late: skip to the newest arrived item, looking only at timestamps
                chosen = pending
                while True:
                    candidate = next(it, _END)
                    if candidate is _END:
                        break
                    if self.arrival(candidate) <= self._clock():  # type: ignore[arg-type]
                        self.dropped += 1
                        chosen = candidate  # type: ignore[assignment]
                    else:
                        held = candidate
                        break
                loaded = self._take(chosen, ahead)
            ahead = None
            self.taken += 1
            if late and self._prefetch is not None:  # behind: the next frame is likely late too
                if held is _END:
                    held = next(it, _END)
                if held is not _END:
                    ahead = (held, self._prefetch(self._load, held))  # type: ignore[arg-type]
                    self.prefetched += 1
            if self._peek and held is _END:  # the next item's timestamp, for next_arrival
                held = next(it, _END)
            self.next_arrival = None if held is _END else self.arrival(held)  # type: ignore[arg-type]
            yield chosen, loaded
            if held is _END:
                held = next(it, _END)
