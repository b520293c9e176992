"""Multi-view geometry on numpy arrays: projection, triangulation and pose-only optimization.

Poses are 4x4 ``cam_from_world``; pixels are ideal (undistorted) pinhole pixels of the intrinsic matrix ``K``.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from vslam.transforms import orthonormalize_pose, so3_exp

CHI2_2DOF = 5.991
"""95 % quantile of the chi-square distribution with 2 degrees of freedom (reprojection outlier test)."""

CHI2_1DOF = 3.841
"""95 % quantile of the chi-square distribution with 1 degree of freedom (distance to an epipolar line)."""

POSE_STEP_TOL = 1e-6
"""Pose-only Gauss-Newton stops when a step is shorter than this (radians and map units: a micro-radian is far
below what a pixel measures)."""


def project(K: np.ndarray, cam_from_world: np.ndarray, points_w: np.ndarray) -> tuple[np.ndarray, np.ndarray]:  # noqa: N803
    """Pixels ``(N, 2)`` and depths ``(N,)`` of world points ``(N, 3)`` seen by a camera ``(4, 4)``, or each by
    its own camera ``(N, 4, 4)``."""
    if cam_from_world.ndim == 3:
        pc = np.einsum("nij,nj->ni", cam_from_world[:, :3, :3], points_w) + cam_from_world[:, :3, 3]
    else:
        pc = points_w @ cam_from_world[:3, :3].T + cam_from_world[:3, 3]
    z = pc[:, 2]
    with np.errstate(divide="ignore", invalid="ignore"):
        u = K[0, 0] * pc[:, 0] / z + K[0, 2]
        v = K[1, 1] * pc[:, 1] / z + K[1, 2]
    return np.stack([u, v], axis=1), z


def triangulate(
    K: np.ndarray,  # noqa: N803
    cam1_from_world: np.ndarray,
    cam2_from_world: np.ndarray,
    uv1: np.ndarray,
    uv2: np.ndarray,
) -> np.ndarray:
    """Linear (DLT) triangulation of pixel pairs ``(N, 2)``; returns world points ``(N, 3)`` (inf or NaN where
    the two rays are parallel). ``cam2_from_world`` is one pose ``(4, 4)``, or one per pair ``(N, 4, 4)``.

    Each pair gives the four equations ``x P_3 - P_1 = 0``, ``y P_3 - P_2 = 0`` of both cameras (``P`` the 3 x 4
    ``cam_from_world`` rows, ``(x, y)`` normalized coordinates) in the homogeneous point ``h``; the DLT point is
    the eigenvector of the smallest eigenvalue of their 4 x 4 normal matrix ``N = [[M, n], [n^T, s]]``. It is
    found by inverse iteration in closed form, for all pairs at once (several times faster than a batched
    eigensolver): ``X_0 = -M^-1 n`` (the least-squares point with ``h = (X, 1)``, itself one inverse-iteration
    step from ``(0, 0, 0, 1)``), then ``N^-1 (X_k, 1)`` in block form, ``X_{k+1} = X_0 + c M^-1 X_k / (1 + X_0 .
    X_k)`` with ``c = s + n . X_0``; ``M^-1`` is the adjugate over the determinant. Three steps meet the
    eigensolver's point to ~1e-10 relative on well-conditioned pairs.
    """
    kinv = np.linalg.inv(K)
    x1 = (uv1 @ kinv[:2, :2].T + kinv[:2, 2]).T
    x2 = (uv2 @ kinv[:2, :2].T + kinv[:2, 2]).T
    p1 = cam1_from_world[:3, :, None]  # (3, 4, 1): row, column, (broadcast over pairs)
    p2 = cam2_from_world[:3, :, None] if cam2_from_world.ndim == 2 else cam2_from_world[:, :3].transpose(1, 2, 0)
    # the equations' coefficients (4 equations, 4 unknowns, N pairs): a[k, i] (N,)
    a = np.stack([p1[2] * x1[0] - p1[0], p1[2] * x1[1] - p1[1], p2[2] * x2[0] - p2[0], p2[2] * x2[1] - p2[1]])
    a0, a1, a2, a3 = a[:, 0], a[:, 1], a[:, 2], a[:, 3]
    m00, m01, m02 = (a0 * a0).sum(0), (a0 * a1).sum(0), (a0 * a2).sum(0)
    m11, m12, m22 = (a1 * a1).sum(0), (a1 * a2).sum(0), (a2 * a2).sum(0)
    n, s = np.stack([(a0 * a3).sum(0), (a1 * a3).sum(0), (a2 * a3).sum(0)]), (a3 * a3).sum(0)
    c00, c01, c02 = m11 * m22 - m12 * m12, m02 * m12 - m01 * m22, m01 * m12 - m02 * m11
    c11, c12, c22 = m00 * m22 - m02 * m02, m01 * m02 - m00 * m12, m00 * m11 - m01 * m01
    with np.errstate(divide="ignore", invalid="ignore", over="ignore"):
        inv_det = 1.0 / (m00 * c00 + m01 * c01 + m02 * c02)

        def m_inv(v: np.ndarray) -> np.ndarray:
            return np.stack([c00 * v[0] + c01 * v[1] + c02 * v[2], c01 * v[0] + c11 * v[1] + c12 * v[2],
                             c02 * v[0] + c12 * v[1] + c22 * v[2]]) * inv_det

        x0 = m_inv(-n)
        c = s + (n * x0).sum(0)
        x = x0
        for _ in range(3):
            x = x0 + m_inv(x) * (c / (1.0 + (x0 * x).sum(0)))
        return x.T


def triangulate_checked(
    K: np.ndarray,  # noqa: N803
    pose1: np.ndarray,
    pose2: np.ndarray,
    uv1: np.ndarray,
    uv2: np.ndarray,
    sigma2_1: np.ndarray,
    sigma2_2: np.ndarray,
    max_cos_parallax: float,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Triangulate matches ``uv1``, ``uv2`` ``(N, 2)`` of two cameras (``cam_from_world`` poses; ``pose2`` may
    be one per pair, ``(N, 4, 4)``) and check them.

    Returns ``(points (N, 3) in the world frame, zeros where triangulation failed; good (N,): finite, in front of
    both cameras, reprojection chi-square under ``CHI2_2DOF`` in both images for variances ``sigma2_1``,
    ``sigma2_2`` ``(N,)`` pixels^2, parallax cosine under ``max_cos_parallax``; parallax cosines (N,))``.
    """
    pts = triangulate(K, pose1, pose2, uv1, uv2)
    good = np.isfinite(pts).all(1)
    pts = np.where(good[:, None], pts, 0.0)
    p1, z1 = project(K, pose1, pts)
    p2, z2 = project(K, pose2, pts)
    e1 = ((p1 - uv1) ** 2).sum(1) / sigma2_1
    e2 = ((p2 - uv2) ** 2).sum(1) / sigma2_2
    cos_par = parallax_cos(camera_center(pose1), camera_center(pose2), pts)
    good &= (z1 > 0) & (z2 > 0) & (e1 < CHI2_2DOF) & (e2 < CHI2_2DOF) & (cos_par < max_cos_parallax)
    return pts, good, cos_par


def parallax_cos(center1: np.ndarray, center2: np.ndarray, points_w: np.ndarray) -> np.ndarray:
    """Cosine ``(N,)`` of the angle at each point between the rays to two camera centres (``(3,)`` each, or one
    per point, ``(N, 3)``)."""
    r1 = points_w - center1
    r2 = points_w - center2
    n = np.linalg.norm(r1, axis=1) * np.linalg.norm(r2, axis=1)
    return (r1 * r2).sum(1) / np.maximum(n, 1e-12)


def camera_center(cam_from_world: np.ndarray) -> np.ndarray:
    """Camera centre ``(3,)`` in the world frame of a pose ``(4, 4)``; centres ``(N, 3)`` of poses ``(N, 4, 4)``."""
    if cam_from_world.ndim == 3:
        return -np.einsum("nji,nj->ni", cam_from_world[:, :3, :3], cam_from_world[:, :3, 3])
    return -cam_from_world[:3, :3].T @ cam_from_world[:3, 3]


@dataclass(frozen=True)
class PoseEstimate:
    """Result of pose-only optimization."""

    cam_from_world: np.ndarray
    """``(4, 4)`` the optimized pose."""
    inliers: np.ndarray
    """``(N,)`` bool, observations that passed the chi-square test in the last round."""

    @property
    def n_inliers(self) -> int:
        """Number of inlier observations."""
        return int(self.inliers.sum())


def fill_pixel_jacobian(jac: np.ndarray, fx: float, fy: float, xz: np.ndarray, yz: np.ndarray,
                        iz: np.ndarray) -> None:
    """Write ``d(u, v) / d(omega, v)`` of the update ``pc <- pc + omega x pc + v`` (closed form) into rows 0
    and 1 of ``jac`` ``(6, R, M)`` (``R >= 2``; entries that are always 0 are left as they are), for camera
    points with normalized coordinates ``xz``, ``yz`` and inverse depths ``iz`` ``(M,)``."""
    xy = xz * yz
    jac[0, 0] = -fx * xy
    jac[1, 0] = fx * (1.0 + xz * xz)
    jac[2, 0] = -fx * yz
    jac[3, 0] = fx * iz
    jac[5, 0] = -fx * xz * iz
    jac[0, 1] = -fy * (1.0 + yz * yz)
    jac[1, 1] = fy * xy
    jac[2, 1] = fy * xz
    jac[4, 1] = fy * iz
    jac[5, 1] = -fy * yz * iz


def pose_step(jac: np.ndarray, w: np.ndarray, res: np.ndarray,
              pose: np.ndarray) -> tuple[np.ndarray, bool] | None:
    """One weighted Gauss-Newton update ``T <- exp(delta) T`` of a pose from Jacobians ``jac`` ``(6, R, M)``
    (``delta = (omega, v)`` in the camera frame), weights ``w`` ``(M,)`` and residuals ``res`` ``(R, M)``:
    ``(new pose, whether |delta|`` is under ``POSE_STEP_TOL``), or None when the normal equations are singular."""
    rows = jac.shape[1] * jac.shape[2]
    flat = jac.reshape(6, rows)
    weighted = (jac * w).reshape(6, rows)
    try:
        d = np.linalg.solve(weighted @ flat.T + 1e-9 * np.eye(6), weighted @ res.reshape(-1))
    except np.linalg.LinAlgError:
        return None
    step = np.eye(4)
    step[:3, :3] = so3_exp(d[:3])
    step[:3, 3] = d[3:]
    return step @ pose, bool(np.linalg.norm(d) < POSE_STEP_TOL)


def optimize_pose(
    K: np.ndarray,  # noqa: N803
    cam_from_world: np.ndarray,
    points_w: np.ndarray,
    uv: np.ndarray,
    sigma2: np.ndarray,
    rounds: int = 4,
    iterations: int = 10,
) -> PoseEstimate:
    """Pose-only Gauss-Newton with a Huber kernel and chi-square outlier rejection.

    Observations ``uv`` ``(N, 2)`` of fixed world points ``(N, 3)`` with variances ``sigma2`` ``(N,)`` pixels^2.
    Each round optimizes on the current inliers, then reclassifies every observation by its chi-square value
    (2 DOF, 95 %); outliers can come back in a later round. A round that converged and left the inliers as they
    were is the last (the next one would start where it ended). The update is ``T <- exp(delta) T`` with
    ``delta = (omega, v)`` in the camera frame.
    """
    pose = cam_from_world.copy()
    n = len(points_w)
    inliers = np.ones(n, dtype=bool)
    if n < 3:
        return PoseEstimate(pose, np.zeros(n, dtype=bool))
    info_all = 1.0 / np.asarray(sigma2, dtype=np.float64)
    u_all = np.ascontiguousarray(uv[:, 0], dtype=np.float64)
    v_all = np.ascontiguousarray(uv[:, 1], dtype=np.float64)
    points_w = np.asarray(points_w, dtype=np.float64)
    fx, fy, cx, cy = K[0, 0], K[1, 1], K[0, 2], K[1, 2]
    delta_huber = np.sqrt(CHI2_2DOF)
    for rnd in range(rounds):
        sel = np.flatnonzero(inliers)
        pts, u, v, info = points_w[sel], u_all[sel], v_all[sel], info_all[sel]
        m = len(sel)
        jac = np.zeros((6, 2, m))  # d(u, v)/d(omega, v) per point, rows contiguous
        converged = False
        for _ in range(iterations):
            pc = pts @ pose[:3, :3].T + pose[:3, 3]
            z = pc[:, 2]
            iz = 1.0 / np.maximum(z, 1e-6)
            xz, yz = pc[:, 0] * iz, pc[:, 1] * iz
            res = np.empty((2, m))
            np.subtract(u, fx * xz + cx, out=res[0])
            np.subtract(v, fy * yz + cy, out=res[1])
            chi2 = (res[0] * res[0] + res[1] * res[1]) * info
            # Huber: weight 1 inside delta, delta / e outside; points behind the camera weigh nothing
            w = info * np.minimum(1.0, delta_huber / np.sqrt(np.maximum(chi2, 1e-300)))
            w[z <= 0] = 0.0
            fill_pixel_jacobian(jac, fx, fy, xz, yz, iz)
            stepped = pose_step(jac, w, res, pose)
            if stepped is None:
                break
            pose, converged = stepped
            if converged:
                break
        pc = points_w @ pose[:3, :3].T + pose[:3, 3]
        z = pc[:, 2]
        iz = 1.0 / np.where(z > 0, z, 1.0)
        du = u_all - (fx * pc[:, 0] * iz + cx)
        dv = v_all - (fy * pc[:, 1] * iz + cy)
        chi2 = (du * du + dv * dv) * info_all
        previous = inliers
        inliers = (chi2 < CHI2_2DOF) & (z > 0)
        if inliers.sum() < 10 and rnd < rounds - 1:
            break
        if converged and np.array_equal(inliers, previous):
            break
    return PoseEstimate(orthonormalize_pose(pose), inliers)
