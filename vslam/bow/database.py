"""A keyframe database: an inverted index from vocabulary words to the keyframes that have them.

Each keyframe's :class:`~vslam.bow.vocabulary.BowVector` is kept with it. A query visits only the keyframes that
share a word with the query vector: it counts the shared words of each (one pass over the query's posting lists),
keeps those with at least ``min_common_ratio`` (0.8, as ORB-SLAM does) of the largest count, and returns their
L1 scores, accumulated over the same postings (which hold each keyframe's weight of the word). The database is
mutable and has one owner (the map's owner adds and removes keyframes).
"""

from __future__ import annotations

from collections.abc import Iterable

import numpy as np

from vslam.bow.vocabulary import BowVector


class KeyframeDatabase:
    """Inverted index ``word -> keyframes`` with each keyframe's BoW vector.

    The postings of a word hold each keyframe's slot (a dense index reused after removal) and its weight of the
    word, so that one query scores every keyframe sharing a word in a few vectorized passes over the postings
    (the L1 score needs only the shared words, ``vslam.bow.vocabulary.l1_score``).
    """

    min_common_ratio: float = 0.8
    """Candidates must share at least this fraction of the largest shared-word count of any keyframe."""

    def __init__(self) -> None:
        self._vectors: dict[int, BowVector] = {}
        """BoW vector of each keyframe."""
        self._slot: dict[int, int] = {}
        """Slot of each keyframe."""
        self._keyframe_of_slot: list[int] = []
        """Keyframe id in each slot, -1 for a free one."""
        self._free: list[int] = []
        """Free slots."""
        self._postings: dict[int, tuple[list[int], list[float]]] = {}
        """Slots and weights of the keyframes having each word."""
        self._arrays: dict[int, tuple[np.ndarray, np.ndarray]] = {}
        """The postings of words as arrays, made when a query needs them and dropped when they change."""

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
        if self._free:
            slot = self._free.pop()
            self._keyframe_of_slot[slot] = keyframe_id
        else:
            slot = len(self._keyframe_of_slot)
            self._keyframe_of_slot.append(keyframe_id)
        self._slot[keyframe_id] = slot
        self._vectors[keyframe_id] = bow
        for w, weight in zip(bow.words.tolist(), bow.weights.tolist(), strict=True):
            slots, weights = self._postings.setdefault(w, ([], []))
            slots.append(slot)
            weights.append(weight)
            self._arrays.pop(w, None)

    def remove(self, keyframe_id: int) -> None:
        """Forget a keyframe (no error if it is not held)."""
        keyframe_id = int(keyframe_id)
        bow = self._vectors.pop(keyframe_id, None)
        if bow is None:
            return
        slot = self._slot.pop(keyframe_id)
        for w in bow.words.tolist():
            slots, weights = self._postings[w]
            i = slots.index(slot)
            del slots[i], weights[i]
            self._arrays.pop(w, None)
            if not slots:
                del self._postings[w]
        self._keyframe_of_slot[slot] = -1
        self._free.append(slot)

    def _posting_arrays(self, word: int) -> tuple[np.ndarray, np.ndarray]:
        """``(slots (p,) int64, weights (p,) float64)`` of a word's postings."""
        arrays = self._arrays.get(word)
        if arrays is None:
            slots, weights = self._postings[word]
            arrays = (np.array(slots, np.int64), np.array(weights, np.float64))
            self._arrays[word] = arrays
        return arrays

    def _tally(self, bow: BowVector, exclude: Iterable[int]) -> tuple[np.ndarray, np.ndarray]:
        """Per slot: ``(shared words (S,) int64, L1 score (S,) float64)`` with the query; excluded slots 0."""
        n = len(self._keyframe_of_slot)
        found = [(w, q) for w, q in zip(bow.words.tolist(), bow.weights.tolist(), strict=True)
                 if w in self._postings]
        if not found:
            return np.zeros(n, np.int64), np.zeros(n)
        arrays = [self._posting_arrays(w) for w, _ in found]
        slots = np.concatenate([a[0] for a in arrays])
        weights = np.concatenate([a[1] for a in arrays])
        q = np.repeat(np.array([q for _, q in found]), [len(a[0]) for a in arrays])
        count = np.bincount(slots, minlength=n)
        score = 0.5 * np.bincount(slots, weights=q + weights - np.abs(q - weights), minlength=n)
        drop = [self._slot[int(e)] for e in exclude if int(e) in self._slot]
        count[drop] = 0
        return count, np.clip(score, 0.0, 1.0)

    def shared_words(self, bow: BowVector, exclude: Iterable[int] = ()) -> dict[int, int]:
        """Keyframe id -> number of the query's words it has, for every keyframe sharing one (not in
        ``exclude``)."""
        count, _ = self._tally(bow, exclude)
        at = np.flatnonzero(count)
        return {self._keyframe_of_slot[i]: int(count[i]) for i in at.tolist()}

    def query(self, bow: BowVector, *, exclude: Iterable[int] = (), min_score: float = 0.0,
              max_results: int | None = None) -> list[tuple[int, float]]:
        """The keyframes most like ``bow``, best first: ``[(keyframe_id, L1 score), ...]``.

        Only keyframes sharing words with the query are visited; of those, only the ones with at least
        ``min_common_ratio`` times the largest shared-word count are candidates. Keyframes in ``exclude`` and
        scores below ``min_score`` are left out; ties are broken by keyframe id.
        """
        count, score = self._tally(bow, exclude)
        most = int(count.max(initial=0))
        if most == 0:
            return []
        cand = np.flatnonzero((count > 0) & (count >= self.min_common_ratio * most) & (score >= min_score))
        scored = [(self._keyframe_of_slot[i], float(score[i])) for i in cand.tolist()]
        scored.sort(key=lambda item: (-item[1], item[0]))
        return scored if max_results is None else scored[:max_results]
