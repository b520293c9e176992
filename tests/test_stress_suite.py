"""The synthetic stress suite (tools/make_stress_suite.py): an exact renderer, readable TUM folders, exact ground
truth, determinism, and the motion each scenario claims."""

from __future__ import annotations

import functools
import json
import math
import sys
from pathlib import Path

import cv2
import numpy as np
import pytest

from vslam.camera import Camera
from vslam.sources import open_sequence
from vslam.trajectory.io import read_trajectory
from vslam.transforms import invert_pose, make_pose, rotation_angle, so3_exp

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "tools"))

import make_stress_suite  # noqa: E402
from synthetic import motion as motions  # noqa: E402
from synthetic.render import Backdrop, Renderer, Texture, clip_near, face_from_edges  # noqa: E402
from synthetic.scenarios import SCENARIOS, Scenario, build  # noqa: E402
from synthetic.writer import scenario_trajectory, write_scenario  # noqa: E402

SQUARE = 64  # texels per checker square
TPM = 1000.0  # texels per metre: squares of 6.4 cm


def _checker() -> Texture:
    """A 1024 x 1024 checkerboard (squares of 64 texels, dark where row + column is even)."""
    i = np.arange(1024) // SQUARE
    return Texture.from_image(np.where((i[:, None] + i[None, :]) % 2 == 1, 220, 30).astype(np.uint8))


def _backdrop() -> Backdrop:
    return Backdrop(Texture.from_image(np.random.default_rng(0).integers(0, 256, (256, 512)).astype(np.uint8)))


def _world():
    """A checkered wall 1 m ahead (the plane z = 1, facing -z) and a checkered floor (y = 0.4, facing -y)
    that extends behind the camera, through the near plane."""
    wall = face_from_edges(np.array([-0.5, -0.5, 1.0]), np.array([0, 0.9, 0]), np.array([1.0, 0, 0]), 0, TPM)
    floor = face_from_edges(np.array([-0.5, 0.4, -2.0]), np.array([1.0, 0, 0]), np.array([0, 0, 2.9]), 0, TPM)
    return [wall, floor]


CAMERAS = {
    "pinhole": Camera(320, 240, 300.0, 300.0, 159.5, 119.5),
    "distorted": Camera(376, 240, 229.3, 228.6, 183.4, 124.2, (-0.3, 0.1, 0.0, 0.0, 0.0)),
}


@pytest.mark.parametrize("which", sorted(CAMERAS))
def test_renderer_is_geometrically_exact(which: str) -> None:
    camera = CAMERAS[which]
    faces = _world()
    renderer = Renderer(faces, [_checker()], _backdrop(), camera, supersample=2, near=0.05)
    world_from_cam = make_pose(so3_exp([0.25, -0.2, 0.05]), np.array([0.05, -0.05, 0.15]))
    out = renderer.render(world_from_cam)
    assert out.empty == 0
    image = np.clip(np.rint(out.image), 0, 255).astype(np.uint8)
    cam_from_world = invert_pose(world_from_cam)
    rng = np.random.default_rng(1)
    errors, parity_checked = [], 0
    for k, face in enumerate(faces):
        o, u, v = (np.array(x) for x in (face.origin, face.u_axis, face.v_axis))
        for i in range(1, int(face.size[0] * TPM / SQUARE) + 1):
            for j in range(1, int(face.size[1] * TPM / SQUARE) + 1):
                # the corner between texels 64i-1 and 64i lies at texel coordinate 64i - 0.5
                a, b = (SQUARE * i - 0.5) / TPM, (SQUARE * j - 0.5) / TPM
                if a >= face.size[0] or b >= face.size[1]:
                    continue
                x_cam = cam_from_world[:3, :3] @ (o + a * u + b * v) + cam_from_world[:3, 3]
                if x_cam[2] < 0.1:
                    continue
                pixel = camera.project(x_cam[None])[0]
                if not camera.in_image(pixel[None], 10)[0]:
                    continue
                seen = out.face_id[int(round(pixel[1])), int(round(pixel[0]))]
                if seen != k + 1:
                    continue  # hidden by the other face
                start = (pixel + rng.uniform(-1.5, 1.5, 2)).astype(np.float32).reshape(1, 1, 2)
                criteria = (cv2.TERM_CRITERIA_EPS + cv2.TERM_CRITERIA_COUNT, 100, 1e-4)
                found = cv2.cornerSubPix(image, start, (4, 4), (-1, -1), criteria).reshape(2)
                errors.append(float(np.linalg.norm(found - pixel)))
                # the square beyond the corner (texels 64i.., 64j..) is bright when i + j is odd
                a2, b2 = a + 0.5 * SQUARE / TPM, b + 0.5 * SQUARE / TPM
                x2 = cam_from_world[:3, :3] @ (o + a2 * u + b2 * v) + cam_from_world[:3, 3]
                p2 = camera.project(x2[None])[0]
                if camera.in_image(p2[None], 2)[0] and out.face_id[int(round(p2[1])), int(round(p2[0]))] == k + 1:
                    value = out.image[int(round(p2[1])), int(round(p2[0]))]
                    assert (value > 125) == ((i + j) % 2 == 1), (i, j, value)
                    parity_checked += 1
    assert len(errors) > 40 and parity_checked > 40
    assert max(errors) < 0.5, max(errors)
    assert float(np.median(errors)) < 0.15


def test_near_plane_clipping() -> None:
    square = np.array([[-1.0, 0.0, -1.0], [1.0, 0.0, -1.0], [1.0, 0.0, 3.0], [-1.0, 0.0, 3.0]])
    clipped = clip_near(square, 0.5)
    assert clipped[:, 2].min() == pytest.approx(0.5)
    assert len(clipped) == 4 and np.all(clipped[:, 2] >= 0.5 - 1e-12)
    assert len(clip_near(square - [0, 0, 10], 0.5)) == 0


def test_no_empty_pixels_in_any_direction() -> None:
    """Straight up, straight down, backwards, with the distorted camera: every pixel is drawn."""
    scenario = _small("desk_plane")
    for w in ([0.0, 0.0, 0.0], [math.pi / 2, 0, 0], [-math.pi / 2, 0, 0], [0, math.pi, 0], [0.3, 2.0, 0.7]):
        pose = make_pose(so3_exp(w), np.array([0.1, 0.0, 0.3]))
        out = scenario.renderer.render(pose)
        assert out.empty == 0 and np.isfinite(out.image).all()


@functools.cache
def _small(name: str) -> Scenario:
    """The small version of a scenario, seed 0, built once per test session."""
    return build(name, seed=0, small=True)


@pytest.fixture(scope="module")
def small_suite(tmp_path_factory: pytest.TempPathFactory) -> Path:
    out = tmp_path_factory.mktemp("stress_small")
    for name in SCENARIOS:
        write_scenario(_small(name), out / name)
    return out


@pytest.mark.parametrize("name", sorted(SCENARIOS))
def test_small_scenario_is_a_readable_tum_folder_with_exact_ground_truth(small_suite: Path, name: str) -> None:
    folder = small_suite / name
    camera = Camera.load(folder / "camera.yaml")
    settings = SCENARIOS[name][0].small()
    assert camera == settings.camera
    sequence = open_sequence(folder, camera=camera)
    assert sequence.layout == "tum" and len(sequence) == settings.small_frames
    assert sequence.groundtruth is not None
    gt = read_trajectory(folder / "groundtruth.txt")
    np.testing.assert_array_equal(gt.timestamps, sequence.timestamps)  # the same times as rgb.txt
    expected = scenario_trajectory(_small(name))
    np.testing.assert_array_equal(gt.timestamps, expected.timestamps)
    np.testing.assert_allclose(gt.poses, expected.poses, atol=1e-9, rtol=0)
    frames = list(sequence)
    assert len(frames) == len(sequence) and sequence.skipped == 0
    assert frames[0].image.shape == (camera.height, camera.width)
    assert all(f.image.std() > 20 for f in frames)  # textured everywhere, not blank


def test_generation_is_deterministic(small_suite: Path, tmp_path: Path) -> None:
    """A fresh build from the command line writes the same bytes (the street world and the blurred shake)."""
    names = ["car_turn", "shake"]
    assert make_stress_suite.main(["--small", "--out", str(tmp_path), "--max-frames", "2", "--only", *names]) == 0
    for name in names:
        a, b = small_suite / name, tmp_path / name
        pngs = sorted(p.name for p in (b / "rgb").iterdir())
        assert len(pngs) == 2
        for png in pngs:
            assert (a / "rgb" / png).read_bytes() == (b / "rgb" / png).read_bytes(), (name, png)
        assert (a / "camera.yaml").read_bytes() == (b / "camera.yaml").read_bytes()
        assert (a / "groundtruth.txt").read_text().splitlines()[:3] == (b / "groundtruth.txt").read_text().splitlines()
        assert (a / "rgb.txt").read_text().splitlines()[:5] == (b / "rgb.txt").read_text().splitlines()
    settings, motion_fn, _ = SCENARIOS["car_turn"]
    one, two = (motion_fn(np.random.default_rng(s), settings.frames, 10.0) for s in (1, 2))
    assert not np.allclose(one.track.positions, two.track.positions)  # the seed matters


def _steps(poses: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Per-frame translation (m) and rotation (degrees) of ``(N, 4, 4)`` world_from_cam poses."""
    rel = invert_pose(poses[:-1]) @ poses[1:]
    return np.linalg.norm(np.diff(poses[:, :3, 3], axis=0), axis=1), np.degrees(rotation_angle(rel[:, :3, :3]))


def _full(name: str) -> motions.Motion:
    settings, motion_fn, _ = SCENARIOS[name]
    return motion_fn(np.random.default_rng([0, 1]), settings.frames, settings.fps)


def _poses(m: motions.Motion, frames: range, fps: float) -> np.ndarray:
    return np.stack([m.track.world_from_cam(round(i / fps, 6)) for i in frames])


def test_car_turn_motion(small_suite: Path) -> None:
    gt = read_trajectory(small_suite / "car_turn" / "groundtruth.txt")
    _, rot = _steps(gt.poses)
    assert 3.0 <= rot.max() <= 4.0  # the turn's plateau is in the small window
    for seed in (0, 1, 2):
        settings, motion_fn, _ = SCENARIOS["car_turn"]
        m = motion_fn(np.random.default_rng(seed), settings.frames, 10.0)
        poses = _poses(m, range(settings.frames), 10.0)
        step, rot = _steps(poses)
        first, last = m.segments["turn"]
        assert 3.0 <= rot.max() <= 4.0 and rot.argmax() in range(first, last)
        yaw = np.degrees(m.track.angles[:, 0])
        assert yaw[0] == 0.0 and yaw[-1] == pytest.approx(90.0, abs=0.05)
        assert step[:20].mean() * 10 == pytest.approx(6.0, abs=0.6)
        assert step[-20:] * 10 == pytest.approx(np.full(20, 8.0), abs=0.01)  # accelerated to 8 m/s


def test_highway_motion(small_suite: Path) -> None:
    gt = read_trajectory(small_suite / "highway" / "groundtruth.txt")
    step, _ = _steps(gt.poses)
    assert step * 10 == pytest.approx(np.full(len(step), 25.0), abs=0.05)
    info = json.loads((small_suite / "highway" / "scenario.json").read_text())
    assert info["pixel_share"]["backdrop"] + info["pixel_share"]["far"] + info["pixel_share"]["terrain"] > 0.4


def test_desk_plane_motion_and_view(small_suite: Path) -> None:
    camera = Camera.load(small_suite / "desk_plane" / "camera.yaml")
    assert camera.distortion[:2] == (-0.3, 0.1)
    scenario = _small("desk_plane")
    desk = 1 + [f.label for f in scenario.renderer.faces].index("desk")
    for i in list(scenario.indices)[::7]:
        _, render = scenario.render(i)
        assert np.mean(render.face_id == desk) > 0.6
    step, rot = _steps(_poses(_full("desk_plane"), range(300), 30.0))
    assert 0.01 <= step.min() and step.max() <= 0.02  # 1-2 cm per frame
    assert rot.max() < 1.5  # slow rotation


def test_walk_rotation_turns_on_the_spot(small_suite: Path) -> None:
    m = _full("walk_rotation")
    first, last = m.segments["rotation"]
    poses = _poses(m, range(240), 30.0)
    centres = poses[first:last, :3, 3]
    assert np.abs(centres - centres[0]).max() < 1e-9  # the camera centre is fixed
    turn = float(np.degrees(rotation_angle((invert_pose(poses[first]) @ poses[last - 1])[:3, :3])))
    assert 30.0 <= turn <= 60.0
    step, _ = _steps(poses)
    assert step[: first - 20].min() * 30 > 1.0  # walking before, at 1.2-1.4 m/s
    gt = read_trajectory(small_suite / "walk_rotation" / "groundtruth.txt")
    window = [k for k, t in enumerate(gt.timestamps) if first <= round(t * 30) < last]
    assert len(window) > 10
    assert np.abs(gt.positions[window] - gt.positions[window[0]]).max() < 1e-9
    _, rot = _steps(gt.poses[window])
    assert rot.max() > 0.5


def test_shake_is_three_times_the_motion(small_suite: Path) -> None:
    gt = read_trajectory(small_suite / "shake" / "groundtruth.txt")
    frames = [round(t * 30) for t in gt.timestamps]
    first, last = _full("shake").segments["shake"]
    step, rot = _steps(gt.poses)
    inside = np.array([first <= f < last for f in frames[:-1]])
    calm = np.array([f < first - 2 or f >= last + 2 for f in frames[:-1]])
    assert 2.5 <= step[inside].mean() / np.median(step[calm]) <= 3.5
    assert rot[inside].mean() / np.median(rot[calm]) > 2.5


def test_room_loop_circles_twice() -> None:
    m = _full("room_loop")
    poses = _poses(m, range(SCENARIOS["room_loop"][0].frames), 30.0)
    centres = poses[:, :2, 3]
    heading = np.unwrap(np.arctan2(centres[:, 1], centres[:, 0]))
    assert math.degrees(heading[-1] - heading[0]) > 720
    near_start = np.flatnonzero(np.linalg.norm(centres - centres[0], axis=1) < 0.2)
    assert near_start.max() - near_start.min() > 300  # back at the start after the loops
    radius = np.linalg.norm(centres, axis=1)
    assert radius.min() > 1.1 and radius.max() < 1.6
