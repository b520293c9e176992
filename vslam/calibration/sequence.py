"""Calibration views from a camera sequence (a video, or an image folder of hundreds of frames).

1. **Sampling.** Every ``every``-th frame is examined (default: about 5 per second, ``round(fps / 5)`` for a
   video; every image of a folder).
2. **Detection** as for image sets, with the quick sector-based fallback instead of the exhaustive one
   (:func:`detect_chessboard`'s ``fallback``): a sequence has many board-less (or blurred) frames.
3. **Blur.** The edge width at the detected corners (:mod:`vslam.calibration.sharpness`). A frame is blurred
   when its width exceeds the threshold: ``max_edge_width_px`` when given, otherwise
   ``max(1.5 x reference, reference + 1 px)`` with the reference the 10th percentile of the widths of all
   detected frames (how sharp this camera gets). A motion blur of L pixels widens an edge to about L px.
4. **Held positions and the greedy choice** of at most ``max_views`` views: :mod:`vslam.calibration.selection`.

Every sampled frame ends with a status: ``chosen``, ``no board``, ``blurred``, ``redundant`` (same held
position as a kept frame), ``not selected`` (the greedy choice filled ``max_views`` without it) or
``unreadable``.
"""

from __future__ import annotations

import logging
import math
import sys
from collections.abc import Iterator, Sequence
from dataclasses import dataclass, field
from pathlib import Path

import cv2
import numpy as np

from vslam.calibration.boards import BoardSpec, object_points
from vslam.calibration.detect import CharucoFinder, Detection, detect_chessboard
from vslam.calibration.selection import ViewPose, greedy_select, held_positions
from vslam.calibration.sharpness import view_sharpness
from vslam.errors import InputError

log = logging.getLogger(__name__)

VIDEO_SUFFIXES = (".avi", ".mp4", ".mov", ".mkv", ".webm", ".m4v", ".mpg", ".mpeg", ".wmv")
SAMPLES_PER_SECOND = 5.0
STATUSES = ("chosen", "no board", "blurred", "redundant", "not selected", "unreadable")


def is_video(path: str | Path) -> bool:
    """Whether ``path`` names a video file (by its suffix)."""
    return Path(path).suffix.lower() in VIDEO_SUFFIXES


@dataclass(frozen=True)
class SequenceOptions:
    """How frames are sampled, judged and chosen."""

    every: int = 0
    """Examine every N-th frame; 0: about 5 per second of a video (``round(fps / 5)``), every image."""
    max_views: int = 40
    """Most views chosen for the calibration."""
    max_edge_width_px: float = 0.0
    """Blur threshold on the edge width, pixels; 0: from the sequence (see the module doc)."""
    still_fraction: float = 0.02
    """Two frames are one held position when no corner moved by more than this share of the image diagonal."""
    cells: int = 8
    """Columns of the coverage grid of the greedy choice (rows in the image's aspect ratio)."""
    subpix_window: int = 0
    """cornerSubPix half-window, pixels (0: from the corner spacing)."""
    progress: bool = False
    """Show a progress bar on stderr."""

    def __post_init__(self) -> None:
        if self.every < 0:
            raise InputError("--every must be 0 (automatic) or a positive number of frames")
        if self.max_views < 3:
            raise InputError("--max-views must be at least 3")
        if self.max_edge_width_px < 0:
            raise InputError("--max-edge-width must be positive (or 0: automatic)")


@dataclass(frozen=True)
class FrameRecord:
    """What happened to one sampled frame."""

    name: str
    """Frame name: ``VIDEO#INDEX`` or the image path."""
    index: int
    """Frame index in the sequence."""
    time_s: float | None
    """Time in the video, seconds (None for image folders)."""
    status: str
    """One of :data:`STATUSES`."""
    reason: str
    """Why it was dropped (empty when chosen)."""
    edge_width_px: float = float("nan")
    """Edge width at the corners, pixels (nan when no board)."""
    pose: ViewPose | None = None
    """Rough board pose (sharp frames only)."""


@dataclass(frozen=True)
class SequenceViews:
    """The views chosen from a sequence and the fate of every sampled frame."""

    detections: tuple[Detection, ...]
    """The chosen views, in frame order."""
    frames: tuple[FrameRecord, ...]
    """Every sampled frame, in frame order."""
    image_size: tuple[int, int]
    """``(width, height)`` of the frames."""
    source: str
    """The video path, or the first image's folder."""
    fps: float | None
    """The video's frame rate (None for images)."""
    every: int
    """The sampling step used."""
    total_frames: int
    """Frames in the sequence (read through)."""
    edge_width_reference_px: float
    """10th percentile of the edge widths of the detected frames, pixels."""
    edge_width_threshold_px: float
    """Frames with wider edges were rejected as blurred, pixels."""
    threshold_from_sequence: bool
    """Whether the threshold came from the sequence (not from ``max_edge_width_px``)."""
    still_px: float
    """Held-position radius, pixels."""
    choice_order: tuple[str, ...] = field(default=())
    """Names of the chosen views in the order the greedy choice took them."""

    def count(self, status: str) -> int:
        """Number of sampled frames with ``status``."""
        return sum(f.status == status for f in self.frames)

    @property
    def rejected(self) -> dict[str, str]:
        """Frame name -> why it was not chosen."""
        return {f.name: f"{f.status}: {f.reason}" for f in self.frames if f.status != "chosen"}

    def summary(self) -> str:
        """``N sampled: 25 chosen, 80 no board, ...``."""
        parts = [f"{self.count(s)} {s}" for s in STATUSES if self.count(s)]
        return f"{len(self.frames)} frames sampled: " + ", ".join(parts)


def _video_frames(path: Path, every: int) -> tuple[Iterator[tuple[int, float | None, np.ndarray | None]],
                                                   float, int, int]:
    """The sampled frames ``(index, time, grey or None)``, the frame rate, the frame count and the step."""
    cap = cv2.VideoCapture(str(path))
    if not cap.isOpened():
        raise InputError("cannot open the video (corrupt file or a codec OpenCV's FFmpeg cannot decode)",
                         path=path)
    fps = float(cap.get(cv2.CAP_PROP_FPS) or 0.0)
    count = int(cap.get(cv2.CAP_PROP_FRAME_COUNT) or 0)
    step = every or (max(1, int(round(fps / SAMPLES_PER_SECOND))) if fps > 0 else 1)
    if fps <= 0 and not every:
        log.warning("%s: the video does not say its frame rate; examining every frame (use --every)", path)

    def gen() -> Iterator[tuple[int, float | None, np.ndarray | None]]:
        index = 0
        try:
            while True:
                if index % step:
                    if not cap.grab():
                        return
                    index += 1
                    continue
                ok, img = cap.read()
                if not ok:
                    return
                if img is not None and img.ndim == 3:
                    img = cv2.cvtColor(img, cv2.COLOR_BGRA2GRAY if img.shape[2] == 4 else cv2.COLOR_BGR2GRAY)
                yield index, (index / fps if fps > 0 else None), img
                index += 1
        finally:
            cap.release()

    return gen(), fps, count, step


def _image_frames(paths: Sequence[str], every: int) -> Iterator[tuple[int, float | None, np.ndarray | None]]:
    for i in range(0, len(paths), every or 1):
        yield i, None, cv2.imread(paths[i], cv2.IMREAD_GRAYSCALE)


def sequence_views(inputs: Sequence[str], spec: BoardSpec, options: SequenceOptions = SequenceOptions()
                   ) -> SequenceViews:
    """Sample, detect, judge and choose the calibration views of a video (one path) or of image paths."""
    from tqdm import tqdm

    video = len(inputs) == 1 and is_video(inputs[0])
    if video:
        path = Path(inputs[0])
        if not path.is_file():
            raise InputError("video not found", path=path)
        frames, fps, count, step = _video_frames(path, options.every)
        names = None
        source = str(path)
        fps_out: float | None = fps if fps > 0 else None
    else:
        step = options.every or 1
        frames, count = _image_frames(list(inputs), step), len(inputs)
        names = list(inputs)
        source = str(Path(inputs[0]).parent) if inputs else ""
        fps_out = None
    finder = CharucoFinder(spec) if spec.kind == "charuco" else None
    full_obj = object_points(spec)
    size: tuple[int, int] | None = None
    records: dict[int, FrameRecord] = {}
    found: list[tuple[int, float | None, Detection, float]] = []
    bar = tqdm(total=math.ceil(count / step) if count else None, desc="detecting", unit="frame",
               file=sys.stderr, disable=not options.progress, leave=False)
    last = -1
    try:
        for index, t, gray in frames:
            bar.update(1)
            last = index
            name = names[index] if names is not None else f"{source}#{index}"
            if gray is None:
                records[index] = FrameRecord(name, index, t, "unreadable", "cannot read the image")
                continue
            this = (int(gray.shape[1]), int(gray.shape[0]))
            size = size or this
            if this != size:
                records[index] = FrameRecord(name, index, t, "unreadable",
                                             f"{this[0]}x{this[1]}, the first frame is {size[0]}x{size[1]}")
                continue
            if finder is None:
                cb = detect_chessboard(gray, spec, options.subpix_window, fallback="quick")
                if isinstance(cb, str):
                    records[index] = FrameRecord(name, index, t, "no board", cb)
                    continue
                corners, ids = cb, np.arange(len(cb))
            else:
                ch = finder.detect(gray)
                if isinstance(ch, str):
                    records[index] = FrameRecord(name, index, t, "no board", ch)
                    continue
                corners, ids = ch
            width = view_sharpness(gray, corners, ids, spec).width_px
            found.append((index, t, Detection(name, corners, full_obj[ids], ids), width))
    finally:
        bar.close()
    total = count if video and count else (last + 1 if video else len(inputs))
    if size is None:
        raise InputError("no readable frame", path=source)
    widths = np.array([w for *_, w in found])
    finite = widths[np.isfinite(widths)]
    ref = float(np.percentile(finite, 10)) if len(finite) else float("nan")
    auto = options.max_edge_width_px <= 0
    thr = max(1.5 * ref, ref + 1.0) if auto else options.max_edge_width_px
    if auto and np.isfinite(ref) and ref > 3.0:
        log.warning("the sharpest frames have %.1f px wide edges: the camera may be out of focus", ref)
    sharp: list[tuple[int, float | None, Detection, float]] = []
    for index, t, det, w in found:
        if not (w <= thr):
            why = f"edge width {w:.2f} px above {thr:.2f} px"
            records[index] = FrameRecord(det.name, index, t, "blurred", why, w)
        else:
            sharp.append((index, t, det, w))
    diag = float(np.hypot(*size))
    still = options.still_fraction * diag
    views = [d for _, _, d, _ in sharp]
    sw = [w for *_, w in sharp]
    flippable = spec.kind == "chessboard"
    kept, same = held_positions(views, sw, still, flippable)
    for i, k in same.items():
        index, t, det, w = sharp[i]
        records[index] = FrameRecord(det.name, index, t, "redundant",
                                     f"same held position as frame {sharp[k][0]} (corners within "
                                     f"{still:.1f} px)", w)
    cand = [views[i] for i in kept]
    chosen, poses = greedy_select(cand, [sw[i] for i in kept], size, options.max_views, options.cells)
    chosen_set = set(chosen)
    for j, i in enumerate(kept):
        index, t, det, w = sharp[i]
        if j in chosen_set:
            records[index] = FrameRecord(det.name, index, t, "chosen", "", w, poses[j])
        else:
            records[index] = FrameRecord(det.name, index, t, "not selected",
                                         f"the {options.max_views} chosen views cover the image and the board "
                                         "poses better", w, poses[j])
    ordered = tuple(records[k] for k in sorted(records))
    result = SequenceViews(
        detections=tuple(cand[j] for j in sorted(chosen)), frames=ordered, image_size=size, source=source,
        fps=fps_out, every=step, total_frames=total, edge_width_reference_px=ref, edge_width_threshold_px=thr,
        threshold_from_sequence=auto, still_px=still, choice_order=tuple(cand[j].name for j in chosen))
    log.info("%s: %s", source, result.summary())
    return result
