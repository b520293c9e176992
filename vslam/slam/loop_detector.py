"""Loop candidates of a new keyframe from the keyframe database, kept only when consistent over keyframes.

On the map's owner, once a keyframe's bag of words is known (its mapping job came back):

1. ``min_score``: the lowest similarity between the keyframe and its strong covisible neighbours (those sharing at
   least ``Map.covisibility_min_weight`` landmarks: a revisited place must look at least as much like it as its
   own neighbours do);
2. the database's keyframes scoring at least that, the keyframe and its covisible neighbours excluded;
3. grouping by covisibility: each candidate's score is accumulated over its best covisible neighbours that are
   candidates too, and the best keyframe of each group whose accumulated score reaches
   ``GROUP_SCORE_RATIO`` of the best group's is kept;
4. consistency: a candidate's group (the candidate and its strong covisible keyframes, at most
   ``GROUP_NEIGHBOURS``) must share a keyframe with a
   group found for the previous keyframe, for ``SlamConfig.loop_consistency`` keyframes in a row. Only then is
   the candidate handed to geometric verification (:mod:`vslam.slam.loop_closing`).

Map merging (:mod:`vslam.slam.map_merger`) runs the same steps against an older map of the run (``target``): its
keyframes are the candidates, grouped and tested for consistency by its own covisibility, and none is excluded
(the two maps share no keyframe).

This is the scheme of Galvez-Lopez and Tardos (2012, "Bags of binary words for fast place recognition") and of
ORB-SLAM's loop detection (Mur-Artal et al. 2015), written from the papers.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass

from vslam.bow.vocabulary import l1_score
from vslam.slam.map import KeyFrame, Map

log = logging.getLogger(__name__)

GROUP_NEIGHBOURS = 10
"""Covisible neighbours a candidate's score is accumulated over."""
GROUP_SCORE_RATIO = 0.75
"""Groups whose accumulated score reaches this fraction of the best group's are kept."""


@dataclass(frozen=True)
class _Group:
    """A candidate group found for an earlier keyframe."""

    members: frozenset[int]
    """The candidate and its covisible keyframes."""
    consistency: int
    """Consecutive keyframes whose candidates it overlapped (1 when first seen)."""


class LoopDetector:
    """Candidate selection and the consistency test over consecutive keyframes (state: the previous groups)."""

    def __init__(self, consistency: int = 3) -> None:
        """``consistency``: keyframes in a row whose candidate groups must overlap."""
        self.consistency = consistency
        self._groups: list[_Group] = []

    def reset(self) -> None:
        """Forget the consistent groups (after a loop is closed, or on a new map)."""
        self._groups = []

    def candidates(self, the_map: Map, kf: KeyFrame, target: Map | None = None) -> list[int]:
        """Candidates of ``kf`` (a keyframe of ``the_map``) that passed the consistency test, best first (may be
        empty): keyframes of ``the_map`` itself, or of ``target`` (another map of the run, for a merge)."""
        own = the_map.database
        if kf.id not in own:
            return []
        bow = own.vector(kf.id)
        neighbours = [k for k in the_map.neighbours(kf.id, len(kf.covisibility)) if k in own]
        if not neighbours:
            return []
        min_score = min(l1_score(bow, own.vector(k)) for k in neighbours)
        target = the_map if target is None else target
        exclude = {kf.id, *kf.covisibility} if target is the_map else set()
        log.debug("kf %d min_score %.4f over %d neighbours", kf.id, min_score, len(neighbours))
        found = [(k, s) for k, s in target.database.query(bow, exclude=exclude, min_score=min_score)
                 if k in target.keyframes]
        if not found:
            self._groups = []
            return []
        score = dict(found)
        log.debug("kf %d found %s", kf.id, [(k, round(s, 4)) for k, s in found[:6]])
        best_of_group: list[tuple[float, int]] = []
        for k, s in found:
            acc, best, best_s = s, k, s
            for n in target.keyframes[k].best_covisible(GROUP_NEIGHBOURS):
                if n in score:
                    acc += score[n]
                    if score[n] > best_s:
                        best, best_s = n, score[n]
            best_of_group.append((acc, best))
        top = max(a for a, _ in best_of_group)
        kept = list(dict.fromkeys(b for a, b in sorted(best_of_group, key=lambda ab: (-ab[0], ab[1]))
                                  if a >= GROUP_SCORE_RATIO * top))
        return self._consistent(target, kept)

    def _consistent(self, the_map: Map, kept: list[int]) -> list[int]:
        """Update the groups with this keyframe's candidates; those consistent long enough are returned."""
        groups: list[_Group] = []
        ready: list[int] = []
        for cand in kept:
            members = frozenset([cand, *the_map.neighbours(cand, GROUP_NEIGHBOURS)])
            consistency = 1
            for g in self._groups:
                if members & g.members:
                    consistency = max(consistency, g.consistency + 1)
            groups.append(_Group(members, consistency))
            if consistency >= self.consistency and cand not in ready:
                ready.append(cand)
        self._groups = groups
        return ready
