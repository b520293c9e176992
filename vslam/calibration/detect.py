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


def _x_corner_score(gray: np.ndarray, pt: np.ndarray, radius: float) -> float | None:
    """How much ``pt`` looks like a chessboard X-corner, from samples on a circle around it.

    ``None`` when the circle leaves the image.

    An X-corner is point-symmetric (opposite sectors alike: correlation with the half-turned samples near +1)
    and flips under a quarter turn (correlation near -1); the score is the first minus the second, up to 2.
    """
    h, w = gray.shape
    ang = np.linspace(0, 2 * np.pi, 48, endpoint=False)
    xs, ys = pt[0] + radius * np.cos(ang), pt[1] + radius * np.sin(ang)
    if xs.min() < 0 or ys.min() < 0 or xs.max() > w - 1 or ys.max() > h - 1:
        return None
    vals = gray[np.round(ys).astype(int), np.round(xs).astype(int)].astype(float)
    if vals.max() - vals.min() < 20:
        return 0.0
    half = float(np.corrcoef(vals, np.roll(vals, len(vals) // 2))[0, 1])
    quarter = float(np.corrcoef(vals, np.roll(vals, len(vals) // 4))[0, 1])
    return half - quarter


def _grid_continues(gray: np.ndarray, corners: np.ndarray, grid: tuple[int, int]) -> str | None:
    """The edge (left/right/top/bottom) beyond which the found grid continues with more X-corners, if any.

    Both OpenCV detectors accept a part of a bigger board, so a wrong ``--board`` size would pass silently.
    One step past a real board's outermost inner corners lies the board's outer edge, past a partial board
    another row of X-corners. The threshold (median score 1.3) was set on the real sets in ../shared/data:
    no correct board is refused, most (not all) wrong sizes are.
    """
    c, r = grid
    pts = corners.reshape(r, c, 2)
    edges = {"left": pts[:, :3][:, ::-1], "right": pts[:, -3:], "top": pts[:3][::-1].transpose(1, 0, 2),
             "bottom": pts[-3:].transpose(1, 0, 2)}
    for name, seq in edges.items():  # seq: (n, k, 2), the last k points along the row/column, outermost last
        if seq.shape[1] < 2:
            continue
        if seq.shape[1] >= 3:
            nxt = 3 * seq[:, -1] - 3 * seq[:, -2] + seq[:, -3]
        else:
            nxt = 2 * seq[:, -1] - seq[:, -2]
        spacing = np.linalg.norm(seq[:, -1] - seq[:, -2], axis=1)
        scores = [_x_corner_score(gray, p, 0.3 * d) for p, d in zip(nxt, spacing, strict=True)]
        seen = [v for v in scores if v is not None]
        if len(seen) >= 2 and float(np.median(seen)) > 1.3:
            return name
    return None


def detect_chessboard(gray: np.ndarray, spec: BoardSpec, subpix_window: int = 0,
                      fallback: str = "full") -> np.ndarray | str:
    """Sub-pixel inner corners ``(N, 2)`` of a chessboard in a grey image, or why none was accepted.

    ``subpix_window`` is the cornerSubPix half-window in pixels; 0 sizes it from the corner spacing (OpenCV's
    calibration sample uses a fixed 11, which biases corners when squares are smaller than ~25 px).
    ``fallback``: when the classic detector fails, the sector-based one is tried: ``"full"`` (exhaustive and
    accurate: 0.3-1 s on a board-less 640x512 frame), ``"quick"`` (normalised image only: 0.05-0.2 s there;
    what sequences use) or ``"off"``.
    """
    grid = spec.corner_grid
    flags = cv2.CALIB_CB_ADAPTIVE_THRESH | cv2.CALIB_CB_NORMALIZE_IMAGE | cv2.CALIB_CB_FAST_CHECK
    ok, corners = cv2.findChessboardCorners(gray, grid, flags=flags)
    if not ok and fallback == "off":
        return f"no {grid[0]}x{grid[1]} chessboard found"
    if not ok:
        sb_flags = cv2.CALIB_CB_NORMALIZE_IMAGE
        if fallback != "quick":
            sb_flags |= cv2.CALIB_CB_EXHAUSTIVE | cv2.CALIB_CB_ACCURACY
        ok, corners = cv2.findChessboardCornersSB(gray, grid, flags=sb_flags)
        if not ok:
            return f"no {grid[0]}x{grid[1]} chessboard found"
        log.debug("chessboard found by the sector-based detector")
    bigger = _grid_continues(gray, corners.reshape(-1, 2), grid)
    if bigger:
        return (f"the board has more than {grid[0]}x{grid[1]} inner corners (the grid continues at the "
                f"{bigger} edge); check --board")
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
            found_cb = detect_chessboard(gray, spec, subpix_window)
            if isinstance(found_cb, str):
                rejected[name] = found_cb
                continue
            corners, ids = found_cb, np.arange(len(found_cb))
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
