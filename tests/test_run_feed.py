"""The reader thread of the run loop (:func:`vslam.run_feed.read_ahead`): same frames, same order, the source's
errors where it raised them, and no reader left behind when the consumer stops early."""

from __future__ import annotations

import threading
from collections.abc import Iterator

import pytest

from vslam.errors import InputError
from vslam.run_feed import read_ahead


def _source(n: int, fail_at: int | None = None, made: list[int] | None = None) -> Iterator[int]:
    for i in range(n):
        if i == fail_at:
            raise InputError("image of another size", path="frame.png")
        if made is not None:
            made.append(i)
        yield i


def _readers() -> int:
    return sum(t.name == "vslam-reader" for t in threading.enumerate())


def test_same_frames_in_order() -> None:
    assert list(read_ahead(_source(50), 4, lambda: False)) == list(range(50))
    assert _readers() == 0


def test_error_raised_after_the_frames_before_it() -> None:
    got: list[int] = []
    with pytest.raises(InputError, match="another size"):
        for frame in read_ahead(_source(20, fail_at=7), 4, lambda: False):
            got.append(frame)
    assert got == list(range(7))
    assert _readers() == 0


def test_stopping_early_stops_the_reader() -> None:
    made: list[int] = []
    frames = read_ahead(_source(10_000, made=made), 3, lambda: False)
    assert [next(frames) for _ in range(5)] == list(range(5))
    frames.close()
    assert _readers() == 0
    assert len(made) <= 5 + 3 + 2  # the ones taken, the queue, one in the reader's hands and one being made


def test_stop_request_ends_the_feed_while_waiting() -> None:
    def slow() -> Iterator[int]:
        yield 0
        threading.Event().wait(0.5)  # a frame that takes long to read
        yield 1

    stop = {"now": False}
    frames = read_ahead(slow(), 2, lambda: stop["now"])
    assert next(frames) == 0
    stop["now"] = True
    assert list(frames) == []  # frame 1 is never fed: the stop came first
    assert _readers() == 0
