"""Sharpness of a board view, measured at its detected corners: the width of the board's edges in pixels.

Every pair of neighbouring inner corners of a chessboard (or of a ChArUco board) lies on the edge between a
dark and a light square. Across the middle of that segment the intensity steps from one square's grey level to
the other's; the step's *edge width* is ``contrast / steepest slope`` of the profile (pixels). A box blur of
length ``L`` across the edge makes a ramp of width ``L``, a Gaussian blur of deviation ``s`` one of
``s * sqrt(2 pi) ~ 2.5 s``; a sharp edge of a real camera is 1-2 px wide.

Motion blur widens only the edges that it crosses: a motion along the board's rows leaves the edges along the
rows sharp. So the widths of the two edge families (segments along the rows, along the columns) are taken
separately, the median of each, and the view's edge width is the larger of the two medians.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from vslam.calibration.boards import BoardSpec


@dataclass(frozen=True)
class Sharpness:
    """Edge widths of one view."""

    width_px: float
    """The view's edge width: the larger of the two families' median widths, pixels."""
    rows_px: float
    """Median width across the segments between neighbours along a row, pixels (nan when none)."""
    cols_px: float
    """Median width across the segments between neighbours along a column, pixels (nan when none)."""
    segments: int
    """Number of segments measured."""


def _segments(ids: np.ndarray, grid: tuple[int, int]) -> tuple[np.ndarray, np.ndarray]:
    """Index pairs ``(a, b)`` into ``ids`` of neighbours along a row and along a column."""
    c, _ = grid
    pos = {int(i): k for k, i in enumerate(ids)}
    rows, cols = [], []
    for k, i in enumerate(ids):
        i = int(i)
        if (i % c) + 1 < c and i + 1 in pos:
            rows.append((k, pos[i + 1]))
        if i + c in pos:
            cols.append((k, pos[i + c]))
    return np.array(rows, dtype=int).reshape(-1, 2), np.array(cols, dtype=int).reshape(-1, 2)


def edge_widths(gray: np.ndarray, a: np.ndarray, b: np.ndarray, reach: float = 0.4,
                step: float = 0.25) -> np.ndarray:
    """Edge width (pixels) across the middle of every segment ``a[i] -> b[i]`` (``(N, 2)`` pixels each).

    The profile runs along the segment's normal over ``+- reach x`` the segment length (at least 3 px);
    its contrast is the difference of the means of its outer fifths, its slope a central difference over
    one pixel. Segments with a contrast under 10 grey levels give nan.
    """
    if len(a) == 0:
        return np.zeros(0)
    d = b - a
    length = np.linalg.norm(d, axis=1)
    u = d / np.maximum(length, 1e-9)[:, None]
    n = np.column_stack([-u[:, 1], u[:, 0]])
    mid = 0.5 * (a + b)
    half = np.maximum(reach * length, 3.0)
    s = np.linspace(-1.0, 1.0, 2 * int(np.ceil(half.max() / step)) + 1)  # in units of half
    pts = mid[:, None, :] + (s[None, :, None] * half[:, None, None]) * n[:, None, :]
    img = gray.astype(np.float32)
    prof = cv2.remap(img, pts[..., 0].astype(np.float32), pts[..., 1].astype(np.float32), cv2.INTER_LINEAR,
                     borderMode=cv2.BORDER_REPLICATE).astype(np.float64)
    ds = (s[1] - s[0]) * half  # sample spacing, pixels, per segment
    k = np.maximum(np.round(0.5 / ds).astype(int), 1)  # half a pixel in samples
    widths = np.full(len(a), np.nan)
    m = prof.shape[1]
    fifth = max(m // 5, 1)
    for i in range(len(a)):
        p = prof[i]
        contrast = abs(p[:fifth].mean() - p[-fifth:].mean())
        if contrast < 10:
            continue
        ki = int(k[i])
        slope = np.abs(p[2 * ki:] - p[:-2 * ki]) / (2 * ki * ds[i])
        widths[i] = contrast / max(float(slope.max()), 1e-9)
    return widths


def view_sharpness(gray: np.ndarray, corners: np.ndarray, ids: np.ndarray, spec: BoardSpec) -> Sharpness:
    """The edge widths of a view from its detected corners ``(N, 2)`` and their board ids ``(N,)``."""
    rows, cols = _segments(ids, spec.corner_grid)
    reach = 0.4
    if spec.kind == "charuco":  # stay in the white margin around a marker
        reach = max(0.45 * (1.0 - spec.marker_m / spec.square_m), 0.1)
    wr = edge_widths(gray, corners[rows[:, 0]], corners[rows[:, 1]], reach) if len(rows) else np.zeros(0)
    wc = edge_widths(gray, corners[cols[:, 0]], corners[cols[:, 1]], reach) if len(cols) else np.zeros(0)
    mr = float(np.nanmedian(wr)) if np.isfinite(wr).any() else float("nan")
    mc = float(np.nanmedian(wc)) if np.isfinite(wc).any() else float("nan")
    both = [v for v in (mr, mc) if np.isfinite(v)]
    return Sharpness(max(both) if both else float("inf"), mr, mc, int(len(rows) + len(cols)))
