"""Trajectory files, association, alignment and accuracy metrics (ATE, RPE, KITTI odometry).

The modules, one responsibility each:

* :mod:`vslam.trajectory.io`: the :class:`Trajectory` type and the TUM / KITTI / EuRoC file formats.
* :mod:`vslam.trajectory.associate`: matching an estimate to the ground truth by timestamp.
* :mod:`vslam.trajectory.align`: Umeyama SE3 / Sim3 alignment.
* :mod:`vslam.trajectory.metrics`: ATE, RPE, the KITTI odometry metric, tracked fraction.
* :mod:`vslam.trajectory.evaluate`: the whole evaluation (read, associate, align, measure) and its result.
* :mod:`vslam.trajectory.plot`: a PNG of the aligned trajectory and its error (matplotlib, imported lazily).
* :mod:`vslam.trajectory.cli`: ``vslam eval``.
"""

from __future__ import annotations

from vslam.trajectory.io import Trajectory, read_trajectory, write_trajectory

__all__ = ["Trajectory", "read_trajectory", "write_trajectory"]
