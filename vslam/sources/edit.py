"""Sequence edits: a real sequence played backwards, forward then backward, with a jump back or with a blackout.

They make real sequences, with their real ground truth, exercise losing tracking and relocalizing: ``vslam run
--reverse | --palindrome | --jump-back A:B | --blackout START:COUNT``, the ``edit:`` mapping of a ``vslam bench``
suite entry, :attr:`vslam.pipeline.RunConfig.edit`. :func:`edit_sequence` wraps an opened
:class:`~vslam.sources.Sequence` in an :class:`EditedSequence`; the edit applies to the frames as opened (after
``max_frames``).

Exact semantics, for a sequence whose list has ``n`` frames at positions ``0 .. n-1`` with timestamps
``t_0 < t_1 < ... < t_{n-1}``:

**Order** (at most one of the three; none: ``0, 1, ..., n-1``):

* ``reverse``: ``n-1, n-2, ..., 0``.
* ``palindrome``: ``0, 1, ..., n-1, n-2, ..., 0`` (``2n - 1`` frames: the turning frame ``n-1`` once), as ORB-SLAM3's
  peer tool ``run_peer.py --palindrome`` feeds it.
* ``jump_back = (A, B)`` with ``0 <= B < A <= n-1``: ``0, 1, ..., A, B, B+1, ..., n-1`` (``n + A - B + 1``
  frames): after frame ``A`` the frames from ``B`` on are fed again, to the end. (``run_peer.py --jump-back N`` is
  another edit: the whole sequence, then a cut to frame 0 and frames ``0 .. N-1`` again; it is re-timed by the same
  rule.)

**Blackout** ``(START, COUNT)``: the output frames at positions ``START .. START+COUNT-1`` of the order above
(0-based; without an order edit the position is the frame's index) are black: an all-zero image of the camera's
size (and, when depth is read, an all-zero depth image: no measurement). Their images are never read. It combines
with any order edit and changes no timestamp.

**Timestamps** are re-timed where the order changes, at the sequence's frame period ``dt`` (the median difference
of consecutive timestamps): output frame 0 is at ``t_0``; an output frame whose source frame is next to the
previous output frame's source in the list (positions one apart, either way) comes the source spacing
``|t_s - t_prev|`` after it; after any other step (a cut) it comes ``dt`` after it. So the timestamps strictly
increase, an unedited stretch keeps its own timestamps, the backward half of a palindrome is mirrored about
``t_{n-1}`` (frame ``i`` at ``2 t_{n-1} - t_i``, as the peer re-times it), a reversed sequence is mirrored into
``[t_0, t_{n-1}]``, and after a jump back frame ``B`` comes one period after frame ``A`` (the peer's rule for its
jump back too).

**Frames**: :attr:`vslam.sources.Frame.index` of an output frame is its position in the edited order (``0 ..
len - 1``, so progress and per-frame outputs follow the edited sequence); :attr:`EditedSequence.sources` gives each
one's source position. ``Frame.path`` is the source image file, ``""`` for a black frame. An unreadable source
image is skipped (and counted) as in the plain sequence.

**Ground truth**: output frame ``k`` gets the ground-truth pose of its source frame (the one nearest in time to the
source frame's timestamp, within :data:`vslam.trajectory.associate.DEFAULT_MAX_DT`: the evaluator's own
association), stamped with output frame ``k``'s new timestamp; black frames keep theirs; a frame whose source has
none has none. The edited ground truth therefore has one pose per output frame, and ATE and tracked fractions of an
edited run are computed as for any run.

Videos are decoded in order: they take a blackout but no order edit (extract the frames to a folder for that).
"""

from __future__ import annotations

import logging
from collections.abc import Iterator, Mapping
from dataclasses import dataclass, replace
from typing import Any

import numpy as np

from vslam.errors import InputError
from vslam.sources.base import FileSequence, Frame, FrameRef, Sequence, SequenceInfo
from vslam.trajectory.associate import DEFAULT_MAX_DT
from vslam.trajectory.io import Trajectory

log = logging.getLogger(__name__)

#: the fields of :class:`SequenceEdit` (the keys of a suite entry's ``edit:`` mapping)
EDIT_FIELDS: tuple[str, ...] = ("reverse", "palindrome", "jump_back", "blackout")
#: the fields that change the order of the frames (at most one of them per edit)
ORDER_FIELDS: tuple[str, ...] = ("reverse", "palindrome", "jump_back")


class EditError(InputError):
    """A :class:`SequenceEdit` value that makes no sense; :attr:`field` names the field (``edit`` for a
    combination), :attr:`problem` says what is wrong (without the field's name)."""

    def __init__(self, field: str, problem: str) -> None:
        super().__init__(f"{field}: {problem}")
        self.field = field
        self.problem = problem


def _pair(field: str, value: Any, names: tuple[str, str]) -> tuple[int, int]:
    """``value`` as a pair of Python ints; :class:`EditError` if it is not two whole numbers."""
    ok = isinstance(value, (tuple, list)) and len(value) == 2 and all(
        isinstance(v, (int, np.integer)) and not isinstance(v, bool) for v in value)
    if not ok:
        raise EditError(field, f"must be two whole numbers {names[0]}, {names[1]}, got {value!r}")
    return int(value[0]), int(value[1])


@dataclass(frozen=True)
class SequenceEdit:
    """How to edit a sequence before it is fed (module docstring: the exact semantics). At most one of
    ``reverse``, ``palindrome`` and ``jump_back``; ``blackout`` combines with any. Bad values raise
    :class:`EditError` (an :class:`InputError`)."""

    reverse: bool = False
    """Play the frames in reverse order: ``n-1, ..., 0``, re-timed into ``[t_0, t_{n-1}]``."""
    palindrome: bool = False
    """Play forward, then backward: ``0, ..., n-1, n-2, ..., 0`` (as ``run_peer.py --palindrome``)."""
    jump_back: tuple[int, int] | None = None
    """``(A, B)``, ``A > B >= 0``: after frame ``A``, feed the frames from ``B`` on again: ``0, ..., A, B, ...,
    n-1``; ``A`` must be a frame of the sequence (at most ``n - 1``)."""
    blackout: tuple[int, int] | None = None
    """``(START, COUNT)``: the ``COUNT >= 1`` output frames from position ``START`` on (in the edited order) are
    replaced by black images of the same size, keeping their timestamps and ground truth."""

    def __post_init__(self) -> None:
        for name in ("reverse", "palindrome"):
            if not isinstance(getattr(self, name), bool):
                raise EditError(name, f"must be true or false, got {getattr(self, name)!r}")
        if self.jump_back is not None:
            a, b = _pair("jump_back", self.jump_back, ("A", "B"))
            if b < 0:
                raise EditError("jump_back", f"B must be a frame index (>= 0), got {b}")
            if a <= b:
                raise EditError("jump_back", f"A must be greater than B (after frame A the frames from B on are "
                                f"fed again), got A={a}, B={b}")
            object.__setattr__(self, "jump_back", (a, b))
        if self.blackout is not None:
            start, count = _pair("blackout", self.blackout, ("START", "COUNT"))
            if start < 0:
                raise EditError("blackout", f"START must be a frame position (>= 0), got {start}")
            if count < 1:
                raise EditError("blackout", f"COUNT must be at least 1, got {count}")
            object.__setattr__(self, "blackout", (start, count))
        chosen = self.order_fields
        if len(chosen) > 1:
            raise EditError("edit", f"{' and '.join(chosen)} exclude each other (choose one of "
                            f"{', '.join(ORDER_FIELDS)})")

    @property
    def order_fields(self) -> tuple[str, ...]:
        """The order-changing fields that are set."""
        return tuple(f for f in ORDER_FIELDS if getattr(self, f) not in (False, None))

    @property
    def is_identity(self) -> bool:
        """Whether the edit changes nothing (no field set)."""
        return not self.order_fields and self.blackout is None

    def describe(self) -> str:
        """A short label: ``reversed``, ``palindrome``, ``jump back 140->60``, ``blackout 100+15``, joined by
        ``, ``; ``unedited`` when nothing is set."""
        parts = []
        if self.reverse:
            parts.append("reversed")
        if self.palindrome:
            parts.append("palindrome")
        if self.jump_back is not None:
            parts.append(f"jump back {self.jump_back[0]}->{self.jump_back[1]}")
        if self.blackout is not None:
            parts.append(f"blackout {self.blackout[0]}+{self.blackout[1]}")
        return ", ".join(parts) or "unedited"

    def to_json(self) -> dict[str, Any]:
        """The fields as JSON values (pairs as lists), as ``summary.json`` records them under ``edit``."""
        return {"reverse": self.reverse, "palindrome": self.palindrome,
                "jump_back": None if self.jump_back is None else list(self.jump_back),
                "blackout": None if self.blackout is None else list(self.blackout)}

    def arguments(self) -> list[str]:
        """The ``vslam run`` options that make this edit."""
        args = []
        if self.reverse:
            args.append("--reverse")
        if self.palindrome:
            args.append("--palindrome")
        if self.jump_back is not None:
            args += ["--jump-back", f"{self.jump_back[0]}:{self.jump_back[1]}"]
        if self.blackout is not None:
            args += ["--blackout", f"{self.blackout[0]}:{self.blackout[1]}"]
        return args

    @classmethod
    def from_mapping(cls, raw: Mapping[str, Any]) -> SequenceEdit:
        """An edit from a mapping of its fields (a suite entry's ``edit:``; pairs as two-element lists);
        :class:`EditError` for an unknown key or a bad value."""
        unknown = sorted(set(raw) - set(EDIT_FIELDS))
        if unknown:
            raise EditError("edit", f"unknown keys {unknown} (known: {', '.join(EDIT_FIELDS)})")
        return cls(**dict(raw))


def parse_pair(text: str, option: str, names: tuple[str, str]) -> tuple[int, int]:
    """``"A:B"`` as two ints; :class:`InputError` naming ``option`` when it is not two whole numbers."""
    parts = text.split(":")
    try:
        if len(parts) != 2:
            raise ValueError
        return int(parts[0]), int(parts[1])
    except ValueError:
        raise InputError(f"{option} {text}: expected {names[0]}:{names[1]}, two whole numbers "
                         f"(e.g. {option} {'140:60' if names[0] == 'A' else '100:15'})") from None


# ------------------------------------------------------------------------------------------------ the plan


def edit_order(edit: SequenceEdit, n: int) -> np.ndarray:
    """``(M,)`` int: the source position of each output frame, for a sequence of ``n`` frames."""
    forward = np.arange(n)
    if edit.reverse:
        return forward[::-1].copy()
    if edit.palindrome:
        return np.concatenate([forward, forward[-2::-1]])
    if edit.jump_back is not None:
        a, b = edit.jump_back
        return np.concatenate([forward[: a + 1], forward[b:]])
    return forward


def retime(stamps: np.ndarray, order: np.ndarray) -> np.ndarray:
    """``(M,)`` output timestamps of the frames ``order`` of a sequence with timestamps ``stamps`` (the rule of
    the module docstring). Within a run of adjacent steps in one direction the times are the source times plus
    (forward) or minus (backward) one constant, so an unedited run keeps its timestamps exactly."""
    out = np.empty(len(order), dtype=float)
    if len(order) == 0:
        return out
    period = float(np.median(np.diff(stamps))) if len(stamps) > 1 else 0.0
    out[0] = stamps[0]
    direction, offset = 0, 0.0
    for k in range(1, len(order)):
        step = int(order[k] - order[k - 1])
        if abs(step) == 1:
            if step != direction:  # a new run, anchored at the previous output frame
                direction = step
                prev = stamps[order[k - 1]]
                offset = out[k - 1] - prev if step > 0 else out[k - 1] + prev
            t = stamps[order[k]]
            out[k] = t + offset if direction > 0 else offset - t
        else:  # a cut
            if period <= 0:
                raise InputError("a sequence with a single frame cannot be re-ordered")
            out[k] = out[k - 1] + period
            direction = 0
    return out


def source_groundtruth(groundtruth: Trajectory, stamps: np.ndarray, positions: np.ndarray,
                       max_dt: float = DEFAULT_MAX_DT) -> tuple[np.ndarray, np.ndarray]:
    """``(ok (M,) bool, indices (M,) int)``: for frames at ``stamps`` (list ``positions``), the ground-truth pose
    nearest in time within ``max_dt`` (the earlier on a tie, as the evaluator associates), where there is one. A
    ground truth without timestamps (KITTI poses without ``times.txt``) is taken by position."""
    m = len(groundtruth)
    if m == 0:
        return np.zeros(len(stamps), dtype=bool), np.zeros(len(stamps), dtype=int)
    if not groundtruth.has_timestamps:
        return positions < m, np.minimum(positions, m - 1)
    ts = groundtruth.timestamps
    right = np.clip(np.searchsorted(ts, stamps), 0, m - 1)
    left = np.clip(right - 1, 0, m - 1)
    idx = np.where(np.abs(ts[left] - stamps) <= np.abs(ts[right] - stamps), left, right)
    return np.abs(ts[idx] - stamps) <= max_dt, idx


# ------------------------------------------------------------------------------------------------ sequence


class EditedSequence(Sequence):
    """A sequence as a :class:`SequenceEdit` plays it (module docstring). Its info is the base's with the
    edited frame count and ground truth."""

    def __init__(self, base: Sequence, edit: SequenceEdit, info: SequenceInfo, sources: np.ndarray | None,
                 timestamps: np.ndarray | None, black: np.ndarray) -> None:
        super().__init__(info, base.with_depth)
        self.base: Sequence = base
        """The sequence as opened."""
        self.edit: SequenceEdit = edit
        """The edit."""
        self.sources: np.ndarray | None = sources
        """``(M,)`` int: the source position of each output frame (``None`` for a video: blackout only, each
        frame its own source)."""
        self.timestamps: np.ndarray | None = timestamps
        """``(M,)`` output timestamps, seconds (``None`` for a video: its own timestamps)."""
        self.black: np.ndarray = black
        """Sorted output positions of the black frames."""

    def __repr__(self) -> str:
        return f"<EditedSequence {self.edit.describe()}, {len(self)} frames, of {self.base!r}>"

    def _black_frame(self, position: int, timestamp: float, shape: tuple[int, int], with_depth: bool) -> Frame:
        depth = np.zeros(shape, dtype=np.float32) if with_depth and self.info.has_depth else None
        right = None if self.info.stereo is None else np.zeros(shape, dtype=np.uint8)
        return Frame(position, timestamp, np.zeros(shape, dtype=np.uint8), "", depth, right)

    def frames(self, with_depth: bool = False) -> Iterator[Frame]:
        """Yield the edited frames (``with_depth``: with depth images, as the base sequence reads them)."""
        self.skipped = 0
        shape = (self.info.camera.height, self.info.camera.width)
        black = {int(k) for k in self.black}
        if self.sources is None or self.timestamps is None:  # streamed (a video): blackout only
            for frame in self.base.frames(with_depth):
                self.skipped = self.base.skipped
                yield (self._black_frame(frame.index, frame.timestamp, shape, with_depth)
                       if frame.index in black else frame)
            self.skipped = self.base.skipped
            return
        assert isinstance(self.base, FileSequence)
        refs = self.base.refs
        stamps = self.timestamps
        inner = FileSequence(self.base.info, [
            FrameRef(k, float(stamps[k]), refs[s].path, refs[s].depth_path, refs[s].right_path)
            for k, s in enumerate(self.sources.tolist()) if k not in black])
        pending = iter(self.black.tolist())
        nxt = next(pending, None)
        for frame in inner.frames(with_depth):
            while nxt is not None and nxt < frame.index:
                yield self._black_frame(nxt, float(stamps[nxt]), shape, with_depth)
                nxt = next(pending, None)
            self.skipped = inner.skipped
            yield frame
        while nxt is not None:
            yield self._black_frame(nxt, float(stamps[nxt]), shape, with_depth)
            nxt = next(pending, None)
        self.skipped = inner.skipped


def _black_positions(edit: SequenceEdit, length: int | None, sequence: Sequence) -> np.ndarray:
    if edit.blackout is None:
        return np.zeros(0, dtype=int)
    start, count = edit.blackout
    if length is not None and start + count > length:
        last = "no frame" if length == 0 else f"0..{length - 1}"
        raise InputError(f"blackout {start}:{count} (frames {start}..{start + count - 1}) goes past the last frame "
                         f"of the {'edited ' if edit.order_fields else ''}sequence ({length} frames: {last})",
                         path=sequence.info.path)
    return np.arange(start, start + count)


def edit_sequence(sequence: Sequence, edit: SequenceEdit) -> Sequence:
    """``sequence`` as ``edit`` plays it (an :class:`EditedSequence`; ``sequence`` itself for an edit that
    changes nothing). Raises :class:`InputError` naming the sequence for an edit that does not fit it: a jump from
    a frame past its end, a blackout past the end of the edited order, a re-ordering of a video or of a
    single frame."""
    if edit.is_identity:
        return sequence
    info = sequence.info
    if not isinstance(sequence, FileSequence):
        if edit.order_fields:
            raise InputError(f"{' / '.join(edit.order_fields)} needs the list of frames, and a {info.layout} is "
                             "decoded in order: extract its frames to an image folder first", path=info.path)
        black = _black_positions(edit, info.num_frames or None, sequence)
        edited = replace(info)
        log.info("editing %s: %s", info.name, edit.describe())
        return EditedSequence(sequence, edit, edited, None, None, black)
    n = len(sequence.refs)
    if edit.jump_back is not None and edit.jump_back[0] > n - 1:
        a, b = edit.jump_back
        raise InputError(f"jump back {a}:{b}: there is no frame {a} to jump from (the sequence has {n} frames: "
                         f"0..{n - 1})", path=info.path)
    if edit.order_fields and n < 2:
        raise InputError(f"{edit.order_fields[0]} needs at least 2 frames, the sequence has {n}", path=info.path)
    stamps = sequence.timestamps
    order = edit_order(edit, n)
    times = retime(stamps, order)
    black = _black_positions(edit, len(order), sequence)
    groundtruth = None
    if info.groundtruth is not None:
        ok, idx = source_groundtruth(info.groundtruth, stamps[order], order)
        if ok.any():
            groundtruth = Trajectory(times[ok], info.groundtruth.poses[idx[ok]])
    edited = replace(info, num_frames=len(order), groundtruth=groundtruth)
    log.info("editing %s: %s (%d frames from %d, %s ground-truth poses)", info.name, edit.describe(), len(order),
             n, "no" if groundtruth is None else len(groundtruth))
    return EditedSequence(sequence, edit, edited, order, times, black)
