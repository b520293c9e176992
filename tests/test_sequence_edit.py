"""Sequence edits (reverse, palindrome, jump back, blackout): the exact frames, timestamps and ground truth on a tiny
synthetic sequence whose images say which frame they are, the lost-run statistics, the CLI and suite errors, the
peer's options, and a blackout run on the bundled sample that loses tracking at the blackout."""

from __future__ import annotations

import json
from pathlib import Path

import cv2
import numpy as np
import pytest

from vslam.bench.peer import PeerConfig, peer_command, peer_edit_arguments, peer_reference, peer_sequence
from vslam.bench.runner import run_command
from vslam.bench.suite import load_suite
from vslam.camera import Camera
from vslam.cli import main
from vslam.errors import InputError
from vslam.lost_runs import lost_runs, relocalization_frames_max
from vslam.sources import FileSequence, SequenceInfo, open_sequence
from vslam.sources.base import FrameRef
from vslam.sources.edit import EditedSequence, EditError, SequenceEdit, edit_sequence
from vslam.trajectory.io import Trajectory, read_trajectory

ROOT = Path(__file__).resolve().parents[1]
SAMPLE = ROOT / "datasets" / "tum_fr3_teddy_sample"

#: frame times of the synthetic sequence: irregular spacing
STAMPS = [100.0, 100.031, 100.07, 100.1, 100.129, 100.161, 100.2]
#: the synthetic ground truth: 100 Hz from 100.06 s on (frames 0 and 1 have none within 20 ms)
GT_START, GT_STEP, GT_COUNT = 100.06, 0.01, 20
PERIOD = float(np.median(np.diff(STAMPS)))  # the frame period: the median spacing (0.0315 s)


def pose_at(t: float) -> np.ndarray:
    """The synthetic ground-truth pose at ``t``: the camera at x = t."""
    pose = np.eye(4)
    pose[0, 3] = t
    return pose


@pytest.fixture()
def tiny(tmp_path: Path) -> FileSequence:
    """7 frames, 16x12, frame i's image filled with 10 * (i + 1); a 100 Hz ground truth with x = its time."""
    camera = Camera(width=16, height=12, fx=20.0, fy=20.0, cx=8.0, cy=6.0)
    refs = []
    for i, t in enumerate(STAMPS):
        path = tmp_path / f"{i}.png"
        cv2.imwrite(str(path), np.full((12, 16), 10 * (i + 1), dtype=np.uint8))
        refs.append(FrameRef(i, t, path))
    gt_t = GT_START + GT_STEP * np.arange(GT_COUNT)
    gt = Trajectory(gt_t, np.stack([pose_at(t) for t in gt_t]))
    info = SequenceInfo("tiny", "images", tmp_path, camera, len(refs), False, gt)
    return FileSequence(info, refs)


def source_of(image: np.ndarray) -> int | None:
    """The source frame an image of the tiny sequence shows (``None``: black)."""
    value = int(image[0, 0])
    assert (image == value).all()
    return None if value == 0 else value // 10 - 1


def expected_gt_x(source: int) -> float | None:
    """The x of the ground-truth pose nearest to the source frame's time within 20 ms, worked out by hand."""
    t = STAMPS[source]
    if t < GT_START - 0.02:
        return None
    k = round((t - GT_START) / GT_STEP)
    return GT_START + GT_STEP * k


def check(tiny: FileSequence, edit: SequenceEdit, sources: list[int | None], stamps: list[float]) -> EditedSequence:
    """The edited tiny sequence yields the frames of ``sources`` (None: black) at ``stamps``, and its ground truth
    has each non-black and black frame's source pose at the new stamp."""
    edited = edit_sequence(tiny, edit)
    assert isinstance(edited, EditedSequence)
    frames = list(edited)
    assert len(edited) == len(frames) == len(sources)
    assert [f.index for f in frames] == list(range(len(sources)))
    assert [source_of(f.image) for f in frames] == sources
    assert [f.path == "" for f in frames] == [s is None for s in sources]
    np.testing.assert_allclose([f.timestamp for f in frames], stamps, rtol=0, atol=1e-9)
    assert np.all(np.diff([f.timestamp for f in frames]) > 0)
    assert edited.sources is not None
    gt = edited.groundtruth
    assert gt is not None
    want = [(stamps[k], expected_gt_x(int(s))) for k, s in enumerate(edited.sources)]
    want = [(t, x) for t, x in want if x is not None]
    np.testing.assert_allclose(gt.timestamps, [t for t, _ in want], rtol=0, atol=1e-9)
    np.testing.assert_allclose(gt.positions[:, 0], [x for _, x in want], rtol=0, atol=1e-9)
    return edited


# ------------------------------------------------------------------------------------------ the edits


def test_reverse(tiny: FileSequence) -> None:
    t0, t6 = STAMPS[0], STAMPS[-1]
    edited = check(tiny, SequenceEdit(reverse=True), [6, 5, 4, 3, 2, 1, 0], [t0 + t6 - t for t in STAMPS[::-1]])
    assert edited.sources is not None and edited.sources.tolist() == [6, 5, 4, 3, 2, 1, 0]
    assert edited.groundtruth is not None and len(edited.groundtruth) == 5  # frames 0 and 1 have no ground truth


def test_palindrome_matches_the_peers_retiming(tiny: FileSequence) -> None:
    t_last = STAMPS[-1]
    back = [t_last + (t_last - STAMPS[i]) for i in range(5, -1, -1)]  # run_peer.py palindrome()
    check(tiny, SequenceEdit(palindrome=True), [0, 1, 2, 3, 4, 5, 6, 5, 4, 3, 2, 1, 0], STAMPS + back)


def test_jump_back(tiny: FileSequence) -> None:
    cut = STAMPS[4] + PERIOD  # frame 2 one period after frame 4, then its own spacing
    again = [cut + STAMPS[i] - STAMPS[2] for i in range(2, 7)]
    check(tiny, SequenceEdit(jump_back=(4, 2)), [0, 1, 2, 3, 4, 2, 3, 4, 5, 6], STAMPS[:5] + again)


def test_jump_back_one_frame_and_from_the_last(tiny: FileSequence) -> None:
    # 4 -> 3 is a step back by one frame: spaced by the frames' own distance, not a cut
    t = STAMPS
    back = t[4] + (t[4] - t[3])
    check(tiny, SequenceEdit(jump_back=(4, 3)), [0, 1, 2, 3, 4, 3, 4, 5, 6],
          t[:5] + [back, back + t[4] - t[3], back + t[5] - t[3], back + t[6] - t[3]])
    cut = t[6] + PERIOD
    check(tiny, SequenceEdit(jump_back=(6, 0)), list(range(7)) * 2, t + [cut + x - t[0] for x in t])


def test_blackout_keeps_timestamps_and_ground_truth(tiny: FileSequence) -> None:
    edited = check(tiny, SequenceEdit(blackout=(2, 3)), [0, 1, None, None, None, 5, 6], STAMPS)
    assert edited.black.tolist() == [2, 3, 4]
    assert edited.groundtruth is not None and len(edited.groundtruth) == 5  # the black frames 2..4 keep theirs


def test_blackout_counts_in_the_edited_order(tiny: FileSequence) -> None:
    cut = STAMPS[4] + PERIOD
    again = [cut + STAMPS[i] - STAMPS[2] for i in range(2, 7)]
    # positions 4..6 of 0 1 2 3 4 | 2 3 4 5 6: the frames on both sides of the cut
    check(tiny, SequenceEdit(jump_back=(4, 2), blackout=(4, 3)), [0, 1, 2, 3, None, None, None, 4, 5, 6],
          STAMPS[:5] + again)
    t0, t6 = STAMPS[0], STAMPS[-1]
    check(tiny, SequenceEdit(reverse=True, blackout=(0, 2)), [None, None, 4, 3, 2, 1, 0],
          [t0 + t6 - t for t in STAMPS[::-1]])


def test_unreadable_source_image_is_skipped_and_counted(tiny: FileSequence) -> None:
    tiny.refs[3].path.write_bytes(b"not an image")
    edited = edit_sequence(tiny, SequenceEdit(palindrome=True, blackout=(5, 1)))
    frames = list(edited)
    assert [source_of(f.image) for f in frames] == [0, 1, 2, 4, None, 6, 5, 4, 2, 1, 0]
    assert [f.index for f in frames] == [0, 1, 2, 4, 5, 6, 7, 8, 10, 11, 12]
    assert edited.skipped == 2


def test_no_edit_is_the_sequence_itself(tiny: FileSequence) -> None:
    assert edit_sequence(tiny, SequenceEdit()) is tiny
    assert SequenceEdit().is_identity


def test_edit_values_are_checked(tiny: FileSequence) -> None:
    bad = [
        (dict(jump_back=(2, 4)), "jump_back", "greater"),
        (dict(jump_back=(3, 3)), "jump_back", "greater"),
        (dict(jump_back=(3, -1)), "jump_back", ">= 0"),
        (dict(jump_back=(3,)), "jump_back", "two whole numbers"),
        (dict(jump_back=(3.5, 1)), "jump_back", "two whole numbers"),
        (dict(blackout=(-1, 3)), "blackout", ">= 0"),
        (dict(blackout=(1, 0)), "blackout", "at least 1"),
        (dict(reverse=1), "reverse", "true or false"),
        (dict(reverse=True, palindrome=True), "edit", "exclude each other"),
        (dict(palindrome=True, jump_back=(3, 1)), "edit", "exclude each other"),
    ]
    for kwargs, field, words in bad:
        with pytest.raises(EditError, match=words) as info:
            SequenceEdit(**kwargs)  # type: ignore[arg-type]
        assert info.value.field == field
    with pytest.raises(InputError, match="no frame 7 to jump from"):
        edit_sequence(tiny, SequenceEdit(jump_back=(7, 1)))
    with pytest.raises(InputError, match="goes past the last frame"):
        edit_sequence(tiny, SequenceEdit(blackout=(5, 3)))
    edit_sequence(tiny, SequenceEdit(palindrome=True, blackout=(10, 3)))  # 13 frames: fits


def test_video_takes_a_blackout_but_no_reordering(tmp_path: Path) -> None:
    video = tmp_path / "v.avi"
    writer = cv2.VideoWriter(str(video), cv2.VideoWriter_fourcc(*"MJPG"), 10.0, (32, 24))
    for i in range(6):
        writer.write(np.full((24, 32, 3), 40 * (i + 1), dtype=np.uint8))
    writer.release()
    camera = Camera(width=32, height=24, fx=30.0, fy=30.0, cx=16.0, cy=12.0)
    sequence = open_sequence(video, camera, fps=10.0)
    frames = list(edit_sequence(sequence, SequenceEdit(blackout=(2, 2))))
    assert [f.index for f in frames] == list(range(6))
    assert [int(f.image.max()) == 0 for f in frames] == [False, False, True, True, False, False]
    np.testing.assert_allclose([f.timestamp for f in frames], np.arange(6) / 10.0)
    with pytest.raises(InputError, match="extract its frames"):
        edit_sequence(sequence, SequenceEdit(reverse=True))


# ------------------------------------------------------------------------------------------ lost runs


def test_lost_runs_and_relocalization() -> None:
    ok = [bool(c == "T") for c in "FFTTFFTTTFFFTF"]  # not initialized, tracked, lost 2, back, lost 3, back, lost
    assert lost_runs(ok) == [(4, 2), (9, 3), (13, 1)]
    assert relocalization_frames_max(lost_runs(ok), len(ok)) == 3  # the last run never came back
    same = {i: 0 for i in range(14)}
    assert relocalization_frames_max(lost_runs(ok), len(ok), same) == 3
    new_map_after_second = {**same, 12: 1}  # tracking came back in another map after the second run
    assert relocalization_frames_max(lost_runs(ok), len(ok), new_map_after_second) == 2
    assert lost_runs([False, False]) == []
    assert relocalization_frames_max([], 5) is None
    assert relocalization_frames_max([(3, 2)], 5) is None


# ------------------------------------------------------------------------------------------ command line


def run_error(capsys: pytest.CaptureFixture[str], tmp_path: Path, *args: str) -> str:
    code = main(["run", str(SAMPLE), "--out", str(tmp_path / "o"), "--quiet", "--sync", *args])
    err = capsys.readouterr().err
    lines = [ln for ln in err.splitlines() if ln.strip()]
    assert code == 2, err
    assert len(lines) == 1, err
    assert lines[0].startswith("vslam run: error: ")
    return lines[0]


@pytest.mark.parametrize(("args", "words"), [
    (["--jump-back", "60:140"], ["--jump-back 60:140", "A must be greater than B"]),
    (["--jump-back", "140"], ["--jump-back 140", "expected A:B"]),
    (["--jump-back", "a:b"], ["--jump-back a:b", "expected A:B"]),
    (["--blackout", "10:0"], ["--blackout 10:0", "COUNT must be at least 1"]),
    (["--blackout", "1:2:3"], ["--blackout 1:2:3", "expected START:COUNT"]),
    (["--reverse", "--palindrome"], ["--reverse and --palindrome exclude each other"]),
    (["--palindrome", "--jump-back", "140:60"], ["--palindrome and --jump-back exclude each other"]),
    (["--jump-back", "100:60"], [str(SAMPLE), "no frame 100", "100 frames"]),
    (["--max-frames", "50", "--blackout", "45:10"], [str(SAMPLE), "goes past the last frame", "50 frames"]),
])
def test_cli_bad_edit_options(capsys: pytest.CaptureFixture[str], tmp_path: Path, args: list[str],
                              words: list[str]) -> None:
    line = run_error(capsys, tmp_path, *args)
    for w in words:
        assert w in line, line
    assert not (tmp_path / "o" / "summary.json").exists()


# ------------------------------------------------------------------------------------------ bench


def write_suite(tmp_path: Path, body: str) -> Path:
    suite = tmp_path / "suite.yaml"
    suite.write_text(body)
    return suite


def test_suite_edit_entries(tmp_path: Path) -> None:
    suite = write_suite(tmp_path, f"""
- name: jb
  path: {SAMPLE}
  edit: {{jump_back: [80, 30], blackout: [5, 2]}}
- name: pal
  path: {SAMPLE}
  edit: {{palindrome: true}}
- name: plain
  path: {SAMPLE}
""")
    jb, pal, plain = load_suite(suite)
    assert jb.edit == SequenceEdit(jump_back=(80, 30), blackout=(5, 2))
    cmd = run_command(jb, 1, tmp_path / "out")
    assert cmd[cmd.index("--jump-back") + 1] == "80:30" and cmd[cmd.index("--blackout") + 1] == "5:2"
    assert "--palindrome" in run_command(pal, 1, tmp_path / "out")
    assert plain.edit is None and not {"--reverse", "--palindrome", "--jump-back", "--blackout"} & set(
        run_command(plain, 1, tmp_path / "out"))
    # the peer makes the palindrome (run_peer.py --palindrome), not our jump back (its --jump-back N differs)
    assert peer_edit_arguments(pal) == ["--palindrome"] and peer_edit_arguments(plain) == []
    assert peer_edit_arguments(jb) is None
    peer = PeerConfig(python=Path("python"), script=ROOT / "tools" / "x" / "run_peer.py")
    assert peer_sequence(jb, peer) is None
    assert "--palindrome" in peer_command(pal, "tum_fr3_teddy", tmp_path / "peer", peer)


@pytest.mark.parametrize(("edit", "words"), [
    ("{jump_back: [60, 140]}", ["entry 'e'", "edit.jump_back", "A must be greater than B"]),
    ("{jump_back: 140}", ["entry 'e'", "edit.jump_back", "two whole numbers"]),
    ("{blackout: [1, 0]}", ["entry 'e'", "edit.blackout", "COUNT"]),
    ("{reverse: true, palindrome: true}", ["entry 'e'", "edit:", "exclude each other"]),
    ("{rewind: true}", ["entry 'e'", "unknown keys ['rewind']"]),
    ("[reverse]", ["entry 'e'", "edit must be a mapping"]),
])
def test_suite_bad_edit(tmp_path: Path, edit: str, words: list[str]) -> None:
    suite = write_suite(tmp_path, f"- name: e\n  path: {SAMPLE}\n  edit: {edit}\n")
    with pytest.raises(InputError) as info:
        load_suite(suite)
    message = str(info.value)
    assert message.startswith(str(suite))
    for w in words:
        assert w in message, message


def test_suite_edit_takes_no_groundtruth_file(tmp_path: Path) -> None:
    suite = write_suite(tmp_path, f"- name: e\n  path: {SAMPLE}\n  groundtruth: {SAMPLE / 'groundtruth.txt'}\n"
                        "  edit: {reverse: true}\n")
    with pytest.raises(InputError, match="edited groundtruth.tum"):
        load_suite(suite)


def test_peer_reference_is_the_edited_ground_truth(tmp_path: Path) -> None:
    suite = write_suite(tmp_path, f"- name: pal\n  path: {SAMPLE}\n  max_frames: 20\n  edit: {{palindrome: true}}\n")
    (entry,) = load_suite(suite)
    t = open_sequence(SAMPLE, max_frames=20).timestamps
    fed = np.concatenate([t, t[-1] + (t[-1] - t[-2::-1])])  # what run_peer.py --palindrome feeds
    config_dir = tmp_path / "cfg"
    config_dir.mkdir()
    rows = "".join(f"{k}\t0\t{x:.6f}\timg\t\n" for k, x in enumerate(fed))
    (config_dir / "frames_fed.tsv").write_text("idx\tsrc_frame\tt\timage\tdepth\n" + rows)
    reference = read_trajectory(peer_reference(entry, config_dir, tmp_path))
    edited = edit_sequence(open_sequence(SAMPLE, max_frames=20), SequenceEdit(palindrome=True))
    assert edited.groundtruth is not None
    np.testing.assert_allclose(reference.timestamps, edited.groundtruth.timestamps, atol=1e-6)
    np.testing.assert_allclose(reference.poses, edited.groundtruth.poses, atol=1e-6)
    # the backward half's poses are the forward half's, mirrored
    half = len(reference) // 2
    np.testing.assert_allclose(reference.positions[: half], reference.positions[-1 : -half - 1 : -1], atol=1e-6)
    (config_dir / "frames_fed.tsv").write_text("idx\tsrc_frame\tt\timage\tdepth\n" +
                                               "".join(f"{k}\t0\t{x:.6f}\timg\t\n" for k, x in enumerate(fed[:-1])))
    with pytest.raises(InputError, match="not those of the edit"):
        peer_reference(entry, config_dir, tmp_path)


# ------------------------------------------------------------------------------------------ a real run


@pytest.mark.slow
def test_blackout_run_on_the_sample(tmp_path: Path) -> None:
    """50 sample frames with frames 38..45 black: tracking, initialized early and never lost before, is lost at
    the first black frame for at least the blackout; the output ground truth is the edited one, black frames
    included."""
    out = tmp_path / "bo"
    assert main(["run", str(SAMPLE), "--out", str(out), "--sync", "--quiet", "--max-frames", "50",
                 "--blackout", "38:8"]) == 0
    summary = json.loads((out / "summary.json").read_text())
    assert summary["edit"] == {"reverse": False, "palindrome": False, "jump_back": None, "blackout": [38, 8]}
    assert summary["initialized_at_frame"] is not None and summary["initialized_at_frame"] < 30
    first_start, first_length = summary["lost_runs"][0]
    assert first_start == 38 and first_length >= 8
    assert summary["frames"] == 50
    gt = read_trajectory(out / "groundtruth.tum")
    edited = edit_sequence(open_sequence(SAMPLE, max_frames=50), SequenceEdit(blackout=(38, 8)))
    assert edited.groundtruth is not None and isinstance(edited, EditedSequence)
    np.testing.assert_allclose(gt.timestamps, edited.groundtruth.timestamps)
    assert set(np.round(edited.timestamps[38:46], 6)) <= set(np.round(gt.timestamps, 6))
    trajectory = read_trajectory(out / "trajectory.tum")
    assert not set(np.round(edited.timestamps[38:46], 6)) & set(np.round(trajectory.timestamps, 6))


def test_revisits_suite() -> None:
    entries = {e.name: e for e in load_suite(ROOT / "tools" / "suites" / "revisits.yaml", ROOT)}
    assert entries["tum_fr3_teddy"].edit is None
    assert entries["tum_fr3_teddy_palindrome"].edit == SequenceEdit(palindrome=True)
    assert entries["tum_fr3_teddy_jump_140_60"].edit == SequenceEdit(jump_back=(140, 60))
    assert entries["tum_fr3_teddy_blackout_100_15"].edit == SequenceEdit(blackout=(100, 15))
    assert entries["kitti_07_reversed"].edit == SequenceEdit(reverse=True)
    assert all(e.groundtruth is None for e in entries.values())  # evaluated against the edited groundtruth.tum
    with_peer = {n for n, e in entries.items() if peer_edit_arguments(e) is not None}
    assert with_peer == {"tum_fr3_teddy", "tum_fr3_teddy_palindrome"}
