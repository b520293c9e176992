"""The types every input layout shares: :class:`Frame`, :class:`SequenceInfo`, :class:`Sequence`, and helpers.

A :class:`Sequence` is iterated lazily: an image is read from disk only when its frame is yielded. A file that
cannot be decoded (corrupt, truncated, missing) is skipped with a ``logging.warning`` naming it and counted in
:attr:`Sequence.skipped`; an image whose size differs from the camera's raises :class:`InputError`.
"""

from __future__ import annotations

import abc
import logging
import re
from collections.abc import Iterator
from collections.abc import Sequence as SequenceABC
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Literal

import cv2
import numpy as np

from vslam.camera import Camera
from vslam.errors import InputError

if TYPE_CHECKING:
    from vslam.sources.stereo import StereoRig
    from vslam.trajectory.io import Trajectory

log = logging.getLogger(__name__)

Layout = Literal["images", "video", "tum", "euroc", "kitti"]
LAYOUTS: tuple[Layout, ...] = ("images", "video", "tum", "euroc", "kitti")

#: file extensions (lower case) read as images in an image folder
IMAGE_EXTENSIONS = (".png", ".jpg", ".jpeg", ".bmp", ".tif", ".tiff", ".pgm", ".ppm", ".pnm", ".webp")
#: file extensions (lower case) opened as videos
VIDEO_EXTENSIONS = (
    ".mp4",
    ".avi",
    ".mov",
    ".mkv",
    ".webm",
    ".m4v",
    ".mpg",
    ".mpeg",
    ".wmv",
    ".flv",
    ".mjpeg",
)

_PNG_MAGIC = b"\x89PNG\r\n\x1a\n"
_JPEG_MAGIC = b"\xff\xd8"
#: how far from the end of the file the PNG IEND chunk / the JPEG EOI marker may be (trailing padding)
_END_WINDOW = 64


@dataclass(frozen=True, eq=False)
class Frame:
    """One image of a sequence, as yielded by iterating a :class:`Sequence`."""

    index: int
    """Position of the frame in the sequence's list (0-based). Skipped frames leave a gap: indices stay those
    of the dataset's list, so they match e.g. KITTI's line numbers."""
    timestamp: float
    """Capture time in seconds (the dataset's clock; ``index / fps`` for image folders)."""
    image: np.ndarray
    """``(H, W)`` uint8 gray image (colour input is converted with OpenCV's BGR-to-gray weights)."""
    path: str
    """The image file (for a video: ``"<video path>#<index>"``)."""
    depth: np.ndarray | None = None
    """``(H, W)`` float32 depth in metres, 0 where the sensor has no measurement. Only for TUM RGB-D read
    with ``with_depth=True``, when a depth image lies within 20 ms of the colour image; otherwise ``None``."""
    right: np.ndarray | None = None
    """``(H, W)`` uint8 right image of a rectified stereo pair (``image`` the left, both rectified), for a sequence
    opened as stereo (:mod:`vslam.sources.stereo`) when the frame has a readable right image; otherwise ``None``."""


@dataclass(frozen=True)
class SequenceInfo:
    """The static description of a sequence: what :func:`vslam.sources.open_sequence` found."""

    name: str
    """Short name for reports: the folder or file name (``kitti_07`` for KITTI ``sequences/07``, the folder
    above ``mav0`` for EuRoC)."""
    layout: Layout
    """``"images"``, ``"video"``, ``"tum"``, ``"euroc"`` or ``"kitti"``."""
    path: Path
    """The folder or video file that was opened (resolved; for EuRoC the ``mav0`` folder)."""
    camera: Camera
    """The camera of the images: the explicit one when given, else the dataset's own."""
    num_frames: int
    """Number of frames listed (after ``max_frames``), skipped ones included. For a video it is the
    container's frame count, which some formats only estimate."""
    has_depth: bool
    """Whether depth images are available (TUM RGB-D with ``depth.txt``)."""
    groundtruth: Trajectory | None = field(default=None, compare=False)
    """Ground-truth ``world_from_cam`` poses of this camera (TUM ``groundtruth.txt``, KITTI ``poses/XX.txt``
    with ``times.txt``, EuRoC ``state_groundtruth_estimate0/data.csv`` moved from the body into the cam0
    frame), or ``None`` when the dataset has none. It covers the whole file, not only the first ``max_frames``
    frames."""
    stereo: StereoRig | None = field(default=None, compare=False)
    """For a sequence opened as stereo: the rectified left camera (also :attr:`camera`), its pose from the
    original left camera and the rectification maps; frames then carry :attr:`Frame.right`. ``None``: one
    camera."""


@dataclass(frozen=True)
class FrameRef:
    """Where a frame of a file-based sequence is and when it was taken (no pixels)."""

    index: int
    """Position in the sequence's list (0-based)."""
    timestamp: float
    """Capture time, seconds."""
    path: Path
    """The image file."""
    depth_path: Path | None = None
    """The associated depth image (TUM), if any."""
    right_path: Path | None = None
    """The right image of the stereo pair (KITTI ``image_1``, EuRoC ``cam1``), if any."""


# ------------------------------------------------------------------------------------------------ helpers


def natural_key(name: str) -> list[int | str]:
    """Sort key that orders digit runs by value: ``img2.png`` before ``img10.png``; case-insensitive."""
    return [int(part) if part.isdigit() else part.lower() for part in re.split(r"(\d+)", name)]


def check_increasing(stamps: SequenceABC[float], source: Path, lines: SequenceABC[int] | None = None) -> None:
    """InputError naming ``source`` and the line of the first timestamp that does not increase."""
    for i in range(1, len(stamps)):
        if stamps[i] <= stamps[i - 1]:
            kind = "duplicate timestamp" if stamps[i] == stamps[i - 1] else "timestamp goes backwards:"
            line = None if lines is None else lines[i]
            raise InputError(
                f"{kind} {stamps[i]!r} after {stamps[i - 1]!r}; timestamps must increase",
                path=source,
                line=line,
            )


def data_lines(path: Path, what: str) -> list[tuple[int, str]]:
    """``(1-based line number, stripped text)`` of the non-blank, non-``#`` lines of a text file."""
    try:
        text = path.read_text(encoding="utf-8", errors="replace")
    except FileNotFoundError:
        raise InputError(f"{what} not found", path=path) from None
    except OSError as exc:
        raise InputError(f"cannot read {what}: {exc.strerror}", path=path) from None
    return [
        (n, s.strip())
        for n, s in enumerate(text.splitlines(), start=1)
        if s.strip() and not s.strip().startswith("#")
    ]


def decode_gray(path: Path) -> tuple[np.ndarray | None, str]:
    """Read an image file as ``(H, W)`` uint8 gray; ``(None, reason)`` if unreadable or truncated."""
    try:
        data = path.read_bytes()
    except FileNotFoundError:
        return None, "file not found"
    except OSError as exc:
        return None, f"cannot read file ({exc.strerror})"
    if not data:
        return None, "empty file"
    if data.startswith(_PNG_MAGIC) and b"IEND" not in data[-_END_WINDOW:]:
        return None, "truncated PNG (no IEND chunk)"
    if data.startswith(_JPEG_MAGIC) and b"\xff\xd9" not in data[-_END_WINDOW:]:
        return None, "truncated JPEG (no end-of-image marker)"
    image = cv2.imdecode(np.frombuffer(data, dtype=np.uint8), cv2.IMREAD_GRAYSCALE)
    if image is None or image.size == 0:
        return None, "not a decodable image (corrupt or unsupported format)"
    return image, ""


def decode_depth(path: Path, depth_scale: float) -> np.ndarray | None:
    """A 16-bit depth PNG as ``(H, W)`` float32 metres (``value / depth_scale``); ``None`` if bad (logged)."""
    image, reason = None, ""
    try:
        data = path.read_bytes()
        image = cv2.imdecode(np.frombuffer(data, dtype=np.uint8), cv2.IMREAD_UNCHANGED)
        reason = "not a decodable image"
    except OSError as exc:
        reason = f"cannot read file ({exc.strerror})"
    if image is None or image.ndim != 2:
        log.warning(
            "no depth for this frame: %s: %s", path, reason if image is None else "not a 1-channel image"
        )
        return None
    return image.astype(np.float32) / np.float32(depth_scale)


def read_depth(ref: FrameRef, depth_scale: float, shape: tuple[int, ...]) -> np.ndarray | None:
    """The depth image of a frame in metres, or ``None`` (logged) when it has none, it cannot be read, or its
    size differs from the colour image's ``shape``."""
    if ref.depth_path is None:
        return None
    depth = decode_depth(ref.depth_path, depth_scale)
    if depth is not None and depth.shape != shape[:2]:
        log.warning(
            "ignoring depth %s: size %dx%d differs from the image's %dx%d",
            ref.depth_path,
            depth.shape[1],
            depth.shape[0],
            shape[1],
            shape[0],
        )
        return None
    return depth


def check_size(camera: Camera, width: int, height: int, source: str | Path) -> None:
    """Raise :class:`InputError` naming ``source`` when ``width x height`` is not the camera's size."""
    if (width, height) != (camera.width, camera.height):
        raise InputError(
            f"image is {width}x{height} but the camera is {camera.width}x{camera.height} "
            "(wrong camera file, or resized images: use a camera for this size)",
            path=source,
        )


def first_readable(refs: SequenceABC[FrameRef], source: Path) -> tuple[FrameRef, np.ndarray]:
    """The first frame of ``refs`` that decodes, and its image (size checks at open); InputError if none."""
    for ref in refs:
        image, _ = decode_gray(ref.path)
        if image is not None:
            return ref, image
    raise InputError(f"none of the {len(refs)} images can be read (all corrupt or missing)", path=source)


# ------------------------------------------------------------------------------------------------ sequences


class Sequence(abc.ABC):
    """A sequence of gray frames with timestamps, its camera and (when known) its ground truth.

    Iterating yields :class:`Frame` objects in time order; images are read lazily. ``skipped`` counts the
    unreadable images of the latest pass (it is reset when a new pass starts).
    """

    def __init__(self, info: SequenceInfo, with_depth: bool = False) -> None:
        self.info: SequenceInfo = info
        """The static description."""
        self.with_depth: bool = with_depth
        """Whether plain iteration loads depth images (TUM only)."""
        self.skipped: int = 0
        """Images skipped (unreadable, corrupt, truncated) during the latest pass."""

    # conveniences
    @property
    def name(self) -> str:
        """:attr:`SequenceInfo.name`."""
        return self.info.name

    @property
    def layout(self) -> Layout:
        """:attr:`SequenceInfo.layout`."""
        return self.info.layout

    @property
    def camera(self) -> Camera:
        """:attr:`SequenceInfo.camera`."""
        return self.info.camera

    @property
    def groundtruth(self) -> Trajectory | None:
        """:attr:`SequenceInfo.groundtruth`."""
        return self.info.groundtruth

    def __len__(self) -> int:
        return self.info.num_frames

    def __iter__(self) -> Iterator[Frame]:
        return self.frames(self.with_depth)

    @abc.abstractmethod
    def frames(self, with_depth: bool = False) -> Iterator[Frame]:
        """Yield the frames; ``with_depth`` also loads the associated depth images (TUM)."""

    def __repr__(self) -> str:
        i = self.info
        gt = "no ground truth" if i.groundtruth is None else f"{len(i.groundtruth)} ground-truth poses"
        return f"<Sequence {i.name!r} {i.layout} {i.num_frames} frames, {gt}, {i.path}>"


class FileSequence(Sequence):
    """A sequence whose frames are image files listed up front (image folder, TUM, EuRoC, KITTI)."""

    def __init__(self, info: SequenceInfo, refs: list[FrameRef], with_depth: bool = False) -> None:
        super().__init__(info, with_depth)
        self.refs: tuple[FrameRef, ...] = tuple(refs)
        """The frames' files and timestamps, in time order."""

    @property
    def timestamps(self) -> np.ndarray:
        """``(N,)`` float64 timestamps in seconds of all listed frames (skipped ones included)."""
        return np.array([r.timestamp for r in self.refs], dtype=float)

    def frames(self, with_depth: bool = False) -> Iterator[Frame]:
        """Yield the frames; ``with_depth`` also loads the associated depth images (TUM)."""
        self.skipped = 0
        camera = self.info.camera
        scale = camera.depth_scale or 5000.0
        for ref in self.refs:
            image, reason = decode_gray(ref.path)
            if image is None:
                self.skipped += 1
                log.warning("skipping frame %d: %s: %s", ref.index, ref.path, reason)
                continue
            check_size(camera, image.shape[1], image.shape[0], ref.path)
            depth = read_depth(ref, scale, image.shape) if with_depth else None
            right = None
            if self.info.stereo is not None:
                image, right = self.info.stereo.pair(ref, image)
            yield Frame(ref.index, ref.timestamp, image, str(ref.path), depth, right)
        if self.skipped:
            log.warning(
                "%s: skipped %d of %d frames (unreadable images)",
                self.info.name,
                self.skipped,
                len(self.refs),
            )
