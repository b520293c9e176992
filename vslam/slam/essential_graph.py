"""The essential graph of a loop correction, optimized as a Sim(3) pose graph (back end).

After a loop is accepted, the owner corrects the current keyframe and its neighbours by the loop's similarity and
packs every keyframe into an :class:`EssentialGraphJob`: poses ``world_from_kf`` as similarities (the corrected
ones for the keyframes just corrected, the others' rigid poses), and edges that measure the relative pose of two
keyframes, ``i_from_j``: the spanning tree, the strong covisibility edges (weight >= ``strong_weight``) and the
earlier loop edges, all measured on the poses *before* the correction (what odometry knew), and the new loop
edges, measured on the corrected poses (what the loop knows). :func:`optimize_essential_graph` solves it with
:class:`vslam.graph.PoseGraph` (gtsam's Sim(3) between factors, unit information, as ORB-SLAM's essential
graph; Strasdat et al. 2010), the loop keyframe fixed.
"""

from __future__ import annotations

import time
from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True, eq=False)
class EssentialGraphJob:
    """A Sim(3) pose graph over the keyframes of a map."""

    kf_ids: np.ndarray
    """``(K,)`` keyframe ids."""
    world_from_kf: np.ndarray
    """``(K, 4, 4)`` initial similarities ``world_from_kf``."""
    edges: np.ndarray
    """``(E, 2)`` keyframe ids ``(i, j)``."""
    measurements: np.ndarray
    """``(E, 4, 4)`` similarities ``i_from_j``."""
    fixed: tuple[int, ...]
    """Keyframe ids kept fixed."""
    loop_kf_id: int
    """The keyframe the loop was closed from (the current one)."""
    epoch: int
    """The map's epoch when the job was made."""
    iterations: int = 20
    """Levenberg-Marquardt iterations."""
    kind: str = "sim3"
    """``sim3`` (monocular), or ``se3`` for a metric map (RGB-D, stereo), whose loops correct no scale."""


@dataclass(frozen=True, eq=False)
class EssentialGraphResult:
    """The optimized poses of an :class:`EssentialGraphJob`."""

    kf_ids: np.ndarray
    """``(K,)`` keyframe ids, as in the job."""
    world_from_kf: np.ndarray
    """``(K, 4, 4)`` optimized similarities ``world_from_kf``."""
    chi2_initial: float
    """Chi-square of the graph before."""
    chi2_final: float
    """After."""
    seconds: float
    """Time of the optimization."""


def optimize_essential_graph(job: EssentialGraphJob) -> EssentialGraphResult:
    """Solve the job's pose graph (Levenberg-Marquardt, :class:`vslam.graph.PoseGraph` with kind ``sim3``)."""
    from vslam.graph import PoseGraph

    t0 = time.perf_counter()
    graph = PoseGraph("se3" if job.kind == "se3" else "sim3")
    fixed = set(job.fixed)
    for kf_id, pose in zip(job.kf_ids.tolist(), job.world_from_kf, strict=True):
        graph.add_pose(kf_id, pose, fixed=kf_id in fixed)
    for (i, j), meas in zip(job.edges.tolist(), job.measurements, strict=True):
        graph.add_edge(i, j, meas)
    result = graph.optimize("lm", max_iterations=job.iterations)
    est = graph.estimates()
    poses = np.stack([est[k] for k in job.kf_ids.tolist()])
    return EssentialGraphResult(job.kf_ids.copy(), poses, float(result.chi2_initial), float(result.chi2_final),
                                time.perf_counter() - t0)
