"""The vocabulary tree: training recovers planted centres, transform, BoW vectors, the L1 score, files."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from vslam.bow import BowVector, Vocabulary, VocabularyError, default_vocabulary, l1_score, load_any
from vslam.bow.dbow2 import write_dbow2_text
from vslam.bow.train import build_tree, train_vocabulary


def planted(k: int = 4, per: int = 150, flip: float = 0.06, seed: int = 1) -> tuple[np.ndarray, np.ndarray,
                                                                                     np.ndarray]:
    """``(centres (k, 32), descriptors (k * per, 32), cluster of each)``: random bit flips around k centres."""
    rng = np.random.default_rng(seed)
    centres = rng.integers(0, 256, (k, 32), dtype=np.uint8)
    bits = np.repeat(np.unpackbits(centres, axis=1), per, axis=0)
    noisy = np.packbits(bits ^ (rng.random(bits.shape) < flip), axis=1)
    return centres, noisy, np.repeat(np.arange(k), per)


def hamming(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    return np.unpackbits(a ^ b, axis=-1).sum(axis=-1)


@pytest.fixture(scope="module")
def trained() -> tuple[Vocabulary, np.ndarray, np.ndarray, np.ndarray]:
    centres, x, label = planted()
    vocab = train_vocabulary(x, np.arange(len(x)) // 15, k=4, depth=3, seed=0)
    return vocab, centres, x, label


def test_training_recovers_planted_centres(trained) -> None:
    vocab, centres, _, _ = trained
    first = vocab.descriptors[vocab.node_depth == 1]
    assert len(first) == 4
    # each planted centre is exactly one first-level node (majority of 150 copies with 6 % flips is the centre)
    assert sorted(hamming(first[:, None], centres[None]).argmin(axis=0).tolist()) == [0, 1, 2, 3]
    assert hamming(first[:, None], centres[None]).min(axis=1).max() == 0


def test_transform_sends_noisy_copies_of_a_centre_to_its_branch(trained) -> None:
    vocab, centres, x, label = trained
    words, nodes = vocab.transform(x, direct_level=1)
    assert words.dtype == np.int32 and nodes.dtype == np.int32 and words.shape == (len(x),)
    for c in range(4):
        assert len(set(nodes[label == c].tolist())) == 1  # one first-level node per planted cluster
    assert len(set(nodes.tolist())) == 4
    centre_words, _ = vocab.transform(centres)
    rng = np.random.default_rng(5)
    for c in range(4):  # copies with 2 flipped bits reach the centre's word
        bits = np.repeat(np.unpackbits(centres[c : c + 1], axis=1), 10, axis=0)
        for row in bits:
            row[rng.choice(256, 2, replace=False)] ^= 1
        w, _ = vocab.transform(np.packbits(bits, axis=1))
        assert np.mean(w == centre_words[c]) >= 0.8


def test_transform_matches_a_brute_force_descent(trained) -> None:
    vocab, _, _, _ = trained
    q = np.random.default_rng(3).integers(0, 256, (50, 32), dtype=np.uint8)
    words, nodes = vocab.transform(q, direct_level=2)
    for i in range(len(q)):
        node, path = 0, []
        while vocab.children[node, 0] >= 0:
            kids = vocab.children[node][vocab.children[node] >= 0]
            node = int(kids[np.argmin(hamming(vocab.descriptors[kids], q[i]))])
            path.append(node)
        assert words[i] == vocab.node_word[node]
        assert nodes[i] == path[min(2, len(path)) - 1]


def test_small_nodes_get_one_leaf_per_distinct_descriptor() -> None:
    x = np.random.default_rng(0).integers(0, 256, (7, 32), dtype=np.uint8)
    desc, parents, _ = build_tree(np.concatenate([x, x[:2]]), k=10, depth=6)
    assert len(parents) == 8 and np.all(parents[1:] == 0)  # 7 distinct descriptors -> 7 leaves under the root
    assert sorted(map(bytes, desc[1:])) == sorted(map(bytes, x))


def test_training_is_deterministic() -> None:
    _, x, _ = planted(k=6, per=60, flip=0.2)
    ids = np.arange(len(x)) // 10
    a = train_vocabulary(x, ids, k=3, depth=4, seed=7)
    b = train_vocabulary(x, ids, k=3, depth=4, seed=7)
    assert np.array_equal(a.descriptors, b.descriptors) and np.array_equal(a.parents, b.parents)
    assert np.array_equal(a.idf, b.idf)


def test_idf_is_log_of_documents_over_documents_with_the_word(trained) -> None:
    vocab, _, x, _ = trained
    docs = np.arange(len(x)) // 15
    words, _ = vocab.transform(x)
    w = int(np.bincount(words).argmax())
    assert vocab.idf[w] == pytest.approx(np.log(40 / len(set(docs[words == w].tolist()))))


def test_bow_vector_is_sorted_and_normalized(trained) -> None:
    vocab, _, x, _ = trained
    v = vocab.bow_vector(x[:100])
    assert v.words.dtype == np.int32 and np.all(np.diff(v.words) > 0)
    assert v.weights.sum() == pytest.approx(1.0) and np.all(v.weights > 0)
    assert vocab.score(v, v) == pytest.approx(1.0)
    assert len(vocab.bow_vector(np.zeros((0, 32), np.uint8))) == 0


def bow(words: list[int], weights: list[float]) -> BowVector:
    order = np.argsort(words)
    w = np.asarray(weights, float)[order]
    return BowVector(np.asarray(words, np.int32)[order], w / w.sum())


def test_score_known_answers() -> None:
    a = bow([1, 2, 3], [1, 1, 2])
    assert l1_score(a, a) == pytest.approx(1.0)
    assert l1_score(a, bow([4, 5], [1, 1])) == 0.0
    # a = (.25, .25, .5, 0), b = (0, .5, .5, ... ) on words 1,2,3 and 7: 1 - 0.5 * (.25 + .25 + 0 + 0)... by hand
    b = bow([2, 3], [1, 1])
    assert l1_score(a, b) == pytest.approx(1 - 0.5 * (0.25 + 0.25 + 0.0))
    assert l1_score(a, BowVector(np.zeros(0, np.int32), np.zeros(0))) == 0.0


@settings(max_examples=60, deadline=None)
@given(st.dictionaries(st.integers(0, 40), st.floats(0.01, 10), min_size=1, max_size=15),
       st.dictionaries(st.integers(0, 40), st.floats(0.01, 10), min_size=1, max_size=15))
def test_score_is_symmetric_and_bounded(da: dict[int, float], db: dict[int, float]) -> None:
    a, b = bow(list(da), list(da.values())), bow(list(db), list(db.values()))
    s = l1_score(a, b)
    assert 0.0 <= s <= 1.0
    assert s == pytest.approx(l1_score(b, a))
    dense_a, dense_b = np.zeros(41), np.zeros(41)
    dense_a[a.words], dense_b[b.words] = a.weights, b.weights
    assert s == pytest.approx(1 - 0.5 * np.abs(dense_a - dense_b).sum(), abs=1e-12)


def test_npz_round_trip_is_identical(trained, tmp_path: Path) -> None:
    vocab = trained[0]
    path = tmp_path / "v.npz"
    vocab.save(path)
    back = Vocabulary.load(path)
    for name in ("descriptors", "parents", "children", "node_depth", "node_word", "word_node", "idf"):
        assert np.array_equal(getattr(vocab, name), getattr(back, name)), name
    assert (back.k, back.depth, back.provenance) == (vocab.k, vocab.depth, vocab.provenance)
    assert load_any(path).n_words == vocab.n_words


def test_bad_npz_files(tmp_path: Path) -> None:
    trunc = tmp_path / "t.npz"
    trunc.write_bytes(b"PK\x03\x04garbage")
    with pytest.raises(VocabularyError, match="t.npz"):
        Vocabulary.load(trunc)
    other = tmp_path / "o.npz"
    np.savez(other, descriptors=np.zeros((3, 64), np.uint8), format_version=1, k=2, depth=1,
             parents=np.array([-1, 0, 0]), idf=np.ones(2))
    with pytest.raises(VocabularyError, match=r"o.npz: descriptors of shape \(3, 64\)"):
        load_any(other)
    with pytest.raises(VocabularyError, match="no such file"):
        load_any(tmp_path / "missing.npz")


def _node(parent: int, leaf: int, first: int, rest: int, last: int, weight: str) -> str:
    return " ".join(map(str, [parent, leaf, first] + [rest] * 30 + [last])) + " " + weight


TINY = "\n".join([
    "2 2 0 0",
    _node(0, 0, 0, 0, 0, "0"),  # node 1: inner, children 3 and 4
    _node(0, 1, 255, 255, 255, "0.5"),  # node 2: word 0
    _node(1, 1, 0, 0, 1, "1.25"),  # node 3: word 1
    _node(1, 1, 15, 0, 0, "2"),  # node 4: word 2
]) + "\n"


def test_dbow2_text_tiny_vocabulary(tmp_path: Path) -> None:
    path = tmp_path / "tiny.txt"
    path.write_text(TINY)
    v = load_any(path)
    assert (v.k, v.depth, v.n_nodes, v.n_words) == (2, 2, 5, 3)
    assert v.parents.tolist() == [-1, 0, 0, 1, 1]
    assert v.children.tolist() == [[1, 2], [3, 4], [-1, -1], [-1, -1], [-1, -1]]
    assert v.word_node.tolist() == [2, 3, 4] and v.idf.tolist() == [0.5, 1.25, 2.0]
    q = np.zeros((3, 32), np.uint8)
    q[1, :] = 255
    q[2, 0] = 7  # 3 bits from node 3 (~0), 1 from node 4 (15)
    words, nodes = v.transform(q, direct_level=1)
    assert words.tolist() == [1, 0, 2] and nodes.tolist() == [1, 2, 1]
    out = tmp_path / "again.txt"
    write_dbow2_text(v, out)
    back = Vocabulary.load_dbow2_text(out)
    assert np.array_equal(back.descriptors, v.descriptors) and np.array_equal(back.idf, v.idf)
    assert np.array_equal(back.parents, v.parents)


@pytest.mark.parametrize("header, message", [
    ("2 2 1 0", r"bad.txt:1: scoring 1 \(L2_NORM\) is not supported"),
    ("2 2 0 3", r"bad.txt:1: weighting 3 \(BINARY\) is not supported"),
    ("2 2 0", r"bad.txt:1: header must be"),
    ("hello world", r"bad.txt:1: header must be"),
])
def test_dbow2_text_bad_header(tmp_path: Path, header: str, message: str) -> None:
    path = tmp_path / "bad.txt"
    path.write_text(header + "\n" + TINY.split("\n", 1)[1])
    with pytest.raises(ValueError, match=message):
        Vocabulary.load_dbow2_text(path)


@pytest.mark.parametrize("line, replacement, message", [
    (3, "0 1 255 255", r"bad.txt:3: expected 35 numbers"),
    (4, TINY.splitlines()[3].replace("1 1 0", "1 1 x", 1), r"bad.txt:4: not a number"),
    (5, TINY.splitlines()[4].replace("1 1 15", "7 1 15", 1), r"bad.txt:5: parent 7 must be a node before"),
    (4, TINY.splitlines()[3].replace("1 1 0", "1 1 300", 1), r"bad.txt:4: descriptor bytes"),
    (2, TINY.splitlines()[1].replace("0 0 0", "0 1 0", 1), r"bad.txt:2: is_leaf does not match"),
])
def test_dbow2_text_bad_line(tmp_path: Path, line: int, replacement: str, message: str) -> None:
    lines = TINY.splitlines()
    lines[line - 1] = replacement
    path = tmp_path / "bad.txt"
    path.write_text("\n".join(lines) + "\n")
    with pytest.raises(VocabularyError, match=message):
        Vocabulary.load_dbow2_text(path)


def test_default_vocabulary_loads_with_documented_shape() -> None:
    v = default_vocabulary()
    assert (v.k, v.depth) == (10, 6)
    assert v.n_words > 100_000 and "TUM" in v.provenance and "CC BY 4.0" in v.provenance
    assert default_vocabulary() is v
    d = np.random.default_rng(0).integers(0, 256, (500, 32), dtype=np.uint8)
    words, _ = v.transform(d)
    assert words.min() >= 0 and words.max() < v.n_words
