"""What the map's readers ask of it: :class:`KeyFrame`, and :class:`MapReads`, the read-only half of
:class:`~vslam.slam.map.Map` (its base class; every change to the state is a method of ``Map``)."""

from __future__ import annotations

from collections.abc import Iterable, Sequence
from dataclasses import dataclass, field
from itertools import chain

import numpy as np

from vslam.slam.features import Features
from vslam.slam.landmarks import LandmarkArrays
from vslam.slam.snapshot import MapSnapshot
from vslam.slam.spanning_tree import SpanningTree


@dataclass
class KeyFrame:
    """A keyframe: its features, pose and the landmark seen at each keypoint (mutable, written by the map only)."""

    id: int
    """Keyframe id, increasing with time."""
    frame_index: int
    """Index of the frame of the sequence it was made from."""
    timestamp: float
    """Time of the frame, seconds."""
    features: Features
    """ORB features of the frame (never changed)."""
    cam_from_world: np.ndarray
    """``(4, 4)`` pose."""
    point_ids: np.ndarray
    """``(N,)`` int64 landmark id per keypoint, -1 where none."""
    colors: np.ndarray
    """``(N, 3)`` uint8 RGB image colour at each keypoint."""
    covisibility: dict[int, int] = field(default_factory=dict)
    """Other keyframe id -> number of live landmarks seen by both (no zero entries)."""
    words: np.ndarray | None = None
    """``(N,)`` int32 vocabulary word of each keypoint, once local mapping has computed them."""
    nodes: np.ndarray | None = None
    """``(N,)`` int32 direct-index vocabulary node of each keypoint (see ``SlamConfig.bow_direct_level``)."""
    scale: float = 1.0
    """Product of the scales of the similarity corrections applied to the keyframe: lengths in its camera frame
    now are ``scale`` times those of when it was made (a job made before a correction uses it to catch up)."""

    def best_covisible(self, n: int, min_weight: int = 1) -> list[int]:
        """Ids of the ``n`` keyframes sharing most landmarks with this one (at least ``min_weight``; ties: the
        newer keyframe first)."""
        items = [(w, k) for k, w in self.covisibility.items() if w >= min_weight]
        items.sort(reverse=True)
        return [k for _, k in items[:n]]


@dataclass(frozen=True)
class Observed:
    """Every observation of some landmarks, grouped by landmark (:meth:`Map.update_landmarks`)."""

    ids: np.ndarray
    """``(P,)`` the landmarks (live, each observed)."""
    rows: np.ndarray
    """``(M,)`` each observation's landmark, as a row of ``ids``."""
    kf_ids: np.ndarray
    """``(M,)`` each observation's keyframe id."""
    kf_pos: np.ndarray
    """``(M,)`` each observation's keyframe, as a position in ``frames``."""
    at: np.ndarray
    """``(M,)`` each observation's keypoint in the features of ``frames`` laid end to end."""
    counts: np.ndarray
    """``(P,)`` observations of each landmark."""
    starts: np.ndarray
    """``(P,)`` each landmark's first observation (its rows are ``starts[i]`` to ``starts[i] + counts[i] - 1``)."""
    frames: list[KeyFrame]
    """The observing keyframes, in increasing id."""


class MapReads:
    """The queries of the map's state (they change nothing). The state itself is made and written by
    :class:`~vslam.slam.map.Map`, this class's only subclass."""

    scale_factor: float
    n_levels: int
    covisibility_min_weight: int
    keyframes: dict[int, KeyFrame]
    points: LandmarkArrays
    observations: dict[int, dict[int, int]]
    tree: SpanningTree
    version: int
    loop_edges: set[tuple[int, int]]

    # ------------------------------------------------------------ properties
    @property
    def parent(self) -> dict[int, int | None]:
        """Keyframe id -> its parent in the spanning tree (``None`` for the root; read only)."""
        return self.tree.parent

    @property
    def children(self) -> dict[int, set[int]]:
        """Keyframe id -> its children in the spanning tree (read only)."""
        return self.tree.children

    @property
    def positions(self) -> np.ndarray:
        """``(capacity, 3)`` landmark positions in the world frame (rows of dead ids are stale)."""
        return self.points.positions

    @property
    def descriptors(self) -> np.ndarray:
        """``(capacity, 32)`` representative descriptor of each landmark."""
        return self.points.descriptors

    @property
    def normals(self) -> np.ndarray:
        """``(capacity, 3)`` mean unit viewing direction (from the cameras to the landmark)."""
        return self.points.normals

    @property
    def min_distance(self) -> np.ndarray:
        """``(capacity,)`` smallest distance at which the landmark's descriptor stays valid."""
        return self.points.min_distance

    @property
    def max_distance(self) -> np.ndarray:
        """``(capacity,)`` largest such distance."""
        return self.points.max_distance

    @property
    def alive(self) -> np.ndarray:
        """``(capacity,)`` bool, whether the id is a live landmark."""
        return self.points.alive

    @property
    def n_landmarks(self) -> int:
        """Number of live landmarks."""
        return self.points.n_alive

    def live_ids(self) -> np.ndarray:
        """Ids ``(P,)`` of the live landmarks."""
        return self.points.live_ids()

    # ---------------------------------------------------------------- queries
    def neighbours(self, kf_id: int, n: int) -> list[int]:
        """The ``n`` strongest covisible keyframes of ``kf_id`` with at least the strong-edge weight; when none
        reaches it, the strongest one (as ORB-SLAM's covisibility graph keeps at least one edge)."""
        kf = self.keyframes[kf_id]
        strong = kf.best_covisible(n, self.covisibility_min_weight)
        return strong if strong else kf.best_covisible(1)

    def landmarks_of(self, kf_ids: Iterable[int], exclude: np.ndarray | None = None) -> np.ndarray:
        """Unique live landmark ids ``(P,)`` seen by the given keyframes, ascending, without those in
        ``exclude`` (ids, -1 entries ignored)."""
        arrays = [self.keyframes[k].point_ids for k in kf_ids]
        if not arrays:
            return np.zeros(0, dtype=np.int64)
        seen = np.zeros(len(self.points.positions), dtype=bool)  # ids are rows: a mask instead of a sort
        for ids in arrays:
            seen[ids[ids >= 0]] = True
        if exclude is not None:
            seen[exclude[exclude >= 0]] = False
        return np.flatnonzero(seen)

    def observation_arrays(self, ids: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Every observation of landmarks ``ids`` ``(P,)`` as ``(row in ids, keyframe id, keypoint)`` arrays
        ``(M,)``, grouped by landmark in the order of ``ids`` (dead ids have none)."""
        empty: dict[int, int] = {}
        get = self.observations.get
        obs = [get(pid, empty) for pid in np.asarray(ids).tolist()]
        counts = np.fromiter(map(len, obs), np.int64, len(obs))
        total = int(counts.sum())
        kfs = np.fromiter(chain.from_iterable(o.keys() for o in obs), np.int64, total)
        kps = np.fromiter(chain.from_iterable(o.values() for o in obs), np.int64, total)
        return np.repeat(np.arange(len(obs), dtype=np.int64), counts), kfs, kps

    def observations_in(self, kf_ids: Sequence[int], point_ids: np.ndarray) -> tuple[np.ndarray, np.ndarray,
                                                                                   np.ndarray]:
        """The observations of landmarks ``point_ids`` ``(P,)`` (unique) in keyframes ``kf_ids``, as ``(row in
        point_ids, keyframe id, keypoint)`` arrays ``(M,)``, grouped by keyframe in the order of ``kf_ids``
        and by keypoint within one (from the keyframes' landmark ids: no loop over observations)."""
        row_of = np.full(len(self.points.positions), -1, dtype=np.int64)  # landmark id -> row in point_ids
        row_of[point_ids] = np.arange(len(point_ids))
        rows, kfs, kps = [], [], []
        for k in kf_ids:
            pids = self.keyframes[k].point_ids
            kp = np.flatnonzero(pids >= 0)
            r = row_of[pids[kp]]
            sel = r >= 0
            rows.append(r[sel])
            kps.append(kp[sel])
            kfs.append(np.full(int(sel.sum()), k, dtype=np.int64))
        if not rows:
            return (np.zeros(0, np.int64),) * 3
        return np.concatenate(rows), np.concatenate(kfs), np.concatenate(kps)

    def count_seen(self, kf_ids: Sequence[int], point_ids: np.ndarray) -> np.ndarray:
        """How many of the landmarks ``point_ids`` ``(P,)`` each of keyframes ``kf_ids`` observes, ``(K,)``."""
        seen = np.zeros(len(self.points.positions), dtype=bool)
        seen[point_ids] = True
        counts = np.zeros(len(kf_ids), dtype=np.int64)
        for i, k in enumerate(kf_ids):
            pids = self.keyframes[k].point_ids
            counts[i] = seen[pids[pids >= 0]].sum()
        return counts

    def observer_counts(self, point_ids: np.ndarray) -> dict[int, int]:
        """Keyframe id -> how many of the landmarks ``point_ids`` ``(M,)`` (-1 entries ignored) it observes."""
        counts: dict[int, int] = {}
        for pid in point_ids[point_ids >= 0].tolist():
            for kf_id in self.observations.get(pid, ()):
                counts[kf_id] = counts.get(kf_id, 0) + 1
        return counts

    def n_observations(self, ids: np.ndarray) -> np.ndarray:
        """Number of observations ``(P,)`` of landmarks ``ids`` (0 for dead ones)."""
        empty: dict[int, int] = {}
        get = self.observations.get
        ids = np.asarray(ids, dtype=np.int64)
        return np.fromiter(map(len, (get(p, empty) for p in ids.tolist())), np.int64, len(ids))

    def predict_levels(self, ids: np.ndarray, distances: np.ndarray) -> np.ndarray:
        """Predicted pyramid level ``(P,)`` of landmarks ``ids`` seen from ``distances`` ``(P,)``."""
        ratio = self.points.max_distance[ids] / np.maximum(distances, 1e-9)
        level = np.ceil(np.log(np.maximum(ratio, 1e-9)) / np.log(self.scale_factor))
        return np.clip(level, 0, self.n_levels - 1).astype(int)

    def snapshot(self, current_cam_from_world: np.ndarray | None = None) -> MapSnapshot:
        """A frozen, consistent copy of what readers need (taken by the owner between changes)."""
        kf_ids = np.array(sorted(self.keyframes), dtype=np.int64)
        poses = np.stack([self.keyframes[int(k)].cam_from_world for k in kf_ids]) if len(kf_ids) else \
            np.zeros((0, 4, 4))
        stamps = np.array([self.keyframes[int(k)].timestamp for k in kf_ids], dtype=float)
        live = self.live_ids()
        edges = [(a, b, w) for a in kf_ids.tolist() for b, w in self.keyframes[a].covisibility.items() if a < b]
        tree = [(p, k) for k, p in sorted(self.parent.items()) if p is not None]
        cov = np.array([(a, b) for a, b, _ in edges], dtype=np.int64).reshape(-1, 2)
        return MapSnapshot(
            version=self.version,
            kf_ids=kf_ids,
            kf_timestamps=stamps,
            kf_cam_from_world=poses.copy(),
            point_ids=live,
            point_positions=self.points.positions[live].copy(),
            point_colors=self.points.colors[live].copy(),
            covisibility_edges=cov,
            covisibility_weights=np.array([w for _, _, w in edges], dtype=np.int64),
            tree_edges=np.array(tree, dtype=np.int64).reshape(-1, 2),
            current_cam_from_world=None if current_cam_from_world is None else current_cam_from_world.copy(),
            loop_edges=self.loop_edge_array(),
        )

    def loop_edge_array(self) -> np.ndarray:
        """``(L, 2)`` int64 loop edges, sorted."""
        return np.array(sorted(self.loop_edges), dtype=np.int64).reshape(-1, 2)

    def _observed(self, ids: np.ndarray) -> Observed | None:
        """The observations of the live landmarks of ``ids`` that have any (None: no such landmark)."""
        ids = np.asarray(ids, dtype=np.int64)
        ids = ids[self.points.alive[ids]] if len(ids) else ids
        if len(ids) == 0:
            return None
        row_a, kf_a, kp_a = self.observation_arrays(ids)
        counts = np.bincount(row_a, minlength=len(ids))
        if not counts.all():  # a landmark whose keypoints were all taken over: nothing to compute from
            ids = ids[counts > 0]
            row_a, kf_a, kp_a = self.observation_arrays(ids)
            counts = counts[counts > 0]
        if len(ids) == 0:
            return None
        uniq, kf_pos = np.unique(kf_a, return_inverse=True)
        frames = [self.keyframes[int(k)] for k in uniq]
        # one gather from the keyframes' features laid end to end (a loop over keyframes costs more)
        offset = np.cumsum([0] + [len(f.features) for f in frames[:-1]])
        starts = np.concatenate([[0], np.cumsum(counts)[:-1]])  # each landmark's rows in the arrays
        return Observed(ids, row_a, kf_a, kf_pos, offset[kf_pos] + kp_a, counts, starts, frames)
