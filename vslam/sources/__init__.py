"""Input sequences: image folders, videos, TUM RGB-D, EuRoC MAV and KITTI odometry, behind one function.

:func:`open_sequence` detects the layout from the path, finds the camera and the timestamps, attaches the
dataset's ground truth, and returns a lazily read :class:`Sequence` of gray :class:`Frame` objects.

Layouts, checked in this order:

* ``video``: a file with a video extension (``.mp4``, ``.avi``, ...), read with OpenCV.
* ``tum``: a folder with ``rgb.txt`` and ``rgb/`` (:mod:`vslam.sources.tum`).
* ``euroc``: a ``mav0`` folder or a folder containing one (:mod:`vslam.sources.euroc`).
* ``kitti``: a folder with ``image_0/`` (plus ``times.txt`` and ``calib.txt``; :mod:`vslam.sources.kitti`).
* ``images``: any other folder: its image files in natural order (``img2`` before ``img10``).

The modules, one per layout: :mod:`.base` (shared types), :mod:`.images` (folders and videos), :mod:`.tum`,
:mod:`.euroc`, :mod:`.kitti`. :mod:`.edit` plays an opened sequence reversed, as a palindrome, with a jump back or
a blackout (:func:`edit_sequence`, :class:`SequenceEdit`).
"""

from __future__ import annotations

import logging
from pathlib import Path

from vslam.camera import Camera
from vslam.errors import InputError
from vslam.sources.base import (
    IMAGE_EXTENSIONS,
    LAYOUTS,
    VIDEO_EXTENSIONS,
    FileSequence,
    Frame,
    Layout,
    Sequence,
    SequenceInfo,
    natural_key,
)
from vslam.sources.edit import EditedSequence, SequenceEdit, edit_sequence
from vslam.sources.euroc import euroc_root, open_euroc
from vslam.sources.images import VideoSequence, open_image_folder, open_video
from vslam.sources.kitti import is_kitti, open_kitti
from vslam.sources.tum import is_tum, open_tum

__all__ = [
    "LAYOUTS",
    "EditedSequence",
    "FileSequence",
    "Frame",
    "Layout",
    "Sequence",
    "SequenceEdit",
    "SequenceInfo",
    "VideoSequence",
    "detect_layout",
    "edit_sequence",
    "natural_key",
    "open_sequence",
]

log = logging.getLogger(__name__)


def detect_layout(path: str | Path) -> Layout:
    """The layout of ``path`` (see the module docstring); InputError for a missing or unusable path."""
    p = Path(path)
    if not p.exists():
        raise InputError("no such file or folder", path=p)
    if p.is_file():
        suffix = p.suffix.lower()
        if suffix in VIDEO_EXTENSIONS:
            return "video"
        if suffix in IMAGE_EXTENSIONS:
            raise InputError("is a single image: pass the folder that holds the images", path=p)
        raise InputError(
            f"not a video file (known extensions: {', '.join(VIDEO_EXTENSIONS)}) and not a folder", path=p
        )
    if is_tum(p):
        return "tum"
    if euroc_root(p) is not None:
        return "euroc"
    if is_kitti(p):
        return "kitti"
    sequences = p / "sequences"
    if sequences.is_dir() and any(is_kitti(q) for q in sequences.iterdir() if q.is_dir()):
        raise InputError("is a KITTI odometry root: pass one sequence folder, e.g. sequences/00", path=p)
    return "images"


def open_sequence(
    path: str | Path,
    camera: Camera | None = None,
    fps: float | None = None,
    max_frames: int | None = None,
    with_depth: bool = False,
    stereo: bool = False,
) -> Sequence:
    """Open an image folder, a video or a dataset sequence.

    Args:
        path: the folder or video file; the layout is detected from it.
        camera: the camera to use; overrides the dataset's own calibration. Required for image folders and
            videos.
        fps: frame rate for image folders (frame ``k`` at ``k / fps``) and videos (overrides the container's
            timestamps); takes precedence over ``camera.fps``. Datasets with timestamps ignore it (warning).
        max_frames: read only the first ``max_frames`` frames.
        with_depth: make plain iteration load depth images (TUM RGB-D); ``Sequence.frames`` can ask per pass.
        stereo: open a KITTI sequence or an EuRoC folder as a rectified stereo pair (:mod:`vslam.sources.stereo`):
            the camera is the rectified left one, and frames carry the right image.

    Raises:
        InputError: a missing path, an empty folder, no images, a missing or bad dataset file (named, with its
            line), timestamps that do not increase, no camera, no frame rate, an image size that differs from
            the camera's.
    """
    p = Path(path).expanduser()
    layout = detect_layout(p)
    p = p.resolve()
    if max_frames is not None and max_frames <= 0:
        raise InputError(f"max_frames must be positive, got {max_frames}")
    if fps is not None and not fps > 0:
        raise InputError(f"fps must be positive, got {fps}")
    if stereo and layout not in ("euroc", "kitti"):
        raise InputError(f"--mode stereo needs a KITTI sequence with image_1/ or an EuRoC mav0 with cam0 and cam1 "
                         f"(this is a {layout} {'file' if layout == 'video' else 'folder'})", path=p)
    sequence: Sequence
    if layout == "video":
        sequence = open_video(p, camera, fps, max_frames)
    elif layout == "tum":
        sequence = open_tum(p, camera, fps, max_frames, with_depth)
    elif layout == "euroc":
        sequence = open_euroc(p, camera, fps, max_frames, with_depth, stereo)
    elif layout == "kitti":
        sequence = open_kitti(p, camera, fps, max_frames, with_depth, stereo)
    else:
        sequence = open_image_folder(p, camera, fps, max_frames, with_depth)
    log.info("opened %r", sequence)
    return sequence
