"""A keyframe database: an inverted index from vocabulary words to the keyframes that have them.

Each keyframe's :class:`~vslam.bow.vocabulary.BowVector` is kept with it. A query visits only the keyframes that
share a word with the query vector: it counts the shared words of each (one pass over the query's posting lists),
keeps those with at least ``min_common_ratio`` (0.8, as ORB-SLAM does) of the largest count, and returns their
L1 scores, accumulated over the same postings (which hold each keyframe's weight of the word). The database is
mutable and has one owner (the map's owner adds and removes keyframes).

The postings live in two flat arrays (keyframe slot, weight), each word owning a block of them (start, length,
capacity): a query gathers the blocks of all its words with one vectorized index, without a Python loop over the
words, counts the shared words of every slot, and reads the weights of the candidates' postings only. A word
whose block is full moves to a block of twice the size at the end (amortized O(1) per posting); the arrays are
compacted when more than half of them is moved-out blocks. Adding and removing a keyframe are vectorized over its
words too.
"""

from __future__ import annotations

from collections.abc import Iterable

import numpy as np

from vslam.bow.vocabulary import BowVector

_MIN_BLOCK = 4
"""Smallest block of postings a word gets."""


def _ranges(starts: np.ndarray, lengths: np.ndarray) -> np.ndarray:
    """The concatenated index ranges ``[starts[i], starts[i] + lengths[i])`` as one ``(sum(lengths),)`` array."""
    total = int(lengths.sum())
    if total == 0:
        return np.zeros(0, np.int64)
    offsets = np.cumsum(lengths) - lengths
    return np.arange(total, dtype=np.int64) + np.repeat(starts - offsets, lengths)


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
        self._start = np.zeros(0, np.int64)
        """``(W,)`` first position of each word's block in the posting arrays (W grows with the largest word)."""
        self._len = np.zeros(0, np.int64)
        """``(W,)`` postings of each word."""
        self._cap = np.zeros(0, np.int64)
        """``(W,)`` size of each word's block."""
        self._slots = np.zeros(0, np.int64)
        """Slot of each posting (positions outside the live part of a block are garbage)."""
        self._weights = np.zeros(0, np.float64)
        """The keyframe's weight of the word, for each posting."""
        self._end = 0
        """Positions in use at the start of the posting arrays (blocks and moved-out holes)."""
        self._live = 0
        """Postings held: the sum of ``_len``."""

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

    @property
    def n_postings(self) -> int:
        """Postings held (one per keyframe and word of it)."""
        return self._live

    # ------------------------------------------------------------------ storage
    def _grow_words(self, n_words: int) -> None:
        """Make the per-word arrays cover word ids below ``n_words``."""
        if n_words <= len(self._len):
            return
        size = max(n_words, 2 * len(self._len))
        for name in ("_start", "_len", "_cap"):
            old = getattr(self, name)
            new = np.zeros(size, np.int64)
            new[: len(old)] = old
            setattr(self, name, new)

    def _reserve(self, extra: int) -> None:
        """Room for ``extra`` more positions at the end of the posting arrays (compacting or growing them)."""
        if self._end + extra <= len(self._slots):
            return
        if 2 * self._live < self._end:  # more than half is moved-out blocks: compact first
            self._compact()
            if self._end + extra <= len(self._slots):
                return
        size = max(1024, 2 * (self._end + extra))
        for name, dtype in (("_slots", np.int64), ("_weights", np.float64)):
            old = getattr(self, name)
            new = np.zeros(size, dtype)
            new[: self._end] = old[: self._end]
            setattr(self, name, new)

    def _compact(self) -> None:
        """Rewrite the blocks back to back, each word with room for as many postings again (at least
        ``_MIN_BLOCK``: a word with a block keeps one, so that a word with room before still has room)."""
        used = np.flatnonzero(self._cap > 0)
        cap = np.zeros_like(self._cap)
        cap[used] = np.maximum(_MIN_BLOCK, 2 * self._len[used])
        start = np.zeros_like(self._start)
        start[used] = np.cumsum(cap[used]) - cap[used]
        src = _ranges(self._start[used], self._len[used])
        dst = _ranges(start[used], self._len[used])
        end = int(cap.sum())
        slots = np.zeros(max(1024, 2 * end), np.int64)
        weights = np.zeros(len(slots), np.float64)
        slots[dst] = self._slots[src]
        weights[dst] = self._weights[src]
        self._slots, self._weights, self._start, self._cap, self._end = slots, weights, start, cap, end

    def _move(self, words: np.ndarray) -> None:
        """Give full ``words`` (distinct) blocks of twice the size at the end of the posting arrays."""
        cap = np.maximum(_MIN_BLOCK, 2 * self._cap[words])
        self._reserve(int(cap.sum()))
        start = self._end + np.cumsum(cap) - cap
        src = _ranges(self._start[words], self._len[words])
        dst = _ranges(start, self._len[words])
        self._slots[dst] = self._slots[src]
        self._weights[dst] = self._weights[src]
        self._start[words], self._cap[words] = start, cap
        self._end += int(cap.sum())

    # ------------------------------------------------------------------ changes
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
        words = np.asarray(bow.words, np.int64)  # strictly increasing: no word twice
        if len(words) == 0:
            return
        self._grow_words(int(words[-1]) + 1)
        full = self._len[words] >= self._cap[words]
        if full.any():
            self._move(words[full])
        at = self._start[words] + self._len[words]
        self._slots[at] = slot
        self._weights[at] = bow.weights
        self._len[words] += 1
        self._live += len(words)

    def remove(self, keyframe_id: int) -> None:
        """Forget a keyframe (no error if it is not held)."""
        keyframe_id = int(keyframe_id)
        bow = self._vectors.pop(keyframe_id, None)
        if bow is None:
            return
        slot = self._slot.pop(keyframe_id)
        words = np.asarray(bow.words, np.int64)
        if len(words):
            lengths = self._len[words]
            at = _ranges(self._start[words], lengths)
            mine = at[self._slots[at] == slot]  # one posting per word, in word order
            last = self._start[words] + lengths - 1
            self._slots[mine] = self._slots[last]  # the block's last posting fills the hole
            self._weights[mine] = self._weights[last]
            self._len[words] -= 1
            self._live -= len(words)
        self._keyframe_of_slot[slot] = -1
        self._free.append(slot)

    # ------------------------------------------------------------------ queries
    def _postings_of(self, bow: BowVector, exclude: Iterable[int]
                     ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """The query's postings, word after word: ``(shared words per slot (S,) int64 with excluded slots 0,
        positions (P,), slots (P,), the query's weight of each posting's word (P,))``."""
        n = len(self._keyframe_of_slot)
        words = np.asarray(bow.words, np.int64)
        q = np.asarray(bow.weights, np.float64)
        inside = words < len(self._len)
        if not inside.all():
            words, q = words[inside], q[inside]
        lengths = self._len[words]
        has = lengths > 0
        words, q, lengths = words[has], q[has], lengths[has]
        at = _ranges(self._start[words], lengths)
        slots = self._slots[at]
        count = np.bincount(slots, minlength=n)
        drop = [self._slot[int(e)] for e in exclude if int(e) in self._slot]
        count[drop] = 0
        return count, at, slots, np.repeat(q, lengths)

    def _scores(self, keep: np.ndarray, at: np.ndarray, slots: np.ndarray, q: np.ndarray) -> np.ndarray:
        """``(S,)`` L1 scores of the slots where ``keep`` (S,) is set (0 elsewhere), from the query's postings:
        ``0.5 * sum over shared words of (q + w - |q - w|)``, accumulated in posting order."""
        mine = keep[slots]
        slots, q = slots[mine], q[mine]
        weights = self._weights[at[mine]]
        shared = q + weights  # min(q, w) * 2 = q + w - |q - w|, in place
        q -= weights
        shared -= np.abs(q, out=q)
        return np.clip(0.5 * np.bincount(slots, weights=shared, minlength=len(keep)), 0.0, 1.0)

    def shared_words(self, bow: BowVector, exclude: Iterable[int] = ()) -> dict[int, int]:
        """Keyframe id -> number of the query's words it has, for every keyframe sharing one (not in
        ``exclude``)."""
        count = self._postings_of(bow, exclude)[0]
        at = np.flatnonzero(count)
        return {self._keyframe_of_slot[i]: int(count[i]) for i in at.tolist()}

    def query(self, bow: BowVector, *, exclude: Iterable[int] = (), min_score: float = 0.0,
              max_results: int | None = None) -> list[tuple[int, float]]:
        """The keyframes most like ``bow``, best first: ``[(keyframe_id, L1 score), ...]``.

        Only keyframes sharing words with the query are visited; of those, only the ones with at least
        ``min_common_ratio`` times the largest shared-word count are candidates. Keyframes in ``exclude`` and
        scores below ``min_score`` are left out; ties are broken by keyframe id.
        """
        count, at, slots, q = self._postings_of(bow, exclude)
        most = int(count.max(initial=0))
        if most == 0:
            return []
        keep = (count > 0) & (count >= self.min_common_ratio * most)  # only these are scored
        score = self._scores(keep, at, slots, q)
        cand = np.flatnonzero(keep & (score >= min_score))
        scored = [(self._keyframe_of_slot[i], float(score[i])) for i in cand.tolist()]
        scored.sort(key=lambda item: (-item[1], item[0]))
        return scored if max_results is None else scored[:max_results]
