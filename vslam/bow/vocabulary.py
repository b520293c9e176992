"""A vocabulary tree of ORB descriptors: words of a bag of binary words, TF-IDF weights and the L1 score.

The tree (Nister & Stewenius, 2006; for binary descriptors Galvez-Lopez & Tardos, 2012) has branching ``k`` and
depth ``depth``; its nodes are flat arrays in breadth-first order (node 0 is the root, every parent comes before
its children, siblings are consecutive), and its words are its leaves, numbered in node order. A descriptor's
word is found by descending from the root to the child of least Hamming distance at each level
(:meth:`Vocabulary.transform`, vectorized over descriptors level by level).

Files: our own compressed ``.npz`` (:meth:`Vocabulary.save` / :meth:`Vocabulary.load`, loaded without pickle)
and the DBoW2 text format of ORB-SLAM's ``ORBvoc.txt`` (:meth:`Vocabulary.load_dbow2_text`, in
``vslam/bow/dbow2.py``); :func:`load_any` picks one by the file's content.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from vslam.errors import InputError

DESCRIPTOR_BYTES = 32
"""Bytes of an ORB descriptor (256 bits)."""
FORMAT_VERSION = 1
"""Version of the ``.npz`` layout written by :meth:`Vocabulary.save`."""
_FAR = np.uint16(1 << 15)
"""Distance given to the padding of the children table: more than any Hamming distance."""


class VocabularyError(InputError, ValueError):
    """A vocabulary file that cannot be used: one line naming the file (and line) and the problem."""


@dataclass(frozen=True)
class BowVector:
    """A bag-of-words vector: sparse, sorted by word id, TF-IDF weights L1-normalized (empty for no features)."""

    words: np.ndarray
    """``(m,)`` int32 word ids, strictly increasing."""
    weights: np.ndarray
    """``(m,)`` float64 positive weights of those words, summing to 1."""

    def __len__(self) -> int:
        return len(self.words)


def l1_score(a: BowVector, b: BowVector) -> float:
    """The L1 score ``1 - 0.5 * ||a - b||_1`` of two L1-normalized vectors, in ``[0, 1]`` (1: identical).

    Computed on the shared words only: for non-negative unit-L1 vectors ``||a - b||_1 = 2 - sum over shared words
    of (a_i + b_i - |a_i - b_i|)``, so the score is ``0.5 * sum(a_i + b_i - |a_i - b_i|)`` over them.
    """
    if len(a.words) == 0 or len(b.words) == 0:
        return 0.0
    _, ia, ib = np.intersect1d(a.words, b.words, assume_unique=True, return_indices=True)
    if len(ia) == 0:
        return 0.0
    wa, wb = a.weights[ia], b.weights[ib]
    s = 0.5 * float(np.sum(wa + wb - np.abs(wa - wb)))
    return min(1.0, max(0.0, s))


def children_from_parents(parents: np.ndarray, k: int, source: str | Path = "<vocabulary>") -> np.ndarray:
    """The ``(N, k)`` int32 children table (padded with -1, siblings in node order) of ``(N,)`` parent ids
    (``parents[0] = -1``, every other parent a smaller id)."""
    n = len(parents)
    children = np.full((n, k), -1, np.int32)
    if n <= 1:
        return children
    p = parents[1:].astype(np.int64)
    order = np.argsort(p, kind="stable")
    ps = p[order]
    slot = np.arange(n - 1) - np.searchsorted(ps, ps, side="left")
    if slot.max() >= k:
        bad = int(ps[np.argmax(slot >= k)])
        raise VocabularyError(f"node {bad} has more than k={k} children", path=source)
    children[ps, slot] = (order + 1).astype(np.int32)
    return children


def depths_from_parents(parents: np.ndarray) -> np.ndarray:
    """``(N,)`` int32 depth of each node (root 0) from ``(N,)`` parent ids with every parent before its child."""
    depth = np.zeros(len(parents), np.int32)
    if len(parents) <= 1:
        return depth
    p = parents[1:].astype(np.int64)
    for _ in range(len(parents)):
        new = depth[p] + 1
        if np.array_equal(new, depth[1:]):
            break
        depth[1:] = new
    return depth


@dataclass(frozen=True, eq=False)
class Vocabulary:
    """A vocabulary tree of ORB descriptors with TF-IDF word weights (arrays read-only, node 0 the root)."""

    k: int
    """Branching factor: most children of a node."""
    depth: int
    """Depth of the deepest leaves (the root is at depth 0); leaves may also be shallower."""
    descriptors: np.ndarray
    """``(N, 32)`` uint8 descriptor of each node (the root's is zeros and never used)."""
    parents: np.ndarray
    """``(N,)`` int32 parent of each node, -1 for the root; a parent id is always smaller than its child's."""
    children: np.ndarray
    """``(N, k)`` int32 children of each node in node order, padded with -1 (a leaf's row is all -1)."""
    node_depth: np.ndarray
    """``(N,)`` int32 depth of each node, 0 for the root."""
    node_word: np.ndarray
    """``(N,)`` int32 word id of each leaf, -1 for inner nodes; leaves are numbered 0, 1, ... in node order."""
    word_node: np.ndarray
    """``(W,)`` int32 node id of each word."""
    idf: np.ndarray
    """``(W,)`` float64 IDF weight of each word, ``log(N_docs / docs containing the word)``."""
    provenance: str = ""
    """Where the vocabulary comes from: training images, counts, seed, command, or the file it was read from."""

    def __post_init__(self) -> None:
        n = len(self.descriptors)
        if self.descriptors.ndim != 2 or self.descriptors.shape[1] != DESCRIPTOR_BYTES:
            raise ValueError(f"descriptors must be (N, {DESCRIPTOR_BYTES}), got {self.descriptors.shape}")
        if n < 2 or self.k < 2 or self.depth < 1:
            raise ValueError(f"a vocabulary needs a root, k >= 2 and depth >= 1 (got N={n}, k={self.k})")
        shapes = {"parents": (n,), "children": (n, self.k), "node_depth": (n,), "node_word": (n,),
                  "idf": self.word_node.shape}
        for name, shape in shapes.items():
            if getattr(self, name).shape != shape:
                raise ValueError(f"{name} must have shape {shape}, got {getattr(self, name).shape}")
        for name in ("descriptors", "parents", "children", "node_depth", "node_word", "word_node", "idf"):
            getattr(self, name).flags.writeable = False
        # derived lookup tables of transform(): each inner node's children and their descriptors side by side
        inner = np.flatnonzero(self.children[:, 0] >= 0)
        inner_row = np.full(n, -1, np.int32)
        inner_row[inner] = np.arange(len(inner), dtype=np.int32)
        kids = self.children[inner]
        kid_desc = np.ascontiguousarray(self.descriptors.view(np.uint64)[np.maximum(kids, 0)])
        for name, value in (("_inner_row", inner_row), ("_kids", kids), ("_kid_desc", kid_desc)):
            value.flags.writeable = False
            object.__setattr__(self, name, value)

    @staticmethod
    def from_tree(k: int, depth: int, descriptors: np.ndarray, parents: np.ndarray, idf: np.ndarray,
                  provenance: str = "", source: str | Path = "<vocabulary>") -> Vocabulary:
        """A vocabulary from its tree: ``(N, 32)`` uint8 node descriptors, ``(N,)`` parent ids in breadth-first
        order (root first, -1), ``(W,)`` IDF weights of the leaves in node order. Raises
        :class:`VocabularyError` for an inconsistent tree."""
        descriptors = np.ascontiguousarray(descriptors, np.uint8)
        parents = np.asarray(parents, np.int32)
        n = len(parents)
        if n < 2:
            raise VocabularyError("the tree has no node besides the root", path=source)
        if parents[0] != -1 or np.any(parents[1:] < 0) or np.any(parents[1:] >= np.arange(1, n)):
            raise VocabularyError("parent ids must be -1 for the root and smaller than their child's", path=source)
        children = children_from_parents(parents, k, source)
        node_depth = depths_from_parents(parents)
        if node_depth.max(initial=0) > depth:
            raise VocabularyError(f"nodes deeper than the header's depth {depth}", path=source)
        is_leaf = children[:, 0] < 0
        word_node = np.flatnonzero(is_leaf).astype(np.int32)
        idf = np.asarray(idf, np.float64)
        if len(idf) != len(word_node):
            raise VocabularyError(f"{len(idf)} word weights for {len(word_node)} leaves", path=source)
        node_word = np.full(n, -1, np.int32)
        node_word[word_node] = np.arange(len(word_node), dtype=np.int32)
        return Vocabulary(k, depth, descriptors, parents, children, node_depth, node_word, word_node, idf,
                          provenance)

    # ------------------------------------------------------------------ sizes
    @property
    def n_nodes(self) -> int:
        """Nodes, the root included."""
        return len(self.parents)

    @property
    def n_words(self) -> int:
        """Words (leaves)."""
        return len(self.word_node)

    # ------------------------------------------------------------------ lookup
    def transform(self, descriptors: np.ndarray, direct_level: int = 2) -> tuple[np.ndarray, np.ndarray]:
        """The word of each descriptor and its node at depth ``direct_level``.

        ``descriptors`` ``(n, 32)`` uint8. Returns ``(word_ids (n,) int32, nodes (n,) int32)``: ``nodes`` is the
        node at depth ``direct_level`` on the descriptor's path (the leaf itself where the path ends shallower),
        ORB-SLAM's direct index (``levelsup`` = 4 on a depth-6 tree is ``direct_level`` = 2). Each level is one
        vectorized step: the children's descriptors ``(n, k, 32)`` are XOR-ed with the queries, popcounted and
        the least distance taken (padding -1 children are never taken). 2000 descriptors take about 2-3 ms on
        the default vocabulary (``docs/vocabulary.md``).
        """
        d = np.ascontiguousarray(descriptors, np.uint8)
        if d.ndim != 2 or d.shape[1] != DESCRIPTOR_BYTES:
            raise ValueError(f"descriptors must be (n, {DESCRIPTOR_BYTES}) uint8, got {d.shape}")
        n = len(d)
        node = np.zeros(n, np.int32)
        direct = np.zeros(n, np.int32)
        if n == 0:
            return node, direct
        q = d.view(np.uint64)  # (n, 4): a descriptor as four 64-bit words
        inner_row: np.ndarray = self._inner_row  # type: ignore[attr-defined]  # (N,) row in the tables, -1: leaf
        kid_table: np.ndarray = self._kids  # type: ignore[attr-defined]  # (inner, k) children ids
        kid_desc: np.ndarray = self._kid_desc  # type: ignore[attr-defined]  # (inner, k, 4) their descriptors
        active: np.ndarray | None = None  # rows still descending (None: all of them)
        qa = q
        for level in range(1, self.depth + 1):
            r = np.take(inner_row, node if active is None else node[active])  # (a,)
            inner = r >= 0
            if not inner.all():
                active = np.flatnonzero(inner) if active is None else active[inner]
                if len(active) == 0:
                    break
                r = r[inner]
                qa = np.take(q, active, axis=0)
            x = np.take(kid_desc, r, axis=0)  # (a, k, 4)
            kids = np.take(kid_table, r, axis=0)  # (a, k)
            x ^= np.repeat(qa[:, None, :], self.k, axis=1)
            c = np.bitwise_count(x)  # (a, k, 4) uint8, each at most 64
            dist = np.add(c[..., 0], c[..., 1], dtype=np.uint16)  # (a, k), at most 256
            dist += c[..., 2]
            dist += c[..., 3]
            dist[kids < 0] = _FAR
            best = np.take_along_axis(kids, np.argmin(dist, axis=1)[:, None], axis=1)[:, 0]
            if active is None:
                node = best
            else:
                node[active] = best
            if level == direct_level:
                direct = node.copy()
        if direct_level > 0:
            shallow = self.node_depth[node] < direct_level
            direct[shallow] = node[shallow]
        return self.node_word[node], direct

    def bow_vector(self, descriptors: np.ndarray) -> BowVector:
        """The TF-IDF bag-of-words vector of one image's ``(n, 32)`` uint8 descriptors: each feature adds its
        word's IDF weight, words of zero weight are dropped, and the weights are L1-normalized."""
        words, _ = self.transform(descriptors)
        return self.bow_from_words(words)

    def bow_from_words(self, words: np.ndarray) -> BowVector:
        """The :class:`BowVector` of ``(n,)`` word ids (one per feature, as :meth:`transform` returns them)."""
        words = np.asarray(words)
        words = words[words >= 0]
        ids, counts = np.unique(words, return_counts=True)
        w = counts * self.idf[ids]
        keep = w > 0
        ids, w = ids[keep].astype(np.int32), w[keep]
        total = w.sum()
        return BowVector(ids, w / total if total > 0 else w)

    @staticmethod
    def score(a: BowVector, b: BowVector) -> float:
        """The L1 score of two vectors, in ``[0, 1]`` (:func:`l1_score`)."""
        return l1_score(a, b)

    # ------------------------------------------------------------------ files
    def save(self, path: str | Path) -> None:
        """Write the vocabulary as a compressed ``.npz`` (the tree as parent ids; no pickle)."""
        with open(path, "wb") as f:
            np.savez_compressed(
                f, format_version=np.int32(FORMAT_VERSION), kind=np.str_("vslam-bow-vocabulary"),
                k=np.int32(self.k), depth=np.int32(self.depth), provenance=np.str_(self.provenance),
                descriptors=self.descriptors, parents=self.parents, idf=self.idf)

    @staticmethod
    def load(path: str | Path) -> Vocabulary:
        """Read a vocabulary written by :meth:`save`; :class:`VocabularyError` (one line) for a bad file."""
        path = Path(path)
        try:
            with np.load(path, allow_pickle=False) as z:
                data = {name: z[name] for name in z.files}
        except FileNotFoundError:
            raise VocabularyError("no such file", path=path) from None
        except (OSError, ValueError, EOFError) as exc:
            raise VocabularyError(f"not a vocabulary .npz file ({str(exc).splitlines()[0]})", path=path) from None
        except Exception as exc:  # zipfile.BadZipFile and friends of a truncated file
            raise VocabularyError(f"corrupt .npz file ({type(exc).__name__})", path=path) from None
        missing = {"format_version", "k", "depth", "descriptors", "parents", "idf"} - set(data)
        if missing:
            raise VocabularyError(f"not a vslam vocabulary (missing {', '.join(sorted(missing))})", path=path)
        version = int(data["format_version"])
        if version != FORMAT_VERSION:
            raise VocabularyError(f"format version {version}, this vslam reads {FORMAT_VERSION}", path=path)
        desc = data["descriptors"]
        if desc.ndim != 2 or desc.shape[1] != DESCRIPTOR_BYTES or desc.dtype != np.uint8:
            raise VocabularyError(f"descriptors of shape {desc.shape} {desc.dtype}, expected (N, 32) uint8 "
                                  "(ORB)", path=path)
        if len(data["parents"]) != len(desc):
            raise VocabularyError(f"{len(data['parents'])} parents for {len(desc)} nodes", path=path)
        provenance = str(data.get("provenance", ""))
        return Vocabulary.from_tree(int(data["k"]), int(data["depth"]), desc, data["parents"], data["idf"],
                                    provenance, source=path)

    @staticmethod
    def load_dbow2_text(path: str | Path) -> Vocabulary:
        """Read a DBoW2 text vocabulary (ORB-SLAM's ``ORBvoc.txt``): TF-IDF weighting and L1 scoring only
        (``vslam/bow/dbow2.py``)."""
        from vslam.bow.dbow2 import read_dbow2_text

        return read_dbow2_text(path)


def load_any(path: str | Path) -> Vocabulary:
    """A vocabulary from a ``.npz`` written by :meth:`Vocabulary.save` or a DBoW2 text file, told apart by the
    file's first bytes (a zip archive or text)."""
    path = Path(path)
    try:
        with open(path, "rb") as f:
            head = f.read(4)
    except FileNotFoundError:
        raise VocabularyError("no such file", path=path) from None
    except OSError as exc:
        raise VocabularyError(f"cannot read: {exc.strerror}", path=path) from None
    if head.startswith(b"PK"):
        return Vocabulary.load(path)
    if path.suffix == ".npz":
        raise VocabularyError("not a .npz archive (truncated or another format)", path=path)
    return Vocabulary.load_dbow2_text(path)
