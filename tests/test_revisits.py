"""``vslam revisits``: pairs confirmed by geometry are true correspondences (checked against the TUM ground truth
and depth), known revisits are found, chance matches never confirm a pair, bad input is a one-line error."""

from __future__ import annotations

import json
import zipfile
from pathlib import Path

import cv2
import numpy as np
import pytest

from vslam.bow.place_recognition import TumFrames, tum_frames
from vslam.bow.revisits import (
    chance_probability,
    epipolar_distances,
    estimate_model,
    min_inliers,
    read_images,
    verify_pair,
)
from vslam.camera import Camera
from vslam.cli import main
from vslam.slam.features import Features

ROOT = Path(__file__).resolve().parents[1]
SAMPLE = ROOT / "datasets" / "tum_fr3_teddy_sample"
CAMERA = ROOT / "calib" / "tum_fr3.yaml"
WRONG_MATCH_PX = 20.0
"""A correct match lands within a few pixels of where the ground truth and depth put it (the TUM colour images
and the motion capture are 10-30 ms apart at up to 16 degrees/s: up to about 8 px); a wrong one anywhere in the
image (hundreds of pixels). Half a correct pair's inliers are much closer than this bound."""


@pytest.fixture(scope="module")
def frames() -> TumFrames:
    return tum_frames(SAMPLE)


def transfer_errors(frames: TumFrames, a: int, b: int, pa: np.ndarray, pb: np.ndarray) -> np.ndarray | None:
    """Pixel distances ``(m,)`` between ``pb`` and where the ground truth and frame ``a``'s depth put ``pa`` in
    frame ``b`` (keypoints without depth left out); None when a pose or the depth image is missing."""
    cam = frames.camera
    known = np.all(np.isfinite(frames.poses[[a, b]]))
    if not known or frames.depth_paths[a] is None:
        return None
    depth = cv2.imread(str(frames.depth_paths[a]), cv2.IMREAD_UNCHANGED).astype(float) / (cam.depth_scale or 5000)
    u = np.clip(np.rint(pa[:, 0]).astype(int), 0, cam.width - 1)
    v = np.clip(np.rint(pa[:, 1]).astype(int), 0, cam.height - 1)
    z = depth[v, u]
    ok = z > 0
    x = np.column_stack([(pa[:, 0] - cam.cx) / cam.fx * z, (pa[:, 1] - cam.cy) / cam.fy * z, z])[ok]
    b_from_a = np.linalg.inv(frames.poses[b]) @ frames.poses[a]
    y = x @ b_from_a[:3, :3].T + b_from_a[:3, 3]
    q = y[:, :2] / y[:, 2:] * [cam.fx, cam.fy] + [cam.cx, cam.cy]
    return np.linalg.norm(q - pb[ok], axis=1)


def run_revisits(tmp_path: Path, files: list[Path], *extra: str) -> dict:
    out = tmp_path / "revisits.json"
    assert main(["revisits", *map(str, files), "--camera", str(CAMERA), "--json", str(out), "--quiet",
                 *extra]) == 0
    return json.loads(out.read_text())


def test_forward_frames_every_pair_passes_its_own_check_and_the_ground_truth(
        tmp_path: Path, frames: TumFrames, capsys: pytest.CaptureFixture[str]) -> None:
    files = list(frames.paths[::4])  # 25 frames, 4 apart (about 5 cm)
    result = run_revisits(tmp_path, files, "--candidates", "5")
    assert "candidate pairs verified by an essential matrix" in capsys.readouterr().out
    assert result["images"] == sorted(p.name for p in files) and result["model"] == "essential"
    pairs = result["pairs"]
    assert pairs and len(pairs) <= result["pairs_tested"]
    camera = Camera.load(CAMERA)
    images = read_images([str(p) for p in files], camera)
    frame_of = {p.name: frames.paths.index(p) for p in files}
    checked = 0
    for p in pairs:
        i, j = p["i"], p["j"]
        assert 0 <= i < j < len(files) and 0 < p["score"] <= 1
        # the pair's own check, run again: confirmed, with the reported inliers
        geo = verify_pair(images.features[i], images.features[j], images.sizes[i], images.sizes[j], camera,
                          result["pairs_tested"])
        assert geo.confirmed and geo.n_inliers == p["inliers"] >= geo.min_inliers
        # and the ground truth: the inlier matches are true correspondences
        a, b = frame_of[result["images"][i]], frame_of[result["images"][j]]
        m = geo.matches[geo.inliers]
        err = transfer_errors(frames, a, b, images.features[i].undistorted[m[:, 0]],
                              images.features[j].undistorted[m[:, 1]])
        if err is not None:
            checked += 1
            assert np.median(err) < WRONG_MATCH_PX, (result["images"][i], result["images"][j], np.median(err))
    assert checked >= 0.8 * len(pairs)
    # neighbours 4 frames apart always show the same place: every one of them is found
    found = {(p["i"], p["j"]) for p in pairs}
    assert all((i, i + 1) in found for i in range(len(files) - 1))


def test_known_revisits_of_a_forward_then_backward_folder_are_found(tmp_path: Path, frames: TumFrames) -> None:
    """Forward frames 0, 8, ..., 96 and backward frames 92, 84, ..., 4 under shuffled names (an unordered
    folder): every backward image that has a forward image within 0.1 m is paired with one, and every
    forward-backward pair reported is a true correspondence."""
    folder = tmp_path / "images"
    folder.mkdir()
    chosen = list(range(0, 100, 8)) + list(range(92, 0, -8))
    names = np.random.default_rng(7).permutation(len(chosen))
    frame_of = {}
    for k, f in enumerate(chosen):
        name = f"{names[k]:03d}.png"
        (folder / name).symlink_to(frames.paths[f])
        frame_of[name] = f
    result = run_revisits(tmp_path, [folder], "--candidates", "5")
    frame = [frame_of[n] for n in result["images"]]
    forward = {k for k, f in enumerate(frame) if f % 8 == 0}
    pos = frames.positions
    camera = Camera.load(CAMERA)
    images = read_images([str(folder)], camera)
    recalled, revisits = set(), 0
    for p in result["pairs"]:
        i, j = p["i"], p["j"]
        if (i in forward) == (j in forward):
            continue
        if not np.all(np.isfinite(pos[[frame[i], frame[j]]])):
            continue  # no ground truth for one of them
        revisits += 1
        back = j if i in forward else i
        if np.linalg.norm(pos[frame[i]] - pos[frame[j]]) <= 0.1:
            recalled.add(back)
        geo = verify_pair(images.features[i], images.features[j], images.sizes[i], images.sizes[j], camera,
                          result["pairs_tested"])
        m = geo.matches[geo.inliers]
        err = transfer_errors(frames, frame[i], frame[j], images.features[i].undistorted[m[:, 0]],
                              images.features[j].undistorted[m[:, 1]])
        assert err is None or np.median(err) < WRONG_MATCH_PX
    backward = [k for k in range(len(frame)) if k not in forward and np.all(np.isfinite(pos[frame[k]]))]
    answerable = [k for k in backward if np.nanmin(np.linalg.norm(pos[[frame[f] for f in forward]] - pos[frame[k]],
                                                               axis=1)) <= 0.1]
    assert len(answerable) >= 10 and revisits >= len(answerable)
    assert len(recalled & set(answerable)) >= 0.9 * len(answerable)


def test_min_gap_leaves_out_neighbours(tmp_path: Path, frames: TumFrames) -> None:
    files = list(frames.paths[:40:4])
    result = run_revisits(tmp_path, files, "--min-gap", "2")
    assert result["pairs"] and all(p["j"] - p["i"] > 2 for p in result["pairs"])


# ------------------------------------------------------------------------------------------------ geometry
def synthetic_pair(rng: np.random.Generator, n_true: int, n_random: int) -> tuple[Features, Features, Camera]:
    """Two views of a random scene: ``n_true`` correspondences (same descriptor, exact projections plus 0.5 px
    noise) and ``n_random`` chance pairings (same descriptor, independent uniform positions)."""
    cam = Camera(640, 480, 500.0, 500.0, 319.5, 239.5)
    x = rng.uniform([-2, -1.5, 4], [2, 1.5, 9], (n_true, 3))
    rot, _ = cv2.Rodrigues(np.array([0.02, -0.15, 0.03]))
    t = np.array([0.6, 0.05, 0.1])
    pa = x @ cam.K.T
    pa = pa[:, :2] / pa[:, 2:]
    y = (x @ rot.T + t) @ cam.K.T
    pb = y[:, :2] / y[:, 2:] + rng.normal(0, 0.5, (n_true, 2))
    ra, rb = rng.uniform([0, 0], [639, 479], (2, n_random, 2))
    pa, pb = np.concatenate([pa, ra]), np.concatenate([pb, rb])
    desc = rng.integers(0, 256, (len(pa), 32), dtype=np.uint8)
    zeros = np.zeros(len(pa), int)

    def features(p: np.ndarray) -> Features:
        return Features(p, p.copy(), zeros, np.zeros(len(p), np.float32), desc)

    return features(pa), features(pb), cam


@pytest.mark.parametrize("with_camera", [True, False])
def test_true_geometry_confirms_with_its_inliers_only(with_camera: bool) -> None:
    fa, fb, cam = synthetic_pair(np.random.default_rng(1), 120, 80)
    geo = verify_pair(fa, fb, cam.size, cam.size, cam if with_camera else None, n_pairs=100)
    assert len(geo.matches) == 200 and geo.confirmed
    true = geo.matches[:, 0] < 120
    assert geo.inliers[true].mean() >= 0.95 and geo.inliers[~true].sum() <= 4


@pytest.mark.parametrize("with_camera", [True, False])
def test_chance_matches_never_confirm(with_camera: bool) -> None:
    """Pure chance pairings (the null hypothesis of the inlier threshold): the best model RANSAC finds has
    fewer inliers than the threshold in every trial, while the threshold is well below a real pair's count."""
    best = []
    for seed in range(12):
        fa, fb, cam = synthetic_pair(np.random.default_rng(100 + seed), 0, 150)
        geo = verify_pair(fa, fb, cam.size, cam.size, cam if with_camera else None, n_pairs=1)
        assert not geo.confirmed
        best.append(geo.n_inliers)
    assert max(best) < geo.min_inliers <= 30


def test_min_inliers_grows_with_matches_and_tests() -> None:
    p = float(chance_probability(np.array([1.96]), 640, 480)[0])
    assert p == pytest.approx(2 * 1.96 * 800 / (640 * 480))
    ks = [min_inliers(n, p, "fundamental", 1000) for n in (20, 50, 100, 200, 400, 800)]
    assert ks == sorted(ks) and ks[0] > 7 and ks[-1] < 0.1 * 800
    assert min_inliers(200, p, "fundamental", 10**6) > min_inliers(200, p, "fundamental", 1)
    assert min_inliers(200, p, "essential", 1000) < min_inliers(200, p, "fundamental", 1000)
    assert min_inliers(5, p, "essential", 1) == 6  # never reached by 5 matches


def test_model_convention_is_b_from_a() -> None:
    fa, fb, cam = synthetic_pair(np.random.default_rng(3), 100, 0)
    for camera in (cam, None):
        f = estimate_model(fa.undistorted, fb.undistorted, camera, 1.96)
        assert f is not None
        da, db = epipolar_distances(f, fa.undistorted, fb.undistorted)
        assert np.median(np.maximum(da, db)) < 1.0
        da, db = epipolar_distances(f.T, fa.undistorted, fb.undistorted)  # the other way round is wrong
        assert np.median(np.maximum(da, db)) > 3.0


# ------------------------------------------------------------------------------------------------ bad input
def two_images(folder: Path) -> Path:
    folder.mkdir(exist_ok=True)
    for k in range(2):
        (folder / f"{k}.png").symlink_to(SAMPLE / "rgb" / sorted((SAMPLE / "rgb").iterdir())[k].name)
    return folder


def bad_vocabularies(tmp: Path) -> dict[str, tuple[Path, str]]:
    """name -> (file, what the error says)."""
    truncated = tmp / "truncated.npz"
    data = (ROOT / "vslam" / "bow" / "data" / "default.npz").read_bytes()
    truncated.write_bytes(data[: len(data) // 2])
    foreign = tmp / "photo.png"
    foreign.write_bytes((SAMPLE / "rgb" / sorted((SAMPLE / "rgb").iterdir())[0].name).read_bytes())
    text = tmp / "notes.txt"
    text.write_text("hello, this is not a vocabulary\n")
    zipped = tmp / "other.npz"
    with zipfile.ZipFile(zipped, "w") as z:
        z.writestr("readme.txt", "a zip archive, not numpy")
    wide = tmp / "wide.npz"
    np.savez(wide, format_version=1, k=2, depth=1, descriptors=np.zeros((3, 64), np.uint8),
             parents=np.array([-1, 0, 0]), idf=np.ones(2))
    wide_txt = tmp / "surf_voc.txt"
    wide_txt.write_text("2 1 0 0\n" + "".join(f"0 1 {' '.join(['7'] * 64)} 1.0\n" for _ in range(2)))
    ints = tmp / "ints.npz"
    np.savez(ints, format_version=1, k=2, depth=1, descriptors=np.zeros((3, 32), np.int32),
             parents=np.array([-1, 0, 0]), idf=np.ones(2))
    cut_txt = tmp / "cut.txt"  # k=2, L=2: two inner nodes with two leaves each, cut after the first's leaves
    nodes = [(0, 0), (0, 0), (1, 1), (1, 1), (2, 1), (2, 1)]
    lines = [f"{parent} {leaf} {' '.join(['1'] * 32)} 0.5" for parent, leaf in nodes]
    cut_txt.write_text("\n".join(["2 2 0 0", *lines[:4]]) + "\n")
    return {
        "missing": (tmp / "nothing.npz", "no such file"),
        "truncated npz": (truncated, "corrupt .npz file"),
        "image": (foreign, "binary data"),
        "text": (text, "header must be"),
        "zip": (zipped, "not a vslam vocabulary"),
        "64-byte npz": (wide, "descriptors of shape (3, 64)"),
        "64-byte text": (wide_txt, "64-byte descriptors"),
        "int npz": (ints, "int32"),
        "truncated text": (cut_txt, "truncated"),
    }


@pytest.mark.parametrize("case", ["missing", "truncated npz", "image", "text", "zip", "64-byte npz",
                                  "64-byte text", "int npz", "truncated text"])
def test_bad_vocabulary_is_a_one_line_error(tmp_path: Path, capsys: pytest.CaptureFixture[str], case: str) -> None:
    path, message = bad_vocabularies(tmp_path)[case]
    folder = two_images(tmp_path / "img")
    assert main(["revisits", str(folder), "--vocabulary", str(path), "--quiet"]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and str(path) in err and message in err, err


def test_fewer_than_two_readable_images(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    folder = tmp_path / "img"
    folder.mkdir()
    (folder / "a.png").symlink_to(SAMPLE / "rgb" / sorted((SAMPLE / "rgb").iterdir())[0].name)
    (folder / "b.png").write_bytes(b"\x89PNG\r\n\x1a\n truncated")
    assert main(["revisits", str(folder), "--quiet"]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and str(folder) in err and "fewer than two readable images (1 of 2" in err
    empty = tmp_path / "empty"
    empty.mkdir()
    assert main(["revisits", str(empty), "--quiet"]) == 2
    assert "fewer than two readable images (0 of 0" in capsys.readouterr().err


@pytest.mark.parametrize("argv, message", [
    (["--camera", "{tmp}/none.yaml"], "none.yaml: camera file not found"),
    (["--camera", str(ROOT / "calib" / "kitti_04-12.yaml")], "image is 640x480, the camera's is"),
    (["--min-gap", "-1"], "--min-gap must not be negative"),
    (["--candidates", "0"], "--candidates must be at least 1"),
])
def test_other_bad_input(tmp_path: Path, capsys: pytest.CaptureFixture[str], argv: list[str], message: str) -> None:
    folder = two_images(tmp_path / "img")
    assert main(["revisits", str(folder), "--quiet", *[a.format(tmp=tmp_path) for a in argv]]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and message in err, err

