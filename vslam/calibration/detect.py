"""Board detection: chessboard corners (sub-pixel) and ChArUco corners through OpenCV's objdetect API.

Chessboards: ``cv2.findChessboardCorners`` with adaptive threshold, normalisation and the fast check (which
rejects board-less images quickly), then ``cv2.cornerSubPix`` with a window sized from the corner spacing (so
that it never reaches a neighbouring corner). When the classic detector fails, the sector-based detector
``cv2.findChessboardCornersSB`` gets a second try (its corners are refined by cornerSubPix too: on
a synthetic fisheye render that took them from 0.20 to 0.14 px RMS of the truth).

ChArUco: ``cv2.aruco.CharucoDetector.detectBoard`` (markers, then interpolated and sub-pixel refined
chessboard corners); a view needs at least 6 corners that are not all on one line.
"""

from __future__ import annotations

import logging
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

from vslam.calibration.boards import BoardSpec, charuco_board, object_points

log = logging.getLogger(__name__)

MIN_CHARUCO_CORNERS = 6
_SUBPIX_CRITERIA = (cv2.TERM_CRITERIA_EPS + cv2.TERM_CRITERIA_COUNT, 40, 0.001)


@dataclass(frozen=True)
class Detection:
    """The board corners found in one image."""

    name: str
    """The image's name (its path as given)."""
    image_points: np.ndarray
    """Corner pixels ``(N, 2)`` float64 (pixel-centre convention)."""
    object_points: np.ndarray
    """The same corners on the board ``(N, 3)`` in metres."""
    ids: np.ndarray
    """Board corner index of every point ``(N,)`` (row-major over the inner-corner grid)."""


@dataclass(frozen=True)
class DetectionSet:
    """Detections of a list of images, with the reason for every image without a usable board."""

    detections: tuple[Detection, ...]
    """Images where the board was found, in input order."""
    rejected: dict[str, str]
    """Image name -> why it is not usable."""
    image_size: tuple[int, int]
    """``(width, height)`` shared by all images (``(0, 0)`` when no image could be read)."""


def _subpix_window(corners: np.ndarray, grid: tuple[int, int]) -> int:
    """Half-size of the cornerSubPix window: 40 % of the smallest neighbour spacing, in [2, 11]."""
    c, r = grid
    pts = corners.reshape(r, c, 2)
    dx = np.linalg.norm(np.diff(pts, axis=1), axis=2).min() if c > 1 else np.inf
    dy = np.linalg.norm(np.diff(pts, axis=0), axis=2).min() if r > 1 else np.inf
    return int(np.clip(0.4 * min(dx, dy), 2, 11))


def detect_chessboard(gray: np.ndarray, spec: BoardSpec, subpix_window: int = 0) -> np.ndarray | None:
    """Sub-pixel inner corners ``(N, 2)`` of a chessboard in a grey image, or ``None`` when not found.

    ``subpix_window`` is the cornerSubPix half-window in pixels; 0 sizes it from the corner spacing (OpenCV's
    calibration sample uses a fixed 11, which biases corners when squares are smaller than ~25 px).
    """
    grid = spec.corner_grid
    flags = cv2.CALIB_CB_ADAPTIVE_THRESH | cv2.CALIB_CB_NORMALIZE_IMAGE | cv2.CALIB_CB_FAST_CHECK
    ok, corners = cv2.findChessboardCorners(gray, grid, flags=flags)
    if not ok:
        sb_flags = cv2.CALIB_CB_NORMALIZE_IMAGE | cv2.CALIB_CB_EXHAUSTIVE | cv2.CALIB_CB_ACCURACY
        ok, corners = cv2.findChessboardCornersSB(gray, grid, flags=sb_flags)
        if not ok:
            return None
        log.debug("chessboard found by the sector-based detector")
    win = subpix_window or _subpix_window(corners.reshape(-1, 2), grid)
    corners = cv2.cornerSubPix(gray, corners.astype(np.float32), (win, win), (-1, -1), _SUBPIX_CRITERIA)
    return corners.reshape(-1, 2).astype(np.float64)


class CharucoFinder:
    """A reusable ChArUco detector for one board spec."""

    def __init__(self, spec: BoardSpec) -> None:
        self.spec = spec
        self.board = charuco_board(spec)
        params = cv2.aruco.CharucoParameters()
        params.tryRefineMarkers = True
        self.detector = cv2.aruco.CharucoDetector(self.board, params)
        self.object_points = object_points(spec)

    def detect(self, gray: np.ndarray) -> tuple[np.ndarray, np.ndarray] | str:
        """``(corners (N, 2), ids (N,))`` or the reason why the view is unusable."""
        corners, ids, _marker_corners, marker_ids = self.detector.detectBoard(gray)
        n_markers = 0 if marker_ids is None else len(marker_ids)
        if ids is None or len(ids) < MIN_CHARUCO_CORNERS:
            got = 0 if ids is None else len(ids)
            return (f"only {got} ChArUco corners found ({n_markers} markers; need at least "
                    f"{MIN_CHARUCO_CORNERS})")
        ids = ids.reshape(-1).astype(np.int64)
        if self.board.checkCharucoCornersCollinear(ids.reshape(-1, 1).astype(np.int32)):
            return f"the {len(ids)} ChArUco corners found are all on one line"
        return corners.reshape(-1, 2).astype(np.float64), ids


def detect_views(paths: Sequence[str | Path], spec: BoardSpec, subpix_window: int = 0) -> DetectionSet:
    """Detect the board in every image; unreadable or board-less images are listed with a reason."""
    detections: list[Detection] = []
    rejected: dict[str, str] = {}
    size: tuple[int, int] | None = None
    finder = CharucoFinder(spec) if spec.kind == "charuco" else None
    full_obj = object_points(spec)
    for p in paths:
        name = str(p)
        gray = cv2.imread(name, cv2.IMREAD_GRAYSCALE)
        if gray is None:
            rejected[name] = "cannot read the image" if Path(name).is_file() else "file not found"
            continue
        this = (int(gray.shape[1]), int(gray.shape[0]))
        if size is None:
            size = this
        elif this != size:
            rejected[name] = f"image is {this[0]}x{this[1]}, the first image is {size[0]}x{size[1]}"
            continue
        if finder is None:
            corners = detect_chessboard(gray, spec, subpix_window)
            if corners is None:
                c, r = spec.corner_grid
                rejected[name] = f"no {c}x{r} chessboard found"
                continue
            ids = np.arange(len(corners))
        else:
            found = finder.detect(gray)
            if isinstance(found, str):
                rejected[name] = found
                continue
            corners, ids = found
        detections.append(Detection(name, corners, full_obj[ids], ids))
        log.debug("%s: %d corners", name, len(corners))
    return DetectionSet(tuple(detections), rejected, size or (0, 0))


def rejection_summary(rejected: dict[str, str], limit: int = 6) -> str:
    """``name: reason; ...`` for the first ``limit`` rejected views, with a count of the rest."""
    items = [f"{Path(k).name}: {v}" for k, v in list(rejected.items())[:limit]]
    if len(rejected) > limit:
        items.append(f"and {len(rejected) - limit} more")
    return "; ".join(items)
