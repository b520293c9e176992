"""Triangulation and fusion around a new keyframe, as a pure function of a frozen :class:`MappingJob`.

The map's owner packs the keyframe, its neighbours and their landmarks into a job; :func:`map_keyframe` (in line,
in a thread or in a worker process) works on a private copy and returns a :class:`MappingResult`: the new
landmarks with their two observations, and the fusion decisions as a list of operations, which the owner applies
with checks against the map as it is by then (:meth:`vslam.slam.local_mapper.LocalMapper.apply_mapping`).

Landmark ids in a result: ids below :data:`NEW_ID_BASE` are existing landmarks; ``NEW_ID_BASE + i`` is the
``i``-th new landmark (-1 keeps meaning "no landmark" in point-id arrays).
"""

from __future__ import annotations

from collections import defaultdict
from dataclasses import dataclass, field

import numpy as np

from vslam.bow.vocabulary import BowVector, Vocabulary
from vslam.camera import Camera
from vslam.slam.config import SlamConfig
from vslam.slam.features import Features, scale_sigma2
from vslam.slam.geometry import (
    CHI2_1DOF,
    CHI2_2DOF,
    camera_center,
    parallax_cos,
    project,
    triangulate_checked,
)
from vslam.slam.matching import PixelGrid, hamming_pairs, match_by_radius, mutual_best_pairs, same_node_pairs
from vslam.transforms import skew

NEW_ID_BASE = 1 << 48
"""First id of the landmarks a job creates (far above any real id)."""

OBSERVE, MERGE = 0, 1
"""Kinds of fusion operation: landmark ``a`` observed by keyframe ``b`` at keypoint ``c``; landmark ``a`` merged
into landmark ``b``."""


@dataclass(frozen=True, eq=False)
class KeyframeView:
    """A keyframe as a job sees it."""

    id: int
    """Keyframe id."""
    cam_from_world: np.ndarray
    """``(4, 4)`` pose."""
    point_ids: np.ndarray
    """``(N,)`` landmark id per keypoint (-1: none), a copy."""
    features: Features | None
    """Its features; ``None`` in transit when the worker already holds them (see :mod:`vslam.slam.backend`)."""
    nodes: np.ndarray | None = None
    """``(N,)`` int32 vocabulary node of each keypoint at depth ``config.bow_direct_level`` (the direct index);
    ``None`` when not known yet (the job computes it)."""


@dataclass(frozen=True, eq=False)
class LandmarkTable:
    """Attributes of the landmarks a job needs, ``ids`` increasing."""

    ids: np.ndarray
    """``(P,)`` landmark ids."""
    positions: np.ndarray
    """``(P, 3)`` world positions."""
    descriptors: np.ndarray
    """``(P, 32)`` representative descriptors."""
    normals: np.ndarray
    """``(P, 3)`` mean viewing directions."""
    min_distance: np.ndarray
    """``(P,)`` scale-invariance range, lower end."""
    max_distance: np.ndarray
    """``(P,)`` upper end."""
    n_obs: np.ndarray
    """``(P,)`` number of observations."""
    ray_spans: np.ndarray
    """``(P,)`` largest angle between their observing rays, radians (:attr:`LandmarkArrays.ray_span`)."""


@dataclass(frozen=True, eq=False)
class MappingJob:
    """Triangulate and fuse around keyframe ``kf``."""

    kf: KeyframeView
    """The new keyframe."""
    views: tuple[KeyframeView, ...]
    """Every other keyframe the job reads."""
    partners: tuple[int, ...]
    """Ids of the views to triangulate with, best first."""
    targets: tuple[int, ...]
    """Ids of the views to fuse with."""
    landmarks: LandmarkTable
    """The landmarks seen by ``kf`` and the views."""
    camera: Camera
    """The camera (ideal pinhole pixels with its K)."""
    config: SlamConfig
    """The run's settings."""
    map_version: int
    """The map's version when the job was made."""
    kf_scale: float = 1.0
    """:attr:`~vslam.slam.map.KeyFrame.scale` of the keyframe when the job was made."""

    def with_views(self, kf: KeyframeView, views: tuple[KeyframeView, ...]) -> MappingJob:
        """The same job with other views (features stripped or restored in transit)."""
        return MappingJob(kf, views, self.partners, self.targets, self.landmarks, self.camera, self.config,
                          self.map_version, self.kf_scale)


@dataclass(frozen=True, eq=False)
class MappingResult:
    """New landmarks and fusion operations of one :class:`MappingJob`."""

    kf_id: int
    """The keyframe of the job."""
    map_version: int
    """The job's map version."""
    positions: np.ndarray
    """``(Q, 3)`` new landmark positions."""
    descriptors: np.ndarray
    """``(Q, 32)`` their descriptors (the new keyframe's)."""
    kf_keypoints: np.ndarray
    """``(Q,)`` keypoint of each new landmark in the new keyframe."""
    partner_ids: np.ndarray
    """``(Q,)`` keyframe it was triangulated with."""
    partner_keypoints: np.ndarray
    """``(Q,)`` its keypoint there."""
    ops: np.ndarray
    """``(F, 4)`` fusion operations ``(kind, a, b, c)`` in order (see :data:`OBSERVE`, :data:`MERGE`)."""
    kf_words: np.ndarray | None = None
    """``(N,)`` int32 vocabulary word of each keypoint of the keyframe (None without a vocabulary)."""
    kf_nodes: np.ndarray | None = None
    """``(N,)`` int32 its direct-index node (see :attr:`KeyframeView.nodes`)."""
    kf_bow: BowVector | None = None
    """The keyframe's bag-of-words vector (for the keyframe database)."""
    replaced: np.ndarray = field(default_factory=lambda: np.zeros(0, np.int64))
    """``(R,)`` landmarks whose keypoints new landmarks took over with more parallax (removed before the new
    ones are created)."""


class _Work:
    """The job's private, mutable copy: views' point ids and the landmark table, growing with new landmarks."""

    def __init__(self, job: MappingJob, vocabulary: Vocabulary | None) -> None:
        self.job = job
        self.cfg = job.config
        self.K = job.camera.K
        self.views = {v.id: v for v in (job.kf, *job.views)}
        self.point_ids = {v.id: v.point_ids.copy() for v in self.views.values()}
        lm = job.landmarks
        self.real_ids = lm.ids
        self.positions = lm.positions.copy()
        self.descriptors = lm.descriptors.copy()
        self.normals = lm.normals.copy()
        self.min_distance = lm.min_distance.copy()
        self.max_distance = lm.max_distance.copy()
        self.n_obs = lm.n_obs.copy()
        self.alive = np.ones(len(lm.ids), dtype=bool)
        self.merged: dict[int, int] = {}
        self.n_new = 0
        self.ops: list[tuple[int, int, int, int]] = []
        self._row = {pid: row for row, pid in enumerate(lm.ids.tolist())}
        self._seen: defaultdict[int, dict[int, int]] | None = None
        self.words: np.ndarray | None = None
        self.nodes: dict[int, np.ndarray] = {}
        """View id -> direct-index nodes ``(N,)`` of its keypoints (empty without a vocabulary)."""
        if vocabulary is not None:
            level = self.cfg.bow_direct_level
            self.words, self.nodes[job.kf.id] = vocabulary.transform(self.features(job.kf.id).descriptors, level)
            for v in job.views:
                self.nodes[v.id] = v.nodes if v.nodes is not None else \
                    vocabulary.transform(self.features(v.id).descriptors, level)[1]

    def row_of(self, pid: int) -> int:
        """Table row of one landmark id."""
        return len(self.real_ids) + pid - NEW_ID_BASE if pid >= NEW_ID_BASE else self._row[pid]

    def seen(self) -> defaultdict[int, dict[int, int]]:
        """Landmark id -> {view id: keypoint} over the job's views, built on first use (after triangulation)
        and kept up to date by fusion."""
        if self._seen is None:
            self._seen = defaultdict(dict)
            for view_id, pids in self.point_ids.items():
                kps = np.flatnonzero(pids >= 0)
                for kp, pid in zip(kps.tolist(), pids[kps].tolist(), strict=True):
                    self._seen[pid][view_id] = kp
        return self._seen

    def features(self, kf_id: int) -> Features:
        f = self.views[kf_id].features
        assert f is not None, f"features of keyframe {kf_id} missing from the job"
        return f

    def rows(self, ids: np.ndarray) -> np.ndarray:
        """Table rows ``(N,)`` of landmark ids (existing ids must be in the table)."""
        ids = np.asarray(ids, dtype=np.int64)
        rows = np.searchsorted(self.real_ids, ids)
        new = ids >= NEW_ID_BASE
        rows[new] = len(self.real_ids) + (ids[new] - NEW_ID_BASE)
        return rows

    def ids_of_rows(self, rows: np.ndarray) -> np.ndarray:
        n = len(self.real_ids)
        return np.where(rows < n, self.real_ids[np.minimum(rows, n - 1)] if n else -1, NEW_ID_BASE + (rows - n))

    def append(self, positions: np.ndarray, descriptors: np.ndarray, normals: np.ndarray, min_d: np.ndarray,
               max_d: np.ndarray) -> np.ndarray:
        """Add new landmarks; returns their ids (from :data:`NEW_ID_BASE` on)."""
        q = len(positions)
        ids = NEW_ID_BASE + np.arange(self.n_new, self.n_new + q, dtype=np.int64)
        self.n_new += q
        self.positions = np.concatenate([self.positions, positions])
        self.descriptors = np.concatenate([self.descriptors, descriptors])
        self.normals = np.concatenate([self.normals, normals])
        self.min_distance = np.concatenate([self.min_distance, min_d])
        self.max_distance = np.concatenate([self.max_distance, max_d])
        self.n_obs = np.concatenate([self.n_obs, np.full(q, 2, dtype=np.int64)])
        self.alive = np.concatenate([self.alive, np.ones(q, dtype=bool)])
        return ids


def map_keyframe(job: MappingJob, vocabulary: Vocabulary | None = None) -> MappingResult:
    """Triangulate new landmarks between the job's keyframe and its partners, then fuse duplicates. With a
    vocabulary, the candidate pairs of triangulation are keypoints of the same direct-index node (as ORB-SLAM
    matches by its vocabulary's feature vectors), and the result carries the keyframe's words and nodes; without
    one, every pair near the epipolar line is a candidate."""
    work = _Work(job, vocabulary)
    *new, replaced = _triangulate(work)
    _fuse(work)
    ops = np.array(work.ops, dtype=np.int64).reshape(-1, 4)
    bow = None if vocabulary is None or work.words is None else vocabulary.bow_from_words(work.words)
    return MappingResult(job.kf.id, job.map_version, *new, ops, work.words, work.nodes.get(job.kf.id), bow,
                         replaced)


# ------------------------------------------------------------------------------------------ triangulation


def _triangulate(work: _Work) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """New landmarks between the job's keyframe and its partners: ``(positions (Q, 3), descriptors (Q, 32), kf
    keypoints (Q,), partner ids (Q,), partner keypoints (Q,), replaced landmark ids (R,))``.

    Every keypoint is a candidate, whether it holds a landmark or not, unless its landmark's rays span more than
    the pair could give it (:class:`_GainBound`). Every partner's candidate pairs are triangulated and checked,
    and each keypoint of the keyframe takes the pair with the most parallax; a pair at a keypoint that holds a
    landmark must have more parallax than that landmark's rays span (:attr:`LandmarkTable.ray_spans`), and the
    landmark is then replaced (:attr:`MappingResult.replaced`): its position rests on less parallax than the new
    one. (The angle the two centres make at the old position is no test: a landmark placed too far away makes a
    small one there.) Forward motion triangulates its distant points first from nearby keyframes, with little
    parallax and a poor depth; they would hold their keypoints for good, and carry that depth's error into the
    map's scale (KITTI 07's first turn, ``docs/profile.md``).

    The candidate pairs are found partner by partner (:func:`_partner_pairs`); the matching, triangulation and
    checks then run once over all partners' pairs (each partner's pairs keep to themselves: a mutual best match
    is one within a partner)."""
    cfg = work.cfg
    kf = work.job.kf
    f1 = work.features(kf.id)
    own = work.point_ids[kf.id]
    c1 = camera_center(kf.cam_from_world)
    spans = work.job.landmarks.ray_spans  # rows of the table: the new landmarks are never taken over
    own_bound = _GainBound(work, own, spans, c1)
    x1 = np.c_[f1.undistorted, np.ones(len(f1))]
    partners, pairs = [], []
    for nid in work.job.partners:
        found = _partner_pairs(work, nid, own_bound, x1, spans, c1)
        if found is not None:
            partners.append(nid)
            pairs.append(found)
    if not pairs:
        return _take_best(work, None, c1)
    # one query / point id space over the partners: g * n1 + keypoint, g * n2 + keypoint (g: partner's index)
    f2s = [work.features(nid) for nid in partners]
    n1, n2 = len(f1), max(len(f) for f in f2s)
    group = np.repeat(np.arange(len(pairs)), [len(ka) for ka, _, _ in pairs])
    ka = np.concatenate([ka for ka, _, _ in pairs])
    kb = np.concatenate([kb for _, kb, _ in pairs])
    dist = np.concatenate([d for _, _, d in pairs])
    q, p = mutual_best_pairs(group * n1 + ka, group * n2 + kb, dist, cfg.match_threshold_low, 0.6)
    if len(q) == 0:
        return _take_best(work, None, c1)
    g, i1 = np.divmod(q, n1)  # by partner, then keyframe keypoint
    i2 = p - g * n2
    views = [work.views[nid] for nid in partners]
    poses = np.stack([v.cam_from_world for v in views])[g]
    start = np.cumsum([0] + [len(f) for f in f2s])[:-1]
    at2 = start[g] + i2  # rows of the partners' keypoints stacked
    und2 = np.concatenate([f.undistorted for f in f2s])[at2]
    oct2 = np.concatenate([f.octaves for f in f2s])[at2]
    theirs = np.concatenate([work.point_ids[nid] for nid in partners])[at2]
    pts, good, cos_par = triangulate_checked(work.K, kf.cam_from_world, poses, f1.undistorted[i1], und2,
                                             scale_sigma2(cfg, f1.octaves[i1]), scale_sigma2(cfg, oct2), 0.9998)
    centers = np.stack([camera_center(v.cam_from_world) for v in views])
    dist1 = np.linalg.norm(pts - c1, axis=1)
    dist2 = np.linalg.norm(pts - centers[g], axis=1)
    ratio_dist = dist2 / np.maximum(dist1, 1e-12)
    ratio_oct = cfg.scale_factor ** (f1.octaves[i1] - oct2).astype(float)
    good &= (ratio_dist * 1.5 > ratio_oct) & (ratio_dist < ratio_oct * 1.5)
    parallax = np.arccos(np.clip(cos_par, -1.0, 1.0))
    good &= _beats(work, own[i1], spans, parallax) & _beats(work, theirs, spans, parallax)
    k = np.flatnonzero(good)
    found = _PairCandidates(np.array(partners, np.int64), centers, g[k], i1[k], i2[k], theirs[k], pts[k],
                            parallax[k], dist1[k], dist2[k])
    return _take_best(work, found, c1)


def _partner_pairs(work: _Work, nid: int, own_bound: _GainBound, x1: np.ndarray, spans: np.ndarray,
                   c1: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray] | None:
    """The candidate pairs of the keyframe with partner ``nid``: ``(keyframe keypoints (C,), partner keypoints
    (C,), Hamming distances (C,))``, keypoints near each other's epipolar lines (of the same vocabulary node when
    there is a vocabulary, else any); ``None`` when the partner has too few candidates or is too close to the
    keyframe for its scene (a baseline under 1 % of the partner's median depth). ``x1`` ``(N1, 3)`` the
    keyframe's homogeneous undistorted pixels."""
    cfg = work.cfg
    K = work.K  # noqa: N806
    kf = work.job.kf
    other = work.views[nid]
    theirs = work.point_ids[nid]
    c2 = camera_center(other.cam_from_world)
    open1 = np.flatnonzero(own_bound.candidates(c1, c2))
    open2 = np.flatnonzero(_GainBound(work, theirs, spans, c2).candidates(c1, c2))
    if len(open1) == 0 or len(open2) < 2:
        return None
    ids = theirs[theirs >= 0]
    if len(ids):
        depths = project(K, other.cam_from_world, work.positions[work.rows(ids)])[1]
        if np.linalg.norm(c2 - c1) / max(float(np.median(depths)), 1e-9) < 0.01:
            return None
    f2 = work.features(nid)
    # fundamental matrix mapping kf pixels to epipolar lines in the other keyframe
    kinv = np.linalg.inv(K)
    rel = other.cam_from_world @ np.linalg.inv(kf.cam_from_world)
    fmat = kinv.T @ (skew(rel[:3, 3]) @ rel[:3, :3]) @ kinv
    x2 = np.c_[f2.undistorted[open2], np.ones(len(open2))]
    lines = x1[open1] @ fmat.T  # (n1, 3) lines in image 2, scaled so that line . x2 is a distance in pixels
    lines /= np.maximum(np.hypot(lines[:, 0], lines[:, 1]), 1e-12)[:, None]
    band = np.sqrt(CHI2_1DOF * scale_sigma2(cfg, f2.octaves[open2]))
    nodes1 = work.nodes.get(kf.id)
    if nodes1 is None:
        qa, qb = _near_epipolar_lines(lines, x2, band)
    else:  # candidates: keypoints of the same vocabulary node, then near the epipolar line
        qa, qb = same_node_pairs(nodes1[open1], work.nodes[nid][open2])
        la, lb, lc = lines.T.astype(np.float32)
        xb, yb = x2[:, 0].astype(np.float32), x2[:, 1].astype(np.float32)
        near = np.abs(la[qa] * xb[qb] + lb[qa] * yb[qb] + lc[qa]) < band.astype(np.float32)[qb]
        qa, qb = qa[near], qb[near]
    ka, kb = open1[qa], open2[qb]
    return ka, kb, hamming_pairs(work.features(kf.id).descriptors, f2.descriptors, ka, kb)


@dataclass(frozen=True)
class _PairCandidates:
    """The checked triangulations of the keyframe with its partners, by partner, then keyframe keypoint: partner
    index ``(C,)`` into ``partners`` ``(G,)`` (their centres ``(G, 3)``), keypoints ``(C,)`` in the keyframe and
    the partner, the landmark the partner's keypoint holds ``(C,)`` (-1: none), points ``(C, 3)``, parallax
    angles ``(C,)`` radians, distances ``(C,)`` to both centres."""

    partners: np.ndarray
    centers: np.ndarray
    group: np.ndarray
    i1: np.ndarray
    i2: np.ndarray
    theirs: np.ndarray
    points: np.ndarray
    parallax: np.ndarray
    d1: np.ndarray
    d2: np.ndarray


def _take_best(work: _Work, found: _PairCandidates | None, c1: np.ndarray) -> tuple[np.ndarray, ...]:
    """Each keyframe keypoint's candidate with the most parallax (ties: the earlier partner) becomes a landmark;
    the landmarks at the keypoints taken over are replaced (dead in the work, their keypoints freed for fusion)."""
    cfg = work.cfg
    kf_id = work.job.kf.id
    f1 = work.features(kf_id)
    own = work.point_ids[kf_id]
    e = np.zeros(0, np.int64)
    if found is None or len(found.i1) == 0:
        return np.zeros((0, 3)), np.zeros((0, 32), np.uint8), e, e, e, e
    order = np.lexsort((-found.parallax, found.i1))  # stable: by keypoint, then most parallax, then partner order
    first = np.ones(len(order), dtype=bool)
    first[1:] = found.i1[order[1:]] != found.i1[order[:-1]]
    sel = np.sort(order[first])  # in the candidates' order: by partner, then keypoint
    g, i1, i2, pts, d1, d2 = (a[sel] for a in (found.group, found.i1, found.i2, found.points, found.d1, found.d2))
    held = np.concatenate([own[i1], found.theirs[sel]])
    gone = np.unique(held[held >= 0])
    normal = (pts - c1) / np.maximum(d1, 1e-12)[:, None] + \
        (pts - found.centers[g]) / np.maximum(d2, 1e-12)[:, None]
    normal /= np.maximum(np.linalg.norm(normal, axis=1), 1e-12)[:, None]
    max_d = d1 * cfg.scale_factor ** f1.octaves[i1].astype(float)
    ids = work.append(pts, f1.descriptors[i1], normal, max_d / cfg.scale_factor ** (cfg.n_levels - 1), max_d)
    own[i1] = ids
    for k, nid in enumerate(found.partners.tolist()):
        at = g == k
        work.point_ids[nid][i2[at]] = ids[at]
    if len(gone):
        work.alive[work.rows(gone)] = False
        for pids in work.point_ids.values():
            pids[np.isin(pids, gone)] = -1
    return pts, f1.descriptors[i1], i1, found.partners[g], i2, gone


class _GainBound:
    """Which keypoints of a view (centre ``seen_from``, landmark ids ``point_ids`` ``(N,)``) are triangulation
    candidates for a pair of centres: free, or holding a landmark whose rays span less than the parallax the pair
    would give it at the nearest distance its descriptor is valid from (``min_distance``) along the view's ray:
    the most the pair can give it, whatever its true depth. With depth (RGB-D, stereo) a landmark's position does
    not rest on parallax alone, and only free keypoints are candidates. The nearest points are found once per
    view (the keyframe's serve every partner)."""

    def __init__(self, work: _Work, point_ids: np.ndarray, spans: np.ndarray, seen_from: np.ndarray) -> None:
        self.free = point_ids < 0
        self.occupied = np.zeros(0, np.int64) if work.cfg.has_depth else np.flatnonzero(~self.free)
        rows = work.rows(point_ids[self.occupied])
        ray = work.positions[rows] - seen_from
        ray /= np.maximum(np.linalg.norm(ray, axis=1), 1e-12)[:, None]
        self.nearest = seen_from + ray * work.min_distance[rows][:, None]
        """``(O, 3)`` the nearest valid points of the occupied keypoints' landmarks along the view's rays."""
        self.spans = spans[rows]

    def candidates(self, c1: np.ndarray, c2: np.ndarray) -> np.ndarray:
        """``(N,)`` whether each keypoint is a candidate for the pair of centres ``c1``, ``c2`` ``(3,)``."""
        candidate = self.free.copy()
        if len(self.occupied):
            most = np.arccos(np.clip(parallax_cos(c1, c2, self.nearest), -1.0, 1.0))
            candidate[self.occupied] = self.spans < most
        return candidate


def _beats(work: _Work, point_ids: np.ndarray, spans: np.ndarray, parallax: np.ndarray) -> np.ndarray:
    """``(C,)`` whether triangulations with ``parallax`` ``(C,)`` radians may take over keypoints holding landmarks
    ``point_ids`` ``(C,)`` (-1: free): more parallax than the landmark's rays span."""
    ok = point_ids < 0
    occupied = np.flatnonzero(~ok)
    if len(occupied):
        ok[occupied] = parallax[occupied] > spans[work.rows(point_ids[occupied])]
    return ok


EPIPOLAR_BLOCK = 1 << 18
"""Line-point distances computed at a time (1 MB of float32): blocks of lines small enough to stay in cache,
which the tracking thread on the other core shares."""


def _near_epipolar_lines(lines: np.ndarray, x2: np.ndarray, band: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Pairs ``(line index, point index)`` ``(C,)``, row-major, of lines ``(n1, 3)`` (normalized: ``line . x`` is
    a distance in pixels) and homogeneous points ``(n2, 3)`` closer than the point's ``band`` ``(n2,)`` pixels
    (float32: a distance of a few pixels needs no more)."""
    n2 = len(x2)
    x2t = x2.T.astype(np.float32)
    lim = band.astype(np.float32)[None, :]
    rows = max(1, EPIPOLAR_BLOCK // max(n2, 1))
    out_a, out_b = [], []
    for start in range(0, len(lines), rows):
        dist_px = lines[start:start + rows].astype(np.float32) @ x2t
        near = np.less(np.abs(dist_px, out=dist_px), lim).ravel()
        a, b = np.divmod(np.flatnonzero(near), n2)  # (np.nonzero of the 2-D mask is slower)
        out_a.append(a + start)
        out_b.append(b)
    if not out_a:
        e = np.zeros(0, np.int64)
        return e, e
    return np.concatenate(out_a), np.concatenate(out_b)


# ------------------------------------------------------------------------------------------------- fusion


def _fuse(work: _Work) -> None:
    kf_id = work.job.kf.id
    for t in work.job.targets:
        own = work.point_ids[kf_id]
        _fuse_into(work, t, own[own >= 0])
    cand = [work.point_ids[t] for t in work.job.targets]
    if cand:
        ids = np.concatenate(cand)
        _fuse_into(work, kf_id, np.unique(ids[ids >= 0]))


def _fuse_into(work: _Work, view_id: int, ids: np.ndarray) -> None:
    """Project landmarks ``ids`` into a view; merge with the landmark a matched keypoint has, else observe."""
    cfg = work.cfg
    rows = work.rows(ids)
    rows = rows[work.alive[rows]]
    pids = work.point_ids[view_id]
    in_view = np.zeros(len(work.alive), dtype=bool)
    in_view[work.rows(pids[pids >= 0])] = True
    rows = np.unique(rows[~in_view[rows]])  # (a mask and a sort: several times faster than np.setdiff1d)
    if len(rows) == 0:
        return
    view = work.views[view_id]
    feats = work.features(view_id)
    center = camera_center(view.cam_from_world)
    pos = work.positions[rows]
    uv, z = project(work.K, view.cam_from_world, pos)
    dist = np.linalg.norm(pos - center, axis=1)
    ray_cos = ((pos - center) * work.normals[rows]).sum(1) / np.maximum(dist, 1e-12)
    ok = (z > 0) & work.job.camera.in_image(np.nan_to_num(uv, nan=-1.0))
    ok &= (dist >= 0.8 * work.min_distance[rows]) & (dist <= 1.2 * work.max_distance[rows])
    ok &= ray_cos > 0.5
    rows, uv, dist = rows[ok], uv[ok], dist[ok]
    if len(rows) == 0:
        return
    ratio = work.max_distance[rows] / np.maximum(dist, 1e-9)
    level = np.clip(np.ceil(np.log(np.maximum(ratio, 1e-9)) / np.log(cfg.scale_factor)), 0, cfg.n_levels - 1)
    level = level.astype(int)
    radius = 3.0 * cfg.scale_factor**level
    grid = PixelGrid(feats.undistorted, float(radius.max()), feats.octaves)
    qi, pi, _ = match_by_radius(uv, work.descriptors[rows], radius, grid, feats.descriptors,
                                cfg.match_threshold_low, None, query_level=level, point_level=feats.octaves,
                                level_window=1)
    err = ((uv[qi] - feats.undistorted[pi]) ** 2).sum(1) / scale_sigma2(cfg, feats.octaves[pi])
    keep = err < CHI2_2DOF
    ids_of = work.ids_of_rows(rows).tolist()
    seen = work.seen()
    for q, p in zip(qi[keep].tolist(), pi[keep].tolist(), strict=True):
        row = int(rows[q])
        if not work.alive[row]:
            continue
        pid = ids_of[q]
        if view_id in seen[pid]:
            continue
        existing = int(pids[p])
        if existing >= 0 and work.alive[work.row_of(existing)]:
            if work.n_obs[work.row_of(existing)] >= work.n_obs[row]:
                _merge(work, pid, existing)
            else:
                _merge(work, existing, pid)
        else:
            pids[p] = pid
            seen[pid][view_id] = p
            work.n_obs[row] += 1
            work.ops.append((OBSERVE, pid, view_id, p))


def _merge(work: _Work, old: int, new: int) -> None:
    """Merge landmark ``old`` into ``new`` in the job's copy, and record it."""
    r_old, r_new = work.row_of(old), work.row_of(new)
    work.alive[r_old] = False
    work.n_obs[r_new] += work.n_obs[r_old]
    seen = work.seen()
    where_new = seen[new]
    for view_id, kp in seen.pop(old).items():
        pids = work.point_ids[view_id]
        if view_id in where_new:
            pids[kp] = -1
        else:
            pids[kp] = new
            where_new[view_id] = kp
    work.ops.append((MERGE, old, new, 0))
