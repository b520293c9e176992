"""Input sequences on real data: layout detection, frames, timestamps, cameras, ground truth, bad input."""

from __future__ import annotations

import filecmp
import logging
import shutil
import subprocess
import sys
from pathlib import Path

import cv2
import numpy as np
import pytest

from vslam.camera import Camera
from vslam.errors import InputError
from vslam.sources import FileSequence, detect_layout, natural_key, open_sequence
from vslam.sources.tum import associate
from vslam.trajectory.io import read_trajectory, write_trajectory

ROOT = Path(__file__).resolve().parents[1]
DATA = (ROOT.parent / "shared" / "data").resolve()  # CI may reach it through a symlink
CALIB = ROOT / "calib"
SAMPLE = ROOT / "datasets" / "tum_fr3_teddy_sample"
TUM = DATA / "tum_fr3_teddy"
KITTI = DATA / "kitti_07" / "sequences" / "07"
EUROC = DATA / "euroc_v101_static"


def _need(path: Path) -> Path:
    if not path.exists():
        pytest.skip(f"shared data not available: {path}")
    return path


def _list_times(path: Path) -> list[float]:
    return [
        float(line.split()[0]) for line in path.read_text().splitlines() if line and not line.startswith("#")
    ]


def _tum_images(n: int) -> list[Path]:
    return sorted((_need(TUM) / "rgb").glob("*.png"))[:n]


# --------------------------------------------------------------------------------------------------- TUM


def test_tum_shared_folder() -> None:
    seq = open_sequence(_need(TUM))
    info = seq.info
    assert (info.layout, info.name, info.num_frames, info.has_depth) == ("tum", "tum_fr3_teddy", 200, True)
    assert info.camera == Camera.load(CALIB / "tum_fr3.yaml")
    assert isinstance(seq, FileSequence)
    np.testing.assert_array_equal(seq.timestamps, _list_times(TUM / "rgb.txt"))
    assert info.groundtruth is not None and len(info.groundtruth) == 8080
    assert info.groundtruth.timestamps[0] == pytest.approx(1341841873.4151)


def test_tum_frames_and_depth() -> None:
    seq = open_sequence(_need(TUM), max_frames=4, with_depth=True)
    frames = list(seq)
    assert len(frames) == 4 and seq.skipped == 0
    f = frames[0]
    assert f.index == 0 and f.timestamp == pytest.approx(1341841873.273798)
    assert f.image.shape == (480, 640) and f.image.dtype == np.uint8
    assert Path(f.path).resolve() == (TUM / "rgb" / "1341841873.273798.png").resolve()
    colour = cv2.imread(f.path, cv2.IMREAD_COLOR)
    gray = cv2.cvtColor(colour, cv2.COLOR_BGR2GRAY)
    assert np.abs(gray.astype(int) - f.image.astype(int)).max() <= 1
    assert f.depth is not None and f.depth.dtype == np.float32 and f.depth.shape == (480, 640)
    raw = cv2.imread(str(TUM / "depth" / "1341841873.273820.png"), cv2.IMREAD_UNCHANGED)
    np.testing.assert_allclose(f.depth, raw / 5000.0, rtol=1e-6)
    valid = f.depth[f.depth > 0]
    assert 0.3 < np.median(valid) < 5.0  # a hand-held Kinect looking at a teddy bear, in metres
    # depth is only loaded when asked for
    assert next(iter(open_sequence(TUM, max_frames=1))).depth is None


def test_tum_depth_association_matches_associate_py_output() -> None:
    """associated.txt (TUM tools, run on the full sequence) pairs the same rgb and depth files as we do."""
    seq = open_sequence(_need(TUM))
    assert isinstance(seq, FileSequence)
    ours = {r.path.name: (r.depth_path.name if r.depth_path else None) for r in seq.refs}
    checked = 0
    for line in (TUM / "associated.txt").read_text().splitlines():
        parts = line.split()
        rgb, depth = Path(parts[9]).name, Path(parts[11]).name
        if rgb in ours and (TUM / "depth" / depth).exists():
            assert ours[rgb] == depth
            checked += 1
    assert checked > 150
    # every match is within 20 ms, each depth used once
    times = [r.timestamp for r in seq.refs]
    d_times = _list_times(TUM / "depth.txt")
    match = associate(np.array(times), np.array(d_times))
    ok = match >= 0
    assert np.all(np.abs(np.array(times)[ok] - np.array(d_times)[match[ok]]) < 0.02)
    assert len(set(match[ok].tolist())) == int(ok.sum())


def test_associate_is_greedy_by_smallest_difference() -> None:
    # 0.010 takes 0.012 (2 ms apart) first, so 0.0 gets 0.019; nothing within 20 ms of 0.5
    m = associate(np.array([0.0, 0.010, 0.5]), np.array([0.012, 0.019, 0.9]))
    assert m.tolist() == [1, 0, -1]
    assert associate(np.array([0.0]), np.array([0.02])).tolist() == [-1]  # strictly closer than 20 ms


def test_bundled_sample() -> None:
    assert not (ROOT / "datasets" / "__init__.py").exists()
    assert (SAMPLE / "LICENSE.md").is_file() and (ROOT / "datasets" / "README.md").is_file()
    seq = open_sequence(SAMPLE)
    info = seq.info
    assert (info.layout, info.num_frames, info.has_depth) == ("tum", 100, True)
    assert info.camera == Camera.load(CALIB / "tum_fr3.yaml")
    for name in ("rgb.txt", "depth.txt", "groundtruth.txt"):
        assert "# file: 'rgbd_dataset_freiburg3_teddy.bag'" in (SAMPLE / name).read_text().splitlines()[1]
    assert info.groundtruth is not None and len(info.groundtruth) == 418
    t = seq.timestamps
    gt = info.groundtruth.timestamps
    assert gt[0] >= t[0] - 1.0 and gt[-1] <= t[-1] + 1.0 + 1e-6 and gt[-1] > t[-1] + 0.9
    assert sum(1 for _ in seq) == 100 and seq.skipped == 0
    if TUM.exists():  # copied byte for byte, the first 100 of each list
        assert _list_times(SAMPLE / "rgb.txt") == _list_times(TUM / "rgb.txt")[:100]
        assert _list_times(SAMPLE / "depth.txt") == _list_times(TUM / "depth.txt")[:100]
        for sub in ("rgb", "depth"):
            names = sorted(p.name for p in (SAMPLE / sub).iterdir())
            assert len(names) == 100
            _, mismatch, errors = filecmp.cmpfiles(SAMPLE / sub, TUM / sub, names, shallow=False)
            assert not mismatch and not errors
        full = read_trajectory(TUM / "groundtruth.txt")
        inside = (full.timestamps >= t[0] - 1.0) & (full.timestamps <= max(t[-1], gt[-1]) + 1e-9)
        np.testing.assert_array_equal(full.poses[inside], info.groundtruth.poses)


def test_tum_camera_from_header_and_explicit_camera(tmp_path: Path) -> None:
    folder = _tum_copy(tmp_path, "rgbd_dataset_freiburg1_desk_sample")
    lines = (folder / "rgb.txt").read_text().splitlines()
    (folder / "rgb.txt").write_text("\n".join(["# color images", "# file: 'x.bag'"] + lines[3:]) + "\n")
    assert open_sequence(folder).camera == Camera.load(CALIB / "tum_fr1.yaml")  # from the folder name
    other = tmp_path / "plain_name"
    folder.rename(other)
    with pytest.raises(InputError, match="--camera"):
        open_sequence(other)
    explicit = Camera.load(CALIB / "tum_fr2.yaml")
    assert open_sequence(other, camera=explicit).camera == explicit


def _tum_copy(tmp_path: Path, name: str = "tum", n: int = 5) -> Path:
    """A TUM folder in tmp with the first ``n`` frames (rgb/ files copied) and the original headers."""
    src = _need(TUM)
    folder = tmp_path / name
    (folder / "rgb").mkdir(parents=True)
    lines = (src / "rgb.txt").read_text().splitlines()
    keep = lines[:3] + lines[3 : 3 + n]
    for line in keep[3:]:
        shutil.copy(src / line.split()[1], folder / line.split()[1])
    (folder / "rgb.txt").write_text("\n".join(keep) + "\n")
    return folder


# ------------------------------------------------------------------------------------------------- KITTI


def test_kitti_sequence() -> None:
    seq = open_sequence(_need(KITTI))
    info = seq.info
    assert (info.layout, info.name, info.num_frames, info.has_depth) == ("kitti", "kitti_07", 160, False)
    cam = info.camera
    assert (cam.width, cam.height, cam.fx, cam.fy, cam.cx, cam.cy) == (
        1226,
        370,
        707.0912,
        707.0912,
        601.8873,
        183.1104,
    )
    assert cam.distortion == ()
    ref = Camera.load(CALIB / "kitti_04-12.yaml")
    assert (cam.width, cam.height, cam.fx, cam.fy, cam.cx, cam.cy, cam.fps) == (
        ref.width,
        ref.height,
        ref.fx,
        ref.fy,
        ref.cx,
        ref.cy,
        ref.fps,
    )
    assert cam.cam1_from_cam0 is not None and ref.cam1_from_cam0 is not None
    np.testing.assert_allclose(cam.cam1_from_cam0, ref.cam1_from_cam0, atol=1e-8)
    assert cam.cam1_from_cam0[3] == pytest.approx(-379.8145 / 707.0912)
    assert isinstance(seq, FileSequence)
    np.testing.assert_allclose(seq.timestamps, _list_times(KITTI / "times.txt"))
    assert seq.timestamps[1] == pytest.approx(0.1038752)
    gt = info.groundtruth
    assert gt is not None and len(gt) == 160 and gt.has_timestamps
    np.testing.assert_allclose(gt.timestamps, seq.timestamps)
    np.testing.assert_allclose(gt.poses[0], np.eye(4), atol=1e-9)
    assert gt.poses[1][2, 3] == pytest.approx(9.154274e-02)  # the car drives along +z of cam0
    with pytest.raises(InputError, match="KITTI odometry root: pass one sequence folder"):
        open_sequence(KITTI.parent.parent)
    frames = list(open_sequence(KITTI, max_frames=3))
    assert [f.index for f in frames] == [0, 1, 2]
    assert frames[2].image.shape == (370, 1226) and Path(frames[2].path).name == "000002.png"


def test_kitti_without_poses_and_bad_times(tmp_path: Path, caplog: pytest.LogCaptureFixture) -> None:
    seq_dir = tmp_path / "sequences" / "07"
    seq_dir.mkdir(parents=True)
    (seq_dir / "image_0").symlink_to(_need(KITTI) / "image_0")
    shutil.copy(KITTI / "calib.txt", seq_dir / "calib.txt")
    times = (KITTI / "times.txt").read_text().splitlines()
    (seq_dir / "times.txt").write_text("\n".join(times) + "\n")
    seq = open_sequence(seq_dir)
    assert seq.groundtruth is None and seq.name == "kitti_07"
    swapped = times[:5] + [times[6], times[5]] + times[7:]
    (seq_dir / "times.txt").write_text("\n".join(swapped) + "\n")
    with pytest.raises(InputError, match=r"times\.txt:7: timestamp goes backwards"):
        open_sequence(seq_dir)
    (seq_dir / "times.txt").write_text("\n".join(times[:100]) + "\n")
    with pytest.raises(InputError, match="100 times but image_0/ has 160 images"):
        open_sequence(seq_dir)
    (seq_dir / "times.txt").unlink()
    with caplog.at_level(logging.WARNING, logger="vslam.sources"):
        seq = open_sequence(seq_dir)  # KITTI's 10 Hz, with a warning
    assert "no times.txt" in caplog.text and "10 Hz" in caplog.text
    assert len(seq) == 160
    np.testing.assert_allclose(seq.timestamps, np.arange(160) / 10.0)
    np.testing.assert_allclose(open_sequence(seq_dir, fps=9.65).timestamps, np.arange(160) / 9.65)


def test_kitti_without_times_keeps_its_ground_truth(tmp_path: Path) -> None:
    """The poses file is read by index: pose k belongs to frame k, at the frames' rate."""
    seq_dir = tmp_path / "sequences" / "07"
    seq_dir.mkdir(parents=True)
    (seq_dir / "image_0").symlink_to(_need(KITTI) / "image_0")
    shutil.copy(KITTI / "calib.txt", seq_dir / "calib.txt")
    (tmp_path / "poses").mkdir()
    shutil.copy(KITTI.parent.parent / "poses" / "07.txt", tmp_path / "poses" / "07.txt")
    seq = open_sequence(seq_dir)
    with_times = open_sequence(KITTI)
    assert seq.groundtruth is not None and with_times.groundtruth is not None
    np.testing.assert_array_equal(seq.groundtruth.poses, with_times.groundtruth.poses)
    np.testing.assert_allclose(seq.groundtruth.timestamps, seq.timestamps)


# ------------------------------------------------------------------------------------------------- EuRoC


def test_euroc_folder_and_mav0() -> None:
    for path in (_need(EUROC), EUROC / "mav0"):
        assert detect_layout(path) == "euroc"
        seq = open_sequence(path)
        info = seq.info
        assert (info.layout, info.name, info.num_frames, Path(info.path).resolve()) == (
            "euroc",
            "euroc_v101_static",
            40,
            (EUROC / "mav0").resolve(),
        )
        assert info.groundtruth is None  # state_groundtruth_estimate0/data.csv is missing here
    assert isinstance(seq, FileSequence)
    assert seq.timestamps[0] == pytest.approx(1403715273.262142976, abs=1e-6)
    assert np.diff(seq.timestamps) == pytest.approx(np.full(39, 0.05), abs=1e-6)
    cam = seq.camera
    ref = Camera.load(CALIB / "euroc_cam0.yaml")
    assert (cam.width, cam.height, cam.fx, cam.fy, cam.cx, cam.cy, cam.distortion, cam.fps) == (
        752,
        480,
        458.654,
        457.296,
        367.215,
        248.375,
        (-0.28340811, 0.07395907, 0.00019359, 1.76187114e-05),
        20.0,
    )
    assert cam.cam1_from_cam0 is not None and ref.cam1_from_cam0 is not None
    np.testing.assert_allclose(cam.cam1_from_cam0, ref.cam1_from_cam0, atol=1e-9)
    np.testing.assert_allclose(cam.extra["body_from_cam"], ref.extra["body_from_cam"])
    assert np.linalg.norm(np.reshape(cam.cam1_from_cam0, (4, 4))[:3, 3]) == pytest.approx(0.1101, abs=1e-4)
    cam1 = Camera.load(CALIB / "euroc_cam1.yaml")
    assert (cam1.fx, cam1.cx) == (457.587, 379.999)
    frame = next(iter(seq))
    assert frame.image.shape == (480, 752) and Path(frame.path).parent == EUROC / "mav0" / "cam0" / "data"


def test_euroc_groundtruth_csv_is_moved_into_cam0(tmp_path: Path) -> None:
    src = _need(EUROC) / "mav0"
    mav0 = tmp_path / "V1_01_easy" / "mav0"
    (mav0 / "state_groundtruth_estimate0").mkdir(parents=True)
    for cam in ("cam0", "cam1"):
        (mav0 / cam).symlink_to(src / cam)
    body = read_trajectory(
        src / "state_groundtruth_estimate0" / "groundtruth_V101_tum_from_evo.txt", fmt="tum"
    )
    write_trajectory(mav0 / "state_groundtruth_estimate0" / "data.csv", body, fmt="euroc")
    seq = open_sequence(mav0.parent)
    gt = seq.groundtruth
    assert seq.name == "V1_01_easy" and gt is not None and len(gt) == len(body)
    body_from_cam = np.reshape(seq.camera.extra["body_from_cam"], (4, 4))
    np.testing.assert_allclose(gt.poses, body.poses @ body_from_cam, atol=1e-6)
    np.testing.assert_allclose(gt.timestamps, body.timestamps, atol=1e-6)


def test_euroc_bad_data_csv(tmp_path: Path) -> None:
    src = _need(EUROC) / "mav0"
    mav0 = tmp_path / "mav0"
    (mav0 / "cam0").mkdir(parents=True)
    (mav0 / "cam0" / "data").symlink_to(src / "cam0" / "data")
    shutil.copy(src / "cam0" / "sensor.yaml", mav0 / "cam0" / "sensor.yaml")
    lines = (src / "cam0" / "data.csv").read_text().splitlines()
    (mav0 / "cam0" / "data.csv").write_text("\n".join(lines[:4] + [lines[3]] + lines[4:]) + "\n")
    with pytest.raises(InputError, match=r"data\.csv:5: duplicate timestamp"):
        open_sequence(mav0)
    (mav0 / "cam0" / "data.csv").write_text("\n".join(lines) + "\n")
    text = (mav0 / "cam0" / "sensor.yaml").read_text()
    (mav0 / "cam0" / "sensor.yaml").write_text(text.replace("intrinsics:", "intrinsix:"))
    with pytest.raises(InputError, match=r"sensor\.yaml: missing key\(s\): intrinsics"):
        open_sequence(mav0)


# ----------------------------------------------------------------------------------- image folders, video


def test_natural_key() -> None:
    names = ["img10.png", "img2.png", "IMG1.png", "img1b.png", "a.png"]
    assert sorted(names, key=natural_key) == ["a.png", "IMG1.png", "img1b.png", "img2.png", "img10.png"]


def test_image_folder_natural_sort_and_fps(tmp_path: Path) -> None:
    src = _tum_images(3)
    for name, image in zip(("img2.png", "img10.png", "img1.png"), src, strict=True):
        shutil.copy(image, tmp_path / name)
    (tmp_path / "notes.txt").write_text("not an image")
    cam = Camera.load(CALIB / "tum_fr3.yaml")
    assert detect_layout(tmp_path) == "images"
    seq = open_sequence(tmp_path, camera=cam, fps=10.0)
    assert (seq.layout, seq.info.num_frames, seq.info.groundtruth, seq.info.has_depth) == (
        "images",
        3,
        None,
        False,
    )
    frames = list(seq)
    assert [Path(f.path).name for f in frames] == ["img1.png", "img2.png", "img10.png"]
    assert [f.timestamp for f in frames] == [0.0, 0.1, 0.2]
    assert [f.index for f in frames] == [0, 1, 2]
    assert all(f.image.ndim == 2 and f.image.dtype == np.uint8 for f in frames)
    # fps from the camera file (30), and the errors without fps / without camera
    assert [f.timestamp for f in open_sequence(tmp_path, camera=cam)] == pytest.approx([0, 1 / 30, 2 / 30])
    no_fps = Camera(640, 480, 535.4, 539.2, 320.1, 247.6)
    with pytest.raises(InputError, match="--fps"):
        open_sequence(tmp_path, camera=no_fps)
    with pytest.raises(InputError, match="--camera"):
        open_sequence(tmp_path, fps=30)
    assert len(list(open_sequence(tmp_path, camera=no_fps, fps=5, max_frames=2))) == 2


def test_video_round_trip(tmp_path: Path) -> None:
    src = _tum_images(6)
    video = tmp_path / "clip.avi"
    writer = cv2.VideoWriter(str(video), cv2.VideoWriter_fourcc(*"MJPG"), 30.0, (640, 480))
    assert writer.isOpened()
    originals = []
    for p in src:
        image = cv2.imread(str(p), cv2.IMREAD_COLOR)
        originals.append(cv2.cvtColor(image, cv2.COLOR_BGR2GRAY))
        writer.write(image)
    writer.release()
    cam = Camera.load(CALIB / "tum_fr3.yaml")
    assert detect_layout(video) == "video"
    seq = open_sequence(video, camera=cam)
    assert (seq.layout, seq.name, seq.info.num_frames) == ("video", "clip", 6)
    frames = list(seq)
    assert len(frames) == 6 and seq.skipped == 0
    assert [f.timestamp for f in frames] == pytest.approx([k / 30 for k in range(6)], abs=1e-6)
    assert frames[3].path == f"{video.resolve()}#3"
    for f, original in zip(frames, originals, strict=True):
        assert f.image.shape == (480, 640) and f.image.dtype == np.uint8
        assert np.abs(f.image.astype(float) - original).mean() < 6.0  # MJPG is lossy
    assert [f.timestamp for f in open_sequence(video, camera=cam, fps=10)] == pytest.approx(
        [k / 10 for k in range(6)]
    )
    assert len(list(open_sequence(video, camera=cam, max_frames=2))) == 2
    with pytest.raises(InputError, match="--camera"):
        open_sequence(video)
    with pytest.raises(InputError, match=r"640x480 but the camera is 1226x370"):
        open_sequence(video, camera=Camera.load(CALIB / "kitti_04-12.yaml"))
    bad = tmp_path / "broken.mp4"
    bad.write_bytes(b"\x00not a video" * 100)
    with pytest.raises(InputError, match="cannot open video"):
        open_sequence(bad, camera=cam)


# ------------------------------------------------------------------------------------------------ bad input


def test_missing_path_and_empty_folder(tmp_path: Path) -> None:
    with pytest.raises(InputError, match="no such file or folder") as exc:
        open_sequence(tmp_path / "nope")
    assert "nope" in str(exc.value) and "\n" not in str(exc.value)
    empty = tmp_path / "empty"
    empty.mkdir()
    with pytest.raises(InputError, match="folder is empty"):
        open_sequence(empty, camera=Camera.load(CALIB / "tum_fr3.yaml"), fps=30)
    (empty / "readme.txt").write_text("x")
    with pytest.raises(InputError, match="no images in folder"):
        open_sequence(empty)
    single = tmp_path / "one.png"
    single.write_bytes(b"x")
    with pytest.raises(InputError, match="single image"):
        open_sequence(single)


def test_corrupt_and_truncated_images_are_skipped(tmp_path: Path, caplog: pytest.LogCaptureFixture) -> None:
    src = _tum_images(3)
    for k, p in enumerate(src):
        shutil.copy(p, tmp_path / f"frame{2 * k}.png")
    data = src[0].read_bytes()
    (tmp_path / "frame1.png").write_bytes(data[: len(data) // 2])  # truncated PNG
    (tmp_path / "frame3.png").write_bytes(b"garbage" * 50)  # corrupt
    jpeg = cv2.imencode(".jpg", cv2.imread(str(src[1])))[1].tobytes()
    (tmp_path / "frame5.jpg").write_bytes(jpeg[: len(jpeg) - 200])  # truncated JPEG
    (tmp_path / "frame6.jpg").write_bytes(jpeg)
    seq = open_sequence(tmp_path, camera=Camera.load(CALIB / "tum_fr3.yaml"), fps=10)
    assert seq.info.num_frames == 7
    with caplog.at_level(logging.WARNING, logger="vslam.sources"):
        frames = list(seq)
    assert seq.skipped == 3
    assert [Path(f.path).name for f in frames] == ["frame0.png", "frame2.png", "frame4.png", "frame6.jpg"]
    assert [f.index for f in frames] == [0, 2, 4, 6] and frames[1].timestamp == pytest.approx(0.2)
    logged = caplog.text
    for name in ("frame1.png", "frame3.png", "frame5.jpg"):
        assert name in logged
    assert "truncated PNG" in logged and "truncated JPEG" in logged
    assert sum(1 for _ in seq) == 4 and seq.skipped == 3  # a second pass counts afresh


def test_image_size_mismatch(tmp_path: Path) -> None:
    with pytest.raises(InputError) as exc:
        open_sequence(_need(TUM), camera=Camera.load(CALIB / "kitti_04-12.yaml"))
    message = str(exc.value)
    assert "1341841873.273798.png" in message and "640x480" in message and "1226x370" in message
    # an image of another size in the middle of a folder
    for k, p in enumerate(_tum_images(2)):
        shutil.copy(p, tmp_path / f"{k}.png")
    cv2.imwrite(str(tmp_path / "2.png"), np.zeros((240, 320), np.uint8))
    seq = open_sequence(tmp_path, camera=Camera.load(CALIB / "tum_fr3.yaml"), fps=30)
    with pytest.raises(InputError, match=r"2\.png: image is 320x240 but the camera is 640x480"):
        list(seq)


def test_tum_bad_timestamps(tmp_path: Path) -> None:
    folder = _tum_copy(tmp_path)
    lines = (folder / "rgb.txt").read_text().splitlines()
    swapped = lines[:4] + [lines[5], lines[4]] + lines[6:]
    (folder / "rgb.txt").write_text("\n".join(swapped) + "\n")
    with pytest.raises(InputError, match=r"rgb\.txt:6: timestamp goes backwards"):
        open_sequence(folder)
    (folder / "rgb.txt").write_text("\n".join(lines[:5] + [lines[4]] + lines[5:]) + "\n")
    with pytest.raises(InputError, match=r"rgb\.txt:6: duplicate timestamp"):
        open_sequence(folder)
    (folder / "rgb.txt").write_text("\n".join(lines[:4] + ["oops rgb/x.png"]) + "\n")
    with pytest.raises(InputError, match=r"rgb\.txt:5: not a timestamp"):
        open_sequence(folder)
    (folder / "rgb.txt").write_text("\n".join(lines[:3]) + "\n")
    with pytest.raises(InputError, match=r"rgb\.txt: lists no images"):
        open_sequence(folder)


def test_tum_missing_image_file_is_skipped(tmp_path: Path) -> None:
    folder = _tum_copy(tmp_path)
    missing = sorted((folder / "rgb").iterdir())[2]
    missing.unlink()
    seq = open_sequence(folder)
    assert len(list(seq)) == 4 and seq.skipped == 1


def test_camera_file_missing_a_key(tmp_path: Path) -> None:
    bad = tmp_path / "cam.yaml"
    bad.write_text((CALIB / "tum_fr3.yaml").read_text().replace("fy: 539.2\n", ""))
    with pytest.raises(InputError, match=r"cam\.yaml: camera file is missing key\(s\): fy"):
        Camera.load(bad)


def test_all_calib_files_load() -> None:
    names = sorted(p.name for p in CALIB.glob("*.yaml"))
    for name in (
        "tum_fr1.yaml",
        "tum_fr2.yaml",
        "tum_fr3.yaml",
        "euroc_cam0.yaml",
        "euroc_cam1.yaml",
        "kitti_00-02.yaml",
        "kitti_03.yaml",
        "kitti_04-12.yaml",
    ):
        assert name in names
    fr1 = Camera.load(CALIB / "tum_fr1.yaml")
    assert fr1.distortion == (0.2624, -0.9531, -0.0054, 0.0026, 1.1633) and fr1.depth_scale == 5000
    k00 = Camera.load(CALIB / "kitti_00-02.yaml")
    assert (k00.width, k00.height, k00.fx, k00.cx, k00.cy) == (1241, 376, 718.856, 607.1928, 185.2157)
    assert k00.cam1_from_cam0 is not None and k00.cam1_from_cam0[3] == pytest.approx(-386.1448 / 718.856)


def test_dataset_info_tool() -> None:
    tool = ROOT / "tools" / "dataset_info.py"
    ok = subprocess.run([sys.executable, str(tool), str(SAMPLE)], capture_output=True, text=True, timeout=60)
    assert ok.returncode == 0 and "layout:       tum" in ok.stdout and "418 poses" in ok.stdout
    bad = subprocess.run(
        [sys.executable, str(tool), "/nonexistent/x"], capture_output=True, text=True, timeout=60
    )
    assert bad.returncode == 2 and "Traceback" not in bad.stderr and len(bad.stderr.strip().splitlines()) == 1
