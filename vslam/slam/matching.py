"""Descriptor matching: Hamming distances, radius searches in the image, and one-to-one assignment.

Everything is vectorized over candidate pairs: a grid hash finds, for each query position, the keypoints within a
radius; Hamming distances are computed for those pairs only; the best pair per query passes a distance threshold
and a ratio test, and a keypoint claimed by several queries goes to the closest descriptor.
"""

from __future__ import annotations

import numpy as np

_POPCOUNT = np.array([bin(i).count("1") for i in range(256)], dtype=np.uint8)


def words(desc: np.ndarray) -> np.ndarray | None:
    """Descriptors ``(N, B)`` uint8 viewed as ``(N, B / 8)`` uint64 words, or None when B is not a multiple of 8
    (popcounts of 64-bit words are several times faster than a byte lookup table)."""
    if desc.shape[-1] % 8:
        return None
    return np.ascontiguousarray(desc).view(np.uint64)


def hamming(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Row-wise Hamming distances ``(N,)`` between uint8 descriptor arrays ``(N, 32)`` and ``(N, 32)``."""
    words_a, words_b = words(a), words(b)
    if words_a is None or words_b is None or len(a) == 0:
        return _POPCOUNT[np.bitwise_xor(a, b)].sum(axis=1, dtype=np.int32)
    return np.bitwise_count(np.bitwise_xor(words_a, words_b)).sum(axis=1, dtype=np.int32)


HAMMING_SPAN = 257
"""Hamming distances of 256-bit descriptors are below this: the factor that puts a distance into a sort key."""


def hamming_pairs(a: np.ndarray, b: np.ndarray, ia: np.ndarray, ib: np.ndarray) -> np.ndarray:
    """Hamming distances ``(C,)`` of the pairs ``(a[ia], b[ib])`` of descriptors ``(N, 32)`` and ``(M, 32)``
    (gathered as 64-bit words, which is faster than gathering bytes)."""
    words_a, words_b = words(a), words(b)
    if words_a is None or words_b is None:
        return hamming(a[ia], b[ib])
    return np.bitwise_count(words_a[ia] ^ words_b[ib]).sum(axis=1, dtype=np.int32)


def same_node_pairs(nodes_a: np.ndarray, nodes_b: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """All pairs ``(ia, ib)`` ``(C,)`` with ``nodes_a[ia] == nodes_b[ib]``: the candidates of a search by
    vocabulary node (descriptors of one node of a vocabulary tree are alike), sorted by ``ia``."""
    order = np.argsort(nodes_b, kind="stable")
    sorted_b = nodes_b[order]
    lo = np.searchsorted(sorted_b, nodes_a, side="left")
    counts = np.searchsorted(sorted_b, nodes_a, side="right") - lo
    total = int(counts.sum())
    ia = np.repeat(np.arange(len(nodes_a)), counts)
    starts = np.cumsum(counts) - counts
    ib = order[np.repeat(lo - starts, counts) + np.arange(total)]
    return ia, ib


def hamming_matrix(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """All Hamming distances ``(N, M)`` between descriptors ``(N, 32)`` and ``(M, 32)``."""
    if len(a) == 0 or len(b) == 0:
        return np.zeros((len(a), len(b)), dtype=np.int32)
    words_a, words_b = words(a), words(b)
    if len(a) * len(b) <= 4096 and words_a is not None and words_b is not None:  # small sets: word popcounts
        return np.bitwise_count(words_a[:, None, :] ^ words_b[None, :, :]).sum(axis=2, dtype=np.int32)
    bits_a = np.unpackbits(a, axis=1).astype(np.float32)
    bits_b = np.unpackbits(b, axis=1).astype(np.float32)
    # |a xor b| = |a| + |b| - 2 a.b for bit vectors
    d = bits_a.sum(1)[:, None] + bits_b.sum(1)[None, :] - 2.0 * bits_a @ bits_b.T
    return np.rint(d).astype(np.int32)


class PixelGrid:
    """A grid of 2-D points for fixed-radius neighbour queries: the points sorted by (pyramid level, cell), and a
    table of where each cell's points start (dense over the levels and cells the points span; sorted cell ids
    searched beyond ``DENSE_CELLS``). With levels, a query can ask for the points of a few levels only, so that
    the other levels' points never become candidate pairs."""

    DENSE_CELLS = 1 << 20
    """Largest table of cells kept dense; more (points spread over a huge area) searches the sorted cell ids."""

    def __init__(self, points: np.ndarray, cell: float, levels: np.ndarray | None = None) -> None:
        """Index ``points`` ``(M, 2)`` with square cells of side ``cell`` pixels, and by their pyramid ``levels``
        ``(M,)`` ints >= 0 when given."""
        self.points = np.asarray(points, dtype=np.float64).reshape(-1, 2)
        self.cell = float(cell)
        self.levels = None if levels is None else np.asarray(levels, dtype=np.int64).reshape(-1)
        """``(M,)`` level of each point, or None."""
        self._x = np.ascontiguousarray(self.points[:, 0])
        self._y = np.ascontiguousarray(self.points[:, 1])
        ij = np.floor(self.points / self.cell).astype(np.int64)
        if len(ij):
            self._lo = ij.min(axis=0)
            self._span = ij.max(axis=0) - self._lo + 1
        else:
            self._lo = np.zeros(2, np.int64)
            self._span = np.ones(2, np.int64)
        self._n_cells = int(self._span[0] * self._span[1])
        self._n_levels = 1 if self.levels is None or len(self.levels) == 0 else int(self.levels.max()) + 1
        ids = (ij[:, 0] - self._lo[0]) * self._span[1] + (ij[:, 1] - self._lo[1])
        if self.levels is not None:
            ids = ids + self.levels * self._n_cells
        self._order = np.argsort(ids, kind="stable")  # by level, cell (x-major), then point index
        self._sorted = ids[self._order]
        self._start: np.ndarray | None = None
        if self._n_cells * self._n_levels <= self.DENSE_CELLS:  # start of cell c: how many points lie before it
            self._start = np.zeros(self._n_cells * self._n_levels + 1, np.int64)
            np.cumsum(np.bincount(ids, minlength=self._n_cells * self._n_levels), out=self._start[1:])

    def _cells(self, i: np.ndarray, j: np.ndarray, level: np.ndarray | int = 0) -> tuple[np.ndarray, np.ndarray]:
        """``(first position in the sorted points, count)`` of the cells ``(i, j)`` of ``level`` (any ints,
        ``(C,)``)."""
        i, j = i - self._lo[0], j - self._lo[1]
        inside = (i >= 0) & (i < self._span[0]) & (j >= 0) & (j < self._span[1])
        inside &= (level >= 0) & (level < self._n_levels)
        ids = np.where(inside, level * self._n_cells + i * self._span[1] + j, 0)
        if self._start is not None:
            lo = self._start[ids]
            n = self._start[ids + 1] - lo
        else:
            lo = np.searchsorted(self._sorted, ids, side="left")
            n = np.searchsorted(self._sorted, ids, side="right") - lo
        return lo, np.where(inside, n, 0)

    def pairs_within(self, queries: np.ndarray, radius: np.ndarray | float, query_levels: np.ndarray | None = None,
                     level_window: int = 0) -> tuple[np.ndarray, np.ndarray]:
        """All ``(query index, point index)`` pairs with distance <= radius (per query ``(N,)`` or scalar), by
        query, then by level, then by cell (x-major), then by point index.

        With ``query_levels`` ``(N,)`` (the grid must have levels), only points within ``level_window`` levels
        of the query's are paired. A query of radius ``r`` looks at the cells within ``ceil(r / cell)`` cells of
        its own (3 x 3 cells when ``r <= cell``), so a cell somewhat smaller than the typical radius keeps the
        candidate pairs few.
        """
        q = np.asarray(queries, dtype=np.float64).reshape(-1, 2)
        r = np.broadcast_to(np.asarray(radius, dtype=np.float64), (len(q),))
        if len(q) == 0 or len(self.points) == 0:
            return np.zeros(0, np.int64), np.zeros(0, np.int64)
        if query_levels is not None and self.levels is None:
            raise ValueError("a level window needs a grid built with levels")
        qij = np.floor(q / self.cell).astype(np.int64)
        reach = np.maximum(np.ceil(r / self.cell).astype(np.int64), 1)
        if query_levels is None:  # every level of the grid
            first_level = np.zeros(len(q), np.int64)
            n_slots = self._n_levels
        else:
            first_level = np.asarray(query_levels, dtype=np.int64) - level_window
            n_slots = 2 * level_window + 1
        # every (query, level, neighbouring cell) triple at once, the cells of a query in row-major order
        side = 2 * reach + 1
        n_cells = side * side
        if reach.min() == reach.max():  # one reach for all (the usual case): a (query, combo) broadcast
            k, s = int(reach[0]), int(side[0])
            local = np.arange(s * s * n_slots)
            slot, cell = divmod(local, s * s)
            di, dj = cell // s - k, cell % s - k
            owner = np.repeat(np.arange(len(q)), len(local))
            lo, n = self._cells((qij[:, 0, None] + di).ravel(), (qij[:, 1, None] + dj).ravel(),
                                (first_level[:, None] + slot).ravel())
        else:
            n_combos = n_cells * n_slots
            owner = np.repeat(np.arange(len(q)), n_combos)
            local = np.arange(int(n_combos.sum())) - np.repeat(np.cumsum(n_combos) - n_combos, n_combos)
            c_q = n_cells[owner]
            slot, local = local // c_q, local % c_q
            s, k_q = side[owner], reach[owner]
            lo, n = self._cells(qij[owner, 0] + local // s - k_q, qij[owner, 1] + local % s - k_q,
                                first_level[owner] + slot)
        total = int(n.sum())
        if total == 0:
            return np.zeros(0, np.int64), np.zeros(0, np.int64)
        offs = np.arange(total) - np.repeat(np.cumsum(n) - n, n)
        qi = np.repeat(owner, n)
        pi = self._order[np.repeat(lo, n) + offs]
        dx = q[qi, 0] - self._x[pi]
        dy = q[qi, 1] - self._y[pi]
        keep = dx * dx + dy * dy <= r[qi] ** 2
        return qi[keep], pi[keep]


def _run_heads(keys: np.ndarray) -> np.ndarray:
    """Indices ``(R,)`` where the runs of equal values of a sorted ``(N,)`` array start."""
    first = np.ones(len(keys), dtype=bool)
    first[1:] = keys[1:] != keys[:-1]
    return np.flatnonzero(first)


def _second_of_run(heads: np.ndarray, values: np.ndarray, missing: int) -> np.ndarray:
    """``values`` ``(N,)`` just after each run head ``(R,)`` when the run has a second element, else ``missing``."""
    second = np.full(len(heads), missing, dtype=np.int64)
    nxt = heads + 1
    has = nxt < np.append(heads[1:], len(values))
    second[has] = values[nxt[has]]
    return second


def best_matches(
    qi: np.ndarray,
    pi: np.ndarray,
    dist: np.ndarray,
    max_dist: int,
    ratio: float | None,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """One-to-one matches from candidate pairs with descriptor distances.

    For each query the best candidate is kept when its distance is <= ``max_dist`` and, with a ratio, when it is
    below ``ratio`` times the second best distance to a *different* point. A point claimed by several queries goes
    to the query with the smallest distance. Returns ``(query indices, point indices, distances)``.
    """
    if len(qi) == 0:
        e = np.zeros(0, np.int64)
        return e, e, np.zeros(0, np.int32)
    if not np.all(qi[1:] >= qi[:-1]):  # PixelGrid.pairs_within gives them grouped by query already
        order = np.argsort(qi, kind="stable")  # a query's pairs keep their order: ties go to its first
        qi, pi, dist = qi[order], pi[order], dist[order]
    heads = _run_heads(qi)
    run = np.repeat(np.arange(len(heads)), np.diff(np.append(heads, len(qi))))
    best_d = np.minimum.reduceat(dist, heads)
    at_best = np.flatnonzero(dist == best_d[run])
    first = at_best[_run_heads(run[at_best])]  # the first pair of each query at its best distance
    best_q, best_p = qi[first], pi[first]
    ok = best_d <= max_dist
    if ratio is not None:
        rest = dist.astype(np.int64)
        rest[first] = np.iinfo(np.int32).max
        ok &= best_d < ratio * np.minimum.reduceat(rest, heads)
    best_q, best_p, best_d = best_q[ok], best_p[ok], best_d[ok]
    # resolve conflicts: each point to its closest query (ordered by point, then distance: a stable argsort of
    # one key, several times faster than np.lexsort)
    order = np.argsort(best_p.astype(np.int64) * HAMMING_SPAN + best_d, kind="stable")
    best_q, best_p, best_d = best_q[order], best_p[order], best_d[order]
    keep = _run_heads(best_p)
    return best_q[keep], best_p[keep], best_d[keep]


def match_by_radius(
    query_uv: np.ndarray,
    query_desc: np.ndarray,
    radius: np.ndarray | float,
    grid: PixelGrid,
    point_desc: np.ndarray,
    max_dist: int,
    ratio: float | None,
    point_allowed: np.ndarray | None = None,
    query_level: np.ndarray | None = None,
    point_level: np.ndarray | None = None,
    level_window: int | None = None,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Match queries (projected landmarks) to image keypoints within a pixel radius.

    ``point_allowed`` ``(M,)`` masks keypoints that may be matched; with levels and a window, a keypoint's pyramid
    level must be within ``level_window`` of the query's predicted level. Returns ``(query idx, point idx, dist)``.
    """
    windowed = level_window is not None and query_level is not None
    if windowed and grid.levels is not None:  # the grid pairs only the levels in the window
        qi, pi = grid.pairs_within(query_uv, radius, query_level, level_window or 0)
    else:
        qi, pi = grid.pairs_within(query_uv, radius)
        if windowed and point_level is not None and len(pi):
            keep = np.abs(point_level[pi] - query_level[qi]) <= level_window
            qi, pi = qi[keep], pi[keep]
    if point_allowed is not None and len(pi):
        keep = point_allowed[pi]
        qi, pi = qi[keep], pi[keep]
    dist = hamming(query_desc[qi], point_desc[pi])
    return best_matches(qi, pi, dist, max_dist, ratio)


def rotation_consistent(angle_a: np.ndarray, angle_b: np.ndarray, bins: int = 30, keep: int = 3) -> np.ndarray:
    """Mask ``(N,)`` of matches whose keypoint rotation change (degrees) falls in the ``keep`` fullest of
    ``bins`` histogram bins; a bin less than a tenth as full as the fullest is dropped too."""
    if len(angle_a) == 0:
        return np.zeros(0, dtype=bool)
    diff = np.mod(np.asarray(angle_b, float) - np.asarray(angle_a, float), 360.0)
    b = np.minimum((diff * bins / 360.0).astype(int), bins - 1)
    counts = np.bincount(b, minlength=bins)
    order = np.argsort(-counts, kind="stable")[:keep]
    good = order[counts[order] >= 0.1 * counts[order[0]]]
    return np.isin(b, good)


def match_brute_force(
    desc_a: np.ndarray, desc_b: np.ndarray, max_dist: int, ratio: float
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Mutual one-to-one matches of all descriptors ``a`` against ``b`` with a ratio test."""
    d = hamming_matrix(desc_a, desc_b)
    if d.size == 0 or d.shape[1] < 2:
        e = np.zeros(0, np.int64)
        return e, e, np.zeros(0, np.int32)
    part = np.partition(d, 1, axis=1)
    best_b = d.argmin(axis=1)
    best = part[:, 0]
    ok = (best <= max_dist) & (best < ratio * part[:, 1])
    best_a_for_b = d.argmin(axis=0)
    ia = np.flatnonzero(ok & (best_a_for_b[best_b] == np.arange(len(desc_a))))
    return ia, best_b[ia], best[ia]


def mutual_best_pairs(
    qi: np.ndarray, pi: np.ndarray, dist: np.ndarray, max_dist: int, ratio: float, no_match: int = 256
) -> tuple[np.ndarray, np.ndarray]:
    """Mutual best matches among candidate pairs ``(qi, pi)`` ``(C,)`` with descriptor distances ``dist``.

    The sparse form of a masked distance matrix whose other entries are ``no_match``: a query keeps its best
    point (ties: the lowest index) when the distance is <= ``max_dist`` and below ``ratio`` times its second
    best (``no_match`` when it has one candidate), and that point's best query (ties: the lowest index) is the
    query itself. Returns ``(query indices, point indices)``, sorted by query.
    """
    # a pair this far can neither pass nor fail another pair's ratio test, nor beat a passing pair: dropped
    near = dist < np.ceil(max_dist / ratio)
    qi, pi, dist = qi[near], pi[near], dist[near]
    if len(qi) == 0:
        e = np.zeros(0, np.int64)
        return e, e
    # sort orders as one int64 key each: a stable argsort is several times faster than np.lexsort, and the pairs
    # are unique, so the orders are the same
    n_q, n_p = int(qi.max()) + 1, int(pi.max()) + 1
    q64, p64 = qi.astype(np.int64), pi.astype(np.int64)
    order = np.argsort((q64 * HAMMING_SPAN + dist) * n_p + p64, kind="stable")  # by query, distance, point
    q, p, d = qi[order], pi[order], dist[order]
    at = _run_heads(q)
    ok = (d[at] <= max_dist) & (d[at] < ratio * _second_of_run(at, d, no_match))
    order = np.argsort((p64 * HAMMING_SPAN + dist) * n_q + q64, kind="stable")  # by point, distance, query
    pq, pp = qi[order], pi[order]
    head = _run_heads(pp)
    back = np.full(int(pp[-1]) + 1, -1, dtype=np.int64)  # each point's best query
    back[pp[head]] = pq[head]
    best_q, best_p = q[at][ok], p[at][ok]
    mutual = back[best_p] == best_q
    return best_q[mutual], best_p[mutual]
