"""Place recognition, teddy forward then backward (a small version of issue 11's acceptance): the keyframe
database's top 3 candidates hold a keyframe within 0.1 m of the query's true place."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from vslam.bow import default_vocabulary
from vslam.bow.place_recognition import evaluate_place_recognition, forward_backward, tum_frames
from vslam.bow.train import extract_descriptors
from vslam.bow.vocabulary import BowVector

SAMPLE = Path(__file__).resolve().parents[1] / "datasets" / "tum_fr3_teddy_sample"


@pytest.fixture(scope="module")
def sample() -> tuple[list[BowVector], np.ndarray]:
    """BoW vectors of the 100 sample frames' SLAM features and their true camera centres."""
    frames = tum_frames(SAMPLE)
    vocab = default_vocabulary()
    bows = []
    for d in extract_descriptors(frames.paths):
        assert d is not None
        bows.append(vocab.bow_vector(d))
    return bows, frames.positions


def test_forward_then_backward_keyframes() -> None:
    forward, backward = forward_backward(20, 6)
    assert forward == [0, 6, 12, 18] and backward == [15, 9, 3]
    assert not set(forward) & set(backward)


def test_backward_keyframes_find_their_place(sample: tuple[list[BowVector], np.ndarray]) -> None:
    bows, positions = sample
    r = evaluate_place_recognition(bows, positions, every=6, top=3, radius=0.1)
    assert len(r.keyframes) >= 15 and len(r.queries) >= 15 and r.answerable == len(r.queries)
    assert all(len(q.candidates) <= 3 for q in r.queries)
    assert r.rate >= 0.9  # the acceptance figure
    assert r.chance < 0.5  # candidates at random would not get there
    for q in r.queries:  # found means a true neighbour among the candidates
        assert q.found == any(np.linalg.norm(positions[k] - positions[q.frame]) <= 0.1 for k in q.candidates)


def test_queries_with_the_wrong_images_are_not_found(sample: tuple[list[BowVector], np.ndarray]) -> None:
    """The control: each backward keyframe queries with the image of the frame mirrored in time (98 - f, not a
    keyframe image), which shows another place except near the middle; the rate collapses."""
    bows, positions = sample
    forward, backward = forward_backward(len(bows), 6)
    swapped = list(bows)
    for f in backward:
        swapped[f] = bows[len(bows) - 2 - f]
    r = evaluate_place_recognition(swapped, positions, every=6, top=3, radius=0.1)
    assert r.rate < 0.5
