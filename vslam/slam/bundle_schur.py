"""Bundle adjustment by Levenberg-Marquardt with a Schur complement onto the cameras, in vectorized numpy.

A drop-in replacement of :func:`vslam.slam.bundle.solve`: the same :class:`~vslam.slam.bundle.BundleProblem` in,
the same :class:`~vslam.slam.bundle.BundleResult` out, the same loss, two passes, outlier test and stopping rule,
without gtsam's generic sparse elimination (which spends most of a local BA on ~1000 tiny point cliques).

Model. Observation ``m`` of point ``X_j`` (world) by camera ``(R_i, t_i) = cam_from_world`` is the pixel ``uv_m``
with standard deviation ``s_m``; the residual is ``r_m = uv_m - pi(R_i X_j + t_i)``, its whitened norm
``e_m = |r_m| / s_m``, and the cost ``sum_m rho(e_m)`` with Huber's ``rho(e) = e^2/2`` (``e <= k``) or
``k e - k^2/2``, ``k = sqrt(5.991)``: what gtsam's ``Robust(Huber(k), Isotropic(s))`` factors sum to in
``graph.error``. A point behind a camera counts as in gtsam's projection factor: residual ``(2 fx, 2 fx)``, zero
Jacobians. Fixed keyframes are not variables (gtsam holds them with a 1e-6 prior).

Normal equations (IRLS). With the Huber weight ``w_m = min(1, k / e_m) / s_m^2`` and the Jacobians
``A_m = d pi / d delta_i`` (2 x 6; ``delta = (omega, v)``, update ``T <- exp(delta) T`` in the camera frame as in
:func:`vslam.slam.geometry.optimize_pose`) and ``B_m = d pi / d X_j = (d pi / d p_c) R_i`` (2 x 3)::

    [ U   W ] [dc]   [bc]     U_i = sum_{m in i} A_m^T w_m A_m  (6 x 6),   bc_i = sum_{m in i} A_m^T w_m r_m
    [ W^T V ] [dp] = [bp]     V_j = sum_{m in j} B_m^T w_m B_m  (3 x 3),   bp_j = sum_{m in j} B_m^T w_m r_m
                              W_m = A_m^T w_m B_m  (6 x 3), one block per observation by a free camera

Levenberg-Marquardt adds ``lambda I`` to U and V (gtsam's default, non-diagonal damping); V also gets a floor of
1e-9 of its trace, so that a point seen once (V of rank 2) stays invertible: its step along the ray is ~0.
Eliminating the points leaves the reduced camera system on the F free cameras (6F x 6F, dense)::

    S = U - sum_j sum_{m, n in j} W_m V_j^-1 W_n^T,      S dc = bc - sum_m W_m V_j^-1 bp_j,
    dp_j = V_j^-1 (bp_j - sum_{m in j} W_m^T dc_i)

With ``V_j = L_j L_j^T`` (closed-form 3 x 3 Cholesky, all points at once) and ``Z_m = W_m L_j^-T``, the double sum
over pairs of observations of the same point is ``Z Z^T``, Z the (6F x 3P') matrix holding ``Z_m`` at (camera,
point) of each observation: one BLAS product (``A @ A.T``, a syrk) instead of per-pair 6 x 6 products, which
numpy runs at ~1/20 of BLAS speed. The points are taken in chunks ordered by the first camera that sees them,
each chunk's product restricted to the band of cameras seeing its points (narrower on a forward trajectory). S is
factored by ``np.linalg.cholesky`` (a failure rejects the step).

Layout. Per-observation arrays keep the observation axis last (``(2, M)``, ``(2, 3, M)``, ``(6, 3, Q)``) so that
every operation is a contiguous vector operation; the M used observations are in point order (V, kept as its 6
lower entries ``(6, P')``, and bp ``(3, P')`` are ``np.add.reduceat`` over runs), the Q of free cameras in (camera,
point) order (bc ``(6, F)`` likewise; U ``(6, 6, F)`` is one BLAS product ``A^T w A`` per camera run). No Python
loop runs over observations or points, only over cameras and point chunks.

Schedule, as gtsam's ``LevenbergMarquardtOptimizer`` with its defaults: lambda starts at 1e-5, is divided by 10
after an accepted step and multiplied by 10 after a rejected one (accepted: the cost falls by more than 1e-3 of the
linear model's prediction), giving up at 1e5. A pass stops after ``iterations`` accepted steps or when one lowers
the cost by less than 1e-5 relative or 1e-6 absolute.
"""

from __future__ import annotations

from collections.abc import Callable

import numpy as np

from vslam.slam.bundle import BundleProblem, BundleResult, _residual_test, finish_result
from vslam.slam.depth import CHI2_3DOF
from vslam.slam.geometry import CHI2_2DOF
from vslam.transforms import so3_exp

HUBER_K = float(np.sqrt(CHI2_2DOF))
HUBER_K_DEPTH = float(np.sqrt(CHI2_3DOF))
"""Huber threshold of an observation with depth, ``(u, v, u_R)``."""
LAMBDA_INITIAL, LAMBDA_FACTOR, LAMBDA_MAX = 1e-5, 10.0, 1e5
MIN_MODEL_FIDELITY = 1e-3
RELATIVE_TOL, ABSOLUTE_TOL = 1e-5, 1e-6
V_FLOOR = 1e-9
"""Floor on the diagonal of a point block, relative to its trace (on top of lambda)."""
CHUNK_POINTS = 256
"""Points (columns of Z) per dense product."""


def _runs(keys: np.ndarray) -> np.ndarray:
    """Start of each run of equal values of a sorted array."""
    return np.flatnonzero(np.r_[True, keys[1:] != keys[:-1]]) if len(keys) else np.zeros(0, dtype=np.intp)


def _run_sum(values: np.ndarray, starts: np.ndarray) -> np.ndarray:
    """Sums of ``values`` (..., N) over the runs beginning at ``starts`` along the last axis."""
    if len(starts) == 0:
        return np.zeros(values.shape[:-1] + (0,))
    return np.add.reduceat(values, starts, axis=-1)


def _tw(wa: np.ndarray, b: np.ndarray) -> np.ndarray:
    """``wa^T b`` per observation for 2-row (or, with depth, 3-row) blocks: ``(R, i, N)``, ``(R, j, N)`` ->
    ``(i, j, N)``; a ``(R, N)`` b gives ``(i, N)``."""
    if b.ndim == 2:
        out = wa[0] * b[0] + wa[1] * b[1]
        return out + wa[2] * b[2] if len(b) == 3 else out
    out = np.multiply(wa[0][:, None], b[0][None])
    out += wa[1][:, None] * b[1][None]
    if len(b) == 3:
        out += wa[2][:, None] * b[2][None]
    return out


def _sq(r: np.ndarray) -> np.ndarray:
    """Squared norms ``(N,)`` of residuals ``(R, N)``, ``R`` 2 or 3 (the monocular sum unchanged for 2)."""
    out = r[0] ** 2 + r[1] ** 2
    return out + r[2] ** 2 if len(r) == 3 else out


class _Structure:
    """Index arrays of one pass (fixed while the used observations do not change).

    ``obs`` (M,): the used observations in point order; ``pts`` (P',): the points they see, ``slot`` (M,) each
    one's index in ``pts``. ``cams`` (F,): the free keyframes they see; ``q`` (Q,): positions in ``obs`` of the
    observations by free cameras in (camera, point) order, ``f`` their index in ``cams``, ``q_slot`` their point.
    """

    def __init__(self, problem: BundleProblem, use: np.ndarray) -> None:
        act = np.flatnonzero(use)
        self.obs = act[np.argsort(problem.obs_point[act], kind="stable")]
        self.pt_obs, self.kf = problem.obs_point[self.obs], problem.obs_kf[self.obs]
        self.pt_starts = _runs(self.pt_obs)
        self.pts = self.pt_obs[self.pt_starts]
        self.slot = np.repeat(np.arange(len(self.pts)), np.diff(np.r_[self.pt_starts, len(self.obs)]))
        free = np.zeros(len(problem.kf_ids), dtype=bool)
        free[self.kf] = True
        self.cams = np.flatnonzero(free & ~problem.fixed)
        index = np.full(len(problem.kf_ids), -1)
        index[self.cams] = np.arange(len(self.cams))
        q = np.flatnonzero(index[self.kf] >= 0)
        self.q = q[np.lexsort((self.slot[q], index[self.kf[q]]))]
        self.f, self.q_slot = index[self.kf[self.q]], self.slot[self.q]
        self.cam_starts = _runs(self.f)
        self.cam_runs = list(zip(self.cam_starts.tolist(), self.cam_starts[1:].tolist() + [len(self.q)],
                                 strict=False))
        # Z's columns: the points seen by free cameras ordered by the first free camera that sees them, in chunks
        # of CHUNK_POINTS; a chunk's rows are the band of cameras that see its points. ``flat`` is the index of each
        # entry of the chunk's Z_m (6, 3, n) in the chunk's dense block.
        q_pts, first = np.unique(self.q_slot, return_index=True)  # q is in camera order: first = lowest camera
        rank = np.empty(len(q_pts), dtype=np.intp)
        rank[np.argsort(self.f[first], kind="stable")] = np.arange(len(q_pts))
        col = rank[np.searchsorted(q_pts, self.q_slot)]
        self.chunks = []
        for c0 in range(0, len(q_pts), CHUNK_POINTS):
            n = min(CHUNK_POINTS, len(q_pts) - c0)
            sel = np.flatnonzero((col >= c0) & (col < c0 + n))
            lo, hi = int(self.f[sel].min()), int(self.f[sel].max()) + 1
            rows = (self.f[sel] - lo) * 6 + np.arange(6)[:, None, None]
            flat = (rows * n + (col[sel] - c0)) * 3 + np.arange(3)[None, :, None]
            self.chunks.append((sel, flat, 6 * lo, 6 * hi, 3 * n))
        # RGB-D: observations with depth have a third residual u_R and the 3-DOF Huber threshold
        self.right = None if problem.obs_right is None else problem.obs_right[self.obs]
        self.has_right = None if self.right is None else np.isfinite(self.right)
        self.huber_k: float | np.ndarray = HUBER_K if self.has_right is None else \
            np.where(self.has_right, HUBER_K_DEPTH, HUBER_K)


def _residuals(problem: BundleProblem, st: _Structure, poses: np.ndarray, points: np.ndarray) -> tuple:
    """``(camera-frame points (3, M), in front (M,), rotations (3, 3, M), residuals (2, M), whitened norms (M,))``
    of the pass's observations."""
    fx, fy, cx, cy = problem.intrinsics
    rot = poses[:, :3, :3].transpose(1, 2, 0)[:, :, st.kf]
    x = points.T[:, st.pt_obs]
    pc = rot[:, 0] * x[0] + rot[:, 1] * x[1] + rot[:, 2] * x[2] + poses[:, :3, 3].T[:, st.kf]
    front = pc[2] > 0
    z = np.where(front, pc[2], 1.0)
    u = fx * pc[0] / z + cx
    r = problem.obs_uv[st.obs].T - np.stack([u, fy * pc[1] / z + cy])
    r = np.where(front, r, 2.0 * fx)
    if st.right is not None and st.has_right is not None:  # third row u_R = u - bf / z (0 without depth)
        r_right = np.where(front, np.where(st.has_right, st.right, 0.0) - (u - problem.bf / z), 2.0 * fx)
        r = np.concatenate([r, np.where(st.has_right, r_right, 0.0)[None]])
    e = np.sqrt(_sq(r)) / problem.obs_sigma[st.obs]
    return pc, front, rot, r, e


def _cost(e: np.ndarray, k: float | np.ndarray = HUBER_K) -> float:
    return float(np.where(e <= k, 0.5 * e**2, k * e - 0.5 * k**2).sum())


LOWER = ((0, 0), (1, 0), (2, 0), (1, 1), (2, 1), (2, 2))
"""The entries of a symmetric 3 x 3 block that are kept (``v (6, P')``)."""


class _Linearization:
    """The blocks of the normal equations at the current values: ``jp (2, 3, M)``, ``jc (2, 6, Q)``, ``v (6, P')``
    (:data:`LOWER` entries), ``bp (3, P')``, ``wm (6, 3, Q)``, ``u (6, 6, F)``, ``bc (6, F)``."""

    def __init__(self, problem: BundleProblem, st: _Structure, residuals: tuple) -> None:
        fx, fy = problem.intrinsics[0], problem.intrinsics[1]
        pc, front, rot, self.r, e = residuals
        self.error = _cost(e, st.huber_k)
        self.w = np.minimum(1.0, st.huber_k / np.maximum(e, 1e-300)) / problem.obs_sigma[st.obs] ** 2
        self.old_linear = 0.5 * float((self.w * _sq(self.r)).sum())
        x, y, z = pc
        iz = np.where(front, 1.0 / np.where(front, z, 1.0), 0.0)
        a, c = fx * iz, -fx * x * iz * iz  # d u / d pc = (a, 0, c)
        b, d = fy * iz, -fy * y * iz * iz  # d v / d pc = (0, b, d)
        rows = [a * rot[0] + c * rot[2], b * rot[1] + d * rot[2]]
        a_r = c_r = np.zeros(0)
        if st.has_right is not None:  # d u_R / d pc = (a, 0, c + bf / z^2), zero without depth
            a_r = np.where(st.has_right, a, 0.0)
            c_r = np.where(st.has_right, c + problem.bf * iz * iz, 0.0)
            rows.append(a_r * rot[0] + c_r * rot[2])
        self.jp = np.stack(rows)
        wjp = self.w * self.jp
        self.v = _run_sum(np.stack([_tw(wjp[:, i], self.jp[:, j]) for i, j in LOWER]), st.pt_starts)
        self.bp = _run_sum(_tw(wjp, self.r), st.pt_starts)
        a, b, c, d, x, y, z, w = (t[st.q] for t in (a, b, c, d, x, y, z, self.w))
        jc = np.zeros((len(rows), 6, len(st.q)))  # (d pi / d pc) [-[pc]x | I]
        jc[0, 0], jc[0, 1], jc[0, 2], jc[0, 3], jc[0, 5] = c * y, a * z - c * x, -a * y, a, c
        jc[1, 0], jc[1, 1], jc[1, 2], jc[1, 4], jc[1, 5] = d * y - b * z, -d * x, b * x, b, d
        if st.has_right is not None:
            a_r, c_r = a_r[st.q], c_r[st.q]
            jc[2, 0], jc[2, 1], jc[2, 2], jc[2, 3], jc[2, 5] = c_r * y, a_r * z - c_r * x, -a_r * y, a_r, c_r
        self.jc = jc
        wjc = w * jc
        self.wm = _tw(wjc, self.jp[:, :, st.q])
        self.u = np.empty((6, 6, len(st.cams)))
        for i, (s, e) in enumerate(st.cam_runs):  # one BLAS product per camera
            self.u[:, :, i] = np.tensordot(wjc[:, :, s:e], jc[:, :, s:e], axes=([0, 2], [0, 2]))
        self.bc = _run_sum(_tw(wjc, self.r[:, st.q]), st.cam_starts)
        self.v_floor = V_FLOOR * (self.v[0] + self.v[3] + self.v[5]) + 1e-300


def _inverse_cholesky(v: np.ndarray, damping: np.ndarray) -> tuple[np.ndarray, ...]:
    """Entries ``(m00, m10, m11, m20, m21, m22)`` of ``L^-1``, ``L L^T = v + damping I``, for :data:`LOWER`
    entries ``v (6, N)``."""
    l00 = np.sqrt(v[0] + damping)
    l10, l20 = v[1] / l00, v[2] / l00
    l11 = np.sqrt(v[3] + damping - l10**2)
    l21 = (v[4] - l20 * l10) / l11
    l22 = np.sqrt(v[5] + damping - l20**2 - l21**2)
    m00, m11, m22 = 1.0 / l00, 1.0 / l11, 1.0 / l22
    m10 = -l10 * m00 * m11
    return m00, m10, m11, -(l20 * m00 + l21 * m10) * m22, -l21 * m11 * m22, m22


def _lower(m: tuple[np.ndarray, ...], g: np.ndarray) -> np.ndarray:
    m00, m10, m11, m20, m21, m22 = m
    return np.stack([m00 * g[0], m10 * g[0] + m11 * g[1], m20 * g[0] + m21 * g[1] + m22 * g[2]])


def _step(st: _Structure, lin: _Linearization, lam: float) -> tuple[np.ndarray, np.ndarray] | None:
    """``(camera steps (F, 6), point steps (3, P'))`` of the damped system, None if it is not positive definite."""
    n_free = len(st.cams)
    m = _inverse_cholesky(lin.v, lam + lin.v_floor)
    if not all(np.isfinite(t).all() for t in m):
        return None
    m00, m10, m11, m20, m21, m22 = (t[st.q_slot] for t in m)
    wm = lin.wm
    z = np.stack([wm[:, 0] * m00, wm[:, 0] * m10 + wm[:, 1] * m11, wm[:, 0] * m20 + wm[:, 1] * m21 + wm[:, 2] * m22],
                 axis=1)  # (6, 3, Q): W_m L^-T
    s = np.zeros((6 * n_free, 6 * n_free))
    for sel, flat, r0, r1, cols in st.chunks:
        dense = np.zeros((r1 - r0) * cols)
        dense[flat] = z[:, :, sel]
        dense = dense.reshape(r1 - r0, cols)
        s[r0:r1, r0:r1] -= dense @ dense.T
    u = lin.u + lam * np.eye(6)[:, :, None]
    for i in range(n_free):  # the F diagonal blocks
        s[6 * i:6 * i + 6, 6 * i:6 * i + 6] += u[:, :, i]
    s = 0.5 * (s + s.T)
    h = _lower(m, lin.bp)[:, st.q_slot]
    rhs = lin.bc - _run_sum(z[:, 0] * h[0] + z[:, 1] * h[1] + z[:, 2] * h[2], st.cam_starts)
    dc = np.zeros((n_free, 6))
    if n_free:
        try:
            chol = np.linalg.cholesky(s)
        except np.linalg.LinAlgError:
            return None
        dc = np.linalg.solve(chol.T, np.linalg.solve(chol, rhs.T.reshape(-1))).reshape(n_free, 6)
    dcq = dc.T[:, st.f]
    wtd = (wm * dcq[:, None]).sum(0)  # (3, Q): W_m^T dc
    g = lin.bp - np.stack([np.bincount(st.q_slot, wtd[k], len(st.pts)) for k in range(3)])
    t = _lower(m, g)
    m00, m10, m11, m20, m21, m22 = m
    dp = np.stack([m00 * t[0] + m10 * t[1] + m20 * t[2], m11 * t[1] + m21 * t[2], m22 * t[2]])  # L^-T L^-1 g
    if not (np.isfinite(dc).all() and np.isfinite(dp).all()):
        return None
    return dc, dp


def _retract(st: _Structure, poses: np.ndarray, points: np.ndarray, dc: np.ndarray,
             dp: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    poses = poses.copy()
    for i, k in enumerate(st.cams.tolist()):
        step = np.eye(4)
        step[:3, :3] = so3_exp(dc[i, :3])
        step[:3, 3] = dc[i, 3:]
        poses[k] = step @ poses[k]
    points = points.copy()
    points[st.pts] += dp.T
    return poses, points


def _predicted(st: _Structure, lin: _Linearization, dc: np.ndarray, dp: np.ndarray) -> float:
    """Decrease of the linearized (reweighted) cost by the step."""
    jd = (lin.jp * dp[:, st.slot][None]).sum(1)
    jd[:, st.q] += (lin.jc * dc.T[:, st.f][None]).sum(1)
    rl = lin.r - jd
    return lin.old_linear - 0.5 * float((lin.w * _sq(rl)).sum())


def _optimize(problem: BundleProblem, use: np.ndarray, poses: np.ndarray, points: np.ndarray,
              iterations: int, should_stop: Callable[[], bool] | None = None
              ) -> tuple[np.ndarray, np.ndarray, float, float]:
    """One Levenberg-Marquardt run on the observations ``use``: ``(poses, points, initial, final error)``;
    ``should_stop()`` true ends it after the current step."""
    if not use.any():
        return poses, points, 0.0, 0.0
    st = _Structure(problem, use)
    lin = _Linearization(problem, st, _residuals(problem, st, poses, points))
    initial = error = lin.error
    lam = LAMBDA_INITIAL
    accepted = 0
    while error > 0.0 and accepted < iterations:
        while True:  # lambdas until a step is accepted, or lambda too large
            ok, step = False, _step(st, lin, lam)
            if step is not None:
                predicted = _predicted(st, lin, *step)
                if predicted >= 0.0:
                    new_poses, new_points = _retract(st, poses, points, *step)
                    new_residuals = _residuals(problem, st, new_poses, new_points)
                    new_error = _cost(new_residuals[-1], st.huber_k)
                    if predicted > np.finfo(float).eps * lin.old_linear:
                        ok = error - new_error > MIN_MODEL_FIDELITY * predicted
                    else:
                        ok = new_error <= error
            if ok:
                lam /= LAMBDA_FACTOR
                break
            lam *= LAMBDA_FACTOR
            if lam >= LAMBDA_MAX:
                return poses, points, initial, error
        accepted += 1
        poses, points = new_poses, new_points
        decrease, error = error - new_error, new_error
        if decrease <= ABSOLUTE_TOL or decrease <= RELATIVE_TOL * (error + decrease):
            break
        if should_stop is not None and should_stop():
            break
        if accepted < iterations:
            lin = _Linearization(problem, st, new_residuals)
    return poses, points, initial, error


def solve(problem: BundleProblem, should_stop: Callable[[], bool] | None = None) -> BundleResult:
    """Run the bundle adjustment; keyframes or points without observations keep their values.

    ``should_stop()``, asked after every accepted step, ends it early (as ORB-SLAM aborts a local BA when a new
    keyframe arrives): the values reached so far are returned, with the outlier test on them."""
    use = np.ones(len(problem.obs_kf), dtype=bool)
    poses = np.array(problem.cam_from_world, dtype=float)
    points = np.array(problem.points, dtype=float)
    passes = [(max(1, problem.iterations // 2), True), (problem.iterations, False)]
    if not problem.remove_outliers:
        passes = [(problem.iterations, False)]
    initial_error = final_error = 0.0
    for n, (iterations, then_filter) in enumerate(passes):
        poses, points, start, final_error = _optimize(problem, use, poses, points, iterations, should_stop)
        if n == 0:
            initial_error = start
        if should_stop is not None and should_stop():
            break
        if then_filter:
            use &= _residual_test(problem, poses, points)
    return finish_result(problem, poses, points, initial_error, final_error)
