"""``vslam revisits IMAGES``: the pairs of images that show the same place, without running the tracker.

For an image folder (ordered or not) every image's ORB features (the SLAM's extractor, ``vslam/slam/features.py``)
become a bag-of-words vector (the default vocabulary or ``--vocabulary``); each image queries a
:class:`~vslam.bow.database.KeyframeDatabase` of all the images for its ``candidates`` best others, and every
candidate pair is verified by geometry:

1. **Putative matches**: nearest neighbours under Hamming distance that pass Lowe's ratio test (0.8) and are at
   most 64 bits apart (random ORB descriptors are 128 +- 8 bits apart), one to one.
2. **Model**: OpenCV's USAC (GC-RANSAC with local optimization; deterministic) at the median of the matches'
   thresholds: an essential matrix when the camera is known (``--camera``; the keypoints are undistorted
   first), a fundamental matrix otherwise. Either is used as a fundamental matrix in (undistorted) pixels,
   ``F = K^-T E K^-1``. (pycolmap's LO-RANSAC gave the same inliers 3-10 times slower.)
3. **Inliers**: a match whose two keypoints both lie within ``t_i`` of their epipolar lines,
   ``t_i = sqrt(chi2_1(0.95)) * sigma_px * scale_factor ** octave`` (1.96 px at octave 0, the coarser octave of
   the two: the keypoint noise grows with the pyramid level as the SLAM assumes).
4. **Enough inliers** (a contrario, Moisan & Stival 2004): under the null hypothesis that the matches are
   chance pairings, a keypoint falls in the band of half-width ``t_i`` around a line with probability at most
   ``p_i = 2 t_i D / (W H)`` (``D`` the image diagonal, the longest chord). A hypothesis is fixed by ``s`` matches
   (7 for F, 5 for E, up to 3 and 10 solutions), which are inliers by construction, so the expected number of
   chance models with ``k`` inliers among all the pairs tested is at most
   ``NFA(k) = n_pairs * solutions * C(n, s) * P[Binomial(n - s, mean p_i) >= k - s]`` (the mean bounds the tail
   of the true Poisson-binomial count, Hoeffding 1956). A pair is confirmed when its inliers reach the least
   ``k`` with ``NFA(k) <= 0.01``: for 640x480 images, 1,000 pairs tested and octave-0 thresholds, 24 inliers of
   100 matches, 31 of 200, 41 of 400 for F (21, 27, 36 for E) (:func:`min_inliers`). The bound assumes chance
   pairings spread over the image; repeated texture that matches consistently is not covered by it.

Adjacent frames of a video show the same place and are reported like any other pair; ``min_gap`` leaves out the
pairs whose indices differ by ``min_gap`` or less, so that only revisits remain.
"""

from __future__ import annotations

import argparse
import json
import logging
import math
import sys
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

from vslam.bow.database import KeyframeDatabase
from vslam.bow.vocabulary import Vocabulary
from vslam.camera import Camera
from vslam.errors import InputError
from vslam.slam.features import Features

logger = logging.getLogger(__name__)

CHI2_1DOF_95 = 3.841458820694124
"""95 % quantile of the chi-square distribution with one degree of freedom (a distance to a line)."""
MODELS: dict[str, tuple[int, int]] = {"essential": (5, 10), "fundamental": (7, 3)}
"""Model -> (matches of a minimal sample, most solutions of one sample)."""
RANSAC_CONFIDENCE = 0.999
"""Confidence at which the robust estimation stops sampling."""
RANSAC_MAX_ITERATIONS = 10_000
"""Most samples of the robust estimation: finds a model of 25 % inliers (E) at the confidence."""


@dataclass(frozen=True)
class RevisitOptions:
    """How candidate pairs are found and verified."""

    candidates: int = 10
    """Best database candidates each image takes (pairs found from both sides are verified once)."""
    min_gap: int = 0
    """Pairs ``(i, j)`` with ``|i - j| <= min_gap`` are left out (0: every pair; a video's neighbours match)."""
    min_score: float = 0.0
    """BoW candidates scoring below this are left out."""
    ratio: float = 0.8
    """Lowe's ratio: a match's distance is below this fraction of the second best one."""
    max_hamming: int = 64
    """Largest Hamming distance of a putative match, bits (of 256)."""
    sigma_px: float = 1.0
    """Keypoint position noise at pyramid level 0, pixels."""
    false_alarms: float = 0.01
    """Expected number of pairs confirmed by chance, over all the pairs tested (the a-contrario epsilon)."""


@dataclass(frozen=True)
class PairGeometry:
    """The geometric verification of one pair of images ``a``, ``b``."""

    model: str
    """``"essential"`` or ``"fundamental"``."""
    fundamental: np.ndarray | None
    """``(3, 3)`` F in (undistorted) pixels with ``x_b^T F x_a = 0``; None when no model was found."""
    matches: np.ndarray
    """``(m, 2)`` int putative matches: feature index in ``a``, in ``b``."""
    inliers: np.ndarray
    """``(m,)`` bool: both keypoints of the match within their threshold of the epipolar lines."""
    min_inliers: int
    """Inliers needed to confirm the pair (:func:`min_inliers`)."""

    @property
    def n_inliers(self) -> int:
        """Inlier matches."""
        return int(self.inliers.sum())

    @property
    def confirmed(self) -> bool:
        """Whether the pair shows the same place: enough inliers."""
        return self.fundamental is not None and self.n_inliers >= self.min_inliers


@dataclass(frozen=True)
class Revisit:
    """A confirmed pair."""

    i: int
    """Index of the first image (the smaller) in the sorted image list."""
    j: int
    """Index of the second image."""
    score: float
    """BoW L1 score of the two images, in [0, 1]."""
    inliers: int
    """Inlier matches of the verified model."""


@dataclass(frozen=True)
class RevisitResult:
    """What :func:`find_revisits` found."""

    names: tuple[str, ...]
    """The images, sorted; pairs index into this."""
    pairs: tuple[Revisit, ...]
    """Confirmed pairs, sorted by ``(i, j)``."""
    tested: int
    """Candidate pairs verified (the ``n_pairs`` of the inlier threshold)."""
    model: str
    """``"essential"`` or ``"fundamental"``."""

    def to_json(self) -> dict[str, object]:
        """``{"images": [...], "pairs": [{"i", "j", "score", "inliers"}, ...], "model", "pairs_tested"}``."""
        return {"images": list(self.names),
                "pairs": [{"i": p.i, "j": p.j, "score": round(p.score, 6), "inliers": p.inliers}
                          for p in self.pairs],
                "model": self.model, "pairs_tested": self.tested}


# ------------------------------------------------------------------------------------------------ geometry
def _log_binomial(n: int, k: int) -> float:
    return math.lgamma(n + 1) - math.lgamma(k + 1) - math.lgamma(n - k + 1)


def _log_tails(n: int, p: float) -> np.ndarray:
    """``(n + 2,)``: ``log P[Binomial(n, p) >= m]`` for ``m = 0 .. n + 1`` (the last is ``-inf``)."""
    out = np.full(n + 2, -np.inf)
    if p <= 0.0:
        out[0] = 0.0
        return out
    if p >= 1.0:
        out[: n + 1] = 0.0
        return out
    j = np.arange(n, dtype=np.float64)
    # log pmf by the ratio pmf(j + 1) / pmf(j) = (n - j) / (j + 1) * p / (1 - p)
    log_pmf = np.concatenate([[n * math.log1p(-p)],
                              n * math.log1p(-p) + np.cumsum(np.log((n - j) / (j + 1)) + math.log(p / (1 - p)))])
    out[: n + 1] = np.logaddexp.accumulate(log_pmf[::-1])[::-1]
    return out


def min_inliers(n_matches: int, p: float, model: str, n_pairs: int, false_alarms: float = 0.01) -> int:
    """The least inlier count ``k`` whose number of false alarms is at most ``false_alarms`` (module docstring):
    ``n_pairs * solutions * C(n, s) * P[Binomial(n - s, p) >= k - s] <= false_alarms``; ``n_matches + 1`` (never
    reached) when no count is enough."""
    s, solutions = MODELS[model]
    if n_matches <= s:
        return n_matches + 1
    base = math.log(max(1, n_pairs) * solutions) + _log_binomial(n_matches, s)
    nfa = base + _log_tails(n_matches - s, p)  # index m: k = s + m inliers
    ok = np.flatnonzero(nfa <= math.log(false_alarms))
    return s + int(ok[0]) if len(ok) else n_matches + 1


def chance_probability(thresholds: np.ndarray, width: int, height: int) -> np.ndarray:
    """``(m,)`` upper bound of the probability that a point uniform in a ``width x height`` image lies within each
    threshold (pixels) of a line: the band's area ``2 t D`` over the image's (``D`` the diagonal)."""
    diagonal = math.hypot(width, height)
    return np.minimum(1.0, 2.0 * np.asarray(thresholds, float) * diagonal / (width * height))


def epipolar_distances(fundamental: np.ndarray, pa: np.ndarray, pb: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Distances in pixels ``((m,) of pa to its line F^T x_b, (m,) of pb to its line F x_a)``."""
    xa = np.column_stack([pa, np.ones(len(pa))])
    xb = np.column_stack([pb, np.ones(len(pb))])
    lb = xa @ fundamental.T  # lines in b
    la = xb @ fundamental  # lines in a
    r = np.abs(np.sum(xb * lb, axis=1))
    da = r / np.maximum(np.hypot(la[:, 0], la[:, 1]), 1e-300)
    db = r / np.maximum(np.hypot(lb[:, 0], lb[:, 1]), 1e-300)
    return da, db


def match_descriptors(da: np.ndarray, db: np.ndarray, ratio: float = 0.8, max_hamming: int = 64) -> np.ndarray:
    """``(m, 2)`` int matches between ``(n, 32)`` uint8 descriptor sets: each descriptor of ``da`` to its nearest
    in ``db`` (OpenCV's brute-force Hamming matcher) when it passes the ratio test and is at most ``max_hamming``
    bits away, each of ``db`` kept for its closest match only; sorted by the index in ``da``."""
    if len(da) < 2 or len(db) < 2:
        return np.zeros((0, 2), np.int64)
    knn = [m for m in cv2.BFMatcher(cv2.NORM_HAMMING).knnMatch(da, db, k=2) if len(m) == 2]
    best = np.array([(m[0].queryIdx, m[0].trainIdx, m[0].distance, m[1].distance) for m in knn]).reshape(-1, 4)
    best = best[(best[:, 2] <= max_hamming) & (best[:, 2] < ratio * best[:, 3])]
    best = best[np.lexsort((best[:, 0], best[:, 2], best[:, 1]))]  # by db index, then distance
    first = np.ones(len(best), bool)
    first[1:] = best[1:, 1] != best[:-1, 1]
    best = best[first]
    out = best[:, :2].astype(np.int64)
    return out[np.argsort(out[:, 0], kind="stable")]


def estimate_model(pa: np.ndarray, pb: np.ndarray, camera: Camera | None, threshold_px: float) -> np.ndarray | None:
    """``(3, 3)`` F in pixels (``x_b^T F x_a = 0``) of matched ``(m, 2)`` pixels, robustly: OpenCV's USAC
    (GC-RANSAC with local optimization, deterministic), an essential matrix of ``camera``'s K when one is given
    (``pa`` / ``pb`` undistorted), else a fundamental matrix; None when no model is found."""
    if camera is None:
        model, _ = cv2.findFundamentalMat(pa, pb, cv2.USAC_ACCURATE, threshold_px, RANSAC_CONFIDENCE,
                                          RANSAC_MAX_ITERATIONS)
        fundamental = None if model is None or model.shape != (3, 3) else model
    else:
        model, _ = cv2.findEssentialMat(pa, pb, camera.K, cv2.USAC_ACCURATE, RANSAC_CONFIDENCE, threshold_px,
                                        maxIters=RANSAC_MAX_ITERATIONS)
        k_inv = np.linalg.inv(camera.K)
        fundamental = None if model is None or model.shape[1:] != (3,) else k_inv.T @ model[:3] @ k_inv
    if fundamental is None or not np.all(np.isfinite(fundamental)):
        return None
    return np.asarray(fundamental, np.float64)


def verify_pair(fa: Features, fb: Features, size_a: tuple[int, int], size_b: tuple[int, int],
                camera: Camera | None, n_pairs: int, options: RevisitOptions = RevisitOptions(),
                scale_factor: float = 1.2) -> PairGeometry:
    """Geometric verification of two images' features (module docstring): an essential matrix when ``camera`` is
    given (both images taken with it), a fundamental matrix otherwise. ``size_a`` / ``size_b`` are the images'
    ``(width, height)``, ``n_pairs`` the number of pairs tested in all (the multiple-test factor), ``scale_factor``
    the extractor's pyramid scale."""
    model = "fundamental" if camera is None else "essential"
    matches = match_descriptors(fa.descriptors, fb.descriptors, options.ratio, options.max_hamming)
    octave = np.maximum(fa.octaves[matches[:, 0]], fb.octaves[matches[:, 1]])
    thresholds = math.sqrt(CHI2_1DOF_95) * options.sigma_px * scale_factor ** octave.astype(float)
    p = np.maximum(chance_probability(thresholds, *size_a), chance_probability(thresholds, *size_b))
    need = min_inliers(len(matches), float(p.mean()) if len(p) else 1.0, model, n_pairs, options.false_alarms)
    fundamental = None
    if len(matches) > MODELS[model][0]:
        pa = np.ascontiguousarray(fa.undistorted[matches[:, 0]], np.float64)
        pb = np.ascontiguousarray(fb.undistorted[matches[:, 1]], np.float64)
        fundamental = estimate_model(pa, pb, camera, float(np.median(thresholds)))
    if fundamental is None:
        return PairGeometry(model, None, matches, np.zeros(len(matches), bool), need)
    d_a, d_b = epipolar_distances(fundamental, pa, pb)
    return PairGeometry(model, fundamental, matches, np.maximum(d_a, d_b) <= thresholds, need)


# ------------------------------------------------------------------------------------------------ images
@dataclass(frozen=True)
class ImageSet:
    """The readable images named on the command line and their features."""

    names: tuple[str, ...]
    """File names (the paths when two files share a name), sorted."""
    paths: tuple[Path, ...]
    """The image files, in the order of ``names``."""
    features: tuple[Features, ...]
    """ORB features of each image."""
    sizes: tuple[tuple[int, int], ...]
    """``(width, height)`` of each image."""
    unreadable: tuple[Path, ...]
    """Files that OpenCV could not read (skipped)."""


def read_images(items: list[str], camera: Camera | None, progress: bool = False) -> ImageSet:
    """The images named by ``items`` (files, folders, globs) with their ORB features, extracted as the SLAM does
    (``SlamConfig.for_image`` of each image size). With ``camera`` every image must have its size (the keypoints
    are undistorted by it). :class:`InputError` unless at least two images can be read."""
    from tqdm import tqdm

    from vslam.bow.cli import collect_images
    from vslam.slam.config import SlamConfig
    from vslam.slam.features import OrbExtractor

    paths = collect_images(items)
    where = items[0] if len(items) == 1 else " ".join(items)
    names = [p.name for p in paths]
    if len(set(names)) < len(names):
        names = [str(p) for p in paths]
    order = sorted(range(len(paths)), key=lambda i: names[i])
    extractors: dict[tuple[int, int], OrbExtractor] = {}
    kept: list[int] = []
    features, sizes, unreadable = [], [], []
    for i in tqdm(order, unit="image", desc="features", disable=None if progress else True):
        image = cv2.imread(str(paths[i]), cv2.IMREAD_GRAYSCALE)
        if image is None or image.size == 0:
            unreadable.append(paths[i])
            logger.warning("skipped unreadable image %s", paths[i])
            continue
        h, w = image.shape
        if camera is not None and (w, h) != camera.size:
            raise InputError(f"image is {w}x{h}, the camera's is {camera.width}x{camera.height}", path=paths[i])
        if (w, h) not in extractors:
            cam = camera or Camera(w, h, float(w), float(w), (w - 1) / 2.0, (h - 1) / 2.0)  # no distortion
            extractors[(w, h)] = OrbExtractor(cam, SlamConfig.for_image(w, h))
        features.append(extractors[(w, h)](image))
        sizes.append((w, h))
        kept.append(i)
    if len(kept) < 2:
        raise InputError(f"fewer than two readable images ({len(kept)} of {len(paths)} image files)", path=where)
    return ImageSet(tuple(names[i] for i in kept), tuple(paths[i] for i in kept), tuple(features), tuple(sizes),
                    tuple(unreadable))


# ------------------------------------------------------------------------------------------------ search
def candidate_pairs(features: list[Features], vocabulary: Vocabulary,
                    options: RevisitOptions) -> dict[tuple[int, int], float]:
    """``(i, j) -> BoW score`` (``i < j``) of the pairs among each image's ``candidates`` best database
    candidates, pairs within ``min_gap`` left out."""
    bows = [vocabulary.bow_vector(f.descriptors) for f in features]
    db = KeyframeDatabase()
    db.min_common_ratio = 0.0  # rank every image sharing a word by its score (no shared-word pre-selection)
    for i, bow in enumerate(bows):
        db.add(i, bow)
    pairs: dict[tuple[int, int], float] = {}
    for i, bow in enumerate(bows):
        exclude = range(max(0, i - options.min_gap), i + options.min_gap + 1)
        for j, score in db.query(bow, exclude=exclude, min_score=options.min_score,
                                 max_results=options.candidates):
            pairs[(min(i, j), max(i, j))] = score
    return pairs


def find_revisits(images: ImageSet, vocabulary: Vocabulary, camera: Camera | None,
                  options: RevisitOptions = RevisitOptions(), progress: bool = False) -> RevisitResult:
    """The confirmed pairs among the BoW candidates of the images (module docstring)."""
    from tqdm import tqdm

    names, features, sizes = images.names, images.features, images.sizes
    pairs = candidate_pairs(list(features), vocabulary, options)
    model = "fundamental" if camera is None else "essential"
    found = []
    for (i, j), score in tqdm(sorted(pairs.items()), unit="pair", desc="verify", disable=None if progress else True):
        geo = verify_pair(features[i], features[j], sizes[i], sizes[j], camera, len(pairs), options)
        logger.debug("%s - %s: score %.3f, %d matches, %d inliers (need %d)", names[i], names[j], score,
                     len(geo.matches), geo.n_inliers, geo.min_inliers)
        if geo.confirmed:
            found.append(Revisit(i, j, score, geo.n_inliers))
    return RevisitResult(tuple(names), tuple(found), len(pairs), model)


# ------------------------------------------------------------------------------------------------ command
def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Options of ``vslam revisits``."""
    parser.description = ("The pairs of images that show the same place: bag-of-words candidates confirmed by an "
                          "essential matrix (with --camera) or a fundamental matrix with enough inliers. "
                          "Adjacent frames of a video match too: --min-gap leaves them out.")
    parser.add_argument("images", nargs="+", metavar="IMAGES", help="image folder (ordered or not), files or globs")
    parser.add_argument("--camera", metavar="FILE", help="camera YAML file: verify by an essential matrix "
                        "(default: a fundamental matrix, no calibration needed)")
    parser.add_argument("--json", metavar="FILE", help="write the images and pairs as JSON")
    parser.add_argument("--vocabulary", metavar="FILE", help="bag-of-words vocabulary: a vslam .npz or a DBoW2 "
                        "ORBvoc.txt (default: the one shipped with vslam)")
    parser.add_argument("--min-gap", type=int, default=0, metavar="N",
                        help="leave out pairs whose indices differ by N or less (default 0: every pair)")
    parser.add_argument("--candidates", type=int, default=RevisitOptions.candidates, metavar="N",
                        help=f"database candidates verified per image (default {RevisitOptions.candidates})")
    parser.add_argument("--min-score", type=float, default=0.0, metavar="S",
                        help="leave out candidates of a BoW score below S (default 0)")
    parser.add_argument("--quiet", action="store_true", help="no progress bars")


def main(args: argparse.Namespace) -> int:
    """Run ``vslam revisits``; returns the exit code."""
    from vslam.bow import default_vocabulary, load_any

    if args.min_gap < 0:
        raise InputError(f"--min-gap must not be negative, got {args.min_gap}")
    if args.candidates < 1:
        raise InputError(f"--candidates must be at least 1, got {args.candidates}")
    camera = None if args.camera is None else Camera.load(args.camera)
    vocabulary = default_vocabulary() if args.vocabulary is None else load_any(args.vocabulary)
    images = read_images(args.images, camera, progress=not args.quiet)
    if images.unreadable:
        print(f"skipped {len(images.unreadable)} unreadable image(s), first {images.unreadable[0]}",
              file=sys.stderr)
    options = RevisitOptions(candidates=args.candidates, min_gap=args.min_gap, min_score=args.min_score)
    result = find_revisits(images, vocabulary, camera, options, progress=not args.quiet)
    names, features = images.names, images.features
    print(f"{len(names)} images, median {int(np.median([len(f) for f in features]))} features; "
          f"{result.tested} candidate pairs verified by {'an' if camera else 'a'} {result.model} matrix, "
          f"{len(result.pairs)} confirmed" + (f" (pairs within {args.min_gap} indices left out)"
                                              if args.min_gap else ""))
    for p in sorted(result.pairs, key=lambda p: -p.inliers)[:10]:
        print(f"  {names[p.i]}  {names[p.j]}  score {p.score:.3f}  inliers {p.inliers}")
    if len(result.pairs) > 10:
        print(f"  ... {len(result.pairs) - 10} more" + ("" if args.json else " (--json FILE lists them all)"))
    if args.json:
        from vslam.outputs import write_text

        write_text(Path(args.json), json.dumps(result.to_json(), indent=1) + "\n")
        print(f"wrote {args.json}")
    return 0
