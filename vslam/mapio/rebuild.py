"""A :class:`~vslam.slam.map.Map` rebuilt from a :class:`~vslam.mapio.model.SavedMap`, through the map's public
methods only.

What comes back as saved: keyframe ids, frame indices, timestamps, poses, features, colours, vocabulary words and
nodes; landmark ids, positions, colours and creating keyframes; every observation (so the covisibility graph,
which the map derives from them, is the saved one).

What the map sets from the saved values after the keyframes are in: the spanning tree (``Map.set_tree``), the
loop edges (``Map.add_loop_edge``) and
each landmark's normal, distance range and representative descriptor (``Map.set_landmark_attributes``).

What it does not restore:

* the tracking counters (``visible`` / ``found``) start again at 1;
* the keyframe database (``Map.database``) stays empty: ``Map.set_words`` indexes a keyframe only with its
  bag-of-words vector, which is not saved (it follows from the words and the run's vocabulary:
  ``Slam(initial_map=...)`` indexes every keyframe again).

Ids are kept: gaps of removed keyframes are filled by empty keyframes inserted and removed at once, dead
landmark ids by landmarks created and removed at once.
"""

from __future__ import annotations

from typing import TYPE_CHECKING

import numpy as np

if TYPE_CHECKING:
    from vslam.mapio.model import SavedMap
    from vslam.slam.map import Map


def rebuild_map(saved: SavedMap) -> Map:
    """See the module docstring."""
    from vslam.slam.features import Features
    from vslam.slam.map import Map

    cfg = saved.slam_config()
    first_id = int(saved.kf_ids[0]) if saved.n_keyframes else 0  # a run's later map continues the ids
    m = Map(cfg.scale_factor, cfg.n_levels, cfg.covisibility_min_weight, first_keyframe_id=first_id)
    _add_landmarks(m, saved)
    empty = Features(np.zeros((0, 2)), np.zeros((0, 2)), np.zeros(0, np.int64), np.zeros(0, np.float32),
                     np.zeros((0, 32), np.uint8))
    next_id = first_id
    off = saved.kf_offsets
    for i, kf_id in enumerate(saved.kf_ids.tolist()):
        while next_id < kf_id:  # a removed keyframe's id
            gap = m.insert_keyframe(-1, 0.0, empty, np.eye(4), np.zeros(0, np.int64))
            m.remove_keyframe(gap.id)
            next_id += 1
        rows = slice(int(off[i]), int(off[i + 1]))
        features = Features(saved.kp_pixels[rows].copy(), saved.kp_undistorted[rows].copy(),
                            saved.kp_octaves[rows].copy(), saved.kp_angles[rows].copy(),
                            saved.kp_descriptors[rows].copy())
        kf = m.insert_keyframe(int(saved.kf_frame_index[i]), float(saved.kf_timestamps[i]), features,
                               saved.kf_cam_from_world[i], saved.kp_point_ids[rows].copy(),
                               saved.kp_colors[rows].copy())
        assert kf.id == kf_id, f"rebuilt keyframe id {kf.id} != saved {kf_id}"
        if saved.kf_has_words[i]:
            m.set_words(kf.id, saved.kp_words[rows].copy(), saved.kp_nodes[rows].copy())
        next_id += 1
    m.set_tree(saved.tree_edges)
    for a, b in saved.loop_edges.tolist():
        m.add_loop_edge(a, b)
    m.set_landmark_attributes(saved.point_ids, saved.point_normals, saved.point_min_distance,
                              saved.point_max_distance, saved.point_descriptors)
    return m


def _add_landmarks(m: Map, saved: SavedMap) -> None:
    """Every landmark id of ``[0, n_point_ids)``, in runs of the same creating keyframe; dead ids removed."""
    n = saved.n_point_ids
    positions = np.zeros((n, 3))
    descriptors = np.zeros((n, 32), np.uint8)
    colors = np.zeros((n, 3), np.uint8)
    first = np.full(n, -1, np.int64)
    ids = saved.point_ids
    positions[ids] = saved.point_positions
    descriptors[ids] = saved.point_descriptors
    colors[ids] = saved.point_colors
    first[ids] = saved.point_first_kf
    # dead ids join the run before them, so that runs stay long
    if n:
        alive = np.zeros(n, bool)
        alive[ids] = True
        idx = np.where(alive, np.arange(n), 0)
        np.maximum.accumulate(idx, out=idx)
        first = np.where(alive, first, first[idx])
        first[first < 0] = 0
        starts = np.flatnonzero(np.concatenate([[True], first[1:] != first[:-1]]))
        ends = np.concatenate([starts[1:], [n]])
        for s, e in zip(starts.tolist(), ends.tolist(), strict=True):
            m.add_landmarks(positions[s:e], descriptors[s:e], int(first[s]), colors[s:e])
        for pid in np.flatnonzero(~alive).tolist():
            m.remove_landmark(pid)
