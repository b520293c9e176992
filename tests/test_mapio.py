"""Map files: save -> load round trip, rebuild into a Map, one-line errors, kill -9 during checkpoints."""

from __future__ import annotations

import json
import os
import random
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

import vslam
from vslam.errors import InputError
from vslam.mapio import load_map, save_map
from vslam.mapio.files import ARRAY_FILES

ROOT = Path(__file__).resolve().parents[1]
SAMPLE = ROOT / "datasets" / "tum_fr3_teddy_sample"


@pytest.fixture(scope="module")
def run_dir(sample_run_dir: Path) -> Path:
    """A synchronous run of the sample (shared, read only)."""
    return sample_run_dir


def _cli(*args: object) -> subprocess.CompletedProcess[str]:
    return subprocess.run([sys.executable, "-m", "vslam", *map(str, args)], capture_output=True, text=True,
                          cwd=ROOT, timeout=120)


def test_run_writes_a_map_that_round_trips(run_dir: Path, tmp_path: Path) -> None:
    saved = load_map(run_dir)
    assert saved.n_keyframes >= 10 and saved.n_landmarks >= 500
    assert saved.kf_has_words.any(), "words of keyframes that local mapping has processed"
    assert all(str(p).endswith(".png") for p in saved.kf_image_paths)
    again = load_map(save_map(saved, tmp_path / "map"))
    for name in (f for fields in ARRAY_FILES.values() for f in fields):
        a, b = getattr(saved, name), getattr(again, name)
        assert a.dtype == b.dtype and np.array_equal(a, b), name
    assert again.camera == saved.camera and again.config == saved.config
    assert again.slam_config().seed == 0


def test_to_map_gives_the_same_snapshot(run_dir: Path) -> None:
    from vslam.slam.system import Slam

    saved = load_map(run_dir / "map")
    m = saved.to_map()
    snap = m.snapshot()
    assert np.array_equal(snap.kf_ids, saved.kf_ids)
    assert np.array_equal(snap.kf_cam_from_world, saved.kf_cam_from_world)
    assert np.array_equal(snap.kf_timestamps, saved.kf_timestamps)
    assert np.array_equal(snap.point_ids, saved.point_ids)
    assert np.array_equal(snap.point_positions, saved.point_positions)
    assert np.array_equal(snap.point_colors, saved.point_colors)
    assert np.array_equal(snap.covisibility_edges, saved.covisibility_edges)
    assert np.array_equal(snap.covisibility_weights, saved.covisibility_weights)
    assert np.array_equal(snap.tree_edges, saved.tree_edges)
    p = m.points
    assert np.array_equal(p.descriptors[saved.point_ids], saved.point_descriptors)
    assert np.array_equal(p.normals[saved.point_ids], saved.point_normals)
    assert np.array_equal(p.max_distance[saved.point_ids], saved.point_max_distance)
    for kf_id, start in zip(saved.kf_ids.tolist(), saved.kf_offsets[:-1].tolist(), strict=True):
        kf = m.keyframes[kf_id]
        n = len(kf.features)
        assert np.array_equal(kf.point_ids, saved.kp_point_ids[start:start + n])
        assert np.array_equal(kf.features.descriptors, saved.kp_descriptors[start:start + n])
    # the map's copy of itself saves to the same arrays (what localization / continued mapping will load)
    slam = Slam(saved.camera, saved.slam_config())
    slam.map = m
    from vslam.mapio import take_map

    copy = take_map(slam).assemble()
    for name in ("kf_ids", "kf_cam_from_world", "kp_point_ids", "kp_words", "point_ids", "point_positions",
                 "obs_point", "obs_kf", "obs_keypoint", "covisibility_edges", "covisibility_weights"):
        assert np.array_equal(getattr(copy, name), getattr(saved, name)), name
    slam.close()


def _copy_map(run_dir: Path, tmp_path: Path) -> Path:
    import shutil

    target = tmp_path / "run" / "map"
    shutil.copytree(run_dir / "map", target)
    return target


@pytest.mark.parametrize("damage", ["truncated", "tampered", "version", "missing", "manifest"])
def test_damaged_map_is_a_one_line_error(run_dir: Path, tmp_path: Path, damage: str) -> None:
    folder = _copy_map(run_dir, tmp_path)
    victim = folder / "landmarks.npz"
    expect = "landmarks.npz"
    if damage == "truncated":
        data = victim.read_bytes()
        victim.write_bytes(data[: len(data) // 2])
    elif damage == "tampered":
        data = bytearray(victim.read_bytes())
        data[len(data) // 2] ^= 0xFF
        victim.write_bytes(bytes(data))
    elif damage == "version":
        manifest = json.loads((folder / "map.json").read_text())
        manifest["version"] = 99
        (folder / "map.json").write_text(json.dumps(manifest))
        expect = "map.json"
    elif damage == "missing":
        victim.unlink()
    else:
        (folder / "map.json").write_text('{"format": "vslam-map", "vers')
        expect = "map.json"
    with pytest.raises(InputError, match=expect):
        load_map(folder)
    proc = _cli("export", folder.parent, "--ply", tmp_path / "x.ply")
    assert proc.returncode == 2, proc.stderr
    lines = proc.stderr.strip().splitlines()
    assert len(lines) == 1 and expect in lines[0] and "Traceback" not in proc.stderr, proc.stderr
    assert not (tmp_path / "x.ply").exists()
    if damage in ("truncated", "tampered"):
        assert "sha256" in lines[0]


def test_old_map_is_used_while_the_new_one_is_renamed(run_dir: Path, tmp_path: Path) -> None:
    folder = _copy_map(run_dir, tmp_path)
    folder.rename(folder.with_name("map.old"))
    assert load_map(folder.parent).n_keyframes == load_map(run_dir).n_keyframes


_KILL_CHILD = """
import sys, time
from vslam.mapio import load_map, save_map
saved = load_map(sys.argv[1])
i = 0
while True:
    save_map(saved, sys.argv[2])
    i += 1
    print(i, flush=True)
"""


@pytest.mark.slow
def test_kill_during_checkpoints_leaves_a_readable_map(run_dir: Path, tmp_path: Path) -> None:
    rng = random.Random(0)
    target = tmp_path / "out" / "map"
    expected = load_map(run_dir)
    for attempt in range(20):
        child = subprocess.Popen([sys.executable, "-c", _KILL_CHILD, str(run_dir), str(target)],
                                 stdout=subprocess.PIPE, text=True, cwd=ROOT)
        assert child.stdout is not None
        first = child.stdout.readline()  # at least one checkpoint completed (or one from an earlier attempt)
        assert first.strip(), "the child wrote no checkpoint"
        time.sleep(rng.uniform(0.0, 0.3))
        os.kill(child.pid, signal.SIGKILL)
        child.wait()
        child.stdout.close()
        saved = load_map(target.parent)
        assert saved.n_keyframes == expected.n_keyframes, attempt
        assert np.array_equal(saved.point_positions, expected.point_positions), attempt


def test_checkpoints_during_a_run(tmp_path: Path) -> None:
    out = tmp_path / "run"
    result = vslam.run(SAMPLE, out=out, asynchronous=False, seed=0, max_frames=50, checkpoint_every=2)
    s = result.summary
    assert s["map_checkpoints"] >= 1
    assert s["map_checkpoints"] + s["map_checkpoints_skipped"] >= s["keyframes"] // 2 - 1
    assert s["map_take_ms_median"] < 20.0
    assert load_map(out).n_keyframes == s["keyframes"]


def test_checkpoint_writer_skips_while_busy(run_dir: Path, tmp_path: Path) -> None:
    from vslam.mapio import CheckpointWriter
    from vslam.mapio.model import MapCopy

    saved = load_map(run_dir)
    writer = CheckpointWriter(tmp_path / "map")

    class Slow(MapCopy):
        def assemble(self):  # type: ignore[no-untyped-def]
            time.sleep(0.3)
            return saved

    fields = {f: None for f in MapCopy.__dataclass_fields__}
    slow = Slow(**fields)  # type: ignore[arg-type]
    assert writer.submit(slow)
    time.sleep(0.05)
    assert not writer.submit(slow)
    writer.wait_idle(5)
    writer.close()
    assert writer.written == 1 and writer.skipped == 1
    assert load_map(tmp_path / "map").n_keyframes == saved.n_keyframes
