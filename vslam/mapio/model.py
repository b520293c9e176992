"""The saved map as arrays: :class:`SavedMap`, taken from a live map in two steps, and rebuilt into a :class:`Map`.

:func:`take_map` runs on the map owner's thread (the one calling ``Slam.track``) and only copies what later
changes could touch (poses, keypoint landmark ids, landmark rows, covisibility, tree): a keyframe's
:class:`~vslam.slam.features.Features` and vocabulary words are never changed once made, so they are referenced,
not copied. :meth:`MapCopy.assemble` (on any thread) lays them end to end into a :class:`SavedMap`.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any

import numpy as np

from vslam.camera import Camera

if TYPE_CHECKING:
    from vslam.slam.config import SlamConfig
    from vslam.slam.map import Map
    from vslam.slam.system import Slam

#: version of the map file format written by :func:`vslam.mapio.save_map`
FORMAT_VERSION = 1


@dataclass(frozen=True, eq=False)
class SavedMap:
    """A map as arrays (what ``OUT/map/`` holds). ``K`` keyframes, ``N`` keypoints of all keyframes laid end to
    end in keyframe order, ``P`` live landmarks, ``M`` observations. Poses are ``cam_from_world`` (OpenCV camera
    axes: x right, y down, z forward), positions are in the world frame."""

    camera: Camera
    """The camera of every keyframe."""
    config: dict[str, Any]
    """The resolved :class:`~vslam.slam.config.SlamConfig` as a dict (``dataclasses.asdict``)."""
    kf_ids: np.ndarray
    """``(K,)`` int64 keyframe ids, increasing."""
    kf_frame_index: np.ndarray
    """``(K,)`` int64 index of the frame each keyframe was made from (frames fed to the tracker)."""
    kf_timestamps: np.ndarray
    """``(K,)`` float64 frame times, seconds."""
    kf_cam_from_world: np.ndarray
    """``(K, 4, 4)`` float64 keyframe poses."""
    kf_offsets: np.ndarray
    """``(K + 1,)`` int64: keyframe ``i``'s keypoints are rows ``kf_offsets[i]:kf_offsets[i + 1]`` of ``kp_*``."""
    kf_has_words: np.ndarray
    """``(K,)`` bool: whether the keyframe's vocabulary words and nodes are known (``kp_words`` / ``kp_nodes``)."""
    kf_image_paths: np.ndarray
    """``(K,)`` str: the image file of each keyframe, ``""`` where unknown (a video, a Python caller)."""
    kp_pixels: np.ndarray
    """``(N, 2)`` float64 keypoint positions in the distorted image, pixels."""
    kp_undistorted: np.ndarray
    """``(N, 2)`` float64 positions in the ideal pinhole image with the camera's K, pixels."""
    kp_octaves: np.ndarray
    """``(N,)`` int64 pyramid level."""
    kp_angles: np.ndarray
    """``(N,)`` float32 orientation, degrees."""
    kp_descriptors: np.ndarray
    """``(N, 32)`` uint8 ORB descriptors."""
    kp_point_ids: np.ndarray
    """``(N,)`` int64 landmark id seen at each keypoint, -1 where none."""
    kp_colors: np.ndarray
    """``(N, 3)`` uint8 RGB image colour at each keypoint."""
    kp_words: np.ndarray
    """``(N,)`` int32 vocabulary word of each keypoint, -1 where its keyframe has none."""
    kp_nodes: np.ndarray
    """``(N,)`` int32 direct-index vocabulary node, -1 where its keyframe has none."""
    point_ids: np.ndarray
    """``(P,)`` int64 live landmark ids, increasing."""
    point_positions: np.ndarray
    """``(P, 3)`` float64 world positions."""
    point_descriptors: np.ndarray
    """``(P, 32)`` uint8 representative descriptors."""
    point_colors: np.ndarray
    """``(P, 3)`` uint8 RGB colours."""
    point_normals: np.ndarray
    """``(P, 3)`` float64 mean unit viewing direction (cameras to landmark), world frame."""
    point_min_distance: np.ndarray
    """``(P,)`` float64 smallest distance at which the descriptor stays valid."""
    point_max_distance: np.ndarray
    """``(P,)`` float64 largest such distance."""
    point_first_kf: np.ndarray
    """``(P,)`` int64 id of the keyframe that created each landmark."""
    n_point_ids: int
    """Landmark ids handed out so far (ids ``[0, n_point_ids)``; the missing ones are dead)."""
    obs_point: np.ndarray
    """``(M,)`` int64 landmark id of each observation."""
    obs_kf: np.ndarray
    """``(M,)`` int64 keyframe id of each observation."""
    obs_keypoint: np.ndarray
    """``(M,)`` int64 keypoint index in that keyframe."""
    covisibility_edges: np.ndarray
    """``(E, 2)`` int64 keyframe id pairs ``(a, b)``, ``a < b``, sharing landmarks."""
    covisibility_weights: np.ndarray
    """``(E,)`` int64 landmarks shared by each pair."""
    tree_edges: np.ndarray
    """``(K - roots, 2)`` int64 spanning-tree edges ``(parent, child)``."""
    loop_edges: np.ndarray
    """``(L, 2)`` int64 loop-closure edges ``(a, b)``, ``a < b``, between keyframe ids."""

    @property
    def n_keyframes(self) -> int:
        """Number of keyframes ``K``."""
        return len(self.kf_ids)

    @property
    def n_landmarks(self) -> int:
        """Number of live landmarks ``P``."""
        return len(self.point_ids)

    def slam_config(self) -> SlamConfig:
        """The run's :class:`~vslam.slam.config.SlamConfig` (keys this version does not know are dropped)."""
        from vslam.slam.config import SlamConfig

        names = {f.name for f in dataclasses.fields(SlamConfig)}
        return SlamConfig(**{k: v for k, v in self.config.items() if k in names})

    def point_first_seen(self) -> np.ndarray:
        """``(P,)`` int64 id of the first (lowest-id) keyframe observing each landmark (the creating one when it
        is gone), for replaying the map's growth."""
        first = self.point_first_kf.copy()
        if len(self.obs_point):
            row = np.searchsorted(self.point_ids, self.obs_point)
            seen = np.full(len(self.point_ids), np.iinfo(np.int64).max)
            np.minimum.at(seen, row, self.obs_kf)
            first = np.where(seen < np.iinfo(np.int64).max, seen, first)
        return first

    def to_map(self) -> Map:
        """A :class:`~vslam.slam.map.Map` with these keyframes, landmarks, observations and words, rebuilt with
        the map's public methods only (see :func:`vslam.mapio.rebuild.rebuild_map` for what differs)."""
        from vslam.mapio.rebuild import rebuild_map

        return rebuild_map(self)


@dataclass(frozen=True, eq=False)
class MapCopy:
    """What the owner thread takes from a live map (:func:`take_map`); :meth:`assemble` makes the arrays."""

    camera: Camera
    """The camera."""
    config: dict[str, Any]
    """The resolved configuration as a dict."""
    kf_ids: np.ndarray
    """``(K,)`` keyframe ids, increasing."""
    kf_frame_index: np.ndarray
    """``(K,)`` frame indices."""
    kf_timestamps: np.ndarray
    """``(K,)`` times, seconds."""
    kf_cam_from_world: np.ndarray
    """``(K, 4, 4)`` poses (a copy)."""
    features: tuple[Any, ...]
    """``K`` :class:`~vslam.slam.features.Features` (never changed once made: referenced)."""
    point_ids_per_kf: tuple[np.ndarray, ...]
    """``K`` copies of each keyframe's ``(N_i,)`` landmark ids."""
    colors_per_kf: tuple[np.ndarray, ...]
    """``K`` ``(N_i, 3)`` keypoint colours (never changed once made: referenced)."""
    words_per_kf: tuple[tuple[np.ndarray, np.ndarray] | None, ...]
    """``K`` ``(words, nodes)`` pairs or None (referenced)."""
    image_paths: tuple[str, ...]
    """``K`` image paths, ``""`` where unknown."""
    points: dict[str, np.ndarray]
    """Copied landmark rows of the live ids: ``ids``, ``positions``, ``descriptors``, ``colors``, ``normals``,
    ``min_distance``, ``max_distance``, ``first_kf``."""
    n_point_ids: int
    """Landmark ids handed out so far."""
    covisibility: np.ndarray
    """``(E, 3)`` int64 ``(a, b, weight)`` rows, ``a < b``."""
    tree_edges: np.ndarray
    """``(T, 2)`` int64 ``(parent, child)``."""
    loop_edges: np.ndarray
    """``(L, 2)`` int64 loop-closure edges."""

    def assemble(self) -> SavedMap:
        """The :class:`SavedMap` (concatenates the keyframes' arrays; run it off the owner thread)."""
        k = len(self.kf_ids)
        sizes = np.array([len(f) for f in self.features], dtype=np.int64)
        offsets = np.concatenate([[0], np.cumsum(sizes)]).astype(np.int64)

        def cat(arrays: list[np.ndarray], tail: tuple[int, ...], dtype: Any) -> np.ndarray:
            if not arrays:
                return np.zeros((0,) + tail, dtype=dtype)
            return np.concatenate([np.asarray(a, dtype=dtype).reshape((-1,) + tail) for a in arrays])

        feats = self.features
        words = [w[0] if w is not None else np.full(n, -1, np.int32) for w, n in zip(self.words_per_kf, sizes,
                                                                                    strict=True)]
        nodes = [w[1] if w is not None else np.full(n, -1, np.int32) for w, n in zip(self.words_per_kf, sizes,
                                                                                    strict=True)]
        kp_point_ids = cat(list(self.point_ids_per_kf), (), np.int64)
        kf_of_kp = np.repeat(self.kf_ids, sizes)
        has = np.flatnonzero(kp_point_ids >= 0)
        obs_kf = kf_of_kp[has]
        obs_keypoint = has - np.repeat(offsets[:-1], sizes)[has]
        p = self.points
        return SavedMap(
            camera=self.camera,
            config=self.config,
            kf_ids=self.kf_ids,
            kf_frame_index=self.kf_frame_index,
            kf_timestamps=self.kf_timestamps,
            kf_cam_from_world=self.kf_cam_from_world,
            kf_offsets=offsets,
            kf_has_words=np.array([w is not None for w in self.words_per_kf], dtype=bool).reshape(k),
            kf_image_paths=np.array(self.image_paths, dtype=str).reshape(k),
            kp_pixels=cat([f.pixels for f in feats], (2,), np.float64),
            kp_undistorted=cat([f.undistorted for f in feats], (2,), np.float64),
            kp_octaves=cat([f.octaves for f in feats], (), np.int64),
            kp_angles=cat([f.angles for f in feats], (), np.float32),
            kp_descriptors=cat([f.descriptors for f in feats], (32,), np.uint8),
            kp_point_ids=kp_point_ids,
            kp_colors=cat(list(self.colors_per_kf), (3,), np.uint8),
            kp_words=cat(words, (), np.int32),
            kp_nodes=cat(nodes, (), np.int32),
            point_ids=p["ids"],
            point_positions=p["positions"],
            point_descriptors=p["descriptors"],
            point_colors=p["colors"],
            point_normals=p["normals"],
            point_min_distance=p["min_distance"],
            point_max_distance=p["max_distance"],
            point_first_kf=p["first_kf"],
            n_point_ids=self.n_point_ids,
            obs_point=kp_point_ids[has],
            obs_kf=obs_kf,
            obs_keypoint=obs_keypoint.astype(np.int64),
            covisibility_edges=self.covisibility[:, :2].copy(),
            covisibility_weights=self.covisibility[:, 2].copy(),
            tree_edges=self.tree_edges,
            loop_edges=self.loop_edges,
        )


def take_map(source: Slam | Map, camera: Camera | None = None, config: SlamConfig | None = None,
             image_paths: dict[int, str] | None = None) -> MapCopy:
    """Copy what a save needs from a live map, on its owner's thread (cheap: no keypoint array is copied).

    ``source`` is a :class:`~vslam.slam.system.Slam` (its main map, the one its trajectory describes, with its
    camera and config) or a bare
    :class:`~vslam.slam.map.Map` with ``camera`` and ``config``. ``image_paths`` maps a keyframe's
    ``frame_index`` to its image file.
    """
    from vslam.slam.map import Map

    if isinstance(source, Map):
        if camera is None or config is None:
            raise ValueError("a bare Map needs its camera and config")
        m = source
    else:
        m = getattr(source, "main_map", source.map)  # a run's later maps: the one with the most frames
        camera = camera or source.camera
        config = config or source.config
    ids = sorted(m.keyframes)
    kfs = [m.keyframes[k] for k in ids]
    live = m.live_ids()
    pts = m.points
    cov = [(a, b, w) for a in ids for b, w in m.keyframes[a].covisibility.items() if a < b]
    paths = image_paths or {}
    return MapCopy(
        camera=camera,
        config=dataclasses.asdict(config),
        kf_ids=np.array(ids, dtype=np.int64),
        kf_frame_index=np.array([kf.frame_index for kf in kfs], dtype=np.int64),
        kf_timestamps=np.array([kf.timestamp for kf in kfs], dtype=np.float64),
        kf_cam_from_world=np.array([kf.cam_from_world for kf in kfs], dtype=np.float64).reshape(-1, 4, 4),
        features=tuple(kf.features for kf in kfs),
        point_ids_per_kf=tuple(kf.point_ids.copy() for kf in kfs),
        colors_per_kf=tuple(kf.colors for kf in kfs),
        words_per_kf=tuple(None if kf.words is None or kf.nodes is None else (kf.words, kf.nodes) for kf in kfs),
        image_paths=tuple(paths.get(kf.frame_index, "") for kf in kfs),
        points={
            "ids": live.astype(np.int64),
            "positions": pts.positions[live].astype(np.float64),
            "descriptors": pts.descriptors[live].copy(),
            "colors": pts.colors[live].copy(),
            "normals": pts.normals[live].astype(np.float64),
            "min_distance": pts.min_distance[live].astype(np.float64),
            "max_distance": pts.max_distance[live].astype(np.float64),
            "first_kf": pts.first_kf[live].astype(np.int64),
        },
        n_point_ids=int(pts.size),
        covisibility=np.array(cov, dtype=np.int64).reshape(-1, 3),
        tree_edges=np.array([(p, k) for k, p in sorted(m.parent.items()) if p is not None],
                            dtype=np.int64).reshape(-1, 2),
        loop_edges=m.loop_edge_array(),
    )
