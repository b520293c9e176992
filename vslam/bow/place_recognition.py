"""Place recognition on a sequence played forward, then backward: does the keyframe database find the place?

The evaluation of issue 11's acceptance ("teddy played forward, then backward: for >= 90 % of the backward
keyframes, a keyframe within 0.1 m of the same place is among the top 3 database candidates"):

* **Forward keyframes**: every ``every``-th frame of the forward pass (frames ``0, every, 2 every, ...``), the
  rate at which a SLAM makes keyframes on a hand-held sequence (5-10 frames). Their BoW vectors make the
  :class:`~vslam.bow.database.KeyframeDatabase`.
* **Backward keyframes**: the backward pass visits the frames in reverse; its keyframes are every ``every``-th
  frame offset by half an interval (``every // 2, every // 2 + every, ...``, queried last first), so that no query
  is an image of the database.
* Each backward keyframe queries the database for its ``top`` best candidates; it is **found** when one of them
  has its true camera centre (ground truth) within ``radius`` of the query's.

Frames without a ground-truth pose (none within 20 ms) are left out of both sets. :attr:`PlaceRecognition.chance`
is what candidates drawn at random would score: the mean over the queries of ``1 - C(n - g, top) / C(n, top)``,
``g`` of the ``n`` keyframes within ``radius``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from vslam.bow.database import KeyframeDatabase
from vslam.bow.vocabulary import BowVector
from vslam.camera import Camera
from vslam.errors import InputError

GROUNDTRUTH_MAX_DT = 0.02
"""Largest time from a frame to the ground-truth poses it is interpolated between, seconds."""


@dataclass(frozen=True)
class TumFrames:
    """The frames of a TUM RGB-D folder with their ground-truth poses."""

    paths: tuple[Path, ...]
    """Colour image of each frame, in time order."""
    depth_paths: tuple[Path | None, ...]
    """Associated depth image of each frame (None without one)."""
    timestamps: np.ndarray
    """``(N,)`` seconds."""
    poses: np.ndarray
    """``(N, 4, 4)`` ground-truth ``world_from_cam`` interpolated at each frame; NaN where there is none."""
    camera: Camera
    """The folder's camera (``calib/tum_frN.yaml``)."""

    @property
    def positions(self) -> np.ndarray:
        """``(N, 3)`` camera centres (NaN without ground truth)."""
        return self.poses[:, :3, 3]


def tum_frames(folder: str | Path, max_frames: int | None = None) -> TumFrames:
    """The frames of a TUM folder (``rgb.txt``, ``groundtruth.txt``) with their interpolated ground truth;
    :class:`InputError` when the folder has no ground truth."""
    from vslam.sources.tum import open_tum
    from vslam.trajectory.associate import associate
    from vslam.trajectory.io import Trajectory

    seq = open_tum(Path(folder), None, None, max_frames)
    gt = seq.info.groundtruth
    if gt is None:
        raise InputError("no groundtruth.txt", path=folder)
    stamps = seq.timestamps
    poses = np.full((len(stamps), 4, 4), np.nan)
    a = associate(gt, Trajectory(stamps, np.tile(np.eye(4), (len(stamps), 1, 1))), max_dt=GROUNDTRUTH_MAX_DT,
                  interpolate=True)
    poses[a.estimate_indices] = a.reference.poses
    return TumFrames(tuple(r.path for r in seq.refs), tuple(r.depth_path for r in seq.refs), stamps, poses,
                     seq.info.camera)


def forward_backward(n_frames: int, every: int) -> tuple[list[int], list[int]]:
    """``(forward keyframes, backward keyframes in the order the backward pass meets them)`` of ``n_frames``
    frames: ``0, every, ...`` and ``every // 2 + m every`` from the last down."""
    if every < 2:
        raise ValueError(f"every must be at least 2 (the backward keyframes lie between), got {every}")
    forward = list(range(0, n_frames, every))
    backward = list(range(every // 2, n_frames, every))[::-1]
    return forward, backward


@dataclass(frozen=True)
class PlaceQuery:
    """One backward keyframe's query."""

    frame: int
    """The query frame."""
    candidates: tuple[int, ...]
    """Frames of the database's best candidates, best first (at most ``top``)."""
    scores: tuple[float, ...]
    """Their BoW scores."""
    distances: tuple[float, ...]
    """Their true camera-centre distances to the query, metres."""
    nearest: float
    """Distance of the nearest database keyframe, metres (whether the place is in the database at all)."""
    found: bool
    """Whether a candidate lies within the radius."""


@dataclass(frozen=True)
class PlaceRecognition:
    """The result of :func:`evaluate_place_recognition`."""

    keyframes: tuple[int, ...]
    """Frames of the database (forward keyframes)."""
    queries: tuple[PlaceQuery, ...]
    """Backward keyframes' queries, in the order of the backward pass."""
    top: int
    """Candidates looked at per query."""
    radius: float
    """Largest camera-centre distance of a correct candidate, metres."""
    chance: float
    """The rate of ``top`` candidates drawn at random from the database (module docstring)."""

    @property
    def rate(self) -> float:
        """Share of the queries with a correct candidate in the top ``top``."""
        return float(np.mean([q.found for q in self.queries])) if self.queries else 0.0

    @property
    def top1_rate(self) -> float:
        """Share of the queries whose best candidate is correct."""
        return float(np.mean([bool(q.distances) and q.distances[0] <= self.radius for q in self.queries])
                     ) if self.queries else 0.0

    @property
    def answerable(self) -> int:
        """Queries with a database keyframe within the radius at all."""
        return sum(q.nearest <= self.radius for q in self.queries)


def evaluate_place_recognition(bows: list[BowVector], positions: np.ndarray, every: int = 6, top: int = 3,
                               radius: float = 0.1) -> PlaceRecognition:
    """The forward-then-backward evaluation (module docstring) of frames' BoW vectors and ``(N, 3)`` true camera
    centres (NaN rows: no ground truth, left out)."""
    positions = np.asarray(positions, float)
    forward, backward = forward_backward(len(bows), every)
    known = np.all(np.isfinite(positions), axis=1)
    keyframes = [f for f in forward if known[f]]
    db = KeyframeDatabase()
    for f in keyframes:
        db.add(f, bows[f])
    kf_pos = positions[keyframes]
    queries, chance = [], []
    for f in (f for f in backward if known[f]):
        found = db.query(bows[f], max_results=top)
        frames = tuple(k for k, _ in found)
        dist = tuple(float(np.linalg.norm(positions[k] - positions[f])) for k in frames)
        near = np.linalg.norm(kf_pos - positions[f], axis=1)
        good = int(np.sum(near <= radius))
        n = len(keyframes)
        chance.append(1.0 - math.comb(n - good, min(top, n)) / math.comb(n, min(top, n)) if n else 0.0)
        queries.append(PlaceQuery(f, frames, tuple(s for _, s in found), dist, float(near.min(initial=np.inf)),
                                  any(d <= radius for d in dist)))
    return PlaceRecognition(tuple(keyframes), tuple(queries), top, radius,
                            float(np.mean(chance)) if chance else 0.0)
