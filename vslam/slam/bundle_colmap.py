"""Bundle adjustment with pycolmap's Ceres solver: the :class:`~vslam.slam.bundle.BundleProblem` of
:func:`vslam.slam.bundle.solve` and :func:`vslam.slam.bundle_schur.solve`, as a ``pycolmap.Reconstruction``.

Same cost. COLMAP's observations carry no standard deviation, and its Huber loss (``ceres::HuberLoss(a)``,
``rho(s) = s`` for ``s <= a^2`` else ``2 a sqrt(s) - a^2``, the cost ``1/2 rho(|r|^2)``) acts on the pixel residual
of a camera. The whitened residual ``r_m / s_m`` of our loss is the pixel residual of a camera whose intrinsics are
divided by ``s_m`` observing ``uv_m / s_m``; so each distinct standard deviation (pyramid level) is one PINHOLE camera
``(fx, fy, cx, cy) / s``, all of them sensors of one rig with the identity as ``sensor_from_rig``, and a keyframe is a
frame of that rig holding one image per level it has observations at. With ``a = sqrt(5.991)`` the Ceres cost is
exactly ``sum_m rho_Huber(|r_m| / s_m)``, the graph error of the other two solvers. The intrinsics and the rig are
held constant; the fixed keyframes' ``rig_from_world`` too (with two of them, the gauge of a monocular map:
COLMAP's own gauge fixing is left off).

Same schedule as the other solvers: a first solve of ``iterations // 2``, the removal of the observations that fail
the chi-square or depth test (the reconstruction is rebuilt from the used observations), and a second solve of
``iterations``. Differences: Ceres counts every iteration in ``max_num_iterations`` (rejected steps too; ours count
accepted steps), damps ``J^T J`` by its diagonal (ours by ``lambda I``), and stops on a relative cost change of
``function_tolerance`` (:data:`FUNCTION_TOLERANCE`) without our 1e-6 absolute rule, and a point behind a camera
is left to COLMAP's cost function (the other two solvers give it a constant residual, ``robust_cost`` too).
"""

from __future__ import annotations

import logging
from typing import TYPE_CHECKING

import numpy as np

from vslam.slam.bundle import BundleProblem, BundleResult, _residual_test, finish_result
from vslam.slam.geometry import CHI2_2DOF

if TYPE_CHECKING:
    import pycolmap

log = logging.getLogger(__name__)

HUBER_K = float(np.sqrt(CHI2_2DOF))
FUNCTION_TOLERANCE = 1e-8
"""Ceres stops when a step would change the cost by less than this fraction (and drops that step). Our solvers stop
at 1e-5 (``RELATIVE_TOL``) but keep the last step and take more Gauss-Newton-like steps (lambda 1e-5, against
Ceres' trust region of 1e4 on a scaled Jacobian); at 1e-5 or 1e-6 here Ceres ends measurably short of their optimum
on real global problems (cost up to 3e-6 higher, keyframes 5e-3 degree and 8e-3 of the scene scale apart), at 1e-8
it reaches it (docs/benchmarks_global_ba.md)."""
NUM_THREADS = 1
"""Ceres threads: one, as the system runs BLAS on one thread (``Slam._one_blas_thread``)."""


def robust_cost(problem: BundleProblem, poses: np.ndarray, points: np.ndarray,
                use: np.ndarray | None = None) -> float:
    """``sum_m rho_Huber(|r_m| / s_m)`` over the observations ``use`` (all by default), a point behind its camera
    counting with the residual ``(2 fx, 2 fx)`` as in gtsam's projection factor: the graph error of
    :func:`vslam.slam.bundle.solve`."""
    sel = np.arange(len(problem.obs_kf)) if use is None else np.flatnonzero(use)
    fx, fy, cx, cy = problem.intrinsics
    t = poses[problem.obs_kf[sel]]
    pc = np.einsum("mij,mj->mi", t[:, :3, :3], points[problem.obs_point[sel]]) + t[:, :3, 3]
    front = pc[:, 2] > 0
    z = np.where(front, pc[:, 2], 1.0)
    r = problem.obs_uv[sel] - np.c_[fx * pc[:, 0] / z + cx, fy * pc[:, 1] / z + cy]
    r[~front] = 2.0 * fx
    e = np.sqrt((r**2).sum(1)) / problem.obs_sigma[sel]
    return float(np.where(e <= HUBER_K, 0.5 * e**2, HUBER_K * e - 0.5 * HUBER_K**2).sum())


def _reconstruction(problem: BundleProblem, use: np.ndarray, poses: np.ndarray, points: np.ndarray
                    ) -> tuple[pycolmap.Reconstruction, pycolmap.BundleAdjustmentConfig, np.ndarray, np.ndarray]:
    """The reconstruction of the observations ``use`` at ``poses`` / ``points``, its BA config, and the
    keyframes (frame ``i + 1`` is keyframe ``i``) and points (point3D ``j + 1`` is point ``j``) it holds."""
    import pycolmap

    fx, fy, cx, cy = problem.intrinsics
    obs = np.flatnonzero(use)
    sigmas, level = np.unique(problem.obs_sigma[obs], return_inverse=True)
    rec = pycolmap.Reconstruction()
    rig = pycolmap.Rig(rig_id=1)
    for c, s in enumerate(sigmas.tolist()):
        camera = pycolmap.Camera(camera_id=c + 1, model="PINHOLE", width=1, height=1,
                                 params=[fx / s, fy / s, cx / s, cy / s])
        rec.add_camera(camera)
        if c == 0:
            rig.add_ref_sensor(camera.sensor_id)
        else:
            rig.add_sensor(camera.sensor_id, pycolmap.Rigid3d())
    rec.add_rig(rig)
    kfs = np.unique(problem.obs_kf[obs])
    # observations grouped by (keyframe, level): one image each, its keypoints in the order of ``order``
    order = obs[np.lexsort((level, problem.obs_kf[obs]))]
    lev = np.empty(len(problem.obs_kf), dtype=np.intp)
    lev[obs] = level
    keys = problem.obs_kf[order] * len(sigmas) + lev[order]
    starts = np.flatnonzero(np.r_[True, keys[1:] != keys[:-1]]) if len(order) else np.zeros(0, np.intp)
    ends = np.r_[starts[1:], len(order)]
    image_of = np.zeros(len(problem.obs_kf), dtype=np.int64)
    index_in = np.zeros(len(problem.obs_kf), dtype=np.int64)
    frame_images: dict[int, list[pycolmap.Image]] = {int(i): [] for i in kfs.tolist()}
    for n, (a, b) in enumerate(zip(starts.tolist(), ends.tolist(), strict=True)):
        sel = order[a:b]
        i, c = int(problem.obs_kf[sel[0]]), int(lev[sel[0]])
        image = pycolmap.Image(name=f"{i}_{c}", keypoints=problem.obs_uv[sel] / sigmas[c], camera_id=c + 1,
                               image_id=n + 1)
        image_of[sel], index_in[sel] = n + 1, np.arange(len(sel))
        frame_images[i].append(image)
    for i, images in frame_images.items():
        frame = pycolmap.Frame(frame_id=i + 1, rig_id=1,
                               rig_from_world=pycolmap.Rigid3d(poses[i, :3, :4]))
        for image in images:
            frame.add_data_id(image.data_id)
        rec.add_frame(frame)
        for image in images:
            image.frame_id = i + 1
            rec.add_image(image)
        rec.register_frame(i + 1)
    by_point = obs[np.argsort(problem.obs_point[obs], kind="stable")]
    pts = problem.obs_point[by_point]
    p_starts = np.flatnonzero(np.r_[True, pts[1:] != pts[:-1]]) if len(pts) else np.zeros(0, np.intp)
    for a, b in zip(p_starts.tolist(), np.r_[p_starts[1:], len(pts)].tolist(), strict=True):
        j = int(pts[a])
        sel = by_point[a:b]
        track = pycolmap.Track()
        track.add_elements([pycolmap.TrackElement(int(im), int(k)) for im, k in
                            zip(image_of[sel].tolist(), index_in[sel].tolist(), strict=True)])
        rec.add_point3D_with_id(j + 1, pycolmap.Point3D(xyz=points[j], track=track))
    config = pycolmap.BundleAdjustmentConfig()
    for image_id in rec.reg_image_ids():
        config.add_image(image_id)
    for c in range(len(sigmas)):
        config.set_constant_cam_intrinsics(c + 1)
    for i in np.flatnonzero(problem.fixed).tolist():
        config.set_constant_rig_from_world_pose(i + 1)
    return rec, config, kfs, pts[p_starts]


def _options(iterations: int) -> pycolmap.BundleAdjustmentOptions:
    import pycolmap

    options = pycolmap.BundleAdjustmentOptions()
    options.refine_focal_length = False
    options.refine_principal_point = False
    options.refine_extra_params = False
    options.refine_sensor_from_rig = False
    options.print_summary = False
    options.ceres.loss_function_type = pycolmap.LossFunctionType.HUBER
    options.ceres.loss_function_scale = HUBER_K
    solver = options.ceres.solver_options
    solver.max_num_iterations = iterations
    solver.function_tolerance = FUNCTION_TOLERANCE
    solver.gradient_tolerance = 1e-10
    solver.parameter_tolerance = 1e-8
    solver.num_threads = NUM_THREADS
    options.ceres.solver_options = solver
    return options


def _optimize(problem: BundleProblem, use: np.ndarray, poses: np.ndarray, points: np.ndarray,
              iterations: int) -> tuple[np.ndarray, np.ndarray]:
    """One Ceres solve on the observations ``use``: the new ``(poses, points)``."""
    import pycolmap

    if not use.any():
        return poses, points
    rec, config, kfs, pts = _reconstruction(problem, use, poses, points)
    adjuster = pycolmap.create_default_bundle_adjuster(_options(iterations), config, rec)
    summary = adjuster.solve()
    if not summary.is_solution_usable():
        log.warning("Ceres bundle adjustment failed (%s): keeping the values", summary.termination_type)
        return poses, points
    poses, points = poses.copy(), points.copy()
    for i in kfs[~problem.fixed[kfs]].tolist():  # the fixed ones as they were, not through a quaternion
        poses[i, :3, :4] = rec.frame(i + 1).rig_from_world.matrix()
    points[pts] = np.array([rec.point3D(int(j) + 1).xyz for j in pts.tolist()]).reshape(-1, 3)
    return poses, points


def solve(problem: BundleProblem) -> BundleResult:
    """Run the bundle adjustment with Ceres (pycolmap, imported here); keyframes or points without observations
    keep their values. The errors are :func:`robust_cost` (the other solvers' graph error): the initial one on all
    observations, the final one on those of the last solve."""
    use = np.ones(len(problem.obs_kf), dtype=bool)
    poses = np.array(problem.cam_from_world, dtype=float)
    points = np.array(problem.points, dtype=float)
    initial_error = final_error = robust_cost(problem, poses, points)
    passes = [(max(1, problem.iterations // 2), True), (problem.iterations, False)]
    if not problem.remove_outliers:
        passes = [(problem.iterations, False)]
    for iterations, then_filter in passes:
        poses, points = _optimize(problem, use, poses, points, iterations)
        final_error = robust_cost(problem, poses, points, use)
        if then_filter:
            use &= _residual_test(problem, poses, points)
    return finish_result(problem, poses, points, initial_error, final_error)
