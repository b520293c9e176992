"""A smooth correction field of the camera, self-calibrated by the final bundle adjustment, kept only when it
predicts landmarks it was not fitted on.

The radial refinement (:mod:`vslam.slam.self_calibration`) takes KITTI 07's first-turn scale drift from 25 % to
about 5 %; what remains is a calibration bias that no radial or Brown model expresses (Krešo and Šegvić, "Improving
the egomotion estimation by correcting the calibration bias", VISAPP 2015, learn it per camera as a deformation
field from ground truth). Here the field is estimated from the run's own map: the camera's normalized distorted
coordinates get ``sum_n a_n phi_n(x, y)`` and ``sum_n b_n phi_n(x, y)`` added, ``phi`` the monomials of degree 2
to :data:`FIELD_DEGREE` of the ideal normalized coordinates (:attr:`vslam.camera.Camera.correction`), optimized
with the focal length and ``k2`` (``k1`` is held: the cubic terms include ``k1 x r^2``), the keyframe poses and the
landmarks (the first keyframe held).
Degrees 0 and 1 are left out: the principal point, the aspect and the skew trade with the poses in a sequence's
self-calibration.

It is tried only when the radial refinement was accepted (:meth:`vslam.slam.system.Slam` ``_finish``): a camera
file that the radial test finds right is trusted. On TUM's teddy (a rolling-shutter Kinect, its file not refined)
a field tried anyway predicted held-out landmarks better and still made the trajectory worse (``--sync``: 9.7 ->
10.6 mm), so what a field absorbs there is not only the lens.

**The test is a cross-validation**, not a likelihood ratio: the observations of one map are not independent (a
landmark's keypoints share its patch's localization error over its views), so chi-square drops overstate the
evidence (on the stress suite's exact cameras a field of 24 terms lowered the cost by 2-7 times its chi-square
quantile). The landmarks are split at random into :data:`FOLDS` folds; for each, the camera is fitted on the other
folds (poses, their landmarks and the camera free) twice, with the radial terms alone and with the field, and the
fold's landmarks are re-optimized (with the poses) with the camera held at each. Each held-out landmark's cost
without the field minus with it is one sample; the field is taken when their mean exceeds :data:`MIN_Z` standard
errors (a one-sided test at 99 %). On recorded final maps (``docs/profile.md``), KITTI 07's two gave z 2.86 and
2.93 (the folds' summed gains 28 and 34, chi-square units), the six stress scenarios' exact cameras -2.4 to 1.4
(at 99.9 %, 3.09, KITTI's would not pass: the gain, real on its ground truth, is carried by a minority of the
landmarks, half of the per-landmark gains being positive, and a rank test does not see it).

The solver is Levenberg-Marquardt on the normal equations with the landmarks eliminated (their 3 x 3 blocks), the
reduced system over the free poses and the camera parameters dense and built in chunks of landmarks over the
cameras that see them; the observations are at most :data:`MAX_OBSERVATIONS` (every k-th landmark), so a solve
takes about a second and the whole test 10 s on KITTI 07.
"""

from __future__ import annotations

import dataclasses
import logging
from dataclasses import dataclass
from typing import Any

import numpy as np

from vslam.camera import Camera, correction_basis
from vslam.slam.bundle import BundleProblem, BundleResult
from vslam.slam.bundle_schur import HUBER_K
from vslam.slam.self_calibration import (
    MAX_FOCAL_CHANGE,
    MAX_RADIAL,
    MIN_POSE_OBSERVATIONS,
    calibration_observations,
    square_pixels,
    unsupported,
)
from vslam.transforms import make_pose, so3_exp

log = logging.getLogger(__name__)

FIELD_DEGREE = 4
"""Highest degree of the field's monomials (degrees 2-4: 12 per axis, 24 coefficients)."""
MAX_BORDER_CHANGE = 0.02
"""Largest accepted change of a ray's pixel along the image border, from the given camera to the refined one, as
a fraction of the image diagonal (beyond it the fit is not a correction of a calibrated camera)."""
ITERATIONS = 30
"""Levenberg-Marquardt steps at most per solve."""
MAX_OBSERVATIONS = 80_000
"""Observations taken at most (the landmarks thinned evenly). A field of 24 terms needs more than the radial
refinement's three: on two KITTI 07 maps its held-out gains over the radial terms (two halves of the landmarks)
were -7 to 2 on 14 000-18 000 observations, -3 to 20 on 37 000-42 000."""
FOLDS = 3
"""Folds of the cross-validation over landmarks."""
MIN_Z = 2.33
"""The held-out landmarks' mean gain must exceed this many standard errors (one-sided 99 %): the landmarks are the
units of the test (a landmark's observations share its patch's errors, different landmarks' much less)."""
CHUNK_POINTS = 300
"""Landmarks per chunk of the Schur complement's product."""


@dataclass(frozen=True)
class FieldRefinement:
    """What :func:`refine_field` found."""

    camera: Camera
    """The camera with the field when :attr:`accepted`, else the given one."""
    accepted: bool
    """Whether the field passed the cross-validation (and the map should take the camera)."""
    reason: str
    """Why not, or ``"accepted"``."""
    held_out_gains: tuple[float, ...]
    """Per fold of the landmarks: its cost (chi-square units, poses and its landmarks re-optimized) with the camera
    fitted on the other folds with the radial terms alone, minus with the field too."""
    z: float
    """The mean of the held-out landmarks' gains over its standard error (the test's statistic)."""
    max_px: float
    """Largest change of a ray's pixel along the image border from the given camera to the fitted one, pixels
    (0 when none was fitted)."""
    observations: int
    """Observations taking part."""

    def to_json(self) -> dict[str, Any]:
        """A JSON-serializable summary."""
        return {"accepted": self.accepted, "reason": self.reason,
                "held_out_gains": [round(g, 2) for g in self.held_out_gains], "z": round(self.z, 3),
                "max_px": round(self.max_px, 3), "observations": self.observations,
                "coefficients": len(self.camera.correction)}


@dataclass(frozen=True)
class _Observations:
    """Observations of a calibration problem: keyframe ``kf`` ``(M,)`` and landmark ``point`` ``(M,)`` indices,
    distorted pixels ``uv`` ``(M, 2)`` of square pixels (focal length ``fx`` on both axes), ``sigma`` ``(M,)``."""

    kf: np.ndarray
    point: np.ndarray
    uv: np.ndarray
    sigma: np.ndarray

    def subset(self, points: np.ndarray) -> tuple[_Observations, np.ndarray]:
        """The observations of landmarks ``points`` (indices), renumbered; and those indices in the new order."""
        keep = np.isin(self.point, points)
        used = np.unique(self.point[keep])
        renumber = np.full(int(self.point.max()) + 1, -1)
        renumber[used] = np.arange(len(used))
        sub = _Observations(self.kf[keep], renumber[self.point[keep]], self.uv[keep], self.sigma[keep])
        return sub, used


@dataclass(frozen=True)
class _Intrinsics:
    """The camera's parameters in the solver: focal length (square pixels), radial terms, field, and whether
    they are free."""

    f: float
    k: np.ndarray
    """``(2,)`` k1, k2."""
    field: np.ndarray
    """``(2, n)`` coefficients of x and y."""
    cx: float
    cy: float
    free: str
    """``"none"``; ``"radial"``: f, k1, k2; ``"field"``: f, k2 and the field (k1 held: the field's cubic terms
    include ``k1 x r^2``)."""

    @property
    def size(self) -> int:
        """Free parameters."""
        return {"none": 0, "radial": 3, "field": 2 + self.field.size}[self.free]

    def moved(self, step: np.ndarray) -> _Intrinsics:
        if self.free == "radial":
            return dataclasses.replace(self, f=self.f + step[0], k=self.k + step[1:3])
        return dataclasses.replace(self, f=self.f + step[0], k=self.k + [0.0, step[1]],
                                   field=self.field + step[2:].reshape(self.field.shape))


def _residuals(cam: _Intrinsics, poses: np.ndarray, points: np.ndarray, obs: _Observations, jacobians: bool):
    """Whitened residuals ``(M, 2)`` (observed minus predicted) and, with ``jacobians``, their derivatives by the
    pose (left perturbation ``(omega, v)`` in the camera frame, ``(M, 2, 6)``), the landmark ``(M, 2, 3)`` and the
    camera parameters ``(M, 2, C)``."""
    rot, trans = poses[obs.kf, :3, :3], poses[obs.kf, :3, 3]
    pc = (rot @ points[obs.point][:, :, None])[:, :, 0] + trans
    z = pc[:, 2]
    xy = pc[:, :2] / z[:, None]
    x, y = xy[:, 0], xy[:, 1]
    r2 = x * x + y * y
    g = 1.0 + cam.k[0] * r2 + cam.k[1] * r2 * r2
    phi, dphi_x, dphi_y = correction_basis(xy, cam.field.shape[1])
    xd = g * x + phi @ cam.field[0]
    yd = g * y + phi @ cam.field[1]
    pred = np.stack([cam.f * xd + cam.cx, cam.f * yd + cam.cy], axis=1)
    res = (obs.uv - pred) / obs.sigma[:, None]
    if not jacobians:
        return res, None
    m = len(z)
    dg = 2.0 * cam.k[0] + 4.0 * cam.k[1] * r2  # d g / d (r2), times 2 x or 2 y below
    d_xy = np.empty((m, 2, 2))
    d_xy[:, 0, 0] = g + x * dg * x + dphi_x @ cam.field[0]
    d_xy[:, 0, 1] = x * dg * y + dphi_y @ cam.field[0]
    d_xy[:, 1, 0] = y * dg * x + dphi_x @ cam.field[1]
    d_xy[:, 1, 1] = g + y * dg * y + dphi_y @ cam.field[1]
    d_pc = np.zeros((m, 2, 3))
    d_pc[:, 0, 0] = d_pc[:, 1, 1] = 1.0 / z
    d_pc[:, 0, 2], d_pc[:, 1, 2] = -x / z, -y / z
    j_pc = cam.f * (d_xy @ d_pc)  # d pred / d pc
    skew = np.zeros((m, 3, 3))
    skew[:, 0, 1], skew[:, 0, 2], skew[:, 1, 2] = -pc[:, 2], pc[:, 1], -pc[:, 0]
    skew[:, 1, 0], skew[:, 2, 0], skew[:, 2, 1] = pc[:, 2], -pc[:, 1], pc[:, 0]
    j_pose = np.concatenate([-(j_pc @ skew), j_pc], axis=2)
    j_point = j_pc @ rot
    f_cols = [np.stack([xd, yd], axis=1)]  # d pred / d f
    if cam.free == "radial":
        f_cols.append(cam.f * r2[:, None] * xy)
    if cam.free != "none":
        f_cols.append(cam.f * (r2 * r2)[:, None] * xy)
    j_cam = np.stack(f_cols, axis=2) if cam.free != "none" else np.zeros((m, 2, 0))
    if cam.free == "field":
        zero = np.zeros_like(phi)
        j_cam = np.concatenate([j_cam, np.stack([cam.f * phi, zero], axis=1), np.stack([zero, cam.f * phi], axis=1)],
                               axis=2)
    s = -1.0 / obs.sigma[:, None, None]
    return res, (j_pose * s, j_point * s, j_cam * s)


def _robust(res: np.ndarray) -> np.ndarray:
    """The robust cost of each residual ``(M, 2)`` in chi-square units: ``e^2`` within the Huber threshold,
    ``2 k e - k^2`` beyond."""
    e = np.linalg.norm(res, axis=1)
    return np.where(e <= HUBER_K, e * e, 2.0 * HUBER_K * e - HUBER_K * HUBER_K)


def _cost(res: np.ndarray) -> float:
    """The robust cost of residuals ``(M, 2)``, chi-square units."""
    return float(_robust(res).sum())


def _solve(cam: _Intrinsics, poses: np.ndarray, points: np.ndarray, obs: _Observations, free_pose: np.ndarray
           ) -> tuple[_Intrinsics, np.ndarray, np.ndarray, float]:
    """Levenberg-Marquardt over the free poses ``(K,)`` bool, all landmarks and the camera's free parameters;
    returns the camera, poses ``(K, 4, 4)`` cam_from_world, points ``(P, 3)`` and the final cost."""
    n_pose = int(free_pose.sum())
    index = np.full(len(poses), -1)
    index[free_pose] = np.arange(n_pose)
    g_size = 6 * n_pose + cam.size
    n_points = len(points)
    cost = _cost(_residuals(cam, poses, points, obs, False)[0])
    lam = 1e-5
    for _ in range(ITERATIONS):
        res, (j_pose, j_point, j_cam) = _residuals(cam, poses, points, obs, True)
        e = np.linalg.norm(res, axis=1)
        root_w = np.sqrt(np.where(e <= HUBER_K, 1.0, HUBER_K / np.maximum(e, 1e-12)))[:, None, None]
        j_pose, j_point, j_cam = j_pose * root_w, j_point * root_w, j_cam * root_w
        r = res * root_w[:, :, 0]
        cam_of = index[obs.kf]
        on = cam_of >= 0
        # the blocks of J^T J and J^T r
        h_gg = np.zeros((g_size, g_size))
        g_g = np.zeros(g_size)
        jt = j_pose[on].transpose(0, 2, 1)
        blocks = jt @ j_pose[on]
        pose_blocks = np.zeros((n_pose, 6, 6))
        np.add.at(pose_blocks, cam_of[on], blocks)
        for i in range(n_pose):
            h_gg[6 * i:6 * i + 6, 6 * i:6 * i + 6] = pose_blocks[i]
        g_pose = np.zeros((n_pose, 6))
        np.add.at(g_pose, cam_of[on], -(jt @ r[on][:, :, None])[:, :, 0])
        g_g[:6 * n_pose] = g_pose.ravel()
        c0 = 6 * n_pose
        if cam.size:
            pc_blocks = np.zeros((n_pose, 6, cam.size))
            np.add.at(pc_blocks, cam_of[on], jt @ j_cam[on])
            h_gg[:c0, c0:] = pc_blocks.reshape(6 * n_pose, cam.size)
            h_gg[c0:, :c0] = h_gg[:c0, c0:].T
            flat = j_cam.reshape(-1, cam.size)
            h_gg[c0:, c0:] = flat.T @ flat
            g_g[c0:] = -(flat.T @ r.ravel())
        v = np.zeros((n_points, 3, 3))
        jxt = j_point.transpose(0, 2, 1)
        np.add.at(v, obs.point, jxt @ j_point)
        g_x = np.zeros((n_points, 3))
        np.add.at(g_x, obs.point, -(jxt @ r[:, :, None])[:, :, 0])
        w_pose = j_pose.transpose(0, 2, 1) @ j_point  # (M, 6, 3), by the observation's camera
        w_cam = np.zeros((n_points, cam.size, 3))
        np.add.at(w_cam, obs.point, j_cam.transpose(0, 2, 1) @ j_point)
        while True:
            step = _damped_step(h_gg, g_g, v, g_x, w_pose, w_cam, obs.point, cam_of, on, lam, c0)
            if step is None:
                lam *= 10.0
                if lam > 1e5:
                    return cam, poses, points, cost
                continue
            d_g, d_x = step
            new_poses = poses.copy()
            for k in np.flatnonzero(free_pose):
                d = d_g[6 * index[k]:6 * index[k] + 6]
                new_poses[k] = make_pose(so3_exp(d[:3]), d[3:]) @ poses[k]
            new_cam = cam.moved(d_g[c0:]) if cam.size else cam
            new_points = points + d_x
            new_cost = _cost(_residuals(new_cam, new_poses, new_points, obs, False)[0])
            if new_cost < cost:
                gain = (cost - new_cost) / cost
                cam, poses, points, cost = new_cam, new_poses, new_points, new_cost
                lam = max(lam / 10.0, 1e-9)
                break
            lam *= 10.0
            if lam > 1e5:
                return cam, poses, points, cost
        if gain < 1e-6:
            break
    return cam, poses, points, cost


def _damped_step(h_gg: np.ndarray, g_g: np.ndarray, v: np.ndarray, g_x: np.ndarray, w_pose: np.ndarray,
                 w_cam: np.ndarray, point: np.ndarray, cam_of: np.ndarray, on: np.ndarray, lam: float, c0: int
                 ) -> tuple[np.ndarray, np.ndarray] | None:
    """The step of ``(H + lam I) d = g`` with the landmarks eliminated: ``(d_g (G,), d_x (P, 3))``; ``None`` when
    the reduced system is not positive definite."""
    n_points = len(v)
    v_inv = np.linalg.inv(v + (lam + 1e-9) * np.eye(3))
    u = (v_inv @ g_x[:, :, None])[:, :, 0]  # V^-1 g_x
    # Schur complement S = H_gg - sum_j W_j V_j^-1 W_j^T, W_j the (G, 3) coupling of landmark j
    s = h_gg + lam * np.eye(len(g_g))
    b = g_g.copy()
    obs_of = np.flatnonzero(on)
    first = np.full(n_points, np.iinfo(np.int64).max)
    np.minimum.at(first, point[obs_of], cam_of[obs_of])
    n_cam = w_cam.shape[1]
    local = np.full(n_points, -1)
    # landmarks in chunks ordered by the first camera that sees them, each chunk's product restricted to the
    # cameras that see its landmarks (a band on a forward trajectory) and the camera parameters
    for chunk in np.array_split(np.argsort(first, kind="stable"), max(1, n_points // CHUNK_POINTS)):
        local[chunk] = np.arange(len(chunk))
        sel = obs_of[local[point[obs_of]] >= 0]
        cams = np.unique(cam_of[sel])
        rows = np.concatenate([((6 * cams)[:, None] + np.arange(6)).ravel(), c0 + np.arange(n_cam)])
        w = np.zeros((len(rows), 3 * len(chunk)))
        cols = (3 * local[point[sel]])[:, None] + np.arange(3)
        rsel = (6 * np.searchsorted(cams, cam_of[sel]))[:, None] + np.arange(6)
        w[rsel[:, :, None], cols[:, None, :]] = w_pose[sel]  # one observation per (camera, landmark)
        if n_cam:
            w[6 * len(cams):, :] = w_cam[chunk].transpose(1, 0, 2).reshape(n_cam, -1)
        wv = (w.reshape(len(rows), -1, 3).transpose(1, 0, 2) @ v_inv[chunk]).transpose(1, 0, 2)
        s[np.ix_(rows, rows)] -= wv.reshape(len(rows), -1) @ w.T
        b[rows] -= w @ u[chunk].ravel()
        local[chunk] = -1
    try:
        chol = np.linalg.cholesky(s)
    except np.linalg.LinAlgError:
        return None
    d_g = np.linalg.solve(chol.T, np.linalg.solve(chol, b))
    # back-substitution: d_x_j = V_j^-1 (g_x_j - W_j^T d_g)
    wt_d = np.zeros((n_points, 3))
    sel = np.flatnonzero(on)
    d_pose = d_g[:c0].reshape(-1, 6)
    np.add.at(wt_d, point[sel], (d_pose[cam_of[sel]][:, None, :] @ w_pose[sel])[:, 0])
    if w_cam.shape[1]:
        wt_d += d_g[c0:] @ w_cam
    d_x = (v_inv @ (g_x - wt_d)[:, :, None])[:, :, 0]
    return d_g, d_x


def refine_field(problem: BundleProblem, result: BundleResult, camera: Camera, seed: int = 0) -> FieldRefinement:
    """Fit the correction field (with the focal length and ``k2``) on the final bundle adjustment's ``problem``
    (ideal pixels of ``camera``) and ``result`` (its optimum with ``camera``); accept it when the cross-validation
    over landmark folds (drawn with ``seed``) says so. See the module."""
    def kept(reason: str, gains: tuple[float, ...] = (), z: float = 0.0, max_px: float = 0.0, n: int = 0
             ) -> FieldRefinement:
        log.info("camera correction field not taken: %s", reason)
        return FieldRefinement(camera, False, reason, gains, z, max_px, n)

    why = unsupported(camera) or ("a camera with a correction field already" if camera.correction else None)
    if why is not None:
        return kept(why)
    use, points = calibration_observations(problem, result, MAX_OBSERVATIONS)
    if len(points) < 20:
        return kept("too few landmarks seen by three keyframes")
    aspect = camera.fy / camera.fx
    px = square_pixels(camera, problem.obs_uv[use])
    renumber = np.full(len(result.points), -1)
    renumber[points] = np.arange(len(points))
    obs = _Observations(problem.obs_kf[use], renumber[problem.obs_point[use]], px, problem.obs_sigma[use])
    xyz = result.points[points]
    seen = np.bincount(obs.kf, minlength=len(result.cam_from_world))
    free_pose = ~problem.fixed & (seen >= MIN_POSE_OBSERVATIONS)
    n = _n_terms(FIELD_DEGREE)
    k = np.array([*camera.distortion[:2], 0.0, 0.0][:2], dtype=float)
    start = _Intrinsics(camera.fx, k, np.zeros((2, n)), camera.cx, camera.cy, free="field")
    radial = dataclasses.replace(start, free="radial")
    fold = np.random.default_rng(seed).permutation(len(points)) % FOLDS
    gains, diffs = [], []
    for k_fold in range(FOLDS):  # fit on the other folds' landmarks, judge on this one's
        fit_on, fit_used = obs.subset(np.flatnonzero(fold != k_fold))
        sub, used = obs.subset(np.flatnonzero(fold == k_fold))
        with_field = _solve(start, result.cam_from_world, xyz[fit_used], fit_on, free_pose)[0]
        without = _solve(radial, result.cam_from_world, xyz[fit_used], fit_on, free_pose)[0]
        per_landmark = []
        for c in (without, with_field):
            held = dataclasses.replace(c, free="none")
            _, poses, pts, _ = _solve(held, result.cam_from_world, xyz[used], sub, free_pose)
            res = _residuals(held, poses, pts, sub, False)[0]
            per_landmark.append(np.bincount(sub.point, _robust(res), minlength=len(used)))
        diffs.append(per_landmark[0] - per_landmark[1])
        gains.append(float(diffs[-1].sum()))
    d = np.concatenate(diffs)
    z = float(d.mean() / (d.std(ddof=1) / np.sqrt(len(d)))) if len(d) > 1 and d.std() > 0 else 0.0
    if not z > MIN_Z:
        return kept(f"it does not predict held-out landmarks better than the radial terms alone (z {z:.2f}; "
                    f"gains {', '.join(f'{g:.1f}' for g in gains)})", tuple(gains), z, n=len(use))
    found = _solve(start, result.cam_from_world, xyz, obs, free_pose)[0]
    refined = dataclasses.replace(camera, fx=found.f, fy=found.f * aspect,
                                  distortion=(float(found.k[0]), float(found.k[1]), 0.0, 0.0),
                                  correction=tuple(float(c) for c in found.field.ravel()))
    max_px = _border_displacement(refined, camera)
    limit_px = MAX_BORDER_CHANGE * float(np.hypot(camera.width, camera.height))
    if abs(found.f / camera.fx - 1.0) > MAX_FOCAL_CHANGE or np.abs(found.k).max() > MAX_RADIAL or max_px > limit_px:
        return kept(f"implausible: f {found.f:.1f} (from {camera.fx:.1f}), k {found.k.round(4).tolist()}, rays moved "
                    f"up to {max_px:.1f} px", tuple(gains), z, max_px, len(use))
    log.info("camera correction field taken: rays moved up to %.2f px at the border, fx %.2f -> %.2f (held-out "
             "z %.2f, gains %s; %d observations)", max_px, camera.fx, found.f, z, ", ".join(f"{g:.1f}" for g in gains),
             len(use))
    return FieldRefinement(refined, True, "accepted", tuple(gains), z, max_px, len(use))


def _n_terms(degree: int) -> int:
    """Monomials of degree 2 to ``degree`` in two variables."""
    return sum(d + 1 for d in range(2, degree + 1))


def _border_displacement(camera: Camera, start: Camera) -> float:
    """Largest change of a ray's pixel along the image border from ``start`` to ``camera``, pixels."""
    u = np.linspace(0.0, camera.width - 1.0, 64)
    v = np.linspace(0.0, camera.height - 1.0, 32)
    border = np.concatenate([np.c_[u, np.zeros_like(u)], np.c_[u, np.full_like(u, camera.height - 1.0)],
                             np.c_[np.zeros_like(v), v], np.c_[np.full_like(v, camera.width - 1.0), v]])
    rays = np.c_[start.undistort_points(border), np.ones(len(border))]
    return float(np.linalg.norm(camera.project(rays) - border, axis=1).max())
