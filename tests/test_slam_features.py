"""ORB extraction: one pyramid per frame, one detection and one description per level, and the grid that keeps
the features spread.

The grid is checked against a plain per-keypoint reference of its rule; the extractor on real frames of the
bundled teddy sample against OpenCV's own multi-level ORB: the features are corners its detection finds (same
positions, levels and orientations) and their descriptors are what its ``compute`` gives for them on the full
image (so the pyramid is OpenCV's); the level budgets hold, no cell takes more than its share while another has
candidates left, weak corners only fill cells short of strong ones.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import cv2
import numpy as np
import pytest

from vslam.camera import Camera
from vslam.slam.config import SlamConfig
from vslam.slam.features import Features, OrbExtractor

SAMPLE = Path(__file__).resolve().parents[1] / "datasets" / "tum_fr3_teddy_sample"
CAMERA = Path(__file__).resolve().parents[1] / "calib" / "tum_fr3.yaml"


def _frames(step: int = 33) -> list[np.ndarray]:
    """A few ``(480, 640)`` uint8 gray frames of the sample."""
    files = sorted((SAMPLE / "rgb").glob("*.png"))[::step]
    return [cv2.imread(str(p), cv2.IMREAD_GRAYSCALE) for p in files]


def _opencv_orb(config: SlamConfig, n: int) -> cv2.ORB:
    """OpenCV's multi-level ORB with the extractor's pyramid and corner settings, built independently of it."""
    return cv2.ORB_create(nfeatures=n, scaleFactor=config.scale_factor, nlevels=config.n_levels, edgeThreshold=19,
                          patchSize=31, fastThreshold=config.fast_threshold_min, scoreType=cv2.ORB_FAST_SCORE)


def _grid(config: SlamConfig, camera: Camera, lv: int) -> tuple[int, float, int, int, int]:
    """Budget, cell side, columns, rows and per-cell share of level ``lv``, from the rule's definition."""
    share = (1.0 / config.scale_factor) ** np.arange(config.n_levels)
    budgets = [max(1, int(np.round(config.n_features * s / share.sum()))) for s in share]
    budget = budgets[lv] if lv < config.n_levels - 1 else max(1, config.n_features - sum(budgets[:-1]))
    cell = config.grid_cell_px * config.scale_factor**lv
    cols, rows = max(1, int(np.ceil(camera.width / cell))), max(1, int(np.ceil(camera.height / cell)))
    return budget, cell, cols, rows, max(1, int(np.ceil(budget / (cols * rows))))


def _reference(config: SlamConfig, camera: Camera, pts: np.ndarray, score: np.ndarray,
               octaves: np.ndarray) -> list[int]:
    """Indices of the candidates chosen one keypoint at a time as the rule says."""
    out: list[int] = []
    for lv in range(config.n_levels):
        budget, cell, cols, rows, per_cell = _grid(config, camera, lv)
        # by decreasing score, ties by row, then column
        mine = sorted((i for i in range(len(pts)) if octaves[i] == lv), key=lambda i: (-score[i], pts[i][1], pts[i][0]))
        counts: dict[int, int] = {}
        picked, spare = [], []
        for i in mine:
            x, y = pts[i]
            c = min(int(y / cell), rows - 1) * cols + min(int(x / cell), cols - 1)
            if counts.get(c, 0) < per_cell:
                counts[c] = counts.get(c, 0) + 1
                picked.append(i)
            elif score[i] >= config.fast_threshold:
                spare.append(i)
        picked = sorted(picked, key=lambda i: -score[i])[:budget]
        out += picked + spare[: max(0, budget - len(picked))]
    return out


def _camera() -> Camera:
    return Camera(width=640, height=480, fx=500.0, fy=500.0, cx=320.0, cy=240.0)


def test_distribution_follows_the_rule() -> None:
    """The keypoints kept are those of the rule (``_reference``), in its order, whether the candidates are ordered
    by a three-key sort of their positions or, given their whole level pixels, by one integer key."""
    rng = np.random.default_rng(4)
    camera = _camera()
    config = SlamConfig(n_features=300, n_levels=3)
    extractor = OrbExtractor(camera, config)
    for trial in range(5):
        # clustered corners (some cells crowded, some empty), FAST-like integer scores with many ties, at whole
        # pixels of their level, scaled to level 0 in single precision as OpenCV's ORB reports them
        n = 900
        centre = rng.uniform([0, 0], [640, 480], (4, 2))
        octaves = rng.integers(0, 3, n)
        scale = (np.float32(config.scale_factor) ** octaves.astype(np.float32))[:, None]
        level0 = np.clip(centre[rng.integers(0, 4, n)] + rng.normal(0, 100, (n, 2)), 0, [639.9, 479.9])
        level_px = np.floor(level0 / scale)
        pts = (level_px.astype(np.float32) * scale).astype(np.float64)
        score = rng.integers(config.fast_threshold_min, 60, n).astype(np.float64)
        expected = _reference(config, camera, pts, score, octaves)
        got = extractor.distribute(pts, score, octaves)
        assert got.tolist() == expected, trial
        assert extractor.distribute(pts, score, octaves, level_px).tolist() == expected, trial
        for lv in range(3):
            assert np.sum(octaves[got] == lv) <= _grid(config, camera, lv)[0]


def test_distribution_by_level_pixels_on_real_frames() -> None:
    """On teddy frames, ordering the candidates by one integer key of their level pixels keeps the features."""
    teddy = Camera.load(CAMERA)
    real = OrbExtractor(teddy, SlamConfig.for_image(teddy.width, teddy.height))
    for image in _frames():
        _, pts, score, octaves, level_px = real.candidates(real.pyramid(image))
        assert real.distribute(pts, score, octaves, level_px).tolist() == real.distribute(pts, score, octaves).tolist()


def test_level_grids_follow_the_geometric_series() -> None:
    config = SlamConfig.for_image(1226, 370)
    camera = Camera(width=1226, height=370, fx=700.0, fy=700.0, cx=613.0, cy=185.0)
    extractor = OrbExtractor(camera, config)
    assert len(extractor.levels) == config.n_levels
    for lv, grid in enumerate(extractor.levels):
        assert (grid.budget, grid.cell, grid.cols, grid.rows, grid.per_cell) == _grid(config, camera, lv)
    budgets = [g.budget for g in extractor.levels]
    assert budgets == sorted(budgets, reverse=True) and sum(budgets) == config.n_features


class _CountingOrb:
    """Passes calls to a real ``cv2.ORB`` and records their names."""

    def __init__(self, orb: Any) -> None:
        self.orb, self.calls = orb, []

    def __getattr__(self, name: str) -> Any:
        self.calls.append(name)
        return getattr(self.orb, name)


def test_one_pyramid_one_detection_and_one_description_per_level(monkeypatch: pytest.MonkeyPatch) -> None:
    """One pyramid, and per level one description and one detection once the extractor knows the level: a
    first look for strong corners only, where the previous image's level had enough of them (the sample's
    levels do not: the first image tries them, the next ones detect at once down to the weak threshold)."""
    extractor = OrbExtractor(Camera.load(CAMERA), SlamConfig.for_image(640, 480))
    counting = [_CountingOrb(orb) for orb in extractor._orbs]
    strong = [_CountingOrb(orb) for orb in extractor._strong_orbs]
    extractor._orbs, extractor._strong_orbs = counting, strong  # type: ignore[assignment]
    resizes: list[tuple[int, int]] = []
    real_resize = cv2.resize

    def resize(src: np.ndarray, size: tuple[int, int], **kw: Any) -> np.ndarray:
        resizes.append(size)
        return real_resize(src, size, **kw)

    monkeypatch.setattr(cv2, "resize", resize)
    first, second = _frames()[:2]
    assert len(extractor(first)) > 500
    assert [c.calls for c in counting] == [["detect", "compute"]] * len(counting)
    assert [c.calls for c in strong] == [["detect"]] * len(strong)
    assert extractor._strong_enough == [False] * len(counting)
    for c in counting + strong:
        c.calls.clear()
    resizes.clear()
    assert len(extractor(second)) > 500
    assert [c.calls for c in counting] == [["detect", "compute"]] * len(counting)
    assert [c.calls for c in strong] == [[]] * len(strong)
    assert len(resizes) == len(counting) - 1  # each coarser level once


@pytest.mark.parametrize("sequence", ["teddy", "kitti_07"])
def test_the_features_do_not_depend_on_looking_for_strong_corners_first(sequence: str) -> None:
    """A level with enough corners of ``fast_threshold`` gets them from a detection at that threshold, the others
    from one down to ``fast_threshold_min``: the same candidates (scores and the non-maximum suppression among
    the strong do not depend on the threshold), hence the same features, either way. On KITTI the fine levels have
    enough strong corners; on teddy none has."""
    if sequence == "teddy":
        images, camera = _frames(), Camera.load(CAMERA)
    else:
        folder = Path(__file__).resolve().parents[2] / "shared" / "data" / "kitti_07" / "sequences" / "07"
        if not folder.is_dir():
            pytest.skip(f"shared data not available: {folder}")
        images = [cv2.imread(str(p), cv2.IMREAD_GRAYSCALE) for p in sorted((folder / "image_0").glob("*.png"))[:60:20]]
        camera = Camera.load(Path(__file__).resolve().parents[1] / "calib" / "kitti_04-12.yaml")
    config = SlamConfig.for_image(camera.width, camera.height)
    guessing, weak_only = OrbExtractor(camera, config), OrbExtractor(camera, config)
    for image in images:
        weak_only._strong_enough = [False] * config.n_levels
        a, b = guessing(image), weak_only(image)
        for name in ("pixels", "octaves", "angles", "descriptors"):
            np.testing.assert_array_equal(getattr(a, name), getattr(b, name), err_msg=name)
    assert any(guessing._strong_enough) == (sequence == "kitti_07")


def test_features_are_opencv_orb_corners_with_its_descriptors() -> None:
    camera = Camera.load(CAMERA)
    config = SlamConfig.for_image(camera.width, camera.height)
    extractor = OrbExtractor(camera, config)
    opencv = _opencv_orb(config, int(round(config.n_features * OrbExtractor.candidate_factor)))
    for image in _frames():
        features = extractor(image)
        assert len(features) <= config.n_features
        # the same corners as OpenCV's detection, with the same orientations (its per-level budgets differ a
        # little from ours at the coarsest level, so a few of ours may be beyond what it keeps there)
        theirs = {(k.pt[0], k.pt[1], k.octave): k.angle for k in opencv.detect(image, None)}
        ours = [(x, y, int(o)) for (x, y), o in zip(features.pixels, features.octaves, strict=True)]
        found = [i for i, key in enumerate(ours) if key in theirs]
        assert len(found) >= 0.95 * len(ours)
        np.testing.assert_array_equal(features.angles[found], np.array([theirs[ours[i]] for i in found], np.float32))
        # described as OpenCV's multi-level compute describes those keypoints on the full image
        kps = [cv2.KeyPoint(float(x), float(y), 31.0 * config.scale_factor**o, float(a), 0.0, o, i)
               for i, ((x, y, o), a) in enumerate(zip(ours, features.angles.tolist(), strict=True))]
        out, desc = opencv.compute(image, kps)
        rows = np.array([k.class_id for k in out])
        assert len(rows) == len(features)
        np.testing.assert_array_equal(features.descriptors[rows], desc)
        assert features.pixels.dtype == np.float64 and features.pixels.shape == (len(features), 2)
        assert features.descriptors.dtype == np.uint8 and features.descriptors.shape == (len(features), 32)
        assert features.angles.dtype == np.float32 and features.octaves.dtype.kind == "i"
        np.testing.assert_array_equal(features.undistorted, features.pixels)  # the TUM camera has no distortion


def _candidates(extractor: OrbExtractor, image: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """``(positions (N, 2), FAST scores (N,), levels (N,))`` of the extractor's candidates of an image."""
    _, pts, score, octaves, _ = extractor.candidates(extractor.pyramid(image))
    return pts, score, octaves


def _index(features: Features, pts: np.ndarray, octaves: np.ndarray) -> np.ndarray:
    """``(K,)`` index of each feature among the candidates (same position and level)."""
    where = {(x, y, int(o)): i for i, ((x, y), o) in enumerate(zip(pts, octaves, strict=True))}
    return np.array([where[(x, y, int(o))] for (x, y), o in zip(features.pixels, features.octaves, strict=True)])


def test_budgets_and_cell_shares_on_real_frames() -> None:
    camera = Camera.load(CAMERA)
    config = SlamConfig.for_image(camera.width, camera.height)
    extractor = OrbExtractor(camera, config)
    for image in _frames():
        features = extractor(image)
        xy, score, octaves = _candidates(extractor, image)
        idx = _index(features, xy, octaves)
        assert len(np.unique(idx)) == len(features)
        chosen = np.zeros(len(xy), bool)
        chosen[idx] = True
        strong = score >= config.fast_threshold
        for lv in range(config.n_levels):
            budget, cell, cols, rows, per_cell = _grid(config, camera, lv)
            on = octaves == lv
            assert np.sum(chosen & on) <= budget
            if np.sum(on) >= budget:
                assert np.sum(chosen & on) == budget or not np.any(on & ~chosen & strong)
            c = np.minimum((xy[:, 1] / cell).astype(int), rows - 1) * cols + np.minimum((xy[:, 0] / cell).astype(int),
                                                                                   cols - 1)
            taken = np.bincount(c[chosen & on], minlength=rows * cols)
            left = np.bincount(c[on & ~chosen], minlength=rows * cols)
            if taken.max(initial=0) > per_cell:  # over its share only when no cell with room has candidates left
                assert not np.any((taken < per_cell) & (left > 0)), lv
            for cc in np.flatnonzero(np.bincount(c[chosen & on & ~strong], minlength=rows * cols)):
                # a weak corner only where every strong corner of its cell was taken
                assert not np.any((c == cc) & on & strong & ~chosen), (lv, cc)


def test_strong_means_found_at_the_normal_threshold() -> None:
    """A FAST score at least ``fast_threshold`` in a low-threshold pass is exactly a normal-threshold corner."""
    config = SlamConfig()
    image = _frames()[1]
    low = cv2.FastFeatureDetector_create(config.fast_threshold_min).detect(image)
    normal = cv2.FastFeatureDetector_create(config.fast_threshold).detect(image)
    assert {k.pt for k in low if k.response >= config.fast_threshold} == {k.pt for k in normal}
    assert len(low) > len(normal) > 100


def test_weak_corners_fill_low_contrast_cells() -> None:
    rng = np.random.default_rng(1)
    strong = 60 + 140 * np.kron(rng.integers(0, 2, (15, 10)), np.ones((32, 32)))  # left: high contrast
    faint = 120 + 20 * np.kron(rng.integers(0, 2, (60, 40)), np.ones((8, 8)))  # right: FAST scores below 20
    image = cv2.GaussianBlur(np.hstack([strong, faint]).astype(np.uint8), (5, 5), 1.0)
    config = SlamConfig(n_features=500)
    features = OrbExtractor(_camera(), config)(image)
    right = features.pixels[:, 0] > 340
    assert right.sum() > 50 and (~right).sum() > 50
    xy, score, octaves = _candidates(OrbExtractor(_camera(), config), image)
    assert (score[_index(features, xy, octaves)[right]] < config.fast_threshold).all()
    assert len(cv2.ORB_create(nfeatures=500).detect(image[:, 330:], None)) == 0  # a normal threshold finds none


def test_deterministic() -> None:
    camera = Camera.load(CAMERA)
    config = SlamConfig.for_image(camera.width, camera.height)
    image = _frames()[2]
    a, b = OrbExtractor(camera, config)(image), OrbExtractor(camera, config)
    for other in (b(image), b(image.copy())):
        for field in ("pixels", "undistorted", "octaves", "angles", "descriptors"):
            np.testing.assert_array_equal(getattr(a, field), getattr(other, field))


@pytest.mark.parametrize("value", [0, 128, 255])
def test_blank_image_gives_empty_features(value: int) -> None:
    features = OrbExtractor(_camera(), SlamConfig())(np.full((480, 640), value, np.uint8))
    assert len(features) == 0
    assert features.pixels.shape == features.undistorted.shape == (0, 2)
    assert features.descriptors.shape == (0, 32) and features.descriptors.dtype == np.uint8
    assert features.octaves.shape == features.angles.shape == (0,)
