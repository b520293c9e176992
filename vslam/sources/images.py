"""Plain image folders and video files: no timestamps, no calibration of their own.

Both need a camera (``--camera``). Frame ``k`` of an image folder (natural sort of the file names) has
``t = k / fps``; a video's frames take the container's timestamps (``CAP_PROP_POS_MSEC``) unless ``fps`` is
given explicitly, in which case ``t = k / fps`` too.
"""

from __future__ import annotations

import logging
from collections.abc import Iterator
from pathlib import Path

import cv2

from vslam.camera import Camera
from vslam.errors import InputError
from vslam.sources.base import (
    IMAGE_EXTENSIONS,
    FileSequence,
    Frame,
    FrameRef,
    Sequence,
    SequenceInfo,
    check_size,
    first_readable,
    natural_key,
)

log = logging.getLogger(__name__)


def _need_camera(camera: Camera | None, path: Path, what: str) -> Camera:
    if camera is None:
        raise InputError(
            f"{what} has no calibration: pass --camera FILE (a camera YAML file, see calib/README.md)",
            path=path,
        )
    return camera


def open_image_folder(
    path: Path, camera: Camera | None, fps: float | None, max_frames: int | None, with_depth: bool = False
) -> FileSequence:
    """An image folder: the image files directly in ``path``, natural sort, ``t = k / fps``."""
    entries = [p for p in path.iterdir() if not p.name.startswith(".")]
    if not entries:
        raise InputError("folder is empty", path=path)
    files = sorted(
        (p for p in entries if p.is_file() and p.suffix.lower() in IMAGE_EXTENSIONS),
        key=lambda p: natural_key(p.name),
    )
    if not files:
        raise InputError(
            f"no images in folder (looked for {', '.join(IMAGE_EXTENSIONS)}); not a TUM, EuRoC or KITTI "
            "layout either",
            path=path,
        )
    camera = _need_camera(camera, path, "an image folder")
    rate = fps if fps is not None else camera.fps
    if rate is None:
        raise InputError(
            "an image folder has no timestamps: pass --fps F (frame k gets t = k/F) or put 'fps' "
            "in the camera file",
            path=path,
        )
    if not rate > 0:
        raise InputError(f"fps must be positive, got {rate}")
    if max_frames is not None:
        files = files[:max_frames]
    refs = [FrameRef(k, k / rate, f) for k, f in enumerate(files)]
    first_ref, first = first_readable(refs, path)
    check_size(camera, first.shape[1], first.shape[0], first_ref.path)
    info = SequenceInfo(path.name, "images", path, camera, len(refs), False, None)
    log.info("image folder %s: %d images at %g fps", path, len(refs), rate)
    return FileSequence(info, refs, with_depth)


class VideoSequence(Sequence):
    """The frames of a video file, decoded with OpenCV (FFmpeg) one at a time."""

    def __init__(self, info: SequenceInfo, fps: float, use_fps: bool, max_frames: int | None) -> None:
        super().__init__(info, False)
        self.fps: float = fps
        """Frame rate used when the container gives no usable timestamps (or when ``use_fps``)."""
        self.use_fps: bool = use_fps
        """Timestamps are ``index / fps`` instead of the container's (an explicit ``fps`` was given)."""
        self.max_frames: int | None = max_frames
        """Stop after this many frames."""

    def frames(self, with_depth: bool = False) -> Iterator[Frame]:
        """Yield the frames (videos have no depth; ``with_depth`` is ignored)."""
        self.skipped = 0
        path = self.info.path
        cap = cv2.VideoCapture(str(path))
        if not cap.isOpened():
            raise InputError("cannot open the video any more", path=path)
        try:
            previous = -1.0
            index = 0
            while self.max_frames is None or index < self.max_frames:
                ok, image = cap.read()
                if not ok or image is None:
                    break
                if image.ndim == 3:
                    image = cv2.cvtColor(
                        image, cv2.COLOR_BGRA2GRAY if image.shape[2] == 4 else cv2.COLOR_BGR2GRAY
                    )
                name = f"{path}#{index}"
                check_size(self.info.camera, image.shape[1], image.shape[0], name)
                t = index / self.fps
                if not self.use_fps:
                    msec = cap.get(cv2.CAP_PROP_POS_MSEC)
                    if msec / 1000.0 > previous:
                        t = msec / 1000.0
                    elif t <= previous:
                        raise InputError(f"frame {index}: timestamp does not increase", path=path)
                previous = t
                yield Frame(index, t, image, name, None)
                index += 1
        finally:
            cap.release()


def open_video(path: Path, camera: Camera | None, fps: float | None, max_frames: int | None) -> VideoSequence:
    """A video file read with OpenCV; timestamps from the container, or ``k / fps`` when ``fps`` is given."""
    cap = cv2.VideoCapture(str(path))
    try:
        if not cap.isOpened():
            raise InputError(
                "cannot open video (corrupt file or a codec OpenCV's FFmpeg cannot decode)", path=path
            )
        count = int(cap.get(cv2.CAP_PROP_FRAME_COUNT))
        container_fps = float(cap.get(cv2.CAP_PROP_FPS) or 0.0)
        ok, image = cap.read()
        if not ok or image is None:
            raise InputError("video has no readable frames", path=path)
        height, width = image.shape[:2]
    finally:
        cap.release()
    camera = _need_camera(camera, path, "a video")
    check_size(camera, width, height, path)
    rate = fps or camera.fps or (container_fps if container_fps > 0 else None)
    if rate is None:
        raise InputError("the video does not say its frame rate: pass --fps F", path=path)
    if count <= 0:
        count = 0
        log.warning("%s: the container gives no frame count", path)
    if max_frames is not None:
        count = min(count, max_frames) if count else max_frames
    info = SequenceInfo(path.stem, "video", path, camera, count, False, None)
    log.info("video %s: %dx%d, about %d frames, %g fps", path, width, height, count, rate)
    return VideoSequence(info, float(rate), fps is not None, max_frames)
