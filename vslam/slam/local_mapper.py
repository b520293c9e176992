"""Local mapping around each new keyframe, fed by the tracker and run beside it.

For each keyframe the :class:`LocalMapper` (on the map owner's thread) packs a
:class:`~vslam.slam.keyframe_mapping.MappingJob` for the back end; when its result comes back it applies the new
landmarks and fusions, culls recent landmarks that tracking rarely finds, and submits a local bundle adjustment;
when that comes back it applies it and culls keyframes. Only the packing and the applying run on the owner's
thread; triangulation, fusion and bundle adjustment run in the back end (in line with ``--sync``).
"""

from __future__ import annotations

import logging
from collections.abc import Callable
from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np

from vslam.bow.vocabulary import BowVector
from vslam.camera import Camera
from vslam.slam import depth
from vslam.slam.backend import Backend, Job, Result
from vslam.slam.bundle import BundleProblem, BundleResult
from vslam.slam.config import SlamConfig
from vslam.slam.features import scale_sigma2
from vslam.slam.keyframe_mapping import (
    MERGE,
    NEW_ID_BASE,
    OBSERVE,
    KeyframeView,
    LandmarkTable,
    MappingJob,
    MappingResult,
)
from vslam.slam.loop_closer import LoopCloser
from vslam.slam.map import KeyFrame, Map
from vslam.slam.scale_monitor import ScaleMonitor, depth_ratio
from vslam.transforms import invert_pose

if TYPE_CHECKING:
    from vslam.slam.map_merger import MapMerger

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class _Chore:
    """What is left of a keyframe's mapping once its landmarks are in the map and its bundle adjustment is
    queued, none of which tracking needs at once: indexing its bag-of-words vector in the keyframe database, the
    scale monitor's depth ratio, the query for loops and merges. Beside tracking they wait for a frame that applies
    no back-end result (or for the wait between a live camera's frames), which evens out the tracking thread's
    frame times: the frame that applies a mapping result is the one that also inserts the next keyframe."""

    kf_id: int
    bow: BowVector | None
    """The keyframe's bag-of-words vector (None without a vocabulary)."""
    cam_from_world: np.ndarray
    """``(4, 4)`` the keyframe's pose when its new landmarks were triangulated."""
    tracked: tuple[np.ndarray, np.ndarray, np.ndarray] | None
    """For the scale monitor: the world positions ``(P, 3)`` and undistorted keypoints ``(P, 2)`` of the
    landmarks the keyframe tracked before its mapping, and the keypoints ``(Q, 2)`` of its new landmarks."""
    new_positions: np.ndarray
    """``(Q, 3)`` the new landmarks as triangulated, world frame of ``cam_from_world``."""


class LocalMapper:
    """Schedules and applies the mapping and local bundle-adjustment jobs of new keyframes."""

    def __init__(self, camera: Camera, config: SlamConfig, the_map: Map, backend: Backend,
                 remove_keyframe: Callable[[int], None], scale_monitor: ScaleMonitor | None = None) -> None:
        """``remove_keyframe(kf_id)`` removes a culled keyframe (the owner re-anchors what refers to it);
        ``scale_monitor`` watches a monocular map's scale (:mod:`vslam.slam.scale_monitor`)."""
        self.camera = camera
        self.config = config
        self.map = the_map
        self.backend = backend
        self._remove_keyframe = remove_keyframe
        self.scale_monitor = scale_monitor
        self._recent = np.zeros(0, dtype=np.int64)
        self._chores: list[_Chore] = []
        self.applied_stale = 0
        """Bundle results dropped because a similarity correction came after their problem."""
        self.loops = LoopCloser(camera, config, the_map, backend, self._apply_ops, keyframe_view, self._table,
                                self.global_problem)
        """Loop detection and correction in this map."""
        self.merger: MapMerger | None = None
        """Map merging, when the run has one (set by :meth:`MapMerger.start_map`): a mapped keyframe is looked for
        in the run's older maps before loop detection, and the merge checks' results are its own."""

    # ------------------------------------------------------------------ state
    @property
    def mapping_pending(self) -> int:
        """Keyframes whose mapping job has not come back yet."""
        return sum(isinstance(j, MappingJob) for j in self.backend.pending)

    # ------------------------------------------------------------ keyframes
    def add_keyframe(self, kf: KeyFrame) -> None:
        """Queue the mapping of a keyframe just inserted into the map."""
        self.backend.submit(self._mapping_job(kf))

    def add_recent(self, ids: np.ndarray) -> None:
        """Landmarks ``ids`` ``(Q,)`` just made outside a mapping job (RGB-D: from a keyframe's depth) are culled
        like triangulated ones when tracking rarely finds them."""
        self._recent = np.concatenate([self._recent, np.asarray(ids, dtype=np.int64)])

    @property
    def descriptors_later(self) -> bool:
        """Whether the descriptors of existing landmarks that gain or lose observations wait for the chores
        (:meth:`Map.refresh_descriptors`): beside tracking, where the chores run on a later frame; in line they
        are updated at once."""
        return self.backend.kind != "inline"

    @property
    def chores_pending(self) -> int:
        """Mapped keyframes whose chores (:class:`_Chore`) have not run yet."""
        return len(self._chores)

    @property
    def has_chores(self) -> bool:
        """Whether :meth:`run_chores` has work: mapped keyframes' chores, or landmark descriptors left for later."""
        return bool(self._chores) or self.map.stale_descriptors

    def step(self, protected: set[int], wait: bool = False, chores: bool = True) -> int:
        """Apply a finished job (beside tracking: one per call, which bounds the cost of a frame), or with
        ``inline`` every job and the jobs they lead to; with ``wait``, everything queued. ``protected``
        keyframes are not culled. Beside tracking, a call that finds no finished job runs the chores of the
        keyframes mapped before (unless ``chores`` is false and nothing is waited for). Returns the jobs
        applied."""
        inline = self.backend.kind == "inline"
        applied = 0
        while True:
            done = self.backend.drain() if wait else self.backend.poll(limit=None if inline else 1)
            if not done:
                if self.has_chores and (wait or (chores and not applied)):
                    self.run_chores()
                    if wait:
                        continue  # the chores may have queued loop checks
                return applied
            for job, result in done:
                self._apply(job, result, protected)
            applied += len(done)
            if not wait and not inline:
                return applied

    def wait_for_mapping(self, protected: set[int]) -> None:
        """Block until the oldest keyframe waiting for its mapping has it, applying results as they come."""
        target = max(self.mapping_pending - 1, 0)
        while self.mapping_pending > target:
            for job, result in self.backend.poll(wait=True, limit=1):
                self._apply(job, result, protected)

    def _apply(self, job: Job, result: Result, protected: set[int]) -> None:
        if self.merger is not None and self.merger.handles(job):
            self.merger.apply(job, result)
        elif self.loops.handles(job):
            self.loops.apply(job, result)
        elif isinstance(job, MappingJob):
            assert isinstance(result, MappingResult)
            self._after_mapping(job, result)
        else:
            assert isinstance(result, BundleResult)
            self._after_bundle(job, result, protected)

    # ----------------------------------------------------------------- jobs
    def _mapping_job(self, kf: KeyFrame) -> MappingJob:
        m = self.map
        cfg = self.config
        partners = m.neighbours(kf.id, cfg.covisible_keyframes)
        second: list[int] = []
        for n in partners:
            second += m.neighbours(n, 5)
        targets = list(dict.fromkeys(partners + [k for k in second if k != kf.id]))
        view_ids = list(dict.fromkeys(partners + targets))
        views = tuple(keyframe_view(m.keyframes[k]) for k in view_ids)
        table = self._table(m.landmarks_of([kf.id, *view_ids]))
        return MappingJob(keyframe_view(kf), views, tuple(partners), tuple(targets), table, self.camera, cfg, m.version,
                          kf.scale)

    def _table(self, ids: np.ndarray) -> LandmarkTable:
        return landmark_table(self.map, ids)

    def _after_mapping(self, job: MappingJob, result: MappingResult) -> None:
        m = self.map
        kf = m.keyframes.get(result.kf_id)
        if kf is None:
            return
        if result.kf_words is not None and result.kf_nodes is not None:
            m.set_words(kf.id, result.kf_words, result.kf_nodes)  # the next mapping jobs group by its nodes
        tracked = None
        if self.scale_monitor is not None:
            kp = np.flatnonzero(kf.point_ids >= 0)
            kp = kp[m.alive[kf.point_ids[kp]]]
            uv = kf.features.undistorted
            tracked = (m.positions[kf.point_ids[kp]], uv[kp], uv[result.kf_keypoints])
        touched = self._apply_mapping(kf, result, job.kf.cam_from_world, kf.scale / job.kf_scale)
        self._cull_recent(kf.id)
        if self.mapping_pending < self.config.mapping_queue:  # else newer keyframes' adjustments will cover it
            problem = self.local_problem(kf)
            if problem is not None:
                self.backend.submit(problem)
        self._chores.append(_Chore(kf.id, result.kf_bow, job.kf.cam_from_world, tracked, result.positions))
        if self.backend.kind == "inline":
            self.run_chores()
        if len(touched):
            log.debug("keyframe %d: %d landmarks touched by mapping", kf.id, len(touched))

    def run_chores(self) -> None:
        """Run the chores of the keyframes mapped so far, oldest first (:class:`_Chore`), after the landmark
        descriptors left for later (:meth:`Map.refresh_descriptors`)."""
        m = self.map
        m.refresh_descriptors()
        chores, self._chores = self._chores, []
        for c in chores:
            kf = m.keyframes.get(c.kf_id)
            if kf is None:
                continue
            if c.bow is not None:
                m.index_words(kf.id, c.bow)
            if self.scale_monitor is not None and c.tracked is not None:
                tracked_w, tracked_uv, new_uv = c.tracked
                ratio = depth_ratio(self.camera.K, c.cam_from_world, tracked_w, tracked_uv, c.new_positions, new_uv)
                log.debug("keyframe %d: new landmarks at %s of the tracked ones' depth", kf.id,
                          "-" if ratio is None else f"{ratio:.2f}")
                self.scale_monitor.observe(kf.id, kf.frame_index, ratio)
            if self.merger is None or not self.merger.keyframe_mapped(kf):
                self.loops.keyframe_mapped(kf)

    def _apply_mapping(self, kf: KeyFrame, result: MappingResult, job_pose: np.ndarray,
                       scale: float = 1.0) -> np.ndarray:
        """Create the new landmarks whose keypoints are still free, then the fusion operations that still make
        sense in the map as it is now. Returns the ids of the landmarks touched.

        The new landmarks were triangulated with the keyframe at ``job_pose``; when a bundle adjustment has moved
        it since, they move with it (rigidly), as the landmarks of newer keyframes do in
        :meth:`Map.apply_bundle`, and when a loop correction has scaled its camera frame by ``scale`` since, they
        are scaled with it."""
        m = self.map
        q = len(result.positions)
        new_ids = np.full(q, -1, dtype=np.int64)
        for pid in result.replaced.tolist():  # triangulated again with more parallax (keyframe_mapping)
            m.remove_landmark(pid)
        if q:
            partners = [m.keyframes.get(int(k)) for k in result.partner_ids]
            ok = np.array([p is not None and p.point_ids[kp2] < 0 for p, kp2 in
                           zip(partners, result.partner_keypoints.tolist(), strict=True)], dtype=bool)
            ok &= kf.point_ids[result.kf_keypoints] < 0
            sel = np.flatnonzero(ok)
            positions = result.positions[sel]
            if scale != 1.0 or not np.array_equal(job_pose, kf.cam_from_world):
                # new_world_from_job_world: into the job's camera frame, scaled, out of the current one
                world_correction = invert_pose(kf.cam_from_world) @ np.diag([scale, scale, scale, 1.0]) @ job_pose
                positions = positions @ world_correction[:3, :3].T + world_correction[:3, 3]
            ids = m.add_landmarks(positions, result.descriptors[sel], kf.id,
                                  kf.colors[result.kf_keypoints[sel]])
            new_ids[sel] = ids
            m.add_observations(kf.id, ids, result.kf_keypoints[sel])
            partner_of, partner_kps = result.partner_ids[sel], result.partner_keypoints[sel]
            for nid in np.unique(partner_of).tolist():
                at = np.flatnonzero(partner_of == nid)
                m.add_observations(nid, ids[at], partner_kps[at])
            self._recent = np.concatenate([self._recent, ids])
        created = new_ids[new_ids >= 0]
        fused = np.setdiff1d(self._apply_ops(result.ops, new_ids, update=False), created)
        m.update_landmarks(created)
        m.update_landmarks(fused, descriptors=not self.descriptors_later)
        return np.union1d(created, fused)

    def fuse(self, ops: np.ndarray) -> np.ndarray:
        """Apply fusion operations ``(F, 4)`` of existing landmarks (a loop's, a merge's) that still make sense in
        the map as it is now; returns the landmarks touched (their attributes updated)."""
        return self._apply_ops(ops)

    def _apply_ops(self, ops: np.ndarray, new_ids: np.ndarray | None = None, update: bool = True) -> np.ndarray:
        """Apply a job's fusion operations (``(F, 4)``, see :data:`OBSERVE` and :data:`MERGE`) that still make
        sense in the map as it is now; ``new_ids`` maps the job's new landmark ids (from :data:`NEW_ID_BASE`) to
        the map's (-1: not created). Returns the landmarks touched (their attributes updated with ``update``)."""
        m = self.map

        def resolve(pid: int) -> int:
            if pid >= NEW_ID_BASE:
                pid = -1 if new_ids is None else int(new_ids[pid - NEW_ID_BASE])
                if pid < 0:
                    return -1
            return m.resolve_one(pid)

        touched: list[int] = []
        for kind, a, b, c in ops.tolist():
            if kind == OBSERVE:
                pid = resolve(a)
                view = m.keyframes.get(b)
                if pid < 0 or view is None or b in m.observations[pid] or view.point_ids[c] >= 0:
                    continue
                m.add_observation(pid, b, c)
                touched.append(pid)
            elif kind == MERGE:
                old, new = resolve(a), resolve(b)
                if old >= 0 and new >= 0 and old != new:
                    m.merge_landmarks(old, new)
                    touched.append(new)
        ids = np.unique(np.array(touched, dtype=np.int64))
        if update:
            m.update_landmarks(ids)
        return ids

    def _cull_recent(self, current_kf: int) -> None:
        """Remove recently created landmarks that tracking rarely finds or that too few keyframes see."""
        m = self.map
        ids = self._recent[m.alive[self._recent]]
        p = m.points
        age = current_kf - p.first_kf[ids]
        ratio = p.found[ids] / np.maximum(p.visible[ids], 1)
        n_obs = m.n_observations(ids)
        bad = (ratio < 0.25) | ((age >= 2) & (n_obs <= 2))
        for pid in ids[bad].tolist():
            m.remove_landmark(pid)
        self._recent = ids[~bad & (age < 3)]

    # ------------------------------------------------------------------- BA
    def local_problem(self, kf: KeyFrame, max_fixed: int = 20) -> BundleProblem | None:
        """The local BA problem: ``kf`` and its covisible keyframes free, their other observers fixed."""
        m = self.map
        local = [kf.id] + kf.best_covisible(self.config.ba_keyframes)
        point_ids = m.landmarks_of(local)
        if len(point_ids) == 0:
            return None
        # the other observers of the local landmarks are covisible with a local keyframe: the fixed ones are
        # those that see the most of them (ties: the older)
        local_set = set(local)
        around = sorted({k for kf_id in local for k in m.keyframes[kf_id].covisibility} - local_set)
        counts = m.count_seen(around, point_ids)
        order = np.argsort(-counts, kind="stable")
        fixed = [around[i] for i in order[counts[order] > 0][:max_fixed].tolist()]
        gauge = 1 if self.config.has_depth else 2  # depth fixes the scale: one keyframe holds the gauge
        if len(fixed) < gauge:
            # gauge of a monocular map: position, orientation and scale; two fixed keyframes hold all three
            # (with one, the solver is free to shrink a low-parallax map towards it)
            oldest = sorted(local)[: gauge - len(fixed)]
            fixed += oldest
            local = [k for k in local if k not in oldest]
        if not local:
            return None
        return build_problem(m, self.camera, self.config, local, fixed, point_ids, self.config.ba_iterations,
                             m.observations_in(local + fixed, point_ids))

    def global_problem(self, iterations: int) -> BundleProblem | None:
        """A bundle adjustment of every keyframe and landmark of the map, its first two keyframes fixed (a
        monocular map's gauge, scale included), queued after a loop correction while tracking goes on. The final
        refinement (``Slam._finish``) fixes the first keyframe only, its scale left to the damping; with one here
        the stress room came out worse (``docs/profile.md``)."""
        m = self.map
        kf_ids = sorted(m.keyframes)
        if len(kf_ids) < 3:
            return None
        return build_problem(m, self.camera, self.config, kf_ids[2:], kf_ids[:2], m.live_ids(), iterations)

    def _after_bundle(self, problem: BundleProblem, result: BundleResult, protected: set[int]) -> None:
        if problem.epoch != self.map.epoch:
            self.applied_stale += 1
            log.info("bundle result dropped: the map was corrected since its problem was made")
            return
        self.map.apply_bundle(problem, result)
        self._cull_keyframes(problem, protected)

    # ------------------------------------------------------ keyframe culling
    def _cull_keyframes(self, problem: BundleProblem, protected: set[int]) -> None:
        """After a bundle adjustment: remove the free keyframes it left with too few observations, and the
        redundant neighbours of the newest keyframe. The first keyframe and the newest are never removed."""
        m = self.map
        if len(m.keyframes) <= 2:
            return
        newest = max(m.keyframes)
        protected = protected | {min(m.keyframes), newest} | {k for edge in m.loop_edges for k in edge}
        doomed = []
        for i, kf_id in enumerate(problem.kf_ids.tolist()):
            kf = m.keyframes.get(kf_id)
            if kf is None or problem.fixed[i] or kf_id in protected:
                continue
            if int((kf.point_ids >= 0).sum()) < self.config.keyframe_min_observations:
                doomed.append(kf_id)
        if newest == int(problem.kf_ids[0]):
            # young keyframes still gather the observations of their new landmarks: never culled as redundant
            young = set(sorted(m.keyframes)[-self.config.keyframe_cull_age:])
            doomed += [k for k in self.redundant_keyframes(m.keyframes[newest], protected | young)
                       if k not in doomed]
        for kf_id in doomed:
            self._remove_keyframe(kf_id)
            self.backend.forget(kf_id)
        if doomed:
            log.debug("culled keyframes %s", doomed)

    def redundant_keyframes(self, kf: KeyFrame, protected: set[int]) -> list[int]:
        """Covisible keyframes of ``kf`` whose landmarks are nearly all seen well by other keyframes.

        A landmark counts as redundant for a keyframe when at least three other keyframes observe it at the
        same or a finer pyramid level (one level of slack); a keyframe with more than
        ``config.keyframe_redundancy`` of its landmarks redundant adds little and is culled, unless one of its
        landmarks has only two observations (culling never destroys a landmark). Keyframes in ``protected``
        are kept.
        """
        m = self.map
        out = []
        for k in kf.best_covisible(self.config.covisible_keyframes):
            if k in protected:
                continue
            cand = m.keyframes[k]
            kps = np.flatnonzero(cand.point_ids >= 0)
            if len(kps) == 0:
                continue
            pids = cand.point_ids[kps]
            rows, kfs, okps = m.observation_arrays(pids)
            n_obs = np.bincount(rows, minlength=len(pids))
            if (n_obs <= 2).any():
                continue  # removing the keyframe would destroy a landmark
            octaves = np.empty(len(kfs), dtype=np.int64)
            for other in np.unique(kfs).tolist():
                sel = np.flatnonzero(kfs == other)
                octaves[sel] = m.keyframes[other].features.octaves[okps[sel]]
            level = cand.features.octaves[kps][rows]
            good = (kfs != k) & (octaves <= level + 1)
            seen = np.bincount(rows[good], minlength=len(pids))
            redundant = int(((seen >= 3) & (n_obs > 3)).sum())
            if redundant > self.config.keyframe_redundancy * len(kps):
                out.append(k)
        return out


def build_problem(the_map: Map, camera: Camera, config: SlamConfig, free: list[int], fixed: list[int],
                  point_ids: np.ndarray, iterations: int,
                  observations: tuple[np.ndarray, np.ndarray, np.ndarray] | None = None,
                  remove_outliers: bool = True) -> BundleProblem:
    """A :class:`BundleProblem` over the given keyframes and landmarks (their observations in those keyframes);
    ``observations`` are :meth:`Map.observation_arrays` of ``point_ids`` when the caller has them."""
    m = the_map
    rows, kfs, kps = observations if observations is not None else m.observation_arrays(point_ids)
    kf_ids = np.array(free + fixed, dtype=np.int64)
    index_of = np.full(int(max(kf_ids.max(), kfs.max(initial=0))) + 1, -1, dtype=np.int64)
    index_of[kf_ids] = np.arange(len(kf_ids))
    obs_kf = index_of[kfs]
    keep = obs_kf >= 0
    obs_kf, obs_pt, obs_kp = obs_kf[keep], rows[keep], kps[keep]
    uv = np.zeros((len(obs_kf), 2))
    octaves = np.zeros(len(obs_kf), dtype=np.int64)
    right = np.full(len(obs_kf), np.nan) if config.has_depth else None
    for i, k in enumerate(kf_ids.tolist()):
        sel = np.flatnonzero(obs_kf == i)
        f = m.keyframes[k].features
        uv[sel] = f.undistorted[obs_kp[sel]]
        octaves[sel] = f.octaves[obs_kp[sel]]
        if right is not None:
            right[sel] = depth.observation_rights(f, obs_kp[sel], camera)
    fixed_mask = np.zeros(len(kf_ids), dtype=bool)
    fixed_mask[len(free):] = True
    K = camera.K  # noqa: N806
    return BundleProblem(
        intrinsics=(K[0, 0], K[1, 1], K[0, 2], K[1, 2]),
        kf_ids=kf_ids,
        cam_from_world=np.stack([m.keyframes[k].cam_from_world for k in kf_ids.tolist()]),
        fixed=fixed_mask,
        point_ids=np.asarray(point_ids, dtype=np.int64),
        points=m.positions[point_ids].copy(),
        obs_kf=obs_kf,
        obs_point=obs_pt,
        obs_uv=uv,
        obs_sigma=np.sqrt(scale_sigma2(config, octaves)),
        iterations=iterations,
        remove_outliers=remove_outliers,
        solver=config.ba_solver,
        epoch=m.epoch,
        obs_right=right,
        bf=depth.bf(camera) if right is not None else 0.0,
    )


def keyframe_view(kf: KeyFrame, id_offset: int = 0) -> KeyframeView:
    """A keyframe as a back-end job sees it, its landmark ids offset by ``id_offset`` (a merge check's older map)."""
    ids = kf.point_ids
    return KeyframeView(kf.id, kf.cam_from_world.copy(), np.where(ids >= 0, ids + id_offset, -1), kf.features,
                        kf.nodes)


def landmark_table(the_map: Map, ids: np.ndarray, id_offset: int = 0) -> LandmarkTable:
    """Landmarks ``ids`` ``(P,)`` of ``the_map`` as a back-end job sees them, their ids offset by ``id_offset``."""
    p = the_map.points
    return LandmarkTable(ids + id_offset, p.positions[ids], p.descriptors[ids], p.normals[ids],
                         p.min_distance[ids], p.max_distance[ids], the_map.n_observations(ids), p.ray_span[ids])
