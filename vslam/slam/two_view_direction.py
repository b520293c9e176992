"""How well two views determine the direction of the camera's translation.

A pair of frames whose matches are all far away (a road scene whose near ground moved too fast to be matched) or
cluster near one image row constrains the translation direction only weakly: a translation sideways with a small
rotation about the vertical axis explains the flow of distant points almost as well as the true forward motion.
The essential matrix's RANSAC then returns whichever local optimum it samples first, and independent RANSAC runs
tend to agree on it, so their consensus says nothing. An initial map built on such a pose is wrong in a way that
tracking never undoes (the car drives "sideways", the error in heading grows each frame).

:func:`direction_profile` measures it directly: from translation directions spread over the sphere, each with the
chosen pose's rotation, it descends to the nearest local optimum of the Sampson error (a few robust Gauss-Newton
steps on rotation and direction, all starts at once) and scores each optimum with the truncated chi-square score
of :mod:`vslam.slam.two_view`. The chosen pose is kept when every optimum far from its direction scores worse
(:meth:`DirectionProfile.margin_per_match`): otherwise RANSAC stopped in the wrong basin, or the matches hardly
determine the direction. Descending, rather than scoring the lattice's directions as they are, matters for a
well-determined pair: its score peak is narrower than the lattice's spacing.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from vslam.slam.geometry import CHI2_1DOF
from vslam.slam.two_view import epipolar_scores

FIT_MATCHES = 300
"""Matches the descent uses at most (evenly spread over the list); the scores count every match."""

N_DIRECTIONS = 200
"""Directions of the sphere's Fibonacci lattice (half of them are tried: a translation and its opposite have the
same epipolar geometry): about 13 degrees apart; each start descends to its local optimum."""


def hemisphere(n: int = N_DIRECTIONS) -> np.ndarray:
    """``(n // 2, 3)`` unit vectors of a Fibonacci lattice of ``n`` points, those with ``z <= 0``."""
    k = np.arange(n) + 0.5
    polar = np.arccos(1.0 - 2.0 * k / n)
    azimuth = np.pi * (1.0 + 5.0**0.5) * k
    d = np.c_[np.cos(azimuth) * np.sin(polar), np.sin(azimuth) * np.sin(polar), np.cos(polar)]
    return d[d[:, 2] <= 0.0]


def _rodrigues(w: np.ndarray) -> np.ndarray:
    """Rotation matrices ``(D, 3, 3)`` of axis-angle vectors ``(D, 3)``."""
    theta = np.linalg.norm(w, axis=1)
    small = theta < 1e-9
    safe = np.where(small, 1.0, theta)
    a = np.where(small, 1.0, np.sin(safe) / safe)
    b = np.where(small, 0.5, (1.0 - np.cos(safe)) / (safe * safe))
    k = np.zeros((len(w), 3, 3))
    k[:, 0, 1], k[:, 0, 2], k[:, 1, 2] = -w[:, 2], w[:, 1], -w[:, 0]
    k[:, 1, 0], k[:, 2, 0], k[:, 2, 1] = w[:, 2], -w[:, 1], w[:, 0]
    return np.eye(3) + a[:, None, None] * k + b[:, None, None] * (k @ k)


def _tangent_bases(t: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Two unit vectors ``(D, 3)`` each, orthogonal to each other and to the unit directions ``t`` ``(D, 3)``."""
    helper = np.where((np.abs(t[:, 0]) < 0.9)[:, None], [1.0, 0.0, 0.0], [0.0, 1.0, 0.0])
    e1 = np.cross(t, helper)
    e1 /= np.linalg.norm(e1, axis=1)[:, None]
    return e1, np.cross(t, e1)


def _cross(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """``a x b`` over the last axis of broadcastable ``(..., 3)`` arrays (np.cross's overhead matters here)."""
    a0, a1, a2 = a[..., 0], a[..., 1], a[..., 2]
    b0, b1, b2 = b[..., 0], b[..., 1], b[..., 2]
    return np.stack([a1 * b2 - a2 * b1, a2 * b0 - a0 * b2, a0 * b1 - a1 * b0], -1)


def fit_poses(x1: np.ndarray, x2: np.ndarray, inv_var: np.ndarray, r0: np.ndarray, directions: np.ndarray,
              iterations: int = 3) -> tuple[np.ndarray, np.ndarray]:
    """From each translation direction ``(D, 3)`` (unit) with the rotation ``r0`` ``(3, 3)`` (``x2 ~ R x1 + t``),
    Gauss-Newton steps on the Sampson error of the matches, rotation and direction together (5 degrees of
    freedom), all directions at once: normalized image points ``x1``, ``x2`` ``(N, 3)`` (homogeneous, ``K^-1``
    applied) with inverse variances ``inv_var`` ``(N,)`` (normalized units). Each step reweights the matches by
    their current error (Cauchy weights at the 1-DOF chi-square threshold), so a start far from the matches'
    geometry is not pulled by its many large residuals. Returns ``(rotations (D, 3, 3), directions (D, 3))``:
    each start's local optimum."""
    rot = np.broadcast_to(r0, (len(directions), 3, 3)).copy()
    t = directions.copy()
    eye5 = np.eye(5)
    for _ in range(iterations):
        rx1 = x1 @ rot.transpose(0, 2, 1)  # R x1, (D, N, 3)
        m = _cross(x2[None], t[:, None]) @ rot  # R^T (x2 x t) = E^T x2
        a = (m * x1[None]).sum(-1)  # algebraic error x2^T [t]x R x1, (D, N)
        line = _cross(t[:, None], rx1)  # E x1
        sampson = np.maximum(line[..., 0] ** 2 + line[..., 1] ** 2 + m[..., 0] ** 2 + m[..., 1] ** 2, 1e-300)
        chi2 = a * a * inv_var[None] / sampson
        weight = inv_var[None] / sampson / (1.0 + chi2 / CHI2_1DOF)
        e1, e2 = _tangent_bases(t)
        q = _cross(rx1, x2[None])  # d a / d t = (R x1) x x2
        jac = np.concatenate([_cross(x1[None], m),  # d a / d w for R <- R exp([w]x)
                              (q * e1[:, None]).sum(-1, keepdims=True), (q * e2[:, None]).sum(-1, keepdims=True)], -1)
        weighted = (jac * weight[..., None]).transpose(0, 2, 1)  # (D, 5, N)
        lhs = weighted @ jac
        # damped relative to the problem's scale: a start with too few informative matches barely moves
        lhs += (1e-6 * np.trace(lhs, axis1=1, axis2=2) + 1e-12)[:, None, None] * eye5
        step = np.linalg.solve(lhs, -(weighted @ a[..., None]))[..., 0]
        rot = rot @ _rodrigues(step[:, :3])
        t = t + step[:, 3:4] * e1 + step[:, 4:5] * e2
        t /= np.linalg.norm(t, axis=1)[:, None]
    return rot, t


@dataclass(frozen=True)
class DirectionProfile:
    """The best score of the epipolar geometry along translation directions, against the chosen pose's."""

    score: float
    """Truncated chi-square score of the chosen pose (the better of it and its local optimum)."""
    best_other: float
    """Best score of a local optimum more than ``min_angle_deg`` from the chosen direction (``-inf`` when no
    start ends that far)."""
    other_direction: np.ndarray
    """``(3,)`` that direction, in the first camera's frame."""
    matches: int
    """Number of matches scored."""

    def margin_per_match(self) -> float:
        """``(score - best_other) / matches``: by how much the chosen direction explains each match better than
        every far direction, in chi-square units summed over both images (negative: a far direction is better,
        the chosen pose is a wrong local optimum)."""
        return (self.score - self.best_other) / max(self.matches, 1)


def direction_profile(uv1: np.ndarray, uv2: np.ndarray, sigma2: np.ndarray, K: np.ndarray,  # noqa: N803
                      cam2_from_cam1: np.ndarray, min_angle_deg: float,
                      directions: np.ndarray | None = None) -> DirectionProfile:
    """Score the chosen relative pose ``cam2_from_cam1`` ``(4, 4)`` of pixel matches ``uv1``, ``uv2`` ``(N, 2)``
    (undistorted, pinhole ``K``; variances ``sigma2`` ``(N,)`` pixels^2) against the best local optimum whose
    translation direction is more than ``min_angle_deg`` away; ``directions`` ``(D, 3)``: the starts (default:
    :func:`hemisphere`)."""
    dirs = hemisphere() if directions is None else directions
    t = cam2_from_cam1[:3, 3] / max(float(np.linalg.norm(cam2_from_cam1[:3, 3])), 1e-12)
    cos_min = np.cos(np.radians(min_angle_deg))
    starts = np.vstack([t[None], dirs[np.abs(dirs @ t) < cos_min]])
    k_inv = np.linalg.inv(K)
    x1 = np.c_[uv1, np.ones(len(uv1))] @ k_inv.T
    x2 = np.c_[uv2, np.ones(len(uv2))] @ k_inv.T
    fit = np.unique(np.linspace(0, len(x1) - 1, min(len(x1), FIT_MATCHES)).astype(np.int64))
    rotations, found = fit_poses(x1[fit], x2[fit], K[0, 0] * K[1, 1] / sigma2[fit], cam2_from_cam1[:3, :3], starts)
    fundamentals = k_inv.T @ _cross(found[:, None, :], rotations.transpose(0, 2, 1)).transpose(0, 2, 1) @ k_inv
    scores = epipolar_scores(fundamentals, uv1, uv2, sigma2)
    own_f = k_inv.T @ _cross(t[None], cam2_from_cam1[:3, :3].T).T @ k_inv  # [t]x R
    own = max(float(scores[0]), float(epipolar_scores(own_f[None], uv1, uv2, sigma2)[0]))
    far = np.flatnonzero(np.abs(found @ t) < cos_min)
    far = far[far > 0]
    if len(far) == 0:
        return DirectionProfile(own, -np.inf, np.zeros(3), len(uv1))
    best = far[int(np.argmax(scores[far]))]
    return DirectionProfile(own, float(scores[best]), found[best].copy(), len(uv1))
