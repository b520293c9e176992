"""Map merging on the map's owner: a keyframe of the current map recognized in an older map of the run joins them.

A run starts a new map when tracking stays lost (``SlamConfig.new_map_after_s``); the old map is kept, and no
longer changes. When the camera comes back to a place an older map has seen, the two become one, with loop
closing's machinery (:mod:`vslam.slam.loop_closer`, :mod:`vslam.slam.loop_closing`):

1. :meth:`MapMerger.keyframe_mapped` (a keyframe's bag of words just arrived, before loop detection): each older
   map's keyframe database is queried as loop detection queries the current map's
   (:meth:`~vslam.slam.loop_detector.LoopDetector.candidates` with ``target``: the same minimum score over the
   keyframe's covisible neighbours, grouping by the older map's covisibility, consistency over
   ``SlamConfig.loop_consistency`` keyframes, a detector per older map), then the first check (shared landmark
   features by vocabulary node). The consistent candidates go to the back end as a
   :class:`~vslam.slam.loop_closing.LoopJob` with :attr:`~vslam.slam.loop_closing.LoopJob.merge_map` set: the
   older map's keyframes and landmarks in its own frame, its landmark ids offset by :data:`MERGE_ID_BASE` (each
   map numbers its landmarks from 0). The verification is the loop's (Sim(3) RANSAC on matched landmarks, guided
   search, refinement, the group check, the fusion decisions; rigid for a metric map), without the drift check.
2. An accepted merge (:meth:`MapMerger.apply`): the older map is moved into the current map's frame by
   ``current_world_from_old_world = inv(T_kf_w) S12 T_cand_w`` (its keyframes, landmarks and frame records,
   scale included), and the current map takes its keyframes (ids are unique over a run) and landmarks (new ids),
   its keyframe database entries and its frame records; the spanning trees are joined (the current keyframe
   becomes its tree's root, under the matched keyframe), the duplicated landmarks around the seam are fused, and
   the merge edge is recorded as a loop edge. Then the essential graph and the global bundle adjustment run as
   after a loop (:meth:`~vslam.slam.loop_closer.LoopCloser.merged`).

The current map stays the one tracked, in its own frame: the tracker's last frame and motion model need no
change. The older map is usually the bigger one, so the merge moves more keyframes than the other way round, but
the map being tracked is never touched but by the fusion.
"""

from __future__ import annotations

import logging
import time

import numpy as np

from vslam.camera import Camera
from vslam.slam.backend import Backend, Job, Result
from vslam.slam.config import SlamConfig
from vslam.slam.keyframe_mapping import MERGE, OBSERVE, LandmarkTable
from vslam.slam.local_mapper import LocalMapper, keyframe_view, landmark_table
from vslam.slam.loop_closer import MAX_CANDIDATES, MIN_KEYFRAMES
from vslam.slam.loop_closing import MIN_BOW_MATCHES, LoopJob, LoopOutcome, bow_matches
from vslam.slam.loop_detector import LoopDetector
from vslam.slam.map import KeyFrame, Map
from vslam.slam.records import FrameRecords
from vslam.transforms import invert_pose

log = logging.getLogger(__name__)

MERGE_ID_BASE = 1 << 40
"""Offset of the older map's landmark ids in a merge check (below the new-landmark ids of mapping jobs,
:data:`~vslam.slam.keyframe_mapping.NEW_ID_BASE`, far above any real id)."""


class MapMerger:
    """Merge detection against the run's older maps, and the merge itself (see the module docstring)."""

    def __init__(self, camera: Camera, config: SlamConfig, backend: Backend,
                 older: list[tuple[Map, FrameRecords]]) -> None:
        """``older``: the owner's list of the maps left behind, oldest first (with their frame records); a map
        merged into the current one leaves it."""
        self.camera = camera
        self.config = config
        self.backend = backend
        self.older = older
        self.maps_merged = 0
        """Merges done so far."""
        self.checks = 0
        """Merge verification jobs submitted."""
        self.owner_ms: list[float] = []
        """Time each step of merging took on the owner's thread (packing a check, the merge), milliseconds."""
        self._mapper: LocalMapper | None = None
        self._records: FrameRecords | None = None
        self._detectors: dict[int, LoopDetector] = {}
        self._busy = False

    def start_map(self, mapper: LocalMapper, records: FrameRecords) -> None:
        """The map now tracked (its local mapper) and its frame records: older maps merge into it."""
        self._mapper, self._records = mapper, records
        mapper.merger = self
        self._detectors.clear()  # their consistency was over the keyframes of the map before

    @property
    def busy(self) -> bool:
        """A merge check is in the back end."""
        return self._busy

    @staticmethod
    def handles(job: Job) -> bool:
        """Whether a back-end job is a merge check."""
        return isinstance(job, LoopJob) and job.merge_map >= 0

    # ------------------------------------------------------------ detection
    def keyframe_mapped(self, kf: KeyFrame) -> bool:
        """Look for ``kf`` (whose words just arrived) in the older maps; verify the consistent candidates of the
        newest map that has some. Returns whether loop detection must leave this keyframe alone (a merge check
        is in the back end)."""
        mapper = self._mapper
        if self._busy:
            return True
        if mapper is None or not self.older or not self.config.loop_closure or mapper.loops.busy:
            return False
        m = mapper.map
        if len(m.keyframes) < MIN_KEYFRAMES or kf.id not in m.database:
            return False
        this = keyframe_view(kf)
        for old_map, records in reversed(self.older):
            detector = self._detectors.setdefault(records.map_number, LoopDetector(self.config.loop_consistency))
            consistent = detector.candidates(m, kf, target=old_map)
            if not consistent:
                continue
            counts = {c: len(bow_matches(this, keyframe_view(old_map.keyframes[c]), self.config)[0])
                      for c in consistent}
            candidates = [c for c in consistent if counts[c] >= MIN_BOW_MATCHES][:MAX_CANDIDATES]
            if not candidates:
                log.info("keyframe %d: merge candidates %s in map %d share too few features (%s < %d)", kf.id,
                         consistent, records.map_number, [counts[c] for c in consistent], MIN_BOW_MATCHES)
                continue
            t0 = time.perf_counter()
            self.backend.submit(self._job(m, kf, old_map, records.map_number, candidates))
            self._busy = True
            self.checks += 1
            self.owner_ms.append(1000 * (time.perf_counter() - t0))
            log.info("keyframe %d: merge candidates %s in map %d, verifying (job packed in %.1f ms)", kf.id,
                     candidates, records.map_number, self.owner_ms[-1])
            return True
        return False

    def _job(self, m: Map, kf: KeyFrame, old_map: Map, number: int, candidates: list[int]) -> LoopJob:
        """The verification of ``kf`` against ``candidates`` of ``old_map``: the current keyframe and its
        neighbours with their landmarks, the candidates and their groups' landmarks (ids offset)."""
        every = 10**6
        connected = m.neighbours(kf.id, every)
        current_ids = m.landmarks_of([kf.id, *connected])
        groups = [old_map.landmarks_of([c, *old_map.neighbours(c, every)]) for c in candidates]
        old_ids = np.unique(np.concatenate(groups))
        table = _concat(landmark_table(m, current_ids), landmark_table(old_map, old_ids, MERGE_ID_BASE))
        views = (*(keyframe_view(old_map.keyframes[c], MERGE_ID_BASE) for c in candidates),
                 *(keyframe_view(m.keyframes[k]) for k in connected))
        return LoopJob(keyframe_view(kf), views, tuple(candidates), tuple(g + MERGE_ID_BASE for g in groups),
                       tuple(connected), table, self.camera, self.config, number)

    # ---------------------------------------------------------------- merge
    def apply(self, job: Job, result: Result) -> None:
        """Apply a merge check's outcome: merge the maps when it found the place."""
        assert isinstance(job, LoopJob) and isinstance(result, LoopOutcome)
        self._busy = False
        for note in result.notes:
            log.info("merge check of keyframe %d in map %d: %s", result.kf_id, job.merge_map, note)
        mapper, records = self._mapper, self._records
        entry = next((e for e in self.older if e[1].map_number == job.merge_map), None)
        if not result.accepted or mapper is None or records is None or entry is None:
            return
        m = mapper.map
        if result.kf_id not in m.keyframes or mapper.loops.busy:
            log.info("merge of keyframe %d dropped: %s", result.kf_id,
                     "a loop is being corrected" if mapper.loops.busy else "the keyframe was culled")
            return
        self._merge(mapper, records, job, result, *entry)

    def _merge(self, mapper: LocalMapper, records: FrameRecords, job: LoopJob, outcome: LoopOutcome,
               old_map: Map, old_records: FrameRecords) -> None:
        t0 = time.perf_counter()
        m = mapper.map
        kf, loop = m.keyframes[outcome.kf_id], old_map.keyframes[outcome.loop_kf_id]
        # old world -> candidate camera -> (S12) current camera -> current world: a similarity
        world_from_old = invert_pose(kf.cam_from_world) @ outcome.cur_from_loop @ loop.cam_from_world
        scale = float(np.cbrt(np.linalg.det(world_from_old[:3, :3])))
        old_records.rescale(old_map.transform_by_similarity(dict.fromkeys(old_map.keyframes, world_from_old)))
        self.older.remove((old_map, old_records))
        self._detectors.pop(old_records.map_number, None)
        connected = [kf.id, *(k for k in job.connected if k in m.keyframes)]
        before = {i: set(m.keyframes[i].covisibility) for i in connected}
        n_old, n_old_frames = len(old_map.keyframes), len(old_records.records)
        id_map = m.absorb(old_map)
        records.absorb(old_records, id_map)
        m.join_trees(kf.id, loop.id)
        touched = mapper.fuse(_translate(outcome.ops, id_map))
        m.add_loop_edge(kf.id, loop.id)
        links = {(i, j) for i in connected for j in set(m.keyframes[i].covisibility) - before[i] - set(connected)
                 if j in m.keyframes}
        links.add((kf.id, loop.id))
        mapper.loops.merged(kf.id, loop.id, links)
        self.maps_merged += 1
        self.owner_ms.append(1000 * (time.perf_counter() - t0))
        log.info("maps merged at frame %d: keyframe %d of the current map with keyframe %d of map %d (%d "
                 "similarity inliers, %d group matches, scale %.3f): %d keyframes and %d frames joined, %d landmarks "
                 "fused, %d merge links; essential graph queued (%.1f ms)", kf.frame_index, kf.id, loop.id,
                 old_records.map_number,
                 outcome.inliers, outcome.group_matches, scale, n_old, n_old_frames, len(touched), len(links),
                 self.owner_ms[-1])


def _concat(a: LandmarkTable, b: LandmarkTable) -> LandmarkTable:
    """Two tables with disjoint ids, ``a``'s all below ``b``'s (the result's ids stay increasing)."""
    return LandmarkTable(*(np.concatenate([getattr(a, f), getattr(b, f)]) for f in
                           ("ids", "positions", "descriptors", "normals", "min_distance", "max_distance", "n_obs",
                            "ray_spans")))


def _translate(ops: np.ndarray, id_map: np.ndarray) -> np.ndarray:
    """A merge check's fusion operations ``(F, 4)`` with the older map's landmark ids (offset by
    :data:`MERGE_ID_BASE`) replaced by their ids in the merged map (-1: removed, the operation is skipped)."""
    out = ops.copy()
    kinds = out[:, 0]
    for column, which in ((1, (kinds == OBSERVE) | (kinds == MERGE)), (2, kinds == MERGE)):
        sel = which & (out[:, column] >= MERGE_ID_BASE)
        out[sel, column] = id_map[out[sel, column] - MERGE_ID_BASE]
    return out
