"""The spanning tree over a map's keyframes: parent and children links, re-attached when a keyframe goes.

Part of :class:`vslam.slam.map.Map`, which is its one writer (each keyframe joins under its strongest covisible
keyframe when it is inserted); the tree ties the keyframes together for loop closing's essential graph.
"""

from __future__ import annotations

from collections.abc import Callable, Iterable, Mapping

import numpy as np


class SpanningTree:
    """Parent and children of each keyframe id (a forest while two maps are being merged, see :meth:`join`)."""

    def __init__(self) -> None:
        self.parent: dict[int, int | None] = {}
        """Keyframe id -> its parent (``None`` for the root)."""
        self.children: dict[int, set[int]] = {}
        """Keyframe id -> its children."""

    def add(self, kf_id: int) -> None:
        """A new keyframe, not attached yet (:meth:`attach`)."""
        self.children[kf_id] = set()

    def attach(self, kf_id: int, parent: int | None) -> None:
        """Give ``kf_id`` its parent (``None``: a root)."""
        self.parent[kf_id] = parent
        if parent is not None:
            self.children[parent].add(kf_id)

    def replace(self, keyframes: Iterable[int], edges: np.ndarray) -> None:
        """Replace the tree by ``edges`` ``(E, 2)`` ``(parent, child)`` over ``keyframes`` (a saved map's tree); a
        keyframe that is no edge's child is a root. Raises ``ValueError`` for an unknown keyframe, a keyframe with
        two parents, or a cycle."""
        edges = np.asarray(edges, dtype=np.int64).reshape(-1, 2)
        parent: dict[int, int | None] = dict.fromkeys(keyframes)
        for p, c in edges.tolist():
            if p not in parent or c not in parent:
                raise ValueError(f"tree edge ({p}, {c}) names a keyframe the map does not have")
            if parent[c] is not None:
                raise ValueError(f"keyframe {c} has two parents in the tree")
            parent[c] = p
        for start in parent:
            seen = {start}
            up = parent[start]
            while up is not None:
                if up in seen:
                    raise ValueError(f"the tree has a cycle through keyframe {up}")
                seen.add(up)
                up = parent[up]
        self.parent = {}
        self.children = {k: set() for k in parent}
        for k, p in parent.items():
            self.attach(k, p)

    def remove(self, kf_id: int, covisibility: Callable[[int], Mapping[int, int]]) -> None:
        """Detach ``kf_id`` from the tree, giving each of its children a new parent (``covisibility(k)``: the
        covisibility weights of keyframe ``k``).

        Starting from ``kf_id``'s parent, the orphan with the strongest covisibility edge to a keyframe already
        re-attached (or to that parent) is attached there, and becomes a candidate parent for the others; orphans
        with no edge to any candidate go to ``kf_id``'s parent. A root's orphans first elect the oldest of them
        as the new root.
        """
        parent = self.parent.pop(kf_id)
        orphans = set(self.children.pop(kf_id))
        if parent is not None:
            self.children[parent].discard(kf_id)
        elif orphans:
            parent = min(orphans)
            orphans.discard(parent)
            self.parent[parent] = None
        if parent is None:
            return
        candidates = [parent]
        while orphans:
            best: tuple[int, int, int] | None = None  # weight, child, candidate
            for child in sorted(orphans):
                cov = covisibility(child)
                for cand in candidates:
                    w = cov.get(cand, 0)
                    if w > 0 and (best is None or w > best[0]):
                        best = (w, child, cand)
            if best is None:
                break
            _, child, cand = best
            self.attach(child, cand)
            orphans.discard(child)
            candidates.append(child)
        for child in sorted(orphans):
            self.attach(child, parent)

    def take(self, other: SpanningTree) -> None:
        """Add another map's tree (its keyframes distinct from these), as a second root until :meth:`join`."""
        self.parent.update(other.parent)
        self.children.update(other.children)

    def join(self, kf_id: int, parent: int) -> None:
        """Join two trees: ``kf_id``'s tree is re-rooted at ``kf_id`` (the parent links of its path to the root
        reversed) and hung under ``parent``, a keyframe of the other. Raises ``ValueError`` when both are in one
        tree."""
        path = [kf_id]
        while (up := self.parent[path[-1]]) is not None:
            path.append(up)
        root = parent
        while (up := self.parent[root]) is not None:
            root = up
        if root == path[-1]:
            raise ValueError(f"keyframes {kf_id} and {parent} are in the same tree")
        for child, up in zip(path[:-1], path[1:], strict=True):
            self.children[up].discard(child)
            self.parent[up] = child
            self.children[child].add(up)
        self.attach(kf_id, parent)
