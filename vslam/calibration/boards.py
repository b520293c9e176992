"""Calibration boards: the ``--board`` spec, the board's 3-D corner points, and synthetic renders for tests.

Board specs (``COLSxROWS`` counts *inner corners* of a chessboard and *squares* of a ChArUco board)::

    chessboard:9x6:0.025
    charuco:7x5:0.04:0.03:DICT_5X5_100

Board coordinates: metres, z = 0 on the board, x along the columns, y along the rows. A chessboard's
origin is its first inner corner; a ChArUco board's origin is the outer corner of its first square
(OpenCV's convention), so its first inner corner is at ``(square, square)``.
"""

from __future__ import annotations

import re
from dataclasses import dataclass

import cv2
import numpy as np

from vslam.camera import Camera
from vslam.errors import InputError

KINDS = ("chessboard", "charuco")
_SIZE = re.compile(r"^(\d+)[xX](\d+)$")


@dataclass(frozen=True)
class BoardSpec:
    """A calibration board (immutable)."""

    kind: str
    """``"chessboard"`` or ``"charuco"``."""
    cols: int
    """Chessboard: inner corners per row. ChArUco: squares per row."""
    rows: int
    """Chessboard: inner corners per column. ChArUco: squares per column."""
    square_m: float
    """Side of one square, metres."""
    marker_m: float = 0.0
    """ChArUco only: side of one ArUco marker, metres."""
    dictionary: str = ""
    """ChArUco only: OpenCV predefined dictionary name, e.g. ``DICT_5X5_100``."""
    legacy: bool = False
    """ChArUco only: the pre-OpenCV-4.6 layout (even-row boards printed before 4.6)."""

    @property
    def corner_grid(self) -> tuple[int, int]:
        """``(cols, rows)`` of the inner-corner grid."""
        if self.kind == "chessboard":
            return (self.cols, self.rows)
        return (self.cols - 1, self.rows - 1)

    @property
    def n_corners(self) -> int:
        """Number of inner corners of the full board."""
        c, r = self.corner_grid
        return c * r

    def describe(self) -> str:
        """A short human description, e.g. ``chessboard 9x6 inner corners, 25 mm squares``."""
        if self.kind == "chessboard":
            return f"chessboard {self.cols}x{self.rows} inner corners, {self.square_m * 1000:g} mm squares"
        return (f"ChArUco {self.cols}x{self.rows} squares, {self.square_m * 1000:g} mm squares, "
                f"{self.marker_m * 1000:g} mm markers, {self.dictionary}{' (legacy)' if self.legacy else ''}")


def parse_board(text: str, legacy: bool = False) -> BoardSpec:
    """A :class:`BoardSpec` from ``--board`` text; a malformed spec raises :class:`InputError`."""
    parts = text.strip().split(":")
    usage = ("expected chessboard:COLSxROWS:SQUARE_M or charuco:COLSxROWS:SQUARE_M:MARKER_M:DICT, "
             f"got '{text}'")
    kind = parts[0].lower()
    if kind not in KINDS:
        raise InputError(f"--board: unknown board type '{parts[0]}'; {usage}")
    want = 3 if kind == "chessboard" else 5
    if len(parts) != want:
        raise InputError(f"--board: {usage}")
    m = _SIZE.match(parts[1])
    if not m:
        raise InputError(f"--board: bad size '{parts[1]}' (COLSxROWS, e.g. 9x6); {usage}")
    cols, rows = int(m.group(1)), int(m.group(2))
    try:
        square = float(parts[2])
        marker = float(parts[3]) if kind == "charuco" else 0.0
    except ValueError:
        raise InputError(f"--board: square and marker sizes must be numbers in metres; {usage}") from None
    if square <= 0 or (kind == "charuco" and not 0 < marker < square):
        raise InputError("--board: sizes must be positive and a marker smaller than a square")
    if kind == "chessboard":
        if cols < 2 or rows < 2:
            raise InputError("--board: a chessboard needs at least 2x2 inner corners")
        return BoardSpec("chessboard", cols, rows, square)
    if cols < 3 or rows < 3:
        raise InputError("--board: a ChArUco board needs at least 3x3 squares")
    dict_name = parts[4].upper()
    if not dict_name.startswith("DICT_"):
        dict_name = "DICT_" + dict_name
    if not hasattr(cv2.aruco, dict_name):
        raise InputError(f"--board: unknown ArUco dictionary '{parts[4]}' (e.g. DICT_4X4_50, DICT_5X5_100)")
    spec = BoardSpec("charuco", cols, rows, square, marker, dict_name, legacy)
    needed = (cols * rows) // 2
    size = cv2.aruco.getPredefinedDictionary(getattr(cv2.aruco, dict_name)).bytesList.shape[0]
    if size < needed:
        raise InputError(f"--board: {dict_name} has {size} markers, a {cols}x{rows} board needs {needed}")
    return spec


def charuco_board(spec: BoardSpec) -> cv2.aruco.CharucoBoard:
    """The OpenCV ``CharucoBoard`` of a ChArUco spec (legacy pattern applied)."""
    if spec.kind != "charuco":
        raise ValueError("not a ChArUco board")
    dictionary = cv2.aruco.getPredefinedDictionary(getattr(cv2.aruco, spec.dictionary))
    board = cv2.aruco.CharucoBoard((spec.cols, spec.rows), spec.square_m, spec.marker_m, dictionary)
    board.setLegacyPattern(spec.legacy)
    return board


def object_points(spec: BoardSpec) -> np.ndarray:
    """The board's inner corners ``(N, 3)`` in metres, in detection order (row-major, x fastest)."""
    if spec.kind == "charuco":
        return np.asarray(charuco_board(spec).getChessboardCorners(), dtype=np.float64).reshape(-1, 3)
    c, r = spec.corner_grid
    grid = np.mgrid[0:c, 0:r].T.reshape(-1, 2) * spec.square_m
    return np.column_stack([grid, np.zeros(len(grid))])


# ------------------------------------------------------------------------------------------ synthetic renders
@dataclass(frozen=True)
class BoardTexture:
    """A flat image of a board and where board coordinates land on it."""

    image: np.ndarray
    """Grey image (uint8) of the board with a white margin."""
    px_per_m: float
    """Texture pixels per metre."""
    origin_px: tuple[float, float]
    """Texture pixel coordinates of the board-frame origin."""


def board_texture(spec: BoardSpec, px_per_square: int = 80) -> BoardTexture:
    """A flat image of the board (for synthetic test renders), with a one-square white margin."""
    margin = px_per_square
    ppm = px_per_square / spec.square_m
    if spec.kind == "charuco":
        w, h = spec.cols * px_per_square + 2 * margin, spec.rows * px_per_square + 2 * margin
        img = charuco_board(spec).generateImage((w, h), marginSize=margin, borderBits=1)
        return BoardTexture(img, ppm, (margin - 0.5, margin - 0.5))
    nx, ny = spec.cols + 1, spec.rows + 1  # squares
    img = np.full((ny * px_per_square + 2 * margin, nx * px_per_square + 2 * margin), 255, np.uint8)
    for j in range(ny):
        for i in range(nx):
            if (i + j) % 2 == 0:
                y0, x0 = margin + j * px_per_square, margin + i * px_per_square
                img[y0:y0 + px_per_square, x0:x0 + px_per_square] = 0
    origin = margin + px_per_square - 0.5
    return BoardTexture(img, ppm, (origin, origin))


def _ray_map(cam: Camera, step: int) -> np.ndarray:
    """Unit rays ``(H*W, 3)`` of every pixel: exact on a grid every ``step`` pixels, bilinear in between."""
    gu = np.arange(0, cam.width + step, step, dtype=np.float64)
    gv = np.arange(0, cam.height + step, step, dtype=np.float64)
    u, v = np.meshgrid(gu, gv)
    coarse = cam.unproject(np.column_stack([u.ravel(), v.ravel()])).reshape(len(gv), len(gu), 3)
    mu, mv = np.meshgrid(np.arange(cam.width, dtype=np.float32) / step,
                         np.arange(cam.height, dtype=np.float32) / step)
    fine = cv2.remap(coarse.astype(np.float32), mu, mv, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)
    fine = fine.reshape(-1, 3).astype(np.float64)
    return fine / np.linalg.norm(fine, axis=1, keepdims=True)


def render_view(texture: BoardTexture, camera: Camera, cam_from_board: np.ndarray, supersample: int = 2,
                background: int = 128) -> np.ndarray:
    """A synthetic grey image of the board seen by ``camera`` at pose ``cam_from_board`` (4x4).

    Every output pixel is back-projected through the camera model (so distortion and fisheye are exact),
    intersected with the board plane and sampled from the texture; ``supersample`` x ``supersample``
    samples per pixel are averaged to anti-alias the edges.
    """
    cam = camera.scaled(supersample) if supersample > 1 else camera
    rays = _ray_map(cam, step=4)
    rot, t = cam_from_board[:3, :3], cam_from_board[:3, 3]
    origin = -rot.T @ t
    dirs = rays @ rot  # R^T d for every ray
    with np.errstate(divide="ignore", invalid="ignore"):
        s = -origin[2] / dirs[:, 2]
    hit = origin[None, :2] + s[:, None] * dirs[:, :2]
    valid = np.isfinite(s) & (s > 0)
    ox, oy = texture.origin_px
    map_x = np.where(valid, ox + hit[:, 0] * texture.px_per_m, -1e6).astype(np.float32)
    map_y = np.where(valid, oy + hit[:, 1] * texture.px_per_m, -1e6).astype(np.float32)
    out = cv2.remap(texture.image, map_x.reshape(cam.height, cam.width), map_y.reshape(cam.height, cam.width),
                    cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT,
                    borderValue=background)
    if supersample > 1:
        out = cv2.resize(out, (camera.width, camera.height), interpolation=cv2.INTER_AREA)
    return out
