"""Similarity transforms between two keyframes' landmarks: RANSAC from 3-D matches, refinement on reprojections.

A loop closure (monocular) is a similarity ``S12 = [[s R, t], [0, 1]]`` that maps points in the camera frame of
keyframe 2 (the old keyframe of the revisited place) into the camera frame of keyframe 1 (the current one):
``p1 = s R p2 + t``. The matches pair a landmark of keyframe 1 (``p1``, its position in camera 1, observed at
``uv1``) with one of keyframe 2 (``p2``, ``uv2``); a match is an inlier when both reprojections agree: ``S12 p2``
projects near ``uv1`` and ``S12^-1 p1`` near ``uv2``, each within the 99 % chi-square bound of two degrees of
freedom, in units of the keypoints' pyramid-level variances (Horn's closed form for the minimal sets, as
in Horn 1987 and Umeyama 1991; the two-sided test and refinement follow Strasdat et al. 2010, "Scale drift-aware
large scale monocular SLAM").
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from vslam.transforms import so3_exp

CHI2_2DOF_99 = 9.21
"""Chi-square 99 % quantile with two degrees of freedom: the inlier bound of one reprojection."""
REFINE_HUBER_CHI2 = 10.0
"""Huber kernel width (chi-square) of the refinement, and the bound it drops outliers with."""


@dataclass(frozen=True)
class Sim3Matches:
    """3-D / 2-D matches between two keyframes (``M`` pairs)."""

    p1: np.ndarray
    """``(M, 3)`` landmark positions in camera 1."""
    p2: np.ndarray
    """``(M, 3)`` landmark positions in camera 2."""
    uv1: np.ndarray
    """``(M, 2)`` ideal pixels of the keypoints in image 1."""
    uv2: np.ndarray
    """``(M, 2)`` ideal pixels in image 2."""
    sigma2_1: np.ndarray
    """``(M,)`` keypoint variances in image 1 (pixels^2, by pyramid level)."""
    sigma2_2: np.ndarray
    """``(M,)`` in image 2."""

    def __len__(self) -> int:
        return len(self.p1)


def horn(p_src: np.ndarray, p_dst: np.ndarray, with_scale: bool = True) -> np.ndarray | None:
    """The ``(4, 4)`` similarity ``dst_from_src`` minimizing ``sum ||dst - S src||^2`` over ``(N, 3)`` point sets
    (``N >= 3``; the scale fixed to 1 unless ``with_scale``: a rigid transform); None for a degenerate
    (collinear) set."""
    mu_s, mu_d = p_src.mean(0), p_dst.mean(0)
    xs, xd = p_src - mu_s, p_dst - mu_d
    var_s = float((xs * xs).sum())
    if var_s < 1e-18:
        return None
    u, d, vt = np.linalg.svd(xd.T @ xs)
    if d[1] < 1e-9 * max(d[0], 1e-300):
        return None
    sign = np.ones(3)
    if np.linalg.det(u) * np.linalg.det(vt) < 0:
        sign[2] = -1.0
    rot = (u * sign) @ vt
    scale = float((d * sign).sum() / var_s) if with_scale else 1.0
    out = np.eye(4)
    out[:3, :3] = scale * rot
    out[:3, 3] = mu_d - scale * rot @ mu_s
    return out


def invert_similarity(s12: np.ndarray) -> np.ndarray:
    """``S^-1`` of a ``(4, 4)`` similarity."""
    a = s12[:3, :3]
    s2 = float(np.cbrt(np.linalg.det(a))) ** 2
    out = np.eye(4)
    out[:3, :3] = a.T / s2
    out[:3, 3] = -out[:3, :3] @ s12[:3, 3]
    return out


def _project(k: np.ndarray, p: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Pixels ``(N, 2)`` and depths ``(N,)`` of camera-frame points ``(N, 3)``."""
    z = p[:, 2]
    iz = 1.0 / np.where(np.abs(z) > 1e-12, z, 1e-12)
    return np.stack([k[0, 0] * p[:, 0] * iz + k[0, 2], k[1, 1] * p[:, 1] * iz + k[1, 2]], axis=1), z


def reprojection_chi2(s12: np.ndarray, m: Sim3Matches, k: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """``(chi2 in image 1 (M,), chi2 in image 2 (M,))`` of the matches under ``S12``; a point that lands behind
    a camera gets ``inf``."""
    s21 = invert_similarity(s12)
    uv1, z1 = _project(k, m.p2 @ s12[:3, :3].T + s12[:3, 3])
    uv2, z2 = _project(k, m.p1 @ s21[:3, :3].T + s21[:3, 3])
    e1 = ((uv1 - m.uv1) ** 2).sum(1) / m.sigma2_1
    e2 = ((uv2 - m.uv2) ** 2).sum(1) / m.sigma2_2
    e1[z1 <= 0] = np.inf
    e2[z2 <= 0] = np.inf
    return e1, e2


def ransac_sim3(m: Sim3Matches, k: np.ndarray, rng: np.random.Generator, iterations: int = 300,
                min_inliers: int = 20, with_scale: bool = True) -> tuple[np.ndarray, np.ndarray] | None:
    """RANSAC over minimal sets of three matches: ``(S12 (4, 4), inlier mask (M,))`` of the hypothesis with the
    most two-sided inliers, refitted on them, or None when it has fewer than ``min_inliers``. Without
    ``with_scale`` (metric maps: RGB-D, stereo) the transform is rigid."""
    n = len(m)
    if n < max(3, min_inliers):
        return None
    best_mask: np.ndarray | None = None
    best_count = 0
    for _ in range(iterations):
        pick = rng.choice(n, 3, replace=False)
        s12 = horn(m.p2[pick], m.p1[pick], with_scale)
        if s12 is None:
            continue
        e1, e2 = reprojection_chi2(s12, m, k)
        mask = (e1 < CHI2_2DOF_99) & (e2 < CHI2_2DOF_99)
        count = int(mask.sum())
        if count > best_count:
            best_count, best_mask = count, mask
            if count > 0.9 * n:
                break
    if best_mask is None or best_count < min_inliers:
        return None
    s12 = horn(m.p2[best_mask], m.p1[best_mask], with_scale)
    if s12 is None:
        return None
    e1, e2 = reprojection_chi2(s12, m, k)
    mask = (e1 < CHI2_2DOF_99) & (e2 < CHI2_2DOF_99)
    if mask.sum() < min_inliers:
        return None
    return s12, mask


def _retract(s12: np.ndarray, delta: np.ndarray) -> np.ndarray:
    """``exp(delta) S12`` to first order: ``delta = (omega (3), v (3), log s)`` in camera 1."""
    step = np.eye(4)
    step[:3, :3] = np.exp(delta[6]) * so3_exp(delta[:3])
    step[:3, 3] = delta[3:6]
    return step @ s12


def _residuals(s12: np.ndarray, m: Sim3Matches, k: np.ndarray) -> np.ndarray:
    """``(M, 4)`` whitened residuals (image 1 u, v, image 2 u, v)."""
    s21 = invert_similarity(s12)
    uv1, _ = _project(k, m.p2 @ s12[:3, :3].T + s12[:3, 3])
    uv2, _ = _project(k, m.p1 @ s21[:3, :3].T + s21[:3, 3])
    r1 = (uv1 - m.uv1) / np.sqrt(m.sigma2_1)[:, None]
    r2 = (uv2 - m.uv2) / np.sqrt(m.sigma2_2)[:, None]
    return np.concatenate([r1, r2], axis=1)


def refine_sim3(s12: np.ndarray, m: Sim3Matches, k: np.ndarray, iterations: int = 5,
                rounds: int = 2, with_scale: bool = True) -> tuple[np.ndarray, np.ndarray]:
    """Gauss-Newton on the two-sided reprojection errors with a Huber kernel (numerical Jacobians over the 7
    parameters, 6 without ``with_scale``), in rounds that drop the matches over :data:`REFINE_HUBER_CHI2` in
    either image. Returns ``(S12, inlier mask (M,))``."""
    dof = 7 if with_scale else 6
    inliers = np.ones(len(m), dtype=bool)
    h = 1e-6
    delta_h = np.sqrt(REFINE_HUBER_CHI2)
    for _ in range(rounds):
        sel = np.flatnonzero(inliers)
        if len(sel) < 3:
            break
        sub = Sim3Matches(m.p1[sel], m.p2[sel], m.uv1[sel], m.uv2[sel], m.sigma2_1[sel], m.sigma2_2[sel])
        for _ in range(iterations):
            r = _residuals(s12, sub, k)  # (n, 4)
            jac = np.empty((r.shape[0], 4, dof))
            for j in range(dof):
                d = np.zeros(7)
                d[j] = h
                jac[:, :, j] = (_residuals(_retract(s12, d), sub, k) - _residuals(_retract(s12, -d), sub, k)) / (2 * h)
            e = np.sqrt(np.stack([(r[:, :2] ** 2).sum(1), (r[:, 2:] ** 2).sum(1)], axis=1))  # (n, 2)
            w = np.minimum(1.0, delta_h / np.maximum(e, 1e-12))
            w4 = np.repeat(w, 2, axis=1)  # per residual row
            jw = jac * w4[:, :, None]
            hess = np.einsum("nri,nrj->ij", jw, jac)
            grad = np.einsum("nri,nr->i", jw, r)
            try:
                step = np.linalg.solve(hess + 1e-9 * np.eye(dof), -grad)
            except np.linalg.LinAlgError:
                break
            s12 = _retract(s12, np.concatenate([step, np.zeros(7 - dof)]))
            if np.linalg.norm(step) < 1e-10:
                break
        e1, e2 = reprojection_chi2(s12, m, k)
        inliers = (e1 < REFINE_HUBER_CHI2) & (e2 < REFINE_HUBER_CHI2)
    return s12, inliers
