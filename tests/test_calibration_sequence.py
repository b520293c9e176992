"""Calibration from sequences: a video assembled from the real Ximea set (tools/make_calibration_video.py) against
the same images calibrated directly; the sharpness measure, held positions and the greedy choice on exact cases."""

from __future__ import annotations

import importlib.util
import json
import sys
from pathlib import Path
from types import ModuleType

import cv2
import numpy as np
import pytest
import yaml

from vslam.calibration.boards import board_texture, object_points, parse_board, render_view
from vslam.calibration.calibrate import CalibrationOptions, calibrate
from vslam.calibration.detect import Detection, detect_chessboard, detect_views
from vslam.calibration.selection import greedy_select, held_positions
from vslam.calibration.sequence import SequenceOptions, sequence_views
from vslam.calibration.sharpness import view_sharpness
from vslam.camera import Camera
from vslam.cli import main as vslam_main
from vslam.transforms import make_pose, so3_exp

ROOT = Path(__file__).resolve().parents[1]
DATA = ROOT.parent / "shared" / "data"
XIMEA = DATA / "calib_stereo_ximea_9x6"
BOARD = "chessboard:9x6:0.025"
needs_data = pytest.mark.skipif(not XIMEA.is_dir(), reason="needs ../shared/data")


def _tool() -> ModuleType:
    """tools/make_calibration_video.py as a module."""
    name = "make_calibration_video"
    if name not in sys.modules:
        spec = importlib.util.spec_from_file_location(name, ROOT / "tools" / "make_calibration_video.py")
        assert spec is not None and spec.loader is not None
        mod = importlib.util.module_from_spec(spec)
        sys.modules[name] = mod  # its dataclasses look their module up
        spec.loader.exec_module(mod)
    return sys.modules[name]


def _left() -> list[str]:
    return [str(XIMEA / f"left{i:02d}.jpg") for i in range(1, 26)]


# ------------------------------------------------------------------------------------------- exact cases
def test_edge_width_of_a_box_blur() -> None:
    """A box blur of L px across the board's edges widens them to L .. L + (the sharp width)."""
    spec = parse_board("chessboard:9x6:0.03")
    cam = Camera(640, 480, 500.0, 500.0, 319.5, 239.5)
    pose = make_pose(so3_exp(np.array([0.2, -0.1, 0.05])), np.array([-0.12, -0.07, 0.5]))
    img = render_view(board_texture(spec), cam, pose, supersample=4)
    ids = np.arange(spec.n_corners)
    truth = cam.project(object_points(spec) @ pose[:3, :3].T + pose[:3, 3])
    sharp = view_sharpness(img, truth, ids, spec)
    assert sharp.width_px < 2.0
    for length in (5, 9, 15):
        for kernel, family in ((np.ones((1, length)) / length, "x"), (np.ones((length, 1)) / length, "y")):
            s = view_sharpness(cv2.filter2D(img, -1, kernel), truth, ids, spec)
            assert length - 0.5 <= s.width_px <= length + sharp.width_px + 0.5, (length, family, s)
            # only the edges the motion crosses widen: the other family stays near the sharp width
            assert min(s.rows_px, s.cols_px) < sharp.width_px + 1.0, (length, family, s)


def _det(name: str, pts: np.ndarray) -> Detection:
    return Detection(name, pts, np.zeros((len(pts), 3)), np.arange(len(pts)))


def test_held_positions_one_view_each() -> None:
    grid = np.stack(np.meshgrid(np.arange(9) * 30.0 + 100, np.arange(6) * 30.0 + 100), -1).reshape(-1, 2)
    a = [_det(f"a{i}", grid + 0.5 * i) for i in range(4)]  # held still (drifting 0.5 px per frame)
    b = [_det(f"b{i}", grid + [200.0, 50.0] + 0.3 * i) for i in range(3)]  # another position
    back = _det("a_again", grid[::-1] + 1.0)  # the first position again, corners in the reverse order
    views = a + b + [back]
    widths = [1.6, 1.5, 1.7, 1.5, 2.0, 1.4, 1.9, 1.0]
    kept, same = held_positions(views, widths, still_px=5.0, flippable=True)
    assert kept == [1, 5]  # the sharpest of each run (ties: the earlier)
    assert same == {0: 1, 2: 1, 3: 1, 4: 5, 6: 5, 7: 1}
    kept, _ = held_positions(views, widths, still_px=5.0, flippable=False)
    assert kept == [1, 5, 7]  # without flips the reversed corners are another position


def test_greedy_choice_covers_the_image_first() -> None:
    """Four views in the four quadrants beat four copies of a centre view."""
    cam = Camera(640, 480, 500.0, 500.0, 319.5, 239.5)
    spec = parse_board("chessboard:9x6:0.03")
    obj = object_points(spec)
    views = []
    centres = [(319.5, 239.5)] * 4 + [(160, 120), (480, 120), (160, 360), (480, 360)]  # pixels
    for i, (u, v) in enumerate(centres):
        t = np.array([(u - cam.cx) / cam.fx * 0.8 - 0.12, (v - cam.cy) / cam.fy * 0.8 - 0.075, 0.8])
        pose = make_pose(np.eye(3), t)  # board centre (0.12, 0.075) seen at (u, v)
        views.append(Detection(f"v{i}", cam.project(obj @ pose[:3, :3].T + pose[:3, 3]), obj,
                               np.arange(len(obj))))
    chosen, poses = greedy_select(views, [1.5] * 8, cam.size, max_views=4)
    assert sorted(chosen) == [4, 5, 6, 7]
    assert all(p.tilt_deg < 1.0 for p in poses)


# ------------------------------------------------------------------------------------------- the video
@pytest.fixture(scope="module")
def ximea_video(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, list[dict]]:
    out = tmp_path_factory.mktemp("video") / "ximea.avi"
    _tool().make_video(_left(), out, fps=30.0, hold_s=1.0, transition=8, seed=0)
    return out, json.loads(out.with_suffix(".json").read_text())["frames"]


@needs_data
@pytest.mark.slow
def test_video_calibrates_like_the_image_set(ximea_video: tuple[Path, list[dict]], tmp_path: Path,
                                             capsys: pytest.CaptureFixture[str]) -> None:
    video, manifest = ximea_video
    assert sum(m["kind"] == "transition" for m in manifest) == 24 * 8 and len(manifest) == 25 * 30 + 24 * 8
    code = vslam_main(["calibrate", str(video), "--board", BOARD, "--out", str(tmp_path / "cam.yaml"),
                       "--report", str(tmp_path / "rep")])
    out = capsys.readouterr()
    assert code == 0, out.err
    cam = Camera.load(tmp_path / "cam.yaml")
    d = detect_views(_left(), parse_board(BOARD))
    direct = calibrate(d.detections, d.image_size, CalibrationOptions()).camera
    for k in ("fx", "fy"):
        assert abs(getattr(cam, k) / getattr(direct, k) - 1) < 0.002, k
    for k in ("cx", "cy"):
        assert abs(getattr(cam, k) - getattr(direct, k)) < 1.0, k
    section = yaml.safe_load((tmp_path / "cam.yaml").read_text())["report"]
    assert section["views"] == 25 and set(section["uncertainty"]) >= {"centre_px", "worst_corner_px",
                                                                     "share_under_0_5px", "worst_corner"}
    report = (tmp_path / "rep" / "report.md").read_text()
    assert "## Sequence" in report and "blurred" in report and "redundant" in report
    assert (tmp_path / "rep" / "camera_uncertainty.png").stat().st_size > 5000
    assert "every 6th of 942 frames" in out.out


@needs_data
@pytest.mark.slow
def test_video_views_rejected_and_chosen(ximea_video: tuple[Path, list[dict]]) -> None:
    """Every sampled transition frame is dropped; one view per held position, all 25 positions."""
    video, manifest = ximea_video
    seq = sequence_views([str(video)], parse_board(BOARD), SequenceOptions())
    assert seq.every == 6 and seq.fps == 30.0 and seq.total_frames == len(manifest)
    transitions = [f for f in seq.frames if manifest[f.index]["kind"] == "transition"]
    assert len(transitions) >= 20
    assert {f.status for f in transitions} <= {"blurred", "no board"}
    assert sum(f.status == "blurred" for f in transitions) >= 5  # boards found in blurred frames, refused
    chosen = [int(d.name.rsplit("#", 1)[1]) for d in seq.detections]
    assert [manifest[i]["kind"] for i in chosen] == ["hold"] * len(chosen)
    held = [manifest[i]["view"] for i in chosen]
    assert sorted(held) == list(range(25))  # no two of the same held position, none missing
    assert seq.edge_width_threshold_px < 3.0 < min(f.edge_width_px for f in transitions if f.status == "blurred")


@needs_data
@pytest.mark.slow
def test_every_transition_frame_rejected(tmp_path: Path) -> None:
    """Every frame examined (--every 1) of a 5-view clip: every transition frame is dropped."""
    video = tmp_path / "short.avi"
    manifest = _tool().make_video(_left()[:5], video, fps=30.0, hold_s=1.0, transition=8, seed=1)
    seq = sequence_views([str(video)], parse_board(BOARD), SequenceOptions(every=1))
    assert len(seq.frames) == len(manifest) == 5 * 30 + 4 * 8
    kinds = {f.index: manifest[f.index].kind for f in seq.frames}
    assert all(f.status in ("blurred", "no board") for f in seq.frames if kinds[f.index] == "transition")
    assert sorted(manifest[int(d.name.rsplit("#", 1)[1])].view for d in seq.detections) == [0, 1, 2, 3, 4]
    assert seq.count("redundant") == 5 * 30 - 5


@needs_data
def test_max_views_and_image_folder_sequence(tmp_path: Path) -> None:
    """An image folder as a sequence: --max-views caps the choice, the rest is 'not selected'."""
    seq = sequence_views(_left(), parse_board(BOARD), SequenceOptions(max_views=10))
    assert len(seq.detections) == 10 and seq.count("not selected") == 15 and seq.fps is None
    assert len(set(seq.choice_order)) == 10


def test_sequence_errors(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    code = vslam_main(["calibrate", str(tmp_path / "none.mp4"), "--board", BOARD, "--out",
                       str(tmp_path / "c.yaml")])
    err = capsys.readouterr().err
    assert code == 2 and "none.mp4: video not found" in err and len(err.strip().splitlines()) == 1
    bad = tmp_path / "bad.avi"
    bad.write_bytes(b"not a video")
    code = vslam_main(["calibrate", str(bad), "--board", BOARD, "--out", str(tmp_path / "c.yaml")])
    err = capsys.readouterr().err
    assert code == 2 and "bad.avi" in err and len(err.strip().splitlines()) == 1
    code = vslam_main(["calibrate", str(bad), "--board", BOARD, "--every", "-1"])
    assert code == 2 and "--every" in capsys.readouterr().err


def test_detect_chessboard_fallback_off_on_blank() -> None:
    assert detect_chessboard(np.full((100, 120), 128, np.uint8), parse_board(BOARD), fallback="off") == \
        "no 9x6 chessboard found"


def test_charuco_folder_sequence(tmp_path: Path) -> None:
    """Rendered ChArUco views, each held for 3 frames and followed by a 5 px motion-blurred frame: one view per
    position chosen, every blurred frame dropped."""
    spec = parse_board("charuco:7x5:0.04:0.03:DICT_5X5_100")
    cam = Camera(640, 480, 500.0, 500.0, 319.5, 239.5)
    texture = board_texture(spec)
    centre = np.array([0.14, 0.10, 0.0])
    paths = []
    blurred = set()
    for i, (rx, ry, x, y) in enumerate([(0.3, 0.1, -0.08, -0.05), (-0.3, 0.2, 0.08, -0.04),
                                        (0.1, -0.35, -0.06, 0.06), (-0.2, -0.2, 0.07, 0.05)]):
        rot = so3_exp(np.array([rx, ry, 0.05]))
        img = render_view(texture, cam, make_pose(rot, np.array([x, y, 0.6]) - rot @ centre), supersample=3)
        for k in range(3):
            paths.append(tmp_path / f"frame{4 * i + k}.png")
            cv2.imwrite(str(paths[-1]), img)
        paths.append(tmp_path / f"frame{4 * i + 3}.png")
        blurred.add(str(paths[-1]))
        cv2.imwrite(str(paths[-1]), cv2.filter2D(img, -1, np.ones((1, 5)) / 5))
    code = vslam_main(["calibrate", str(tmp_path), "--sequence", "--board", "charuco:7x5:0.04:0.03:DICT_5X5_100",
                       "--min-views", "3", "--out", str(tmp_path / "c.yaml")])
    assert code == 0
    seq = sequence_views([str(p) for p in paths], spec, SequenceOptions())
    assert [Path(d.name).name for d in seq.detections] == ["frame0.png", "frame4.png", "frame8.png", "frame12.png"]
    assert all(f.status in ("blurred", "no board") for f in seq.frames if f.name in blurred)
    assert seq.count("blurred") >= 3 and seq.count("redundant") == 8
