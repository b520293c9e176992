"""Pose types of :class:`vslam.graph.PoseGraph`: numpy API forms <-> gtsam types, tangent orderings.

* ``"se2"``: ``(3,)`` ``(x, y, theta)`` (``(3, 3)`` accepted) <-> ``gtsam.Pose2``; tangent ``(x, y, theta)``
  in both.
* ``"se3"``: ``(4, 4)`` rigid <-> ``gtsam.Pose3``; API tangent ``(x, y, z, rx, ry, rz)``, gtsam's
  ``(rx, ry, rz, x, y, z)``.
* ``"sim3"``: ``(4, 4)`` ``[[s R, t], [0, 1]]`` <-> ``gtsam.Similarity3`` (which maps ``p`` to
  ``s (R p + t')``, so ``t' = t / s``); API tangent ``(x, y, z, rx, ry, rz, log s)``, gtsam's
  ``(rx, ry, rz, x, y, z, log s)``.
"""

from __future__ import annotations

from typing import Any, Literal

import gtsam
import numpy as np

from vslam.transforms import decompose_similarity, make_similarity, matrix_to_se2

PoseKind = Literal["se2", "se3", "sim3"]
#: gtsam.Pose2, gtsam.Pose3 or gtsam.Similarity3 (kept internal to vslam.graph)
GtsamPose = Any


class PoseKindAdapter:
    """Conversions between the numpy API forms and gtsam types for one pose type."""

    def __init__(self, name: PoseKind) -> None:
        self.name = name
        if name == "se2":
            self.dim, perm = 3, [0, 1, 2]
            self.between, self.prior, self.at = gtsam.BetweenFactorPose2, gtsam.PriorFactorPose2, "atPose2"
        elif name == "se3":
            self.dim, perm = 6, [3, 4, 5, 0, 1, 2]
            self.between, self.prior, self.at = gtsam.BetweenFactorPose3, gtsam.PriorFactorPose3, "atPose3"
        elif name == "sim3":
            self.dim, perm = 7, [3, 4, 5, 0, 1, 2, 6]
            self.between = gtsam.BetweenFactorSimilarity3
            self.prior, self.at = gtsam.PriorFactorSimilarity3, "atSimilarity3"
        else:
            raise ValueError(f"unknown pose kind {name!r} (choose se2, se3, sim3)")
        #: gtsam tangent index k holds API index perm[k]; both permutations used are their own inverse
        self.perm = np.array(perm)

    def canonical(self, pose: np.ndarray) -> np.ndarray:
        """Validated copy of a pose in the API form (``(3,)`` for se2, ``(4, 4)`` otherwise)."""
        p = np.array(pose, dtype=float)
        if not np.all(np.isfinite(p)):
            raise ValueError("pose has non-finite entries")
        if self.name == "se2":
            if p.shape == (3, 3):
                p = matrix_to_se2(p)
            if p.shape != (3,):
                raise ValueError(f"an se2 pose is (x, y, theta) or a 3x3 matrix, got shape {p.shape}")
            return p
        s, r, t = decompose_similarity(p)
        if self.name == "se3":
            if abs(s - 1.0) > 1e-6:
                raise ValueError("an se3 pose must be rigid (rotation block with unit scale)")
            return make_similarity(1.0, r, t)
        return make_similarity(s, r, t)

    def to_gtsam(self, p: np.ndarray) -> GtsamPose:
        if self.name == "se2":
            return gtsam.Pose2(float(p[0]), float(p[1]), float(p[2]))
        s, r, t = decompose_similarity(p)
        rot = gtsam.Rot3.ClosestTo(r)
        if self.name == "se3":
            return gtsam.Pose3(rot, t)
        return gtsam.Similarity3(rot, t / s, s)  # gtsam maps p to s (R p + t')

    def from_gtsam(self, g: GtsamPose) -> np.ndarray:
        if self.name == "se2":
            return np.array([g.x(), g.y(), g.theta()])
        if self.name == "se3":
            return np.asarray(g.matrix(), dtype=float).copy()
        s = float(g.scale())
        return make_similarity(s, g.rotation().matrix(), s * np.asarray(g.translation(), dtype=float))

    def to_gtsam_matrix(self, m: np.ndarray) -> np.ndarray:
        """Information or covariance from API ordering to gtsam's and back (an involution)."""
        return m[np.ix_(self.perm, self.perm)]


