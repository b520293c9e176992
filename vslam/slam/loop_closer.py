"""Loop closing on the map's owner: detection, the correction of a verified loop, the essential graph's result.

The flow, one loop at a time, beside tracking (the back end runs the two heavy steps):

1. :meth:`LoopCloser.keyframe_mapped` (a keyframe's bag of words just arrived): candidates from the keyframe
   database that are consistent over consecutive keyframes (:class:`~vslam.slam.loop_detector.LoopDetector`) go to
   the back end as a :class:`~vslam.slam.loop_closing.LoopJob`.
2. A :class:`~vslam.slam.loop_closing.LoopOutcome` that accepts a loop: the current keyframe and its covisible
   neighbours are corrected by the loop's similarity (their landmarks with them), the loop group's landmarks are
   fused into them, the loop edge is recorded in the map, and the essential graph goes to the back end
   (:class:`~vslam.slam.essential_graph.EssentialGraphJob`).
3. Its result: every keyframe (and the landmarks it made) is corrected by its optimized similarity; keyframes
   made meanwhile follow their spanning-tree ancestor. The frame records follow their keyframes. A global
   bundle adjustment is queued (``SlamConfig.loop_ba_iterations``), applied as local ones are.

Each correction bumps the map's epoch, so local bundle adjustments computed before are dropped.
"""

from __future__ import annotations

import logging
import time
from collections.abc import Callable

import numpy as np

from vslam.camera import Camera
from vslam.slam.backend import Backend, Job, Result
from vslam.slam.bundle import BundleProblem
from vslam.slam.config import SlamConfig
from vslam.slam.essential_graph import EssentialGraphJob, EssentialGraphResult
from vslam.slam.keyframe_mapping import KeyframeView, LandmarkTable
from vslam.slam.loop_closing import MIN_BOW_MATCHES, LoopJob, LoopOutcome, bow_matches
from vslam.slam.loop_detector import LoopDetector
from vslam.slam.map import KeyFrame, Map
from vslam.slam.sim3 import invert_similarity
from vslam.transforms import invert_pose

log = logging.getLogger(__name__)

STRONG_EDGE_WEIGHT = 100
"""Covisibility weight from which an edge joins the essential graph."""
MIN_KEYFRAMES = 12
"""Keyframes a map needs before loops are looked for."""
LOOP_GAP_KEYFRAMES = 10
"""Keyframes after a closed loop before the next one is looked for."""
MAX_CANDIDATES = 3
"""Consistent candidates verified per keyframe."""


class LoopCloser:
    """Loop detection and correction for one map (see the module docstring)."""

    def __init__(self, camera: Camera, config: SlamConfig, the_map: Map, backend: Backend,
                 fuse: Callable[[np.ndarray], np.ndarray], view: Callable[[KeyFrame], KeyframeView],
                 table: Callable[[np.ndarray], LandmarkTable],
                 global_problem: Callable[[int], BundleProblem | None]) -> None:
        """``fuse(ops)`` applies fusion operations to the map (returns the landmarks touched); ``view(kf)`` and
        ``table(ids)`` pack keyframes and landmarks for a job; ``global_problem(iterations)`` is a bundle
        adjustment of the whole map (the local mapper's)."""
        self.camera = camera
        self.config = config
        self.map = the_map
        self.backend = backend
        self._fuse = fuse
        self._view = view
        self._table = table
        self._global_problem = global_problem
        self.detector = LoopDetector(config.loop_consistency)
        self.loops_closed = 0
        """Loops corrected so far."""
        self.checks = 0
        """Verification jobs submitted (keyframes whose consistent candidates were checked geometrically)."""
        self.owner_ms: list[float] = []
        """Time each step of loop closing took on the owner's thread (packing a check, correcting the loop's
        neighbourhood, applying the essential graph), milliseconds (with ``inline``, the jobs themselves too)."""
        self.corrected_scales: dict[int, float] = {}
        """Scale of the last correction of each keyframe, for the owner's frame records (read and cleared by
        the owner)."""
        self._busy = False
        self._last_loop_kf = -(10**9)

    @staticmethod
    def handles(job: Job) -> bool:
        """Whether a back-end job is one of loop closing's."""
        return isinstance(job, LoopJob | EssentialGraphJob)

    @property
    def busy(self) -> bool:
        """A loop is being verified or corrected."""
        return self._busy

    # ------------------------------------------------------------ detection
    def keyframe_mapped(self, kf: KeyFrame) -> None:
        """Look for loop candidates of a keyframe whose words just arrived; verify the consistent ones."""
        m = self.map
        if not self.config.loop_closure or self._busy or len(m.keyframes) < MIN_KEYFRAMES:
            return
        if kf.id < self._last_loop_kf + LOOP_GAP_KEYFRAMES:
            self.detector.reset()
            return
        consistent = [c for c in self.detector.candidates(m, kf) if c in m.keyframes]
        if not consistent:
            return
        # the first check of the verification, here: most candidates share too few landmark features to try
        this = self._view(kf)
        counts = {c: len(bow_matches(this, self._view(m.keyframes[c]), self.config)[0]) for c in consistent}
        candidates = [c for c in consistent if counts[c] >= MIN_BOW_MATCHES][:MAX_CANDIDATES]
        if not candidates:
            log.info("keyframe %d: loop candidates %s share too few features (%s < %d)", kf.id, consistent,
                     [counts[c] for c in consistent], MIN_BOW_MATCHES)
            return
        t0 = time.perf_counter()
        self.backend.submit(self._loop_job(kf, candidates))
        self._busy = True
        self.checks += 1
        self.owner_ms.append(1000 * (time.perf_counter() - t0))
        log.info("keyframe %d: loop candidates %s, verifying (job packed in %.1f ms)", kf.id, candidates,
                 self.owner_ms[-1])

    def _loop_job(self, kf: KeyFrame, candidates: list[int]) -> LoopJob:
        m = self.map
        every = 10**6
        connected = [k for k in m.neighbours(kf.id, every) if k not in candidates]
        groups, ids = [], [m.landmarks_of([kf.id, *connected, *candidates])]
        for c in candidates:
            group = m.landmarks_of([c, *m.neighbours(c, every)])
            groups.append(group)
            ids.append(group)
        table = self._table(np.unique(np.concatenate(ids)))
        views = tuple(self._view(m.keyframes[k]) for k in (*candidates, *connected))
        return LoopJob(self._view(kf), views, tuple(candidates), tuple(groups), tuple(connected), table,
                       self.camera, self.config)

    # ------------------------------------------------------------ results
    def apply(self, job: Job, result: Result) -> None:
        """Apply a loop-closing job's result."""
        if isinstance(job, LoopJob):
            assert isinstance(result, LoopOutcome)
            for note in result.notes:
                log.info("loop check of keyframe %d: %s", result.kf_id, note)
            m = self.map
            if result.accepted and result.kf_id in m.keyframes and result.loop_kf_id in m.keyframes:
                self._correct(job, result)
            else:
                self._busy = False
        else:
            assert isinstance(job, EssentialGraphJob) and isinstance(result, EssentialGraphResult)
            self._apply_graph(job, result)
            self._busy = False

    def _correct(self, job: LoopJob, outcome: LoopOutcome) -> None:
        """Correct the current keyframe and its neighbours by the loop, fuse, and queue the essential graph."""
        t0 = time.perf_counter()
        m = self.map
        kf, loop = m.keyframes[outcome.kf_id], m.keyframes[outcome.loop_kf_id]
        s_kw = outcome.cur_from_loop @ loop.cam_from_world  # corrected cam_from_world of kf, a similarity
        # the keyframes made while the job was in the worker follow the current one, as its neighbours do: left
        # where they were, they would no longer agree with the landmarks they share with corrected keyframes
        # (which move), and the tracker's reference keyframe is usually among them
        newer = [k for k, f in m.keyframes.items() if f.frame_index > kf.frame_index and k not in job.connected]
        connected = [kf.id, *(k for k in job.connected if k in m.keyframes), *newer]
        old = {k: f.cam_from_world.copy() for k, f in m.keyframes.items()}
        kf_from_world = invert_pose(old[kf.id])
        corrected = {i: old[i] @ kf_from_world @ s_kw for i in connected}  # i_from_world, similarities
        before = {i: set(m.keyframes[i].covisibility) for i in connected}
        self._record_scales(m.transform_by_similarity(
            {i: invert_similarity(s) @ old[i] for i, s in corrected.items()}))
        touched = self._fuse(outcome.ops)
        m.add_loop_edge(kf.id, loop.id)
        links = {(i, j) for i in connected for j in set(m.keyframes[i].covisibility) - before[i] - set(connected)
                 if j in m.keyframes}
        links.add((kf.id, loop.id))
        self.backend.submit(self._graph_job(old, corrected, links, loop.id, kf.id))
        self.owner_ms.append(1000 * (time.perf_counter() - t0))
        log.info("loop closed: keyframe %d with keyframe %d (%d similarity inliers, %d group matches), "
                 "%d keyframes corrected, %d landmarks fused, %d loop links; essential graph queued (%.1f ms)", kf.id,
                 loop.id, outcome.inliers, outcome.group_matches, len(connected), len(touched), len(links),
                 self.owner_ms[-1])
        self._last_loop_kf = kf.id
        self.loops_closed += 1
        self.detector.reset()

    def merged(self, kf_id: int, other_kf_id: int, links: set[tuple[int, int]]) -> None:
        """Older map merged into this one (:mod:`vslam.slam.map_merger`) at keyframe ``kf_id`` with
        ``other_kf_id``: the essential graph and the global bundle adjustment follow as after a loop, the new
        ``links`` ``(i, j)`` between the two maps' keyframes measured on the merged poses (the merge edge
        among them), ``other_kf_id`` fixed; no loop is looked for in the next keyframes."""
        poses = {k: f.cam_from_world.copy() for k, f in self.map.keyframes.items()}
        self.backend.submit(self._graph_job(poses, {}, links, other_kf_id, kf_id))
        self._busy = True
        self._last_loop_kf = kf_id
        self.detector.reset()

    def _graph_job(self, old: dict[int, np.ndarray], corrected: dict[int, np.ndarray],
                   links: set[tuple[int, int]], loop_kf: int, cur_kf: int) -> EssentialGraphJob:
        """The essential graph: odometry edges measured on the poses before the correction, loop links on the
        corrected ones."""
        m = self.map
        ids = sorted(k for k in old if k in m.keyframes)
        sim = {k: corrected.get(k, old[k]) for k in ids}  # k_from_world: similarity or rigid
        world_from = {k: invert_pose(old[k]) for k in ids}
        world_from_sim = {k: invert_similarity(s) if k in corrected else world_from[k] for k, s in sim.items()}
        edges: dict[tuple[int, int], np.ndarray] = {}

        def add(i: int, j: int, corrected_poses: bool) -> None:
            key = (min(i, j), max(i, j))
            if key not in edges and i in sim and j in sim:
                a, b = key
                edges[key] = sim[a] @ world_from_sim[b] if corrected_poses else old[a] @ world_from[b]  # a_from_b

        for i, j in links:
            add(i, j, True)
        for k in ids:
            parent = m.parent.get(k)
            if parent is not None:
                add(parent, k, False)
            for n, w in m.keyframes[k].covisibility.items():
                if w >= STRONG_EDGE_WEIGHT and n > k:
                    add(k, n, False)
        for a, b in m.loop_edges:  # the new one is among the links already
            add(a, b, False)
        pairs = np.array(list(edges), dtype=np.int64).reshape(-1, 2)
        return EssentialGraphJob(
            kf_ids=np.array(ids, dtype=np.int64),
            world_from_kf=np.stack([world_from_sim[k] for k in ids]),
            edges=pairs,
            measurements=np.stack(list(edges.values())) if edges else np.zeros((0, 4, 4)),
            fixed=(loop_kf,),
            loop_kf_id=cur_kf,
            epoch=m.epoch,
            kind="sim3" if self.config.sensor == "mono" else "se3",
        )

    def _apply_graph(self, job: EssentialGraphJob, result: EssentialGraphResult) -> None:
        """Move every keyframe by its optimized similarity; keyframes made since follow their tree ancestor."""
        t0 = time.perf_counter()
        m = self.map
        by_id: dict[int, np.ndarray] = {}
        for k, initial, final in zip(job.kf_ids.tolist(), job.world_from_kf, result.world_from_kf, strict=True):
            if k in m.keyframes:
                by_id[k] = final @ invert_similarity(initial)  # new_world_from_old_world
        corrections = dict(by_id)
        fallback = by_id.get(job.loop_kf_id, next(iter(by_id.values()), np.eye(4)))
        for k in m.keyframes:
            if k in corrections:
                continue
            a = m.parent.get(k)
            while a is not None and a not in by_id:
                a = m.parent.get(a)
            corrections[k] = by_id[a] if a is not None else fallback
        self._record_scales(m.transform_by_similarity(corrections))
        problem = self._global_problem(self.config.loop_ba_iterations) if self.config.loop_ba_iterations else None
        if problem is not None:
            self.backend.submit(problem)
        self.owner_ms.append(1000 * (time.perf_counter() - t0))
        log.info("essential graph of %d keyframes, %d edges: chi2 %.3g -> %.3g in %.0f ms; map corrected in %.1f ms",
                 len(job.kf_ids), len(job.edges), result.chi2_initial, result.chi2_final, 1000 * result.seconds,
                 self.owner_ms[-1])

    def _record_scales(self, scales: dict[int, float]) -> None:
        for k, s in scales.items():
            self.corrected_scales[k] = self.corrected_scales.get(k, 1.0) * s
