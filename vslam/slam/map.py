"""The map: keyframes, landmarks, their observations, the covisibility graph and the spanning tree.

:class:`Map` is the one writer of this state. Tracking, local mapping and the back end read it (on the owner's
thread) or receive frozen copies (jobs, :class:`~vslam.slam.snapshot.MapSnapshot`); every change goes through a
method here, which keeps the indexes consistent and bumps :attr:`Map.version`:

* observations both ways: ``observations[pid] = {kf_id: keypoint}`` and each keyframe's ``point_ids[keypoint]``;
* the covisibility graph, updated incrementally with each observation: ``kf.covisibility[other]`` is the number
  of live landmarks both keyframes observe (always equal to a count from scratch);
* a spanning tree over the keyframes (each keyframe's parent is its strongest covisible keyframe when it is
  inserted), re-parented when a keyframe is removed.

Landmark attributes live in growable arrays indexed by landmark id (structure of arrays) so that tracking can
project thousands of them at once. The queries of this state, and :class:`KeyFrame`, are in
:mod:`vslam.slam.map_reads` (``Map``'s base class).
"""

from __future__ import annotations

from collections import Counter
from collections.abc import Mapping
from itertools import chain

import numpy as np

from vslam.bow.database import KeyframeDatabase
from vslam.bow.vocabulary import BowVector
from vslam.slam.bundle import BundleProblem, BundleResult
from vslam.slam.features import Features
from vslam.slam.geometry import camera_center
from vslam.slam.landmarks import LandmarkArrays, ray_spans, representative_descriptors
from vslam.slam.map_reads import KeyFrame, MapReads, Observed
from vslam.slam.spanning_tree import SpanningTree
from vslam.transforms import invert_pose, orthonormalize_pose


class Map(MapReads):
    """Keyframes and landmarks, with one writer (see the module docstring)."""

    def __init__(self, scale_factor: float, n_levels: int, covisibility_min_weight: int = 15,
                 first_keyframe_id: int = 0) -> None:
        """``first_keyframe_id``: the id of the first keyframe (a later map of a run continues the ids, so that
        keyframe ids stay unique over the run's maps and the back end)."""
        self.scale_factor = scale_factor
        self.n_levels = n_levels
        self.covisibility_min_weight = covisibility_min_weight
        """Weight from which a covisibility edge counts as strong (:meth:`neighbours`, snapshots)."""
        self.keyframes: dict[int, KeyFrame] = {}
        """Keyframe id -> keyframe (read only outside this class)."""
        self.database = KeyframeDatabase()
        """The keyframes' bag-of-words vectors, for place recognition (read only outside this class)."""
        self.points = LandmarkArrays()
        """Landmark attributes by id (read only outside this class)."""
        self.observations: dict[int, dict[int, int]] = {}
        """Live landmark id -> {keyframe id: keypoint index} (read only outside this class)."""
        self.merged_into: dict[int, int] = {}
        """Landmark id -> id of the landmark it was fused into (see :meth:`resolve`)."""
        self.tree = SpanningTree()
        """The spanning tree over the keyframes (read only outside this class)."""
        self.version = 0
        """Bumped by every change."""
        self.epoch = 0
        """Bumped by every similarity correction: a bundle result computed on an older epoch is stale."""
        self.loop_edges: set[tuple[int, int]] = set()
        """Loop-closure edges ``(a, b)``, ``a < b``, between keyframe ids (read only outside this class)."""
        self._next_kf = first_keyframe_id
        self._stale_descriptors: list[np.ndarray] = []
        """Landmark id arrays whose representative descriptors wait for :meth:`refresh_descriptors`."""

    # ------------------------------------------------------------- keyframes
    def insert_keyframe(self, frame_index: int, timestamp: float, features: Features, cam_from_world: np.ndarray,
                        point_ids: np.ndarray, colors: np.ndarray | None = None,
                        descriptors_later: bool = False) -> KeyFrame:
        """Insert a keyframe with the landmark matched at each keypoint (``point_ids`` ``(N,)``, -1 for none).

        Observations of the live matched landmarks are added, their normals and descriptors updated (with
        ``descriptors_later`` the descriptors by a later :meth:`refresh_descriptors`), and the keyframe joins the
        spanning tree under its strongest covisible keyframe (the previous keyframe when it shares nothing).
        """
        n = len(features)
        kf = KeyFrame(self._next_kf, frame_index, timestamp, features, np.array(cam_from_world, dtype=float),
                      np.full(n, -1, dtype=np.int64),
                      np.zeros((n, 3), np.uint8) if colors is None else np.asarray(colors, np.uint8))
        self._next_kf += 1
        previous = max(self.keyframes) if self.keyframes else None
        self.keyframes[kf.id] = kf
        self.tree.add(kf.id)
        kps = np.flatnonzero(point_ids >= 0)
        kps = kps[self.points.alive[point_ids[kps]]]
        _, first = np.unique(point_ids[kps], return_index=True)  # a landmark matched twice: its first keypoint
        kps = kps[np.sort(first)]
        self._observe_many(kf.id, point_ids[kps], kps)
        best = kf.best_covisible(1)
        self.tree.attach(kf.id, best[0] if best else previous)
        ids = kf.point_ids[kf.point_ids >= 0]
        if len(ids):
            self.update_landmarks(np.unique(ids), descriptors=not descriptors_later)
        self.version += 1
        return kf

    def set_tree(self, edges: np.ndarray) -> None:
        """Replace the spanning tree by ``edges`` ``(E, 2)`` ``(parent, child)`` over the map's keyframes (a saved
        map's tree); a keyframe that is no edge's child is a root. Raises ``ValueError`` for an unknown keyframe,
        a keyframe with two parents, or a cycle."""
        self.tree.replace(self.keyframes, edges)
        self.version += 1

    def set_landmark_attributes(self, ids: np.ndarray, normals: np.ndarray, min_distance: np.ndarray,
                                max_distance: np.ndarray, descriptors: np.ndarray) -> None:
        """Set the normal ``(P, 3)``, distance range ``(P,)`` and representative descriptor ``(P, 32)`` of live
        landmarks ``ids`` ``(P,)`` (a saved map's values, instead of :meth:`update_landmarks` recomputing them)."""
        ids = np.asarray(ids, dtype=np.int64)
        if len(ids) and not self.points.alive[ids].all():
            raise ValueError("attributes given for landmarks that are not live")
        p = self.points
        p.normals[ids] = normals
        p.min_distance[ids] = min_distance
        p.max_distance[ids] = max_distance
        p.descriptors[ids] = descriptors
        self.version += 1

    @property
    def next_keyframe_id(self) -> int:
        """The id the next keyframe will get."""
        return self._next_kf

    def set_words(self, kf_id: int, words: np.ndarray, nodes: np.ndarray, bow: BowVector | None = None) -> None:
        """Record a keyframe's vocabulary words and direct-index nodes ``(N,)`` (computed by local mapping) and
        index its bag-of-words vector, when given, in :attr:`database`."""
        kf = self.keyframes[kf_id]
        kf.words, kf.nodes = words, nodes
        self.version += 1
        if bow is not None:
            self.index_words(kf_id, bow)

    def index_words(self, kf_id: int, bow: BowVector) -> None:
        """Index keyframe ``kf_id``'s bag-of-words vector in :attr:`database` (its words set before)."""
        if kf_id not in self.keyframes:
            raise KeyError(f"keyframe {kf_id} is not in the map")
        self.database.add(kf_id, bow)
        self.version += 1

    def remove_keyframe(self, kf_id: int) -> None:
        """Remove a keyframe and its observations; landmarks left with fewer than 2 observations are removed.
        Its children in the spanning tree are re-parented (see :meth:`SpanningTree.remove`)."""
        kf = self.keyframes[kf_id]
        for kp in np.flatnonzero(kf.point_ids >= 0).tolist():
            pid = int(kf.point_ids[kp])
            self._unobserve(pid, kf_id)
            if len(self.observations[pid]) < 2:
                self._remove_landmark(pid)
        assert not kf.covisibility, "covisibility of a keyframe without observations"
        self.tree.remove(kf_id, lambda k: self.keyframes[k].covisibility)
        self.loop_edges = {e for e in self.loop_edges if kf_id not in e}
        self.database.remove(kf_id)
        del self.keyframes[kf_id]
        self.version += 1

    # ------------------------------------------------------------- landmarks
    def add_landmarks(self, positions: np.ndarray, descriptors: np.ndarray, first_kf: int,
                      colors: np.ndarray | None = None) -> np.ndarray:
        """Create landmarks (without observations) from positions ``(P, 3)``, descriptors ``(P, 32)`` and
        colours ``(P, 3)``; returns their ids ``(P,)``. Observe them (:meth:`add_observation`) right after."""
        ids = self.points.add(positions, descriptors, first_kf, colors)
        for pid in ids.tolist():
            self.observations[pid] = {}
        self.version += 1
        return ids

    def add_observation(self, pid: int, kf_id: int, kp: int) -> None:
        """Record that keyframe ``kf_id`` sees landmark ``pid`` at keypoint ``kp`` (replacing what the keypoint
        saw before; a landmark already seen by the keyframe moves to this keypoint)."""
        kf = self.keyframes[kf_id]
        old = int(kf.point_ids[kp])
        if old == pid:
            return
        if old >= 0:
            self._unobserve(old, kf_id)  # the old landmark stays, even with one observation left
        if kf_id in self.observations[pid]:
            self._unobserve(pid, kf_id)
        self._observe(pid, kf_id, kp)
        self.version += 1

    def add_observations(self, kf_id: int, pids: np.ndarray, kps: np.ndarray) -> None:
        """:meth:`add_observation` of landmarks ``pids`` ``(Q,)`` at keypoints ``kps`` ``(Q,)`` of keyframe
        ``kf_id``, in that order (in one pass over their observers when the keypoints are free, the landmarks not
        yet seen by the keyframe, and neither repeats)."""
        pids, kps = np.asarray(pids, dtype=np.int64), np.asarray(kps, dtype=np.int64)
        kf = self.keyframes[kf_id]
        plain = (len(np.unique(pids)) == len(pids) and len(np.unique(kps)) == len(kps)
                 and bool((kf.point_ids[kps] < 0).all())
                 and not any(kf_id in self.observations[p] for p in pids.tolist()))
        if plain:
            self._observe_many(kf_id, pids, kps)
        else:
            for pid, kp in zip(pids.tolist(), kps.tolist(), strict=True):
                self.add_observation(pid, kf_id, kp)
        self.version += 1

    def remove_observation(self, pid: int, kf_id: int) -> None:
        """Drop one observation; a landmark left with fewer than 2 is removed."""
        obs = self.observations.get(pid)
        if obs is None or kf_id not in obs:
            return
        self._unobserve(pid, kf_id)
        if len(obs) < 2:
            self._remove_landmark(pid)
        self.version += 1

    def remove_landmark(self, pid: int) -> None:
        """Remove a live landmark and all its observations."""
        if pid in self.observations:
            self._remove_landmark(pid)
            self.version += 1

    def merge_landmarks(self, old: int, new: int) -> None:
        """Fuse landmark ``old`` into ``new``: ``new`` takes every observation of ``old`` in keyframes that do not
        see ``new`` yet (the others are dropped), and its tracking counters. Call :meth:`update_landmarks` on
        ``new`` afterwards (once for a batch of merges)."""
        if old == new or old not in self.observations or new not in self.observations:
            return
        obs_old, obs_new = self.observations[old], self.observations[new]
        moved = [k for k in obs_old if k not in obs_new]
        shared = [k for k in obs_old if k in obs_new]
        only_new = [k for k in obs_new if k not in obs_old]
        # covisibility, the net change of removing old and observing new in the moved keyframes: +1 between a
        # moved keyframe and one that saw only new, -1 between two that saw both (the other pairs lose an old
        # shared landmark and gain a new one)
        for a in moved:
            ca = self.keyframes[a].covisibility
            for b in only_new:
                ca[b] = ca.get(b, 0) + 1
                cb = self.keyframes[b].covisibility
                cb[a] = cb.get(a, 0) + 1
        for i, a in enumerate(shared):
            ca = self.keyframes[a].covisibility
            for b in shared[i + 1:]:
                _decrement(ca, b)
                _decrement(self.keyframes[b].covisibility, a)
        for kf_id, kp in obs_old.items():
            kf = self.keyframes[kf_id]
            if kf_id in obs_new:
                if kf.point_ids[kp] == old:
                    kf.point_ids[kp] = -1
            else:
                obs_new[kf_id] = kp
                kf.point_ids[kp] = new
        self.points.visible[new] += self.points.visible[old]
        self.points.found[new] += self.points.found[old]
        del self.observations[old]
        self.points.alive[old] = False
        self.merged_into[old] = new
        self.version += 1

    def count_tracking(self, visible: np.ndarray, found: np.ndarray) -> None:
        """Count that landmarks ``visible`` ``(V,)`` were predicted in view of a frame and ``found`` ``(F,)``
        matched in it (ids may repeat; counted once per occurrence)."""
        np.add.at(self.points.visible, visible, 1)
        np.add.at(self.points.found, found, 1)
        self.version += 1

    def resolve_one(self, pid: int) -> int:
        """The current id of landmark ``pid`` after fusions; -1 when it was removed."""
        while pid >= 0 and not self.points.alive[pid]:
            pid = self.merged_into.get(pid, -1)
        return pid

    def resolve(self, ids: np.ndarray) -> np.ndarray:
        """Current ids ``(N,)`` of landmarks ``ids`` after fusions; -1 for removed ones (and for -1 inputs)."""
        out = np.asarray(ids, dtype=np.int64).copy()
        dead = np.flatnonzero((out >= 0) & ~self.points.alive[np.maximum(out, 0)])
        for i in dead.tolist():
            out[i] = self.resolve_one(int(out[i]))
        return out

    def update_landmarks(self, ids: np.ndarray, descriptors: bool = True) -> None:
        """Recompute ray span, normal, distance range and representative descriptor of live landmarks ``ids``
        ``(P,)``; without ``descriptors`` the descriptors are left to :meth:`refresh_descriptors` (a landmark's
        descriptor stays one of its observations' meanwhile).

        The representative descriptor is the observation with the smallest median Hamming distance to the
        others; the distance range comes from the first keyframe's observation and its pyramid level.
        """
        if not descriptors and len(ids):
            self._stale_descriptors.append(np.array(ids, dtype=np.int64))
        seen = self._observed(ids)
        if seen is None:
            return
        ids, row_a, kf_a = seen.ids, seen.rows, seen.kf_ids
        centers = np.array([camera_center(f.cam_from_world) for f in seen.frames])
        octaves = np.concatenate([f.features.octaves for f in seen.frames])[seen.at].astype(np.int64)
        rays = self.points.positions[ids[row_a]] - centers[seen.kf_pos]
        dists = np.sqrt((rays**2).sum(1))
        unit = rays / np.maximum(dists, 1e-12)[:, None]
        self.points.ray_span[ids] = ray_spans(unit, seen.starts, seen.counts)
        normal = np.zeros((len(ids), 3))
        np.add.at(normal, row_a, unit)
        normal /= np.maximum(seen.counts, 1)[:, None]
        norm = np.sqrt((normal**2).sum(1))
        self.points.normals[ids] = normal / np.maximum(norm, 1e-12)[:, None]
        # distance range from the creating keyframe's observation, else the first listed one
        is_first = kf_a == self.points.first_kf[ids[row_a]]
        ref = seen.starts.copy()
        first_hit = np.flatnonzero(is_first)
        ref[row_a[first_hit[::-1]]] = first_hit[::-1]  # the earliest hit of each row wins
        level = octaves[ref]
        self.points.max_distance[ids] = dists[ref] * self.scale_factor**level
        self.points.min_distance[ids] = self.points.max_distance[ids] / self.scale_factor ** (self.n_levels - 1)
        if descriptors:
            self._set_descriptors(seen)
        self.version += 1

    @property
    def stale_descriptors(self) -> bool:
        """Whether some landmarks' representative descriptors wait for :meth:`refresh_descriptors`."""
        return bool(self._stale_descriptors)

    def refresh_descriptors(self) -> None:
        """Recompute the representative descriptors that :meth:`update_landmarks` left for later (of the
        landmarks still live)."""
        if not self._stale_descriptors:
            return
        ids = np.unique(np.concatenate(self._stale_descriptors))
        self._stale_descriptors = []
        seen = self._observed(ids)
        if seen is not None:
            self._set_descriptors(seen)
            self.version += 1

    def _set_descriptors(self, seen: Observed) -> None:
        descs = np.concatenate([f.features.descriptors for f in seen.frames])[seen.at]
        self.points.descriptors[seen.ids] = representative_descriptors(descs, seen.starts, seen.counts)

    def add_loop_edge(self, a: int, b: int) -> None:
        """Record a loop closure between keyframes ``a`` and ``b``."""
        if a == b or a not in self.keyframes or b not in self.keyframes:
            raise ValueError(f"a loop edge needs two existing keyframes, got {a} and {b}")
        self.loop_edges.add((min(a, b), max(a, b)))
        self.version += 1

    # ------------------------------------------------------- bulk corrections
    def transform_by_similarity(self, corrections: Mapping[int, np.ndarray]) -> dict[int, float]:
        """Correct keyframes and their landmarks by similarity transforms (what loop closing calls).

        ``corrections[kf_id]`` is a ``(4, 4)`` similarity ``new_world_from_old_world`` (``[s R | t]``) for each
        keyframe to correct. A keyframe's pose becomes ``cam_from_world @ inv(S)`` with its camera frame scaled by
        ``s`` (so it stays a rigid pose); each landmark observed by a corrected keyframe moves with the
        correction of its creating keyframe when that one is corrected, else with the one of the lowest id among
        its corrected observers; its normal turns and its distance range scales with it (exact when its observers
        share its correction, as neighbouring keyframes nearly do; the next local mapping around it recomputes
        them). Bumps :attr:`epoch`: bundle results computed before are stale. Returns the scale
        ``s`` of each keyframe's correction (its :attr:`KeyFrame.scale` is multiplied by it).
        """
        scales: dict[int, float] = {}
        order = sorted(corrections)
        seen = [self.keyframes[k].point_ids for k in order]
        pids = np.concatenate(seen) if seen else np.zeros(0, np.int64)
        by = np.repeat(np.array(order, dtype=np.int64), [len(p) for p in seen])
        by, pids = by[pids >= 0], pids[pids >= 0]
        pids, first_seen = np.unique(pids, return_index=True)  # the lowest corrected observer of each
        by = by[first_seen]
        creator = self.points.first_kf[pids]
        corrected = np.isin(creator, np.array(order, dtype=np.int64))
        by[corrected] = creator[corrected]
        for kf_id, sim in corrections.items():
            kf = self.keyframes[kf_id]
            s = float(np.cbrt(np.linalg.det(sim[:3, :3])))
            rot_t = sim[:3, :3] / s
            pose = np.eye(4)
            pose[:3, :3] = kf.cam_from_world[:3, :3] @ rot_t.T
            pose[:3, 3] = s * kf.cam_from_world[:3, 3] - pose[:3, :3] @ sim[:3, 3]
            kf.cam_from_world = pose
            kf.scale *= s
            scales[kf_id] = s
        p = self.points
        for kf_id in np.unique(by).tolist():
            sel = pids[by == kf_id]
            sim = corrections[kf_id]
            s = float(np.cbrt(np.linalg.det(sim[:3, :3])))
            p.positions[sel] = p.positions[sel] @ sim[:3, :3].T + sim[:3, 3]
            # the viewing geometry moves with the landmark: exact when its observers share its correction
            p.normals[sel] = p.normals[sel] @ (sim[:3, :3] / s).T
            p.min_distance[sel] *= s
            p.max_distance[sel] *= s
        self.epoch += 1
        self.version += 1
        return scales

    def absorb(self, other: Map) -> np.ndarray:
        """Move every keyframe and live landmark of ``other`` into this map (a merge: ``other`` is another map of
        the run, already in this map's frame, see :meth:`transform_by_similarity`; the run's maps share no
        keyframe id). Keyframes keep their ids, covisibility, spanning tree (a second root until
        :meth:`join_trees`), loop edges and bag-of-words vectors; landmarks get new ids. ``other`` is left
        unusable. Returns the new id ``(other's ids,)`` of each landmark id of ``other``, fused ones resolved (-1
        for removed ones)."""
        if set(self.keyframes) & set(other.keyframes):
            raise ValueError("maps to merge share keyframe ids")
        live = other.live_ids()
        id_map = np.full(other.points.size, -1, dtype=np.int64)
        id_map[live] = self.points.append(other.points, live)
        for pid in np.flatnonzero(id_map < 0).tolist():
            root = other.resolve_one(pid)
            id_map[pid] = id_map[root] if root >= 0 else -1
        for pid, new in zip(live.tolist(), id_map[live].tolist(), strict=True):
            self.observations[new] = other.observations[pid]
        for k, kf in other.keyframes.items():
            kf.point_ids = np.where(kf.point_ids >= 0, id_map[np.maximum(kf.point_ids, 0)], -1)
            if k in other.database:
                self.database.add(k, other.database.vector(k))
        merged = sorted([*self.keyframes.items(), *other.keyframes.items()])  # keyframes by id, as inserted
        self.keyframes.clear()
        self.keyframes.update(merged)
        self.tree.take(other.tree)
        self.loop_edges |= other.loop_edges
        self._next_kf = max(self._next_kf, other.next_keyframe_id)
        self.epoch += 1
        self.version += 1
        return id_map

    def join_trees(self, kf_id: int, parent: int) -> None:
        """Join two spanning trees of the map (after :meth:`absorb`): ``kf_id``'s tree is re-rooted at ``kf_id``
        and hung under ``parent``, a keyframe of the other (:meth:`SpanningTree.join`)."""
        self.tree.join(kf_id, parent)
        self.version += 1

    def apply_bundle(self, problem: BundleProblem, result: BundleResult) -> None:
        """Write a bundle adjustment's poses and positions back (for what still exists) and drop its outlier
        observations.

        A result that comes back from the worker finds keyframes and landmarks made while it ran; they were
        placed relative to the newest free keyframe of the problem, and move with it (rigidly) so that the map
        stays consistent.
        """
        self._carry_newer(problem, result)
        for i, kf_id in enumerate(result.kf_ids.tolist()):
            kf = self.keyframes.get(kf_id)
            if kf is not None and not problem.fixed[i]:
                kf.cam_from_world = result.cam_from_world[i].copy()
        alive = self.points.alive[result.point_ids]
        self.points.positions[result.point_ids[alive]] = result.points[alive]
        touched: list[int] = []
        for o in np.flatnonzero(~result.obs_inlier).tolist():
            kf_id = int(result.kf_ids[problem.obs_kf[o]])
            pid = int(result.point_ids[problem.obs_point[o]])
            obs = self.observations.get(pid)
            if obs is not None and kf_id in obs:
                self._unobserve(pid, kf_id)
                if len(obs) < 2:
                    self._remove_landmark(pid)
                else:
                    touched.append(pid)
        self.update_landmarks(np.unique(np.array(touched, dtype=np.int64)))
        self.version += 1

    def _carry_newer(self, problem: BundleProblem, result: BundleResult) -> None:
        """Move the keyframes newer than ``problem``'s newest free keyframe, and the landmarks they created, by
        that keyframe's correction."""
        free = ~problem.fixed
        if not free.any():
            return
        i = int(np.argmax(np.where(free, problem.kf_ids, -1)))
        newest = int(problem.kf_ids[i])
        later = [k for k in self.keyframes if k > newest]
        if not later:
            return
        old, new = problem.cam_from_world[i], result.cam_from_world[i]
        kf_correction = invert_pose(old) @ new  # cam_from_world <- cam_from_world @ correction
        for k in later:
            kf = self.keyframes[k]
            kf.cam_from_world = orthonormalize_pose(kf.cam_from_world @ kf_correction)
        ids = self.live_ids()
        in_problem = np.zeros(len(self.points.alive), dtype=bool)
        in_problem[problem.point_ids] = True
        ids = ids[(self.points.first_kf[ids] > newest) & ~in_problem[ids]]
        if len(ids):
            world_correction = invert_pose(new) @ old  # new_world_from_old_world
            moved = self.points.positions[ids] @ world_correction[:3, :3].T + world_correction[:3, 3]
            self.points.positions[ids] = moved

    # --------------------------------------------------------------- helpers
    def _observe(self, pid: int, kf_id: int, kp: int) -> None:
        obs = self.observations[pid]
        kf = self.keyframes[kf_id]
        cov = kf.covisibility
        for other in obs:
            cov[other] = cov.get(other, 0) + 1
            oc = self.keyframes[other].covisibility
            oc[kf_id] = oc.get(kf_id, 0) + 1
        obs[kf_id] = kp
        kf.point_ids[kp] = pid

    def _observe_many(self, kf_id: int, pids: np.ndarray, kps: np.ndarray) -> None:
        """:meth:`_observe` of distinct live landmarks ``pids`` ``(Q,)`` not seen by keyframe ``kf_id`` yet, at
        distinct keypoints ``kps`` ``(Q,)``: the covisibility weights counted once per other keyframe."""
        kf = self.keyframes[kf_id]
        obs = [self.observations[p] for p in pids.tolist()]
        cov = kf.covisibility
        for other, n in Counter(chain.from_iterable(obs)).items():
            cov[other] = cov.get(other, 0) + n
            oc = self.keyframes[other].covisibility
            oc[kf_id] = oc.get(kf_id, 0) + n
        for o, kp in zip(obs, kps.tolist(), strict=True):
            o[kf_id] = kp
        kf.point_ids[kps] = pids

    def _unobserve(self, pid: int, kf_id: int) -> None:
        obs = self.observations[pid]
        kp = obs.pop(kf_id)
        kf = self.keyframes[kf_id]
        if kf.point_ids[kp] == pid:
            kf.point_ids[kp] = -1
        cov = kf.covisibility
        for other in obs:
            _decrement(cov, other)
            _decrement(self.keyframes[other].covisibility, kf_id)

    def _remove_landmark(self, pid: int) -> None:
        for kf_id in list(self.observations[pid]):
            self._unobserve(pid, kf_id)
        del self.observations[pid]
        self.points.alive[pid] = False


def _decrement(weights: dict[int, int], key: int) -> None:
    w = weights[key] - 1
    if w:
        weights[key] = w
    else:
        del weights[key]
