"""The map: keyframes, landmarks and the covisibility graph, with one owner (the :class:`vslam.slam.system.Slam`).

Landmark attributes live in growable arrays indexed by landmark id so that tracking can project thousands of them
at once; observations are per-landmark dicts ``{keyframe id: keypoint index}`` mirrored by each keyframe's
``point_ids`` array.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from vslam.slam.features import Features
from vslam.slam.geometry import camera_center
from vslam.slam.matching import hamming_matrix


@dataclass
class KeyFrame:
    """A keyframe: its features, pose and the landmark seen at each keypoint (mutable, owned by the map)."""

    id: int
    """Keyframe id, increasing with time."""
    frame_index: int
    """Index of the frame of the sequence it was made from."""
    timestamp: float
    """Time of the frame, seconds."""
    features: Features
    """ORB features of the frame."""
    cam_from_world: np.ndarray
    """``(4, 4)`` pose."""
    point_ids: np.ndarray
    """``(N,)`` int64 landmark id per keypoint, -1 where none."""
    covisibility: dict[int, int] = field(default_factory=dict)
    """Other keyframe id -> number of landmarks seen by both."""

    @property
    def center(self) -> np.ndarray:
        """Camera centre ``(3,)`` in the world frame."""
        return camera_center(self.cam_from_world)

    def best_covisible(self, n: int, min_weight: int = 1) -> list[int]:
        """Ids of the ``n`` keyframes sharing most landmarks with this one (at least ``min_weight``)."""
        items = [(w, k) for k, w in self.covisibility.items() if w >= min_weight]
        items.sort(reverse=True)
        return [k for _, k in items[:n]]


class Map:
    """Keyframes and landmarks."""

    def __init__(self, scale_factor: float, n_levels: int) -> None:
        self.keyframes: dict[int, KeyFrame] = {}
        self.scale_factor = scale_factor
        self.n_levels = n_levels
        cap = 4096
        self.positions = np.zeros((cap, 3))
        """``(capacity, 3)`` landmark positions in the world frame."""
        self.descriptors = np.zeros((cap, 32), dtype=np.uint8)
        """``(capacity, 32)`` representative descriptor of each landmark."""
        self.normals = np.zeros((cap, 3))
        """``(capacity, 3)`` mean unit viewing direction (from the cameras to the landmark)."""
        self.min_distance = np.zeros(cap)
        """``(capacity,)`` smallest distance at which the landmark's descriptor stays valid, metres."""
        self.max_distance = np.zeros(cap)
        """``(capacity,)`` largest such distance."""
        self.alive = np.zeros(cap, dtype=bool)
        """``(capacity,)`` whether the id is a live landmark."""
        self.visible = np.zeros(cap, dtype=np.int64)
        """``(capacity,)`` frames in which the landmark was predicted visible."""
        self.found = np.zeros(cap, dtype=np.int64)
        """``(capacity,)`` frames in which it was matched."""
        self.first_kf = np.zeros(cap, dtype=np.int64)
        """``(capacity,)`` id of the keyframe that created it."""
        self.observations: dict[int, dict[int, int]] = {}
        """Landmark id -> {keyframe id: keypoint index}."""
        self.merged_into: dict[int, int] = {}
        """Landmark id -> id of the landmark it was fused into (see :meth:`resolve`)."""
        self._n_points = 0
        self._next_kf = 0

    # ----------------------------------------------------------------- sizes
    @property
    def n_landmarks(self) -> int:
        """Number of live landmarks."""
        return int(self.alive[: self._n_points].sum())

    def live_ids(self) -> np.ndarray:
        """Ids ``(P,)`` of the live landmarks."""
        return np.flatnonzero(self.alive[: self._n_points])

    def _grow(self, extra: int) -> None:
        need = self._n_points + extra
        if need <= len(self.alive):
            return
        cap = max(need, 2 * len(self.alive))
        for name in ("positions", "descriptors", "normals", "min_distance", "max_distance", "alive", "visible",
                     "found", "first_kf"):
            old = getattr(self, name)
            new = np.zeros((cap,) + old.shape[1:], dtype=old.dtype)
            new[: len(old)] = old
            setattr(self, name, new)

    # ------------------------------------------------------------- keyframes
    def add_keyframe(self, frame_index: int, timestamp: float, features: Features,
                     cam_from_world: np.ndarray, point_ids: np.ndarray) -> KeyFrame:
        """Insert a keyframe; observations of its matched landmarks are added and the covisibility updated."""
        kf = KeyFrame(self._next_kf, frame_index, timestamp, features, cam_from_world.copy(),
                      np.full(len(features), -1, dtype=np.int64))
        self._next_kf += 1
        self.keyframes[kf.id] = kf
        for kp, pid in enumerate(point_ids):
            if pid >= 0 and self.alive[pid] and kf.id not in self.observations[int(pid)]:
                self.add_observation(int(pid), kf.id, kp)
        self.update_covisibility(kf.id)
        ids = kf.point_ids[kf.point_ids >= 0]
        if len(ids):
            self.update_landmarks(np.unique(ids))
        return kf

    def remove_keyframe(self, kf_id: int) -> None:
        """Remove a keyframe and its observations; landmarks left with fewer than 2 observations are removed."""
        kf = self.keyframes.pop(kf_id)
        for pid in kf.point_ids[kf.point_ids >= 0]:
            obs = self.observations.get(int(pid))
            if obs is not None:
                obs.pop(kf_id, None)
                if len(obs) < 2:
                    self.remove_landmark(int(pid))
        for other in kf.covisibility:
            if other in self.keyframes:
                self.keyframes[other].covisibility.pop(kf_id, None)

    def update_covisibility(self, kf_id: int) -> None:
        """Recompute the covisibility edges of one keyframe (and the mirrored edges)."""
        kf = self.keyframes[kf_id]
        counts: dict[int, int] = {}
        for pid in kf.point_ids[kf.point_ids >= 0]:
            for other in self.observations[int(pid)]:
                if other != kf_id:
                    counts[other] = counts.get(other, 0) + 1
        for other in list(kf.covisibility):
            if other not in counts and other in self.keyframes:
                self.keyframes[other].covisibility.pop(kf_id, None)
        kf.covisibility = counts
        for other, w in counts.items():
            self.keyframes[other].covisibility[kf_id] = w

    # ------------------------------------------------------------- landmarks
    def add_landmarks(self, positions: np.ndarray, descriptors: np.ndarray, first_kf: int) -> np.ndarray:
        """Create landmarks from positions ``(P, 3)`` and descriptors ``(P, 32)``; returns their ids ``(P,)``."""
        n = len(positions)
        self._grow(n)
        ids = np.arange(self._n_points, self._n_points + n)
        self._n_points += n
        self.positions[ids] = positions
        self.descriptors[ids] = descriptors
        self.alive[ids] = True
        self.visible[ids] = 1
        self.found[ids] = 1
        self.first_kf[ids] = first_kf
        for pid in ids:
            self.observations[int(pid)] = {}
        return ids

    def add_observation(self, pid: int, kf_id: int, kp: int) -> None:
        """Record that keyframe ``kf_id`` sees landmark ``pid`` at keypoint ``kp``."""
        kf = self.keyframes[kf_id]
        old = int(kf.point_ids[kp])
        if old >= 0 and old != pid and old in self.observations:
            self.observations[old].pop(kf_id, None)
        kf.point_ids[kp] = pid
        self.observations[pid][kf_id] = kp

    def remove_observation(self, pid: int, kf_id: int) -> None:
        """Drop one observation; a landmark left with fewer than 2 is removed."""
        obs = self.observations.get(pid)
        if obs is None or kf_id not in obs:
            return
        kp = obs.pop(kf_id)
        kf = self.keyframes.get(kf_id)
        if kf is not None and kf.point_ids[kp] == pid:
            kf.point_ids[kp] = -1
        if len(obs) < 2:
            self.remove_landmark(pid)

    def remove_landmark(self, pid: int) -> None:
        """Remove a landmark and all its observations."""
        obs = self.observations.pop(pid, None)
        self.alive[pid] = False
        if obs is None:
            return
        for kf_id, kp in obs.items():
            kf = self.keyframes.get(kf_id)
            if kf is not None and kf.point_ids[kp] == pid:
                kf.point_ids[kp] = -1

    def replace_landmark(self, old: int, new: int) -> None:
        """Merge landmark ``old`` into ``new`` (fusion of duplicates)."""
        if old == new or not (self.alive[old] and self.alive[new]):
            return
        obs_new = self.observations[new]
        for kf_id, kp in list(self.observations[old].items()):
            kf = self.keyframes.get(kf_id)
            if kf is None:
                continue
            if kf_id in obs_new:
                kf.point_ids[kp] = -1
            else:
                kf.point_ids[kp] = new
                obs_new[kf_id] = kp
        self.visible[new] += self.visible[old]
        self.found[new] += self.found[old]
        self.observations.pop(old)
        self.alive[old] = False
        self.merged_into[old] = new
        self.update_landmarks(np.array([new]))

    def resolve(self, ids: np.ndarray) -> np.ndarray:
        """Current ids ``(N,)`` of landmarks ``ids`` after fusions; -1 for removed ones (and for -1 inputs)."""
        out = np.asarray(ids, dtype=np.int64).copy()
        for i, pid in enumerate(out):
            pid = int(pid)
            while pid >= 0 and not self.alive[pid]:
                pid = self.merged_into.get(pid, -1)
            out[i] = pid
        return out

    def update_landmarks(self, ids: np.ndarray) -> None:
        """Recompute normal, distance range and representative descriptor of landmarks ``ids``.

        The representative descriptor is the observation with the smallest median Hamming distance to the
        others; the distance range comes from the first keyframe's observation and its pyramid level.
        """
        centers: dict[int, np.ndarray] = {}
        for pid in ids:
            pid = int(pid)
            obs = self.observations.get(pid)
            if not obs:
                continue
            kf_ids = list(obs)
            for k in kf_ids:
                if k not in centers:
                    centers[k] = self.keyframes[k].center
            rays = self.positions[pid] - np.array([centers[k] for k in kf_ids])
            dists = np.sqrt((rays**2).sum(1))
            normal = (rays / np.maximum(dists, 1e-12)[:, None]).mean(0)
            self.normals[pid] = normal / max(float(np.sqrt(normal @ normal)), 1e-12)
            first = kf_ids.index(int(self.first_kf[pid])) if int(self.first_kf[pid]) in obs else 0
            ref_kf = self.keyframes[kf_ids[first]]
            ref_level = int(ref_kf.features.octaves[obs[kf_ids[first]]])
            self.max_distance[pid] = dists[first] * self.scale_factor**ref_level
            self.min_distance[pid] = self.max_distance[pid] / self.scale_factor ** (self.n_levels - 1)
            if len(kf_ids) > 2:
                descs = np.array([self.keyframes[k].features.descriptors[obs[k]] for k in kf_ids])
                d = hamming_matrix(descs, descs)
                self.descriptors[pid] = descs[int(np.argmin(np.median(d, axis=1)))]
            else:
                self.descriptors[pid] = self.keyframes[kf_ids[0]].features.descriptors[obs[kf_ids[0]]]

    def predict_levels(self, ids: np.ndarray, distances: np.ndarray) -> np.ndarray:
        """Predicted pyramid level ``(P,)`` of landmarks ``ids`` seen from ``distances`` ``(P,)``."""
        ratio = self.max_distance[ids] / np.maximum(distances, 1e-9)
        level = np.ceil(np.log(np.maximum(ratio, 1e-9)) / np.log(self.scale_factor))
        return np.clip(level, 0, self.n_levels - 1).astype(int)

    def landmarks_of(self, kf_ids: list[int]) -> np.ndarray:
        """Unique live landmark ids ``(P,)`` seen by the given keyframes."""
        if not kf_ids:
            return np.zeros(0, dtype=np.int64)
        ids = np.concatenate([self.keyframes[k].point_ids for k in kf_ids])
        ids = np.unique(ids[ids >= 0])
        return ids[self.alive[ids]]
