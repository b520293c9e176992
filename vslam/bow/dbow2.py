"""The DBoW2 text vocabulary format (ORB-SLAM's ``ORBvoc.txt``), read and written from its description.

Layout: a header line ``k L scoring weighting`` (integers; scoring 0 is L1-norm, weighting 0 is TF-IDF, DBoW2's
enumerations), then one line per node after the root, ``parent_id is_leaf d0 d1 ... d31 weight``, the 32
descriptor bytes as decimal integers. Node ids are implicit: 1, 2, ... in file order, the root is 0; leaves are
the words, numbered in file order, and their weight is the word's IDF (inner nodes write 0).

The body is parsed in one ``numpy.loadtxt`` call; only when that or a check of the values fails are the lines
scanned one by one, to name the first bad line.
"""

from __future__ import annotations

import io
import logging
from pathlib import Path

import numpy as np

from vslam.bow.vocabulary import DESCRIPTOR_BYTES, Vocabulary, VocabularyError

logger = logging.getLogger(__name__)

COLUMNS = 2 + DESCRIPTOR_BYTES + 1
"""Numbers on a node line: parent, is_leaf, 32 descriptor bytes, weight."""
SCORING = {"0": "L1_NORM", "1": "L2_NORM", "2": "CHI_SQUARE", "3": "KL", "4": "BHATTACHARYYA", "5": "DOT_PRODUCT"}
"""DBoW2's scoring types by their number in the header."""
WEIGHTING = {"0": "TF_IDF", "1": "TF", "2": "IDF", "3": "BINARY"}
"""DBoW2's weighting types by their number in the header."""


def _header(line: str, path: Path) -> tuple[int, int]:
    """``(k, L)`` of the header line; :class:`VocabularyError` unless it is ``k L 0 0`` (L1, TF-IDF)."""
    tokens = line.split()
    if len(tokens) != 4 or not all(t.lstrip("-").isdigit() for t in tokens):
        raise VocabularyError(f"header must be 'k L scoring weighting' (4 integers), got {line.strip()[:60]!r}",
                              path=path, line=1)
    k, depth, scoring, weighting = tokens
    if scoring != "0":
        name = SCORING.get(scoring, "unknown")
        raise VocabularyError(f"scoring {scoring} ({name}) is not supported, only 0 (L1_NORM)", path=path, line=1)
    if weighting != "0":
        name = WEIGHTING.get(weighting, "unknown")
        raise VocabularyError(f"weighting {weighting} ({name}) is not supported, only 0 (TF_IDF)", path=path,
                              line=1)
    if int(k) < 2 or int(depth) < 1:
        raise VocabularyError(f"k must be >= 2 and L >= 1, got k={k} L={depth}", path=path, line=1)
    return int(k), int(depth)


def _line_problem(tokens: list[str], node: int) -> str | None:
    """What is wrong with the tokens of node ``node``'s line, or None."""
    if len(tokens) != COLUMNS:
        hint = ""
        if node == 1 and len(tokens) > 3:  # the first node line: the whole file has another descriptor size
            hint = f": a vocabulary of {len(tokens) - 3}-byte descriptors? vslam's ORB descriptors have 32"
        return f"expected {COLUMNS} numbers (parent is_leaf 32 bytes weight), got {len(tokens)}{hint}"
    try:
        ints = [int(t) for t in tokens[:-1]]
        weight = float(tokens[-1])
    except ValueError:
        return "not a number"
    if not 0 <= ints[0] < node:
        return f"parent {ints[0]} must be a node before this one (0..{node - 1})"
    if ints[1] not in (0, 1):
        return f"is_leaf must be 0 or 1, got {ints[1]}"
    if not all(0 <= b <= 255 for b in ints[2:]):
        return "descriptor bytes must be integers 0..255"
    if not np.isfinite(weight) or weight < 0:
        return f"weight must be finite and non-negative, got {tokens[-1]}"
    return None


def _first_bad_line(lines: list[str], path: Path) -> VocabularyError:
    """The error naming the first bad node line (lines after the header, numbered from 2 in the file)."""
    for i, line in enumerate(lines):
        problem = _line_problem(line.split(), i + 1)
        if problem is not None:
            return VocabularyError(problem, path=path, line=i + 2)
    return VocabularyError("inconsistent node lines", path=path)


def read_dbow2_text(path: str | Path) -> Vocabulary:
    """A :class:`Vocabulary` from a DBoW2 text file; :class:`VocabularyError` (one line, naming the file and the
    line) for a foreign or malformed file or another scoring / weighting than L1 / TF-IDF."""
    path = Path(path)
    try:
        raw = path.read_bytes()
    except FileNotFoundError:
        raise VocabularyError("no such file", path=path) from None
    except OSError as exc:
        raise VocabularyError(f"cannot read: {exc.strerror}", path=path) from None
    try:
        text = raw.decode("ascii")
    except UnicodeDecodeError:
        raise VocabularyError("not a DBoW2 text vocabulary (binary data)", path=path) from None
    head, _, body = text.partition("\n")
    k, depth = _header(head, path)
    body = body.rstrip()
    if not body:
        raise VocabularyError("no node lines after the header", path=path)
    try:
        table = np.loadtxt(io.StringIO(body), dtype=np.float64, ndmin=2, comments=None)
    except ValueError:
        raise _first_bad_line(body.split("\n"), path) from None
    if table.shape[1] != COLUMNS:
        raise _first_bad_line(body.split("\n"), path)
    ints = table[:, :-1]
    n = len(table)
    ids = np.arange(1, n + 1)
    ok = (np.all(ints == np.round(ints)) and np.all((ints[:, 2:] >= 0) & (ints[:, 2:] <= 255))
          and np.all((ints[:, 0] >= 0) & (ints[:, 0] < ids)) and np.all((ints[:, 1] == 0) | (ints[:, 1] == 1))
          and np.all(np.isfinite(table[:, -1]) & (table[:, -1] >= 0)))
    if not ok:
        raise _first_bad_line(body.split("\n"), path)
    parents = np.concatenate([[-1], ints[:, 0]]).astype(np.int32)
    descriptors = np.zeros((n + 1, DESCRIPTOR_BYTES), np.uint8)
    descriptors[1:] = ints[:, 2:].astype(np.uint8)
    leaf_flag = ints[:, 1] == 1
    has_children = np.zeros(n + 1, bool)
    has_children[parents[1:]] = True
    wrong = np.flatnonzero(has_children[1:] == leaf_flag)
    if len(wrong):
        node = int(wrong[0]) + 1
        if not has_children[node] and np.all(~has_children[node:]):  # inner nodes without children at the end
            raise VocabularyError(f"is_leaf 0 but no children for node {node} and after: truncated file?",
                                  path=path, line=node + 1)
        raise VocabularyError("is_leaf does not match the children of the node", path=path, line=node + 1)
    vocab = Vocabulary.from_tree(k, depth, descriptors, parents, table[leaf_flag, -1],
                                 provenance=f"DBoW2 text {path.name}", source=path)
    logger.info("read DBoW2 vocabulary %s: k=%d L=%d, %d nodes, %d words", path, k, depth, n, vocab.n_words)
    return vocab


def write_dbow2_text(vocab: Vocabulary, path: str | Path) -> None:
    """Write ``vocab`` in the DBoW2 text format (L1 scoring, TF-IDF weighting), readable by ORB-SLAM."""
    n = vocab.n_nodes - 1
    weight = np.zeros(n)
    leaf = vocab.node_word[1:] >= 0
    weight[leaf] = vocab.idf[vocab.node_word[1:][leaf]]
    table = np.column_stack([vocab.parents[1:], leaf.astype(np.int32), vocab.descriptors[1:]]).astype(np.int64)
    with open(path, "w", encoding="ascii") as f:
        f.write(f"{vocab.k} {vocab.depth} 0 0\n")
        lines = [" ".join(map(str, row)) + f" {w!r}" for row, w in zip(table.tolist(), weight.tolist(), strict=True)]
        f.write("\n".join(lines))
        f.write("\n")
