"""A keyframe database: an inverted index from vocabulary words to the keyframes that have them.

Each keyframe's :class:`~vslam.bow.vocabulary.BowVector` is kept with it. A query visits only the keyframes that
share a word with the query vector: it counts the shared words of each (one pass over the query's posting lists),
keeps those with at least ``min_common_ratio`` (0.8, as ORB-SLAM does) of the largest count, and scores only
those with the L1 score. The database is mutable and has one owner (the map's owner adds and removes keyframes).
"""

from __future__ import annotations

from collections.abc import Iterable

import numpy as np

from vslam.bow.vocabulary import BowVector, l1_score


class KeyframeDatabase:
    """Inverted index ``word -> keyframe ids`` with each keyframe's BoW vector."""

    min_common_ratio: float = 0.8
    """Candidates must share at least this fraction of the largest shared-word count of any keyframe."""

    def __init__(self) -> None:
        self._postings: dict[int, list[int]] = {}
        """Keyframe ids of each word, in insertion order."""
        self._vectors: dict[int, BowVector] = {}
        """BoW vector of each keyframe."""

    def __len__(self) -> int:
        return len(self._vectors)

    def __contains__(self, keyframe_id: object) -> bool:
        return keyframe_id in self._vectors

    def keyframes(self) -> list[int]:
        """Ids of the keyframes held, in insertion order."""
        return list(self._vectors)

    def vector(self, keyframe_id: int) -> BowVector:
        """The BoW vector of a keyframe (``KeyError`` if it is not held)."""
        return self._vectors[keyframe_id]

    def add(self, keyframe_id: int, bow: BowVector) -> None:
        """Index a keyframe; adding an id again replaces its vector."""
        keyframe_id = int(keyframe_id)
        if keyframe_id in self._vectors:
            self.remove(keyframe_id)
        self._vectors[keyframe_id] = bow
        for w in bow.words.tolist():
            self._postings.setdefault(w, []).append(keyframe_id)

    def remove(self, keyframe_id: int) -> None:
        """Forget a keyframe (no error if it is not held)."""
        bow = self._vectors.pop(int(keyframe_id), None)
        if bow is None:
            return
        for w in bow.words.tolist():
            posting = self._postings.get(w)
            if posting is None:
                continue
            posting.remove(int(keyframe_id))
            if not posting:
                del self._postings[w]

    def shared_words(self, bow: BowVector, exclude: Iterable[int] = ()) -> dict[int, int]:
        """Keyframe id -> number of the query's words it has, for every keyframe sharing one (not in
        ``exclude``)."""
        lists = [self._postings[w] for w in bow.words.tolist() if w in self._postings]
        if not lists:
            return {}
        ids = np.fromiter((i for posting in lists for i in posting), np.int64)
        kf, count = np.unique(ids, return_counts=True)
        out = dict(zip(kf.tolist(), count.tolist(), strict=True))
        for e in exclude:
            out.pop(int(e), None)
        return out

    def query(self, bow: BowVector, *, exclude: Iterable[int] = (), min_score: float = 0.0,
              max_results: int | None = None) -> list[tuple[int, float]]:
        """The keyframes most like ``bow``, best first: ``[(keyframe_id, L1 score), ...]``.

        Only keyframes sharing words with the query are visited; of those, only the ones with at least
        ``min_common_ratio`` times the largest shared-word count are scored. Keyframes in ``exclude`` and scores
        below ``min_score`` are left out; ties are broken by keyframe id.
        """
        shared = self.shared_words(bow, exclude)
        if not shared:
            return []
        least = self.min_common_ratio * max(shared.values())
        scored = []
        for kf, n in shared.items():
            if n >= least:
                s = l1_score(bow, self._vectors[kf])
                if s >= min_score:
                    scored.append((kf, s))
        scored.sort(key=lambda item: (-item[1], item[0]))
        return scored if max_results is None else scored[:max_results]
