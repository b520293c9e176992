"""The keyframe database: the planted similar keyframe ranks first; excluded and removed ones never come back."""

from __future__ import annotations

import numpy as np
import pytest

from vslam.bow import BowVector, KeyframeDatabase, l1_score


def random_bow(rng: np.random.Generator, n_words: int = 1000, size: int = 60) -> BowVector:
    words = np.sort(rng.choice(n_words, size, replace=False)).astype(np.int32)
    w = rng.random(size) + 0.1
    return BowVector(words, w / w.sum())


def perturbed(rng: np.random.Generator, bow: BowVector, keep: int) -> BowVector:
    """A vector sharing ``keep`` of ``bow``'s words (weights jittered), the rest new words above 1000."""
    kept = rng.choice(len(bow), keep, replace=False)
    new = 1000 + rng.choice(1000, len(bow) - keep, replace=False)
    words = np.concatenate([bow.words[kept], new]).astype(np.int32)
    w = np.concatenate([bow.weights[kept] * (1 + 0.1 * rng.random(keep)), rng.random(len(new)) * 0.02])
    order = np.argsort(words)
    return BowVector(words[order], w[order] / w.sum())


@pytest.fixture
def db_and_query() -> tuple[KeyframeDatabase, BowVector]:
    rng = np.random.default_rng(0)
    db = KeyframeDatabase()
    for i in range(200):
        db.add(i, random_bow(rng))
    query = random_bow(rng)
    db.add(500, perturbed(rng, query, 45))  # the planted similar keyframe
    db.add(501, perturbed(rng, query, 30))  # a weaker one
    return db, query


def test_planted_keyframe_ranks_first(db_and_query) -> None:
    db, query = db_and_query
    result = db.query(query)
    assert result[0][0] == 500
    assert result[0][1] == pytest.approx(l1_score(query, db.vector(500)))
    scores = [s for _, s in result]
    assert scores == sorted(scores, reverse=True)
    for kf, s in result:  # the scores accumulated over the postings are the L1 scores
        assert s == pytest.approx(l1_score(query, db.vector(kf)), abs=1e-12)


def test_only_candidates_with_enough_shared_words_are_scored(db_and_query) -> None:
    db, query = db_and_query
    shared = db.shared_words(query)
    assert shared[500] == 45 and shared[501] == 30
    returned = {kf for kf, _ in db.query(query)}
    assert returned == {kf for kf, n in shared.items() if n >= 0.8 * 45}
    assert 501 not in returned  # 30 < 0.8 * 45


def test_exclude_remove_and_limits(db_and_query) -> None:
    db, query = db_and_query
    result = db.query(query, exclude={500})
    assert all(kf != 500 for kf, _ in result) and result[0][0] == 501
    db.remove(500)
    db.remove(500)  # twice is fine
    assert 500 not in db and len(db) == 201
    assert all(kf != 500 for kf, _ in db.query(query))
    assert db.query(query, exclude={501})[0][0] != 501
    assert len(db.query(query, max_results=1)) == 1
    assert db.query(query, min_score=1.01) == []
    for kf in db.keyframes():
        db.remove(kf)
    assert db.query(query) == [] and db.n_postings == 0


def test_adding_again_replaces(db_and_query) -> None:
    db, query = db_and_query
    db.add(7, query)
    db.add(7, query)
    assert db.query(query, max_results=1) == [(7, pytest.approx(1.0))]
    assert db.shared_words(query)[7] == len(query)


def test_ratio_zero_ranks_every_sharing_keyframe_but_never_excluded_or_removed_ones(db_and_query) -> None:
    db, query = db_and_query
    db.min_common_ratio = 0.0  # an offline search (vslam revisits) ranks all keyframes sharing a word
    db.remove(3)  # a free slot must not come back as keyframe -1
    shared = db.shared_words(query, exclude={500})
    result = db.query(query, exclude={500})
    assert {kf for kf, _ in result} == set(shared) and 500 not in shared and 3 not in shared
    assert len(result) > len(db.query(query, exclude={500, 501})) and all(kf >= 0 for kf, _ in result)


def test_many_adds_and_removes_match_a_brute_force_search() -> None:
    """Blocks that grow, move and get compacted, slots reused: every query equals the definition (shared words
    by set intersection, scores by l1_score, the 0.8 rule) over the keyframes held at that moment."""
    rng = np.random.default_rng(5)
    db = KeyframeDatabase()
    held: dict[int, BowVector] = {}
    next_id = 0
    for step in range(600):
        if held and rng.random() < 0.4:
            kf = int(rng.choice(list(held)))
            db.remove(kf)
            del held[kf]
        else:
            bow = random_bow(rng, n_words=300 if step % 2 else 3000, size=int(rng.integers(1, 80)))
            kf = int(rng.choice(list(held))) if held and rng.random() < 0.1 else next_id  # sometimes replace
            next_id += kf == next_id
            db.add(kf, bow)
            held[kf] = bow
        if step % 25 == 0 or step == 599:
            query = random_bow(rng, n_words=300, size=50)
            exclude = set(list(held)[:3])
            shared = {k: len(np.intersect1d(v.words, query.words)) for k, v in held.items() if k not in exclude}
            shared = {k: n for k, n in shared.items() if n}
            assert db.shared_words(query, exclude=exclude) == shared
            most = max(shared.values(), default=0)
            expected = sorted(((k, l1_score(query, held[k])) for k, n in shared.items() if n >= 0.8 * most),
                              key=lambda item: (-item[1], item[0]))
            got = db.query(query, exclude=exclude)
            assert [k for k, _ in got] == [k for k, _ in expected]
            assert [s for _, s in got] == pytest.approx([s for _, s in expected], abs=1e-12)
    assert len(db) == len(held) and db.n_postings == sum(len(v) for v in held.values())
