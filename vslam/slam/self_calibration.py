"""The camera's focal length and radial distortion refined by the final bundle adjustment (self-calibration).

A camera file is a measurement too, and can be off: KITTI's rectified odometry cameras are known to carry a
calibration bias (Krešo and Šegvić, "Improving the egomotion estimation by correcting the calibration bias",
VISAPP 2015). On KITTI 07 a bundle adjustment of our own final map with the focal length and two radial terms free
lowers the reprojection error by 1.8 % and takes the first turn's 25 % scale drift down to 5 %; the same map started
from the ground-truth poses converges to the drifting solution when the camera is held fixed (``docs/profile.md``).

:func:`refine_intrinsics` takes the final bundle adjustment's problem and result (the map's keyframes, landmarks and
inlier observations, optimized with the given camera) and optimizes them again with gtsam, with one focal length
``f`` (the camera's ``fy / fx`` kept) and the radial terms ``k1``, ``k2`` free (the principal point stays: in a
sequence's self-calibration it trades with the rotations, and freeing it made teddy worse). The observations are
the distorted pixels, so a camera that already has radial terms starts from them. The refined camera is accepted
only when the data ask for it: the drop of the cost (in chi-square units) must pass the likelihood-ratio test of
three more parameters at 99.9 % (:data:`CHI2_3DOF_999`), taken from the camera-held optimum. It keeps the camera
of an exact synthetic scene, of teddy and of the bundled sample; but on some runs of the stress suite's exact
cameras the test passes (at 693db1c 8 of 18 runs, on four of the six scenarios), and the focal length moves by
0.1-2.2 % (the most on the scenario with motion blur, whose keypoint shifts a focal length can partly absorb;
``docs/profile.md``). Only pinhole cameras with radial
terms alone (no tangential ones, no ``k3``) are refined.
"""

from __future__ import annotations

import dataclasses
import logging
from dataclasses import dataclass
from typing import Any

import numpy as np

from vslam.camera import Camera
from vslam.slam.bundle import BundleProblem, BundleResult
from vslam.slam.geometry import CHI2_2DOF, camera_center
from vslam.transforms import invert_pose

log = logging.getLogger(__name__)

CHI2_3DOF_999 = 16.27
"""99.9 % quantile of the chi-square distribution with 3 degrees of freedom: the likelihood-ratio test of freeing
``f``, ``k1`` and ``k2``."""
MAX_FOCAL_CHANGE = 0.1
"""Largest relative change of the focal length that is accepted (beyond it the data are degenerate, or the camera
file is wrong beyond what a refinement should mend)."""
MAX_RADIAL = 0.5
"""Largest accepted ``|k1|`` and ``|k2|``."""
MIN_VIEWS = 3
"""Observations a landmark needs to take part (two views do not constrain the focal length)."""
MAX_OBSERVATIONS = 20_000
"""Observations taken at most (the landmarks thinned evenly): KITTI 07's 70 000 took 10 s for one solve."""
MIN_POSE_OBSERVATIONS = 10
"""A keyframe with fewer observations taking part is held at its pose."""
FAR_FACTOR = 20.0
"""Observations of landmarks farther than this many times the median observation distance are left out: nearly
at infinity, they carry no depth and a step can put them behind the camera."""


@dataclass(frozen=True)
class IntrinsicsRefinement:
    """What :func:`refine_intrinsics` found."""

    camera: Camera
    """The refined camera when :attr:`accepted`, else the given one."""
    accepted: bool
    """Whether the refined camera passed the tests (and the map should take it)."""
    reason: str
    """Why not, or ``"accepted"``."""
    focal_before: float
    """``fx`` of the given camera, pixels."""
    focal_after: float
    """``fx`` found, pixels."""
    k1: float
    """First radial term found."""
    k2: float
    """Second radial term found."""
    chi2_drop: float
    """Drop of the robust cost with the three parameters free, chi-square units."""
    chi2: float
    """The robust cost with the camera held (at its optimum), chi-square units."""
    observations: int
    """Observations used."""

    def to_json(self) -> dict[str, Any]:
        return {"accepted": self.accepted, "reason": self.reason, "fx_before": round(self.focal_before, 4),
                "fx_after": round(self.focal_after, 4), "k1": round(self.k1, 6), "k2": round(self.k2, 6),
                "chi2_drop": round(self.chi2_drop, 2), "chi2": round(self.chi2, 1), "observations": self.observations}


def unsupported(camera: Camera) -> str | None:
    """Why ``camera`` cannot be refined, or ``None``."""
    if camera.model != "pinhole":
        return f"a {camera.model} camera"
    if any(abs(d) > 0.0 for d in camera.distortion[2:]):
        return "tangential or k3 distortion terms"
    return None


def refine_intrinsics(problem: BundleProblem, result: BundleResult, camera: Camera,
                      iterations: int = 30) -> IntrinsicsRefinement:
    """Refine ``camera``'s focal length and radial terms on the final bundle adjustment's ``problem`` (ideal pixels
    of ``camera``) and ``result`` (its optimum with ``camera`` held, inlier observations); see the module."""
    f0 = camera.fx
    k_start = [*camera.distortion[:2], 0.0, 0.0][:2]

    def kept(reason: str, f: float = f0, k1: float = k_start[0], k2: float = k_start[1], drop: float = 0.0,
             cost: float = 0.0, n: int = 0) -> IntrinsicsRefinement:
        log.info("camera intrinsics kept: %s", reason)
        return IntrinsicsRefinement(camera, False, reason, f0, f, k1, k2, drop, cost, n)

    why = unsupported(camera)
    if why is not None:
        return kept(why)
    use, points = calibration_observations(problem, result)
    if len(use) == 0:
        return kept("too few landmarks seen by three keyframes")
    import gtsam
    from gtsam.symbol_shorthand import K, L, X

    aspect = camera.fy / camera.fx
    px = square_pixels(camera, problem.obs_uv[use])
    graph, values = gtsam.NonlinearFactorGraph(), gtsam.Values()
    seen = np.bincount(problem.obs_kf[use], minlength=len(result.cam_from_world))
    held = gtsam.noiseModel.Isotropic.Sigma(6, 1e-6)
    for i, c in enumerate(result.cam_from_world):
        values.insert(X(i), gtsam.Pose3(invert_pose(c)))
        if problem.fixed[i] or seen[i] < MIN_POSE_OBSERVATIONS:  # the gauge, or a pose the subset leaves loose
            graph.add(gtsam.PriorFactorPose3(X(i), gtsam.Pose3(invert_pose(c)), held))
    for j in points.tolist():
        values.insert(L(j), gtsam.Point3(*result.points[j]))
    start = gtsam.Cal3Bundler(f0, k_start[0], k_start[1], camera.cx, camera.cy)
    values.insert(K(0), start)
    huber = gtsam.noiseModel.mEstimator.Huber.Create(float(np.sqrt(CHI2_2DOF)))
    for m, uv in zip(use.tolist(), px, strict=True):
        noise = gtsam.noiseModel.Robust.Create(huber, gtsam.noiseModel.Isotropic.Sigma(2, float(problem.obs_sigma[m])))
        graph.add(gtsam.GeneralSFMFactor2Cal3Bundler(gtsam.Point2(*uv), noise, X(int(problem.obs_kf[m])),
                                                    L(int(problem.obs_point[m])), K(0)))
    params = gtsam.LevenbergMarquardtParams()
    params.setMaxIterations(iterations)

    def optimized(camera_sigmas: np.ndarray, initial: gtsam.Values) -> gtsam.Values:
        prior = gtsam.NonlinearFactorGraph(graph)
        prior.add(gtsam.PriorFactorCal3Bundler(K(0), start, gtsam.noiseModel.Diagonal.Sigmas(camera_sigmas)))
        return gtsam.LevenbergMarquardtOptimizer(prior, initial, params).optimize()

    # the cost with the camera held, at its own optimum: the final BA's result is near it but not at it, and
    # the rest of its convergence must not count as the camera's gain
    try:
        held_camera = optimized(np.array([1e-6 * f0, 1e-9, 1e-9]), values)
        # then free, under weak priors for conditioning only: a tenth of the focal length, half a unit per term
        found = optimized(np.array([0.1 * f0, 0.5, 0.5]), held_camera)
    except RuntimeError as exc:  # an indeterminant system: the subset does not hold some variable
        return kept(f"degenerate problem ({exc.__class__.__name__})", n=len(use))
    # gtsam's error is half the (robust) squared whitened residual
    cost = 2.0 * graph.error(held_camera)
    drop = cost - 2.0 * graph.error(found)
    cal = found.atCal3Bundler(K(0))
    f, k1, k2 = float(cal.fx()), float(cal.k1()), float(cal.k2())
    if not drop > CHI2_3DOF_999:
        return kept(f"the cost drops by {drop:.1f} (chi-square), within noise", f, k1, k2, drop, cost, len(use))
    if abs(f / f0 - 1.0) > MAX_FOCAL_CHANGE or max(abs(k1), abs(k2)) > MAX_RADIAL:
        return kept(f"implausible: f {f:.1f} (from {f0:.1f}), k1 {k1:.4f}, k2 {k2:.4f}", f, k1, k2, drop, cost,
                    len(use))
    refined = dataclasses.replace(camera, fx=f, fy=f * aspect, distortion=(k1, k2, 0.0, 0.0))
    log.info("camera intrinsics refined: fx %.2f -> %.2f, k1 %.5f, k2 %.5f (cost drop %.0f, %d observations)",
             f0, f, k1, k2, drop, len(use))
    return IntrinsicsRefinement(refined, True, "accepted", f0, f, k1, k2, drop, cost, len(use))


def square_pixels(camera: Camera, ideal: np.ndarray) -> np.ndarray:
    """The distorted image pixels ``(M, 2)`` of ``camera``'s ideal pixels ``ideal`` ``(M, 2)``, their rows scaled to
    square pixels of focal length ``fx`` about ``cy`` (the refinements keep ``fy / fx`` and fit one focal length)."""
    px = camera.distort_pixels(ideal)
    px[:, 1] = camera.cy + (px[:, 1] - camera.cy) / (camera.fy / camera.fx)
    return px


def calibration_observations(problem: BundleProblem, result: BundleResult,
                             max_observations: int = MAX_OBSERVATIONS) -> tuple[np.ndarray, np.ndarray]:
    """The observations ``(M',)`` that take part (inliers of landmarks seen by :data:`MIN_VIEWS` keyframes, not
    nearly at infinity; at most about ``max_observations``) and their landmarks (indices into
    ``problem.point_ids``)."""
    inlier = result.obs_inlier
    if not inlier.any():
        return np.zeros(0, np.int64), np.zeros(0, np.int64)
    dist = np.linalg.norm(result.points[problem.obs_point] - camera_center(result.cam_from_world)[problem.obs_kf],
                          axis=1)
    ok = inlier & (dist < FAR_FACTOR * np.median(dist[inlier]))
    views = np.bincount(problem.obs_point[ok], minlength=len(result.points))
    use = np.flatnonzero(ok & (views[problem.obs_point] >= MIN_VIEWS))
    points = np.unique(problem.obs_point[use])
    if len(use) > max_observations:  # every k-th landmark: three parameters need far fewer, and time is linear
        points = points[:: int(np.ceil(len(use) / max_observations))]
        use = use[np.isin(problem.obs_point[use], points)]
    return use, points
