"""A frozen copy of the map for readers (viewer, map files, exports) that never holds up the writer."""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np


@dataclass(frozen=True, eq=False)
class MapSnapshot:
    """What readers see of the map at one :attr:`version`; arrays are copies, never written after creation."""

    version: int
    """The map's version when the snapshot was taken."""
    kf_ids: np.ndarray
    """``(K,)`` keyframe ids, increasing."""
    kf_timestamps: np.ndarray
    """``(K,)`` keyframe times, seconds."""
    kf_cam_from_world: np.ndarray
    """``(K, 4, 4)`` keyframe poses."""
    point_ids: np.ndarray
    """``(P,)`` live landmark ids."""
    point_positions: np.ndarray
    """``(P, 3)`` landmark positions, world frame."""
    point_colors: np.ndarray
    """``(P, 3)`` uint8 RGB colours."""
    covisibility_edges: np.ndarray
    """``(E, 2)`` keyframe id pairs ``(a, b)``, ``a < b``, sharing at least one landmark."""
    covisibility_weights: np.ndarray
    """``(E,)`` landmarks shared by each pair."""
    tree_edges: np.ndarray
    """``(K - roots, 2)`` spanning-tree edges ``(parent, child)``."""
    current_cam_from_world: np.ndarray | None
    """``(4, 4)`` pose of the latest tracked frame, or None."""
    loop_edges: np.ndarray = field(default_factory=lambda: np.zeros((0, 2), np.int64))
    """``(L, 2)`` loop-closure edges ``(a, b)``, ``a < b``, between keyframe ids."""
