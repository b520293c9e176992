"""Bag of binary words: the vocabulary tree of ORB descriptors, its training and the keyframe database.

:class:`Vocabulary` (``vocabulary.py``) turns descriptors into words and TF-IDF :class:`BowVector`\\ s and scores
two vectors; ``train.py`` builds one by hierarchical k-majority clustering; :class:`KeyframeDatabase`
(``database.py``) is the inverted index that finds the keyframes most like a query. :func:`default_vocabulary`
loads the vocabulary shipped in the package (``vslam/bow/data/README.md`` says what it was trained on).
"""

from __future__ import annotations

from functools import cache
from importlib import resources

from vslam.bow.database import KeyframeDatabase
from vslam.bow.vocabulary import BowVector, Vocabulary, VocabularyError, l1_score, load_any

DEFAULT_VOCABULARY = "default.npz"
"""File name of the shipped vocabulary in ``vslam/bow/data``."""


@cache
def default_vocabulary() -> Vocabulary:
    """The vocabulary shipped in the package (k=10, depth 6, trained on TUM fr3/teddy frames), loaded on the first
    call and then shared (a :class:`Vocabulary` is immutable)."""
    with resources.as_file(resources.files("vslam.bow") / "data" / DEFAULT_VOCABULARY) as path:
        return Vocabulary.load(path)


__all__ = [
    "BowVector",
    "KeyframeDatabase",
    "Vocabulary",
    "VocabularyError",
    "default_vocabulary",
    "l1_score",
    "load_any",
]
