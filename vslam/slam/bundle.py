"""Bundle adjustment with gtsam, as a pure function of a frozen problem (so that it can run in a worker process).

Keyframe poses enter gtsam as ``world_from_cam`` (gtsam's camera pose convention); the message carries
``cam_from_world`` like the rest of the project. Observations are ideal pinhole pixels with a per-observation
standard deviation (the pyramid level's scale); the loss is Huber with the 2-DOF chi-square 95 % threshold. As in
ORB-SLAM's local BA, a first short solve is followed by the removal of observations that still fail the
chi-square test or lie behind the camera, and a second solve.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np

from vslam.slam.geometry import CHI2_2DOF
from vslam.transforms import invert_pose, orthonormalize_pose

if TYPE_CHECKING:
    import gtsam


@dataclass(frozen=True)
class BundleProblem:
    """Keyframes, landmarks and observations of one bundle adjustment."""

    intrinsics: tuple[float, float, float, float]
    """``(fx, fy, cx, cy)`` of the ideal pinhole camera."""
    kf_ids: np.ndarray
    """``(K,)`` keyframe ids."""
    cam_from_world: np.ndarray
    """``(K, 4, 4)`` initial keyframe poses."""
    fixed: np.ndarray
    """``(K,)`` bool, keyframes held fixed."""
    point_ids: np.ndarray
    """``(P,)`` landmark ids."""
    points: np.ndarray
    """``(P, 3)`` initial landmark positions, world frame."""
    obs_kf: np.ndarray
    """``(M,)`` index into ``kf_ids`` of each observation."""
    obs_point: np.ndarray
    """``(M,)`` index into ``point_ids``."""
    obs_uv: np.ndarray
    """``(M, 2)`` observed pixels."""
    obs_sigma: np.ndarray
    """``(M,)`` standard deviation of each observation, pixels."""
    iterations: int = 10
    """Levenberg-Marquardt iterations of the second solve (the first takes half as many)."""
    remove_outliers: bool = True
    """Whether to drop failing observations between the two solves."""
    solver: str = "schur"
    """``schur``: :func:`vslam.slam.bundle_schur.solve` (numpy, Schur complement); ``gtsam``: :func:`solve`;
    ``ceres``: :func:`vslam.slam.bundle_colmap.solve` (pycolmap)."""
    epoch: int = 0
    """The map's :attr:`~vslam.slam.map.Map.epoch` when the problem was made (a later correction makes the
    result stale)."""
    obs_right: np.ndarray | None = None
    """``(M,)`` observed virtual right column ``u_R = u - bf / z`` of each observation with depth (RGB-D), NaN
    for the others; ``None``: a monocular problem (every observation 2-D)."""
    bf: float = 0.0
    """Baseline times focal length of the virtual stereo camera, pixels * metres (with ``obs_right``)."""


@dataclass(frozen=True)
class BundleResult:
    """Optimized values of a :class:`BundleProblem`, in the same order."""

    kf_ids: np.ndarray
    """``(K,)`` keyframe ids."""
    cam_from_world: np.ndarray
    """``(K, 4, 4)`` optimized poses."""
    point_ids: np.ndarray
    """``(P,)`` landmark ids."""
    points: np.ndarray
    """``(P, 3)`` optimized positions."""
    obs_inlier: np.ndarray
    """``(M,)`` bool, observations that pass the chi-square and depth test at the end."""
    initial_error: float
    """Graph error before optimization."""
    final_error: float
    """Graph error after optimization."""


def _graph(problem: BundleProblem, k: gtsam.Cal3_S2) -> gtsam.NonlinearFactorGraph:
    import gtsam
    """The factor graph: observation ``m`` is factor ``m``, then the priors of the fixed keyframes."""
    graph = gtsam.NonlinearFactorGraph()
    huber = gtsam.noiseModel.mEstimator.Huber.Create(float(np.sqrt(CHI2_2DOF)))
    models: dict[float, gtsam.noiseModel.Base] = {}
    X, L = gtsam.symbol_shorthand.X, gtsam.symbol_shorthand.L  # noqa: N806
    factor = gtsam.GenericProjectionFactorCal3_S2
    stereo = _StereoFactors(problem) if problem.obs_right is not None else None
    for m, (uv, s, i, j) in enumerate(zip(problem.obs_uv, problem.obs_sigma.tolist(), problem.obs_kf.tolist(),
                                          problem.obs_point.tolist(), strict=True)):
        if stereo is not None and stereo.has(m):
            graph.add(stereo.factor(m, X(i), L(j)))
            continue
        model = models.get(s)
        if model is None:
            model = gtsam.noiseModel.Robust.Create(huber, gtsam.noiseModel.Isotropic.Sigma(2, s))
            models[s] = model
        graph.add(factor(uv, model, X(i), L(j), k))
    # a tight prior rather than a hard equality: gtsam eliminates it several times faster
    fixed_model = gtsam.noiseModel.Isotropic.Sigma(6, 1e-6)
    for i in np.flatnonzero(problem.fixed):
        graph.add(gtsam.PriorFactorPose3(X(int(i)), gtsam.Pose3(invert_pose(problem.cam_from_world[i])), fixed_model))
    return graph


class _StereoFactors:
    """RGB-D observations as gtsam ``GenericStereoFactor3D`` ``(u, u_R, v)`` factors (robust Huber at the 3-DOF
    chi-square threshold, the level's sigma on each coordinate)."""

    def __init__(self, problem: BundleProblem) -> None:
        import gtsam

        from vslam.slam.depth import CHI2_3DOF

        assert problem.obs_right is not None
        fx, fy, cx, cy = problem.intrinsics
        self.problem = problem
        self.k = gtsam.Cal3_S2Stereo(fx, fy, 0.0, cx, cy, problem.bf / fx)
        self.huber = gtsam.noiseModel.mEstimator.Huber.Create(float(np.sqrt(CHI2_3DOF)))
        self.models: dict[float, gtsam.noiseModel.Base] = {}

    def has(self, m: int) -> bool:
        """Whether observation ``m`` has depth."""
        assert self.problem.obs_right is not None
        return bool(np.isfinite(self.problem.obs_right[m]))

    def factor(self, m: int, pose_key: int, point_key: int) -> gtsam.NonlinearFactor:
        """The factor of observation ``m``."""
        import gtsam

        p = self.problem
        assert p.obs_right is not None
        s = float(p.obs_sigma[m])
        model = self.models.get(s)
        if model is None:
            model = gtsam.noiseModel.Robust.Create(self.huber, gtsam.noiseModel.Isotropic.Sigma(3, s))
            self.models[s] = model
        measured = gtsam.StereoPoint2(float(p.obs_uv[m, 0]), float(p.obs_right[m]), float(p.obs_uv[m, 1]))
        return gtsam.GenericStereoFactor3D(measured, model, pose_key, point_key, self.k)


def finish_result(problem: BundleProblem, poses: np.ndarray, points: np.ndarray, initial_error: float,
                  final_error: float) -> BundleResult:
    """The :class:`BundleResult` of solved ``poses`` ``(K, 4, 4)`` and ``points`` ``(P, 3)`` (changed in place):
    the free keyframes that have observations re-orthonormalized, every observation classified by the residual
    test (the two numpy-side solvers end the same way)."""
    moved = np.zeros(len(poses), dtype=bool)
    moved[problem.obs_kf] = True
    for k in np.flatnonzero(moved & ~problem.fixed):
        poses[k] = orthonormalize_pose(poses[k])
    inlier = _residual_test(problem, poses, points)
    return BundleResult(problem.kf_ids, poses, problem.point_ids, points, inlier, initial_error, final_error)


def _residual_test(problem: BundleProblem, poses: np.ndarray, points: np.ndarray) -> np.ndarray:
    fx, fy, cx, cy = problem.intrinsics
    t = poses[problem.obs_kf]
    pc = np.einsum("mij,mj->mi", t[:, :3, :3], points[problem.obs_point]) + t[:, :3, 3]
    z = pc[:, 2]
    with np.errstate(divide="ignore", invalid="ignore"):
        uv = np.stack([fx * pc[:, 0] / z + cx, fy * pc[:, 1] / z + cy], axis=1)
    chi2 = ((uv - problem.obs_uv) ** 2).sum(1) / problem.obs_sigma**2
    if problem.obs_right is None:
        return (z > 0) & (chi2 < CHI2_2DOF)
    from vslam.slam.depth import CHI2_3DOF

    stereo = np.isfinite(problem.obs_right)
    with np.errstate(divide="ignore", invalid="ignore"):
        dr = np.where(stereo, problem.obs_right - (uv[:, 0] - problem.bf / z), 0.0)
    chi2 = chi2 + dr**2 / problem.obs_sigma**2
    return (z > 0) & (chi2 < np.where(stereo, CHI2_3DOF, CHI2_2DOF))


def solve(problem: BundleProblem) -> BundleResult:
    """Run the bundle adjustment; keyframes or points without observations keep their values. (gtsam is
    imported here: the default solver, :mod:`vslam.slam.bundle_schur`, does without it, and a worker process
    starts faster.)"""
    import gtsam

    X, L = gtsam.symbol_shorthand.X, gtsam.symbol_shorthand.L  # noqa: N806
    fx, fy, cx, cy = problem.intrinsics
    k = gtsam.Cal3_S2(fx, fy, 0.0, cx, cy)
    n_obs = len(problem.obs_kf)
    use = np.ones(n_obs, dtype=bool)
    values = gtsam.Values()
    seen_kf = np.zeros(len(problem.kf_ids), dtype=bool)
    seen_kf[problem.obs_kf] = True
    seen_kf |= problem.fixed
    seen_pt = np.zeros(len(problem.point_ids), dtype=bool)
    seen_pt[problem.obs_point] = True
    for i in np.flatnonzero(seen_kf):
        values.insert(X(int(i)), gtsam.Pose3(invert_pose(problem.cam_from_world[i])))
    for j in np.flatnonzero(seen_pt):
        values.insert(L(int(j)), gtsam.Point3(*problem.points[j]))
    poses = problem.cam_from_world.copy()
    points = problem.points.copy()
    initial_error = final_error = 0.0
    passes = [(max(1, problem.iterations // 2), True), (problem.iterations, False)]
    if not problem.remove_outliers:
        passes = [(problem.iterations, False)]
    graph = _graph(problem, k)
    for iterations, then_filter in passes:
        params = gtsam.LevenbergMarquardtParams()
        params.setMaxIterations(iterations)
        params.setRelativeErrorTol(1e-5)
        params.setAbsoluteErrorTol(1e-6)
        optimizer = gtsam.LevenbergMarquardtOptimizer(graph, values, params)
        if initial_error == 0.0:
            initial_error = float(graph.error(values))
        try:
            values = optimizer.optimize()
        except RuntimeError:
            break  # indeterminate system: keep the last values
        final_error = float(graph.error(values))
        for i in np.flatnonzero(seen_kf):
            poses[i] = invert_pose(values.atPose3(X(int(i))).matrix())
        for j in np.flatnonzero(seen_pt):
            points[j] = values.atPoint3(L(int(j)))
        if then_filter and problem.remove_outliers:
            drop = use & ~_residual_test(problem, poses, points)
            for m in np.flatnonzero(drop).tolist():
                graph.remove(m)
            use &= ~drop
    inlier = _residual_test(problem, poses, points)
    return BundleResult(problem.kf_ids, poses, problem.point_ids, points, inlier, initial_error, final_error)


def solve_any(problem: BundleProblem, should_stop: Callable[[], bool] | None = None) -> BundleResult:
    """Solve with the problem's :attr:`~BundleProblem.solver`; ``should_stop()`` may end the ``schur`` solver
    early (see :func:`vslam.slam.bundle_schur.solve`)."""
    if problem.solver == "gtsam":
        return solve(problem)
    if problem.solver == "ceres":
        from vslam.slam.bundle_colmap import solve as solve_ceres

        return solve_ceres(problem)
    from vslam.slam.bundle_schur import solve as solve_schur

    return solve_schur(problem, should_stop)
