"""The sequencing of a monocular initialization: which frame is tried when, and what comes of a success.

Each attempt (:func:`vslam.slam.initializer.attempt_initialization`) runs in the back end while it has no map to
work on, in line until the worker has started. Beside tracking (a worker), frames do not wait for an attempt: one
costs several frames' extraction (40-190 ms on 1241 x 376 frames, against 20-30 ms), and waiting would stall a
file fed flat out on every attempt (the highway of the stress suite: a track p95 of 3-5x its median,
``docs/profile.md``) and drop a live camera's frames. While an attempt runs, the frames that come are kept, not
tried; when it has failed, the next attempt takes the newest frame; when it succeeds, the kept frames are tracked
against the new map in order, as frames fed flat out (keyframes among them: a slow attempt keeps many). Fed from a
file (not ``live``), a frame waits for the running attempt once :data:`MAX_KEPT` frames have been kept: tried
frames farther apart lose the reference's points from their matching windows. With ``in_order`` each frame
instead waits for the previous frame's attempt, so that every frame is tried, in order, as in line (the attempt of
a frame runs while the next frame's features are extracted).

:class:`MonocularStart` keeps the frames and the attempts; the map's owner writes the initial map that a
:class:`Started` carries, and tracks the frames it names.
"""

from __future__ import annotations

from collections import deque
from dataclasses import dataclass

import numpy as np

from vslam.slam.backend import Backend, Job, Result
from vslam.slam.config import SlamConfig
from vslam.slam.features import Features
from vslam.slam.initializer import InitFrame, InitialMap, InitJob, InitOutcome, attempt_initialization
from vslam.slam.tracker import Tracker


@dataclass(frozen=True, eq=False)
class FrameInput:
    """A frame's features on their way through the system."""

    index: int
    """Index of the frame in the order it was given."""
    timestamp: float
    """Time of the frame, seconds."""
    features: Features
    """Its ORB features."""
    colors: np.ndarray
    """``(N, 3)`` uint8 image colour at each keypoint."""


@dataclass(frozen=True, eq=False)
class Started:
    """A successful attempt: the initial map and what to do with the frames around it."""

    initial: InitialMap
    """The two-frame map to write."""
    colors: np.ndarray
    """``(N, 3)`` uint8 colours of the second frame's keypoints."""
    between: tuple[InitFrame, ...]
    """The frames between the two initial frames, in order (their poses are filled in from both)."""
    kept: tuple[FrameInput, ...]
    """The frames kept since the second initial frame (attempts beside tracking), to track in order."""
    current_is_second: bool
    """The frame just offered is the second initial frame (its attempt ran in line), not one to track."""


MAX_KEPT = 5
"""Frames kept during an attempt, fed from a file, before the next one waits for it. KITTI 07 flat out: attempts
of 150-250 ms against 25 ms of extraction let 6-10 frames pass untried, and where an attempt failed the next one
came 10 frames after it with 47-112 matches instead of 800, the reference was taken again, and the map began at
frame 24-31 instead of 6-9 (3 of 14 runs; ``docs/profile.md``)."""


class MonocularStart:
    """The frames of a monocular initialization and its attempts; see the module docstring."""

    def __init__(self, tracker: Tracker, backend: Backend, config: SlamConfig, in_order: bool = False,
                 live: bool = False) -> None:
        self.tracker = tracker
        self.backend = backend
        self.in_order = in_order
        """Each frame waits for the previous frame's attempt (every frame tried, as in line)."""
        self.live = live
        """The frames come from a live camera: none waits for an attempt (:data:`MAX_KEPT` does not apply)."""
        self.frames: deque[InitFrame] = deque(maxlen=config.init_max_frames_apart + 2)
        """The latest frames, the ones between the initial frames among them."""
        self.kept: list[FrameInput] = []
        """The frames that came while the running attempt was made (none is tried; attempts beside tracking)."""
        self._colors = np.zeros((0, 3), np.uint8)

    def offer(self, frame: FrameInput) -> Started | None:
        """Take the next frame (its attempt submitted, or kept); a :class:`Started` once an attempt succeeded (the
        previous frame's, or beside tracking any earlier one's). The frame itself is to be tracked against the new
        map unless :attr:`Started.current_is_second`."""
        if not self.in_order and self.backend.ready and self.backend.kind != "inline":
            return self._offer_beside(frame)
        started = self._first_success(self.backend.drain())  # the attempt of the previous frame
        if started is not None:
            return started
        self.frames.append((frame.index, frame.timestamp, frame.features))
        job = self._job(frame)
        if job is None:
            return None
        if not self.backend.ready:  # the worker is still starting: the attempt runs here (as it would in line)
            return self._outcome(job, attempt_initialization(job), True)
        self.backend.submit(job)
        done = self.backend.poll()  # in line: done already
        return self._outcome(*done[0], True) if done else None

    def _offer_beside(self, frame: FrameInput) -> Started | None:
        self.frames.append((frame.index, frame.timestamp, frame.features))
        wait = not self.live and len(self.kept) >= MAX_KEPT
        started = self._first_success(self.backend.drain() if wait else self.backend.poll())
        if started is not None:
            return started
        if any(isinstance(job, InitJob) for job in self.backend.pending):
            self.kept.append(frame)
            return None
        self.kept = []
        job = self._job(frame)
        if job is not None:
            self.backend.submit(job)
        return None

    def finish(self) -> Started | None:
        """The outcome of the last attempt, when it is still running (the run ends)."""
        return self._first_success(self.backend.drain())

    def _first_success(self, done: list[tuple[Job, Result]]) -> Started | None:
        """Take the finished attempts ``done`` in order, up to the first that succeeded (of a frame before the
        one being offered)."""
        for job, outcome in done:
            started = self._outcome(job, outcome, False)
            if started is not None:
                return started
        return None

    def _job(self, frame: FrameInput) -> InitJob | None:
        job = self.tracker.init_job(frame.index, frame.timestamp, frame.features)
        if job is not None:
            self._colors = frame.colors
        return job

    def _outcome(self, job: Job, outcome: Result, current_is_second: bool) -> Started | None:
        assert isinstance(job, InitJob) and isinstance(outcome, InitOutcome)
        initial = self.tracker.init_outcome(job, outcome)
        if initial is None:
            return None
        first, second = initial.frames[0][0], initial.frames[1][0]
        between = tuple(f for f in self.frames if first < f[0] < second)
        self.frames.clear()
        kept, self.kept = tuple(self.kept), []
        return Started(initial, self._colors, between, kept, current_is_second)
