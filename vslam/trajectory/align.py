"""Least-squares alignment of an estimated trajectory to the ground truth (Umeyama 1991).

Umeyama, "Least-squares estimation of transformation parameters between two point patterns", IEEE PAMI 13(4),
1991: for point pairs ``x_i`` (estimate) and ``y_i`` (ground truth) the similarity ``y = c R x + t``
minimizing ``sum ||y_i - (c R x_i + t)||^2`` is, with the means ``mu_x, mu_y``, the variance ``sigma_x^2`` of
``x`` and the cross-covariance ``Sigma_xy = 1/n sum (y_i - mu_y)(x_i - mu_x)^T = U D V^T``:

    S = diag(1, 1, det(U) det(V)),  R = U S V^T,  c = tr(D S) / sigma_x^2,  t = mu_y - c R mu_x.

``se3`` fixes ``c = 1``; ``sim3`` estimates it (monocular trajectories have an arbitrary scale); ``none`` is
the identity. Alignment may use only the first ``n`` pairs (e.g. to measure drift from the start).
"""

from __future__ import annotations

import logging
from dataclasses import dataclass
from typing import Literal

import numpy as np

from vslam.errors import InputError
from vslam.trajectory.io import Trajectory

log = logging.getLogger(__name__)

AlignMethod = Literal["sim3", "se3", "none"]
ALIGN_METHODS: tuple[AlignMethod, ...] = ("sim3", "se3", "none")


@dataclass(frozen=True, eq=False)
class Alignment:
    """A similarity ``ref_world_from_est_world``: ``p_ref = scale * rotation @ p_est + translation``.

    Attributes:
        rotation: ``(3, 3)`` rotation from the estimate's world frame to the ground truth's.
        translation: ``(3,)`` translation, in the ground truth's world frame and unit (metres).
        scale: ground-truth units per estimate unit (1 for ``se3`` and ``none``).
        method: ``sim3``, ``se3`` or ``none``.
        pairs: number of pose pairs the alignment was estimated from (0 for ``none``).
    """

    rotation: np.ndarray
    translation: np.ndarray
    scale: float
    method: AlignMethod
    pairs: int

    @property
    def matrix(self) -> np.ndarray:
        """``(4, 4)`` homogeneous similarity ``[[s R, t], [0, 1]]``."""
        m = np.eye(4)
        m[:3, :3] = self.scale * self.rotation
        m[:3, 3] = self.translation
        return m

    def apply(self, trajectory: Trajectory) -> Trajectory:
        """The trajectory in the ground truth's world frame: positions scaled and moved, rotations rotated."""
        poses = trajectory.poses.copy()
        poses[:, :3, :3] = np.einsum("ij,njk->nik", self.rotation, trajectory.rotations)
        poses[:, :3, 3] = self.scale * trajectory.positions @ self.rotation.T + self.translation
        return Trajectory(trajectory.timestamps, poses, trajectory.has_timestamps)


def identity_alignment() -> Alignment:
    """The ``none`` alignment."""
    return Alignment(np.eye(3), np.zeros(3), 1.0, "none", 0)


def umeyama(source: np.ndarray, target: np.ndarray, with_scale: bool) -> tuple[np.ndarray, np.ndarray, float]:
    """``(R (3, 3), t (3,), c)`` minimizing ``sum ||target_i - (c R source_i + t)||^2``; ``c = 1`` unless
    ``with_scale``. ``source`` and ``target`` are ``(N, 3)`` point sets (``N >= 2``, ``source`` not all
    equal).
    """
    x = np.asarray(source, dtype=float)
    y = np.asarray(target, dtype=float)
    if x.shape != y.shape or x.ndim != 2 or x.shape[1] != 3:
        raise ValueError(f"source and target must both be (N, 3), got {x.shape} and {y.shape}")
    n = x.shape[0]
    mu_x = x.mean(axis=0)
    mu_y = y.mean(axis=0)
    xc = x - mu_x
    yc = y - mu_y
    var_x = float(np.sum(xc * xc) / n)
    cov = yc.T @ xc / n
    u, d, vt = np.linalg.svd(cov)
    s = np.ones(3)
    if np.linalg.det(u) * np.linalg.det(vt) < 0:
        s[2] = -1.0
    r = u @ np.diag(s) @ vt
    c = float(np.sum(d * s) / var_x) if with_scale else 1.0
    t = mu_y - c * r @ mu_x
    return r, t, c


def align(
    reference: Trajectory, estimate: Trajectory, method: AlignMethod, first_n: int | None = None
) -> Alignment:
    """The alignment of ``estimate`` onto ``reference`` (matched pose for pose, same length) by their
    positions.

    ``first_n`` uses only the first ``n`` pairs. Raises :class:`InputError` when there are too few pairs or
    the estimated positions are all the same.
    """
    if method not in ALIGN_METHODS:
        raise InputError(f"unknown alignment '{method}' (choose from {', '.join(ALIGN_METHODS)})")
    if len(reference) != len(estimate):
        raise ValueError("reference and estimate must be associated (same length)")
    if method == "none":
        return identity_alignment()
    n = len(estimate) if first_n is None else min(int(first_n), len(estimate))
    if first_n is not None and first_n < 2:
        raise InputError(f"alignment needs at least 2 poses, --align-first is {first_n}")
    if n < 2:
        raise InputError(f"{method} alignment needs at least 2 matched poses, found {n}")
    src = estimate.positions[:n]
    dst = reference.positions[:n]
    spread = float(np.sum((src - src.mean(axis=0)) ** 2))
    if spread <= 1e-24:
        raise InputError(f"{method} alignment impossible: the estimated positions are all the same")
    if np.linalg.matrix_rank(src - src.mean(axis=0), tol=1e-9 * max(np.sqrt(spread), 1e-300)) < 2:
        log.warning(
            "the estimated positions are collinear: the alignment's rotation about that line is arbitrary"
        )
    r, t, c = umeyama(src, dst, with_scale=(method == "sim3"))
    log.info("%s alignment from %d pairs: scale %.6g", method, n, c)
    return Alignment(r, t, c, method, n)
