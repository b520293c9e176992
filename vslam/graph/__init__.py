"""Pose-graph back end: :class:`PoseGraph` (SE2 / SE3 / Sim3 on gtsam) and g2o file reading / writing."""

from vslam.graph.g2o import (
    G2oEdge,
    G2oGraph,
    G2oVertex,
    format_g2o,
    from_pose_graph,
    parse_g2o,
    read_g2o,
    to_pose_graph,
    write_g2o,
)
from vslam.graph.posegraph import Edge, OptimizeResult, PoseGraph

__all__ = [
    "Edge",
    "G2oEdge",
    "G2oGraph",
    "G2oVertex",
    "OptimizeResult",
    "PoseGraph",
    "format_g2o",
    "from_pose_graph",
    "parse_g2o",
    "read_g2o",
    "to_pose_graph",
    "write_g2o",
]
