"""Stereo input: keypoint depths from matching the right image of a rectified pair along rows.

A rectified stereo pair is what :mod:`vslam.slam.depth` models RGB-D input as: a right camera at ``x = +b`` (the
baseline, ``Camera.stereo_baseline``) with the left camera's intrinsics and orientation, so a point seen at
``(u, v)`` on the left is at ``(u - d, v)`` on the right, ``d = b * fx / z`` its disparity. Once each left
keypoint that has a right match carries ``z = b * fx / d`` in :attr:`Features.depth`, everything downstream
(landmarks from one frame, the ``u_R`` residual in pose optimization and bundle adjustment, close and far
points, rigid loops) is the RGB-D path unchanged; with an undistorted (rectified) camera ``u - bf / z`` gives
back the measured right column exactly.

The matching follows the idea of ORB-SLAM2's stereo matching (Mur-Artal and Tardos, IEEE T-RO 2017, sec.
III-A), written here from the paper:

1. ORB features of the right image, found by the same extractor as the left's.
2. Candidates: for each left keypoint, the right keypoints whose row band (their row ``±
   SlamConfig.stereo_row_band_px`` times their pyramid scale) holds the left keypoint's row, at most one pyramid
   level apart, with a disparity in ``[0, fx / stereo_min_depth_baselines]``. Rows are bucketed once per frame,
   so the candidates of all left keypoints come out of a few numpy gathers.
3. The candidate of least Hamming distance, if under ``stereo_match_threshold``; a right keypoint keeps only its
   best left keypoint (one-to-one).
4. Sub-pixel refinement on the left keypoint's pyramid level: the left patch (``2 * stereo_sad_radius + 1``
   square) is compared with right patches slid along the row, ``± stereo_sad_search`` level pixels around the
   match, by the sum of absolute differences of the mean-subtracted patches (so an exposure difference between
   the cameras does not count); a parabola through the least SAD and its two neighbours gives the sub-pixel
   offset. A minimum at the end of the search range or an offset beyond a pixel rejects the match, and so does a
   least SAD above ``stereo_sad_outlier_factor`` times the median of the frame's matches.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass, replace

import numpy as np

from vslam.camera import Camera
from vslam.slam import depth as rgbd
from vslam.slam.config import SlamConfig
from vslam.slam.features import Features
from vslam.slam.matching import hamming_pairs

log = logging.getLogger(__name__)

@dataclass(frozen=True)
class StereoMatches:
    """The left-right matches of one rectified pair."""

    left: np.ndarray
    """``(M,)`` int64 indices of the matched left keypoints, increasing."""
    right: np.ndarray
    """``(M,)`` int64 index of each one's right keypoint."""
    u_right: np.ndarray
    """``(M,)`` float64 sub-pixel column of each match in the right image, level-0 pixels."""
    disparity: np.ndarray
    """``(M,)`` float64 ``u_left - u_right``, pixels (positive)."""
    hamming: np.ndarray
    """``(M,)`` int Hamming distance of each match's descriptors."""

    def __len__(self) -> int:
        return len(self.left)


def _empty() -> StereoMatches:
    i = np.zeros(0, np.int64)
    return StereoMatches(i, i.copy(), np.zeros(0), np.zeros(0), np.zeros(0, np.int64))


def _ranges(starts: np.ndarray, counts: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """For ranges ``[starts[i], starts[i] + counts[i])``: ``(owner (T,), value (T,))`` of every element."""
    owner = np.repeat(np.arange(len(starts)), counts)
    first = np.cumsum(counts) - counts
    return owner, np.repeat(starts, counts) + (np.arange(int(counts.sum())) - np.repeat(first, counts))


def max_disparity(camera: Camera, config: SlamConfig) -> float:
    """Largest disparity searched, pixels: that of a point ``stereo_min_depth_baselines`` baselines away."""
    return camera.fx / config.stereo_min_depth_baselines


def row_candidates(left: Features, right: Features, height: int, camera: Camera,
                   config: SlamConfig) -> tuple[np.ndarray, np.ndarray]:
    """All candidate pairs ``(left indices (P,), right indices (P,))``: a right keypoint in the left keypoint's
    row band, at most one pyramid level apart, at a disparity in ``[0, max_disparity]`` (step 2 of the module
    docstring). ``height``: image rows."""
    if len(left) == 0 or len(right) == 0:
        return np.zeros(0, np.int64), np.zeros(0, np.int64)
    band = config.stereo_row_band_px * config.scale_factor ** right.octaves.astype(np.float64)
    v_right = right.pixels[:, 1]
    lo = np.clip(np.floor(v_right - band).astype(np.int64), 0, height - 1)
    hi = np.clip(np.ceil(v_right + band).astype(np.int64), 0, height - 1)
    kp_of, row_of = _ranges(lo, hi - lo + 1)  # (right keypoint, row) for each row of each band
    by_row = np.argsort(row_of, kind="stable")
    bucket = kp_of[by_row]
    starts = np.searchsorted(row_of[by_row], np.arange(height + 1))
    rows = np.clip(np.rint(left.pixels[:, 1]).astype(np.int64), 0, height - 1)
    li, pos = _ranges(starts[rows], starts[rows + 1] - starts[rows])
    rj = bucket[pos]
    d = left.pixels[li, 0] - right.pixels[rj, 0]
    ok = (d >= 0) & (d <= max_disparity(camera, config)) & (np.abs(left.octaves[li] - right.octaves[rj]) <= 1)
    return li[ok], rj[ok]


def best_matches(left: Features, right: Features, li: np.ndarray, rj: np.ndarray,
                 threshold: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Of candidate pairs ``(li, rj)`` ``(P,)``: each left keypoint's least-Hamming candidate under ``threshold``
    (inclusive), then each right keypoint's best left one; ``(left (M,), right (M,), hamming (M,))`` by left."""
    if len(li) == 0:
        return li, rj, np.zeros(0, np.int64)
    ham = hamming_pairs(left.descriptors, right.descriptors, li, rj).astype(np.int64)
    keep = ham <= threshold
    li, rj, ham = li[keep], rj[keep], ham[keep]
    for by_right in (False, True):  # best per left keypoint, then per right keypoint (ties: first candidate)
        key = rj if by_right else li
        order = np.lexsort((ham, key))
        first = np.ones(len(order), dtype=bool)
        first[1:] = key[order][1:] != key[order][:-1]
        sel = order[first]
        li, rj, ham = li[sel], rj[sel], ham[sel]
    order = np.argsort(li, kind="stable")
    return li[order], rj[order], ham[order]


def _stacked(levels: list[np.ndarray]) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """The level images in one flat buffer: ``(buffer, start of each level (L,), widths (L,), heights (L,))``."""
    sizes = np.array([lv.size for lv in levels], np.int64)
    starts = np.concatenate([[0], np.cumsum(sizes)[:-1]])
    widths = np.array([lv.shape[1] for lv in levels], np.int64)
    heights = np.array([lv.shape[0] for lv in levels], np.int64)
    return np.concatenate([lv.ravel() for lv in levels]), starts, widths, heights


def refine(left_levels: list[np.ndarray], right_levels: list[np.ndarray], u_left: np.ndarray, v_left: np.ndarray,
           u_right: np.ndarray, octaves: np.ndarray, config: SlamConfig) -> tuple[np.ndarray, np.ndarray]:
    """Sub-pixel right columns (step 4 of the module docstring): ``(u_right (M,) level-0 pixels, NaN where
    rejected; least SAD (M,), NaN where rejected)`` for matches at left ``(u_left, v_left)`` and right column
    ``u_right`` (level-0 pixels, ``(M,)`` each) on pyramid levels ``octaves`` ``(M,)``. The two pyramids have
    the same level sizes (images of one size)."""
    w, search = config.stereo_sad_radius, config.stereo_sad_search
    side = 2 * w + 1
    out_u = np.full(len(u_left), np.nan)
    out_sad = np.full(len(u_left), np.nan)
    n_levels = min(len(left_levels), len(right_levels))
    at = np.flatnonzero(octaves < n_levels)
    if len(at) == 0:
        return out_u, out_sad
    flat_l, starts, widths, heights = _stacked(left_levels[:n_levels])
    flat_r = np.concatenate([lv.ravel() for lv in right_levels[:n_levels]])
    lv = octaves[at]
    s = config.scale_factor ** lv.astype(np.float64)
    ul, vl, ur = (np.rint(x[at] / s).astype(np.int64) for x in (u_left, v_left, u_right))
    wd, h = widths[lv], heights[lv]
    inside = ((vl - w >= 0) & (vl + w < h) & (ul - w >= 0) & (ul + w < wd)
              & (ur - w - search >= 0) & (ur + w + search < wd))
    at, lv, s, ul, vl, ur, wd = at[inside], lv[inside], s[inside], ul[inside], vl[inside], ur[inside], wd[inside]
    if len(at) == 0:
        return out_u, out_sad
    offsets = np.arange(-w, w + 1)
    strip = np.arange(-w - search, w + search + 1)
    row_step = offsets[None, :, None] * wd[:, None, None]
    base = starts[lv] + vl * wd
    patch = flat_l[(base + ul)[:, None, None] + row_step + offsets[None, None, :]].astype(np.float32)
    band = flat_r[(base + ur)[:, None, None] + row_step + strip[None, None, :]].astype(np.float32)
    patch -= patch.mean(axis=(1, 2), keepdims=True)  # (P, side, side), zero mean
    cols = np.zeros((len(at), band.shape[2] + 1), np.float32)
    np.cumsum(band.sum(axis=1), axis=1, out=cols[:, 1:])
    means = (cols[:, side:] - cols[:, :-side]) / np.float32(side * side)  # (P, 2 search + 1) window means
    sad = np.empty((len(at), 2 * search + 1), np.float32)
    diff = np.empty_like(patch)
    for k in range(2 * search + 1):  # zero-mean SAD of the right window k level pixels from the strip's start
        np.subtract(band[:, :, k:k + side], patch, out=diff)
        diff -= means[:, k, None, None]
        np.abs(diff, out=diff)
        sad[:, k] = diff.sum(axis=(1, 2))
    sad64 = sad.astype(np.float64)
    best = np.argmin(sad64, axis=1)
    interior = (best > 0) & (best < 2 * search)
    k = np.clip(best, 1, 2 * search - 1)
    rows = np.arange(len(at))
    d1, d2, d3 = sad64[rows, k - 1], sad64[rows, k], sad64[rows, k + 1]
    curvature = d1 + d3 - 2.0 * d2
    with np.errstate(divide="ignore", invalid="ignore"):
        delta = np.where(curvature > 0, (d1 - d3) / (2.0 * curvature), np.nan)
    good = interior & (np.abs(delta) <= 1.0)
    out_u[at[good]] = s[good] * (ur[good] + (k[good] - search) + delta[good])
    out_sad[at[good]] = d2[good]
    return out_u, out_sad


def match_stereo(left: Features, left_levels: list[np.ndarray], right: Features,
                 right_levels: list[np.ndarray], camera: Camera, config: SlamConfig) -> StereoMatches:
    """The matches of a rectified pair's left and right features (with the pyramids they were extracted on,
    finest first): the module docstring's steps 2-4."""
    height = left_levels[0].shape[0]
    li, rj = row_candidates(left, right, height, camera, config)
    li, rj, ham = best_matches(left, right, li, rj, config.stereo_match_threshold)
    if len(li) == 0:
        return _empty()
    u_left = left.pixels[li, 0]
    u_r, sad = refine(left_levels, right_levels, u_left, left.pixels[li, 1], right.pixels[rj, 0],
                      left.octaves[li], config)
    disparity = u_left - u_r
    ok = np.isfinite(u_r) & (disparity > 0) & (disparity <= max_disparity(camera, config))
    if ok.any():
        ok &= sad <= config.stereo_sad_outlier_factor * np.median(sad[ok])
    return StereoMatches(li[ok], rj[ok], u_r[ok], disparity[ok], ham[ok])


def stereo_depths(matches: StereoMatches, n: int, camera: Camera) -> np.ndarray:
    """Depth ``(n,)`` float64 metres of the ``n`` left keypoints (``bf / disparity``), 0 where unmatched."""
    z = np.zeros(n)
    z[matches.left] = rgbd.bf(camera) / matches.disparity
    return z


def with_stereo(left: Features, left_levels: list[np.ndarray], right: Features, right_levels: list[np.ndarray],
                camera: Camera, config: SlamConfig) -> Features:
    """The left features with :attr:`Features.depth` from their stereo matches (0: unmatched)."""
    matches = match_stereo(left, left_levels, right, right_levels, camera, config)
    log.debug("stereo: %d of %d left keypoints matched", len(matches), len(left))
    return replace(left, depth=stereo_depths(matches, len(left), camera))
