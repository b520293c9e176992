"""Rigid and similarity transforms as plain numpy arrays.

Conventions used across the project:

* A pose is a 4x4 homogeneous matrix named ``a_from_b``: it maps points in frame ``b`` to frame ``a``
  (``p_a = a_from_b @ p_b``). ``cam_from_world`` is the usual camera pose; ``world_from_cam`` its inverse.
* Quaternions are unit quaternions; the order is spelled out in every function name (``xyzw`` is TUM's and
  scipy's order, ``wxyz`` is EuRoC's and gtsam's).
* Batched functions accept ``(..., 3, 3)`` / ``(..., 4)`` arrays.
"""

from __future__ import annotations

import math

import numpy as np

FloatArray = np.ndarray


def quat_xyzw_to_matrix(q: FloatArray) -> FloatArray:
    """Rotation matrices from quaternions ``(..., 4)`` in x y z w order; normalizes. Returns ``(..., 3, 3)``."""
    q = np.asarray(q, dtype=float)
    q = q / np.linalg.norm(q, axis=-1, keepdims=True)
    x, y, z, w = q[..., 0], q[..., 1], q[..., 2], q[..., 3]
    r = np.empty(q.shape[:-1] + (3, 3))
    r[..., 0, 0] = 1 - 2 * (y * y + z * z)
    r[..., 0, 1] = 2 * (x * y - z * w)
    r[..., 0, 2] = 2 * (x * z + y * w)
    r[..., 1, 0] = 2 * (x * y + z * w)
    r[..., 1, 1] = 1 - 2 * (x * x + z * z)
    r[..., 1, 2] = 2 * (y * z - x * w)
    r[..., 2, 0] = 2 * (x * z - y * w)
    r[..., 2, 1] = 2 * (y * z + x * w)
    r[..., 2, 2] = 1 - 2 * (x * x + y * y)
    return r


def matrix_to_quat_xyzw(r: FloatArray) -> FloatArray:
    """Unit quaternions ``(..., 4)`` in x y z w order (w >= 0) from rotation matrices ``(..., 3, 3)``.

    Uses the numerically stable branch selection (largest diagonal term) for every element.
    """
    r = np.asarray(r, dtype=float)
    batch = r.shape[:-2]
    m = r.reshape(-1, 3, 3)
    out = np.empty((m.shape[0], 4))
    tr = m[:, 0, 0] + m[:, 1, 1] + m[:, 2, 2]
    diag = np.stack([m[:, 0, 0], m[:, 1, 1], m[:, 2, 2]], axis=1)
    choice = np.where(tr > diag.max(axis=1), 3, diag.argmax(axis=1))
    for i in range(m.shape[0]):
        a = m[i]
        c = choice[i]
        if c == 3:
            s = 2.0 * np.sqrt(max(1.0 + tr[i], 1e-300))
            q = [(a[2, 1] - a[1, 2]) / s, (a[0, 2] - a[2, 0]) / s, (a[1, 0] - a[0, 1]) / s, 0.25 * s]
        elif c == 0:
            s = 2.0 * np.sqrt(max(1.0 + a[0, 0] - a[1, 1] - a[2, 2], 1e-300))
            q = [0.25 * s, (a[0, 1] + a[1, 0]) / s, (a[0, 2] + a[2, 0]) / s, (a[2, 1] - a[1, 2]) / s]
        elif c == 1:
            s = 2.0 * np.sqrt(max(1.0 + a[1, 1] - a[0, 0] - a[2, 2], 1e-300))
            q = [(a[0, 1] + a[1, 0]) / s, 0.25 * s, (a[1, 2] + a[2, 1]) / s, (a[0, 2] - a[2, 0]) / s]
        else:
            s = 2.0 * np.sqrt(max(1.0 + a[2, 2] - a[0, 0] - a[1, 1], 1e-300))
            q = [(a[0, 2] + a[2, 0]) / s, (a[1, 2] + a[2, 1]) / s, 0.25 * s, (a[1, 0] - a[0, 1]) / s]
        out[i] = q
    out /= np.linalg.norm(out, axis=1, keepdims=True)
    out[out[:, 3] < 0] *= -1.0
    return out.reshape(batch + (4,))


def xyzw_to_wxyz(q: FloatArray) -> FloatArray:
    """Reorder quaternions ``(..., 4)`` from x y z w to w x y z."""
    q = np.asarray(q, dtype=float)
    return np.concatenate([q[..., 3:4], q[..., 0:3]], axis=-1)


def wxyz_to_xyzw(q: FloatArray) -> FloatArray:
    """Reorder quaternions ``(..., 4)`` from w x y z to x y z w."""
    q = np.asarray(q, dtype=float)
    return np.concatenate([q[..., 1:4], q[..., 0:1]], axis=-1)


def make_pose(rotation: FloatArray, translation: FloatArray) -> FloatArray:
    """Homogeneous poses ``(..., 4, 4)`` from rotations ``(..., 3, 3)`` and translations ``(..., 3)``."""
    rotation = np.asarray(rotation, dtype=float)
    translation = np.asarray(translation, dtype=float)
    out = np.zeros(rotation.shape[:-2] + (4, 4))
    out[..., :3, :3] = rotation
    out[..., :3, 3] = translation
    out[..., 3, 3] = 1.0
    return out


def look_at(center: FloatArray, target: FloatArray) -> FloatArray:
    """``cam_from_world`` ``(4, 4)`` of a camera at ``center`` ``(3,)`` with its z axis towards ``target`` ``(3,)``
    (x right, y down: the world's y axis points down in the image); the view direction must not be vertical."""
    center = np.asarray(center, dtype=float)
    z = (np.asarray(target, dtype=float) - center) / np.linalg.norm(np.asarray(target, dtype=float) - center)
    x = np.cross([0.0, 1.0, 0.0], z)
    x /= np.linalg.norm(x)
    rot = np.stack([x, np.cross(z, x), z])
    return make_pose(rot, -rot @ center)


def invert_pose(pose: FloatArray) -> FloatArray:
    """Inverse of rigid poses ``(..., 4, 4)`` (``b_from_a`` from ``a_from_b``) without a general inverse."""
    pose = np.asarray(pose, dtype=float)
    r_t = np.swapaxes(pose[..., :3, :3], -1, -2)
    t = pose[..., :3, 3]
    return make_pose(r_t, -np.einsum("...ij,...j->...i", r_t, t))


def orthonormalize_pose(pose: FloatArray) -> FloatArray:
    """The rigid transform ``(4, 4)`` nearest to ``pose``: its rotation block projected onto SO(3) by SVD.

    Products of many poses drift off SO(3) by rounding; a pose composed with the inverse of another
    (``invert_pose`` transposes the rotation) amplifies that drift, so poses that are chained frame after
    frame are cleaned with this.
    """
    out = np.array(pose, dtype=float, copy=True)
    u, _, vt = np.linalg.svd(out[:3, :3])
    if np.linalg.det(u @ vt) < 0:
        u[:, -1] *= -1
    out[:3, :3] = u @ vt
    out[3] = (0.0, 0.0, 0.0, 1.0)
    return out


def skew(v: FloatArray) -> FloatArray:
    """Cross-product matrix ``(3, 3)`` of a 3-vector."""
    x, y, z = np.asarray(v, dtype=float)
    return np.array([[0.0, -z, y], [z, 0.0, -x], [-y, x, 0.0]])


def so3_exp(w: FloatArray) -> FloatArray:
    """Rotation matrix of an axis-angle vector ``(3,)`` (Rodrigues)."""
    x, y, z = (float(v) for v in np.asarray(w, dtype=float).reshape(3))
    theta2 = x * x + y * y + z * z
    theta = math.sqrt(theta2)
    if theta < 1e-8:
        a, b = 1.0, 0.5
    else:
        a, b = math.sin(theta) / theta, (1.0 - math.cos(theta)) / theta2
    # I + a K + b K^2 with K = [w]x, K^2 = w w^T - |w|^2 I, written out (a hot path: no temporary matrices)
    return np.array([
        [1.0 - b * (y * y + z * z), b * x * y - a * z, b * x * z + a * y],
        [b * x * y + a * z, 1.0 - b * (x * x + z * z), b * y * z - a * x],
        [b * x * z - a * y, b * y * z + a * x, 1.0 - b * (x * x + y * y)],
    ])


def rotation_angle(r: FloatArray) -> FloatArray:
    """Rotation angle in radians of rotation matrices ``(..., 3, 3)``; accurate near 0 and pi."""
    r = np.asarray(r, dtype=float)
    tr = np.trace(r, axis1=-2, axis2=-1)
    # sin(theta) from the skew part, cos(theta) from the trace: atan2 is accurate over the whole range
    s = 0.5 * np.linalg.norm(
        np.stack([r[..., 2, 1] - r[..., 1, 2], r[..., 0, 2] - r[..., 2, 0], r[..., 1, 0] - r[..., 0, 1]], -1),
        axis=-1,
    )
    c = np.clip(0.5 * (tr - 1.0), -1.0, 1.0)
    return np.arctan2(s, c)


def transform_points(a_from_b: FloatArray, points_b: FloatArray) -> FloatArray:
    """Apply a ``(4, 4)`` pose (rigid or similarity) to points ``(N, 3)`` in frame b; returns ``(N, 3)`` in a."""
    a_from_b = np.asarray(a_from_b, dtype=float)
    return np.asarray(points_b, dtype=float) @ a_from_b[:3, :3].T + a_from_b[:3, 3]


def quat_slerp_xyzw(q0: FloatArray, q1: FloatArray, alpha: FloatArray) -> FloatArray:
    """Spherical linear interpolation of unit quaternions ``(..., 4)`` (x y z w) at fractions ``alpha (...)``.

    ``alpha = 0`` gives ``q0``, ``alpha = 1`` gives ``q1`` (up to sign); the shorter arc is taken. Returns
    normalized ``(..., 4)`` quaternions in x y z w order.
    """
    q0 = np.asarray(q0, dtype=float)
    q1 = np.asarray(q1, dtype=float)
    q0 = q0 / np.linalg.norm(q0, axis=-1, keepdims=True)
    q1 = q1 / np.linalg.norm(q1, axis=-1, keepdims=True)
    alpha = np.asarray(alpha, dtype=float)[..., None]
    dot = np.sum(q0 * q1, axis=-1, keepdims=True)
    q1 = np.where(dot < 0.0, -q1, q1)
    dot = np.abs(dot)
    theta = np.arccos(np.clip(dot, -1.0, 1.0))
    sin_theta = np.sin(theta)
    small = sin_theta < 1e-9
    safe = np.where(small, 1.0, sin_theta)
    w0 = np.where(small, 1.0 - alpha, np.sin((1.0 - alpha) * theta) / safe)
    w1 = np.where(small, alpha, np.sin(alpha * theta) / safe)
    out = w0 * q0 + w1 * q1
    return out / np.linalg.norm(out, axis=-1, keepdims=True)


def interpolate_poses(pose0: FloatArray, pose1: FloatArray, alpha: FloatArray) -> FloatArray:
    """Interpolate rigid poses ``(..., 4, 4)`` at fractions ``alpha (...)``: linear translation, slerp rotation."""
    pose0 = np.asarray(pose0, dtype=float)
    pose1 = np.asarray(pose1, dtype=float)
    a = np.asarray(alpha, dtype=float)
    q = quat_slerp_xyzw(matrix_to_quat_xyzw(pose0[..., :3, :3]), matrix_to_quat_xyzw(pose1[..., :3, :3]), a)
    t = (1.0 - a)[..., None] * pose0[..., :3, 3] + a[..., None] * pose1[..., :3, 3]
    return make_pose(quat_xyzw_to_matrix(q), t)


def wrap_angle(theta: FloatArray | float) -> FloatArray:
    """Angles wrapped to ``[-pi, pi)``; any shape."""
    return (np.asarray(theta, dtype=float) + np.pi) % (2.0 * np.pi) - np.pi


def se2_to_matrix(xytheta: FloatArray) -> FloatArray:
    """Planar poses ``(..., 3)`` as ``(x, y, theta)`` to homogeneous ``(..., 3, 3)`` matrices ``a_from_b``."""
    p = np.asarray(xytheta, dtype=float)
    c, s = np.cos(p[..., 2]), np.sin(p[..., 2])
    out = np.zeros(p.shape[:-1] + (3, 3))
    out[..., 0, 0], out[..., 0, 1], out[..., 0, 2] = c, -s, p[..., 0]
    out[..., 1, 0], out[..., 1, 1], out[..., 1, 2] = s, c, p[..., 1]
    out[..., 2, 2] = 1.0
    return out


def matrix_to_se2(m: FloatArray) -> FloatArray:
    """Homogeneous planar poses ``(..., 3, 3)`` to ``(..., 3)`` ``(x, y, theta)``, theta in ``[-pi, pi]``."""
    m = np.asarray(m, dtype=float)
    return np.stack([m[..., 0, 2], m[..., 1, 2], np.arctan2(m[..., 1, 0], m[..., 0, 0])], axis=-1)


def se2_compose(a_from_b: FloatArray, b_from_c: FloatArray) -> FloatArray:
    """Compose planar poses given as ``(..., 3)`` ``(x, y, theta)``; returns ``a_from_c`` as ``(..., 3)``."""
    a = np.asarray(a_from_b, dtype=float)
    b = np.asarray(b_from_c, dtype=float)
    c, s = np.cos(a[..., 2]), np.sin(a[..., 2])
    x = a[..., 0] + c * b[..., 0] - s * b[..., 1]
    y = a[..., 1] + s * b[..., 0] + c * b[..., 1]
    return np.stack([x, y, wrap_angle(a[..., 2] + b[..., 2])], axis=-1)


def se2_between(a_from_b: FloatArray, a_from_c: FloatArray) -> FloatArray:
    """Relative planar pose ``b_from_c = inv(a_from_b) a_from_c`` of ``(..., 3)`` ``(x, y, theta)`` poses."""
    a = np.asarray(a_from_b, dtype=float)
    b = np.asarray(a_from_c, dtype=float)
    c, s = np.cos(a[..., 2]), np.sin(a[..., 2])
    dx, dy = b[..., 0] - a[..., 0], b[..., 1] - a[..., 1]
    return np.stack([c * dx + s * dy, -s * dx + c * dy, wrap_angle(b[..., 2] - a[..., 2])], axis=-1)


def make_similarity(scale: float, rotation: FloatArray, translation: FloatArray) -> FloatArray:
    """Similarity ``(4, 4)`` ``[[s R, t], [0, 1]]`` mapping ``p_b`` to ``s R p_b + t`` in frame a."""
    return make_pose(scale * np.asarray(rotation, dtype=float), translation)


def decompose_similarity(a_from_b: FloatArray, tol: float = 1e-6) -> tuple[float, FloatArray, FloatArray]:
    """Split a ``(4, 4)`` similarity ``[[s R, t], [0, 1]]`` into ``(s, R (3, 3), t (3,))``.

    The scale is ``det(s R) ** (1/3)``; raises ``ValueError`` when the scale is not positive or ``R`` is not a
    rotation within ``tol`` (max abs entry of ``R^T R - I``), or the last row is not ``(0, 0, 0, 1)``.
    """
    m = np.asarray(a_from_b, dtype=float)
    if m.shape != (4, 4) or not np.all(np.isfinite(m)):
        raise ValueError(f"a similarity must be a finite 4x4 matrix, got shape {m.shape}")
    if np.max(np.abs(m[3] - [0.0, 0.0, 0.0, 1.0])) > tol:
        raise ValueError("the last row of a similarity must be (0, 0, 0, 1)")
    det = float(np.linalg.det(m[:3, :3]))
    if det <= 0.0:
        raise ValueError("the linear block of a similarity must have a positive determinant")
    s = det ** (1.0 / 3.0)
    r = m[:3, :3] / s
    if np.max(np.abs(r.T @ r - np.eye(3))) > tol:
        raise ValueError("the linear block of a similarity must be a scaled rotation")
    return s, r, m[:3, 3].copy()
