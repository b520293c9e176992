"""``vslam bench``: estimate-only suites, aggregation of run folders made from real trajectories, suite
errors."""

from __future__ import annotations

import argparse
import json
import logging
import os
import re
import subprocess
import sys
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest

from vslam.bench import (
    PEER_COLUMN,
    PEER_NAME,
    PeerConfig,
    RunRecord,
    SuiteEntry,
    aggregate,
    aggregate_peer,
    benchmarks_markdown,
    collect_peer_run,
    collect_run,
    execute_peer_run,
    load_suite,
    markdown_table,
    peer_command,
    peer_config,
    peer_sequence,
    ratios,
    run_command,
    select,
    worst_case_table,
)
from vslam.bench import runner as bench_runner
from vslam.bench.records import reference_times
from vslam.cli import main
from vslam.errors import InputError
from vslam.trajectory.evaluate import EvalOptions, evaluate_files
from vslam.trajectory.io import Trajectory, read_trajectory, write_trajectory

REPO_ROOT = Path(__file__).resolve().parents[1]

DATA = REPO_ROOT.parent / "shared" / "data"
SAMPLES = DATA / "trajectories" / "tum_kitti_euroc_samples"
needs_samples = pytest.mark.skipif(not SAMPLES.is_dir(), reason="../shared/data not present")
TRAJ_SUITE = REPO_ROOT / "tools" / "suites" / "trajectories.yaml"


def _row_cells(table: str, name: str) -> list[str]:
    line = next(ln for ln in table.splitlines() if ln.startswith(f"| {name} |"))
    return [c.strip() for c in line.strip("|").split("|")]


@needs_samples
def test_estimate_only_suite(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    table_md = tmp_path / "docs" / "benchmarks.md"
    rc = main(
        [
            "bench",
            str(TRAJ_SUITE),
            "--root",
            str(REPO_ROOT),
            "--out",
            str(tmp_path / "out"),
            "--table",
            str(table_md),
            "--only",
            "fr1_xyz_orb_kf_mono",
            "fr1_xyz_rgbdslam",
            "kitti_00_orb",
        ]
    )
    assert rc == 0
    printed = capsys.readouterr().out
    results = json.loads((tmp_path / "out" / "results.json").read_text())
    for name, gt, est, align in [
        ("fr1_xyz_orb_kf_mono", "freiburg1_xyz-groundtruth.txt", "freiburg1_xyz-ORB_kf_mono.txt", "sim3"),
        ("fr1_xyz_rgbdslam", "freiburg1_xyz-groundtruth.txt", "freiburg1_xyz-rgbdslam.txt", "se3"),
        ("kitti_00_orb", "KITTI_00_gt.txt", "KITTI_00_ORB.txt", "se3"),
    ]:
        want = evaluate_files(SAMPLES / gt, SAMPLES / est, EvalOptions(align=align))  # type: ignore[arg-type]
        cells = _row_cells(printed, name)
        assert cells[1:3] == ["eval", align]
        assert cells[5] == f"{want.ate.stats.rmse:.4f}"
        assert cells[6] == f"{want.rpe.translation.rmse:.4f} / {want.rpe.rotation.rmse:.3f}"
        run = results["runs"][name][0]
        assert run["ok"] and run["metrics"]["ate_rmse_m"] == pytest.approx(want.ate.stats.rmse, rel=1e-12)
    assert _row_cells(printed, "fr1_xyz_rgbdslam")[3:5] == ["798", f"{100 * 788 / 798:.1f}"]
    assert round(results["runs"]["kitti_00_orb"][0]["metrics"]["kitti_t_err_pct"], 2) == 0.70
    doc = table_md.read_text()
    commit = _row_cells(printed, "kitti_00_orb")[-1]
    assert re.fullmatch(r"[0-9a-f]{4,}(-dirty)?|unknown", commit)
    assert f"commit `{commit}`" in doc and re.search(r"on \d{4}-\d{2}-\d{2} \d{2}:\d{2} UTC", doc)
    assert "| fr1_xyz_rgbdslam | eval | se3 |" in doc


def _make_run(run_dir: Path, estimate: Trajectory, gt: Path, summary: dict) -> None:
    run_dir.mkdir(parents=True)
    write_trajectory(run_dir / "trajectory.tum", estimate, "tum")
    write_trajectory(run_dir / "groundtruth.tum", read_trajectory(gt), "tum")
    (run_dir / "summary.json").write_text(json.dumps(summary))


@needs_samples
def test_aggregation_of_run_folders(tmp_path: Path) -> None:
    """Three run folders in the `vslam run` layout, built from a real estimate with different
    perturbations."""
    gt = SAMPLES / "freiburg1_xyz-groundtruth.txt"
    base = read_trajectory(SAMPLES / "freiburg1_xyz-rgbdslam.txt")
    entry = SuiteEntry(name="fr1", path=tmp_path, align="sim3")
    rng = np.random.default_rng(0)
    summaries = [
        {
            "frames": 798,
            "frames_tracked": 788,
            "initialized_at_frame": 10,
            "keyframes": 50,
            "landmarks": 4000,
            "lost_events": 0,
            "wall_s": 30.0,
            "track_ms_median": 20.0,
            "track_ms_p95": 35.0,
            "frame_ms_median": 30.0,
            "frame_ms_p95": 90.0,
            "frame_ms_max": 140.0,
            "fps": 26.6,
            "feed_fps": 30.1,
            "finish_s": 2.0,
            "realtime": True,
            "frames_dropped": 8,
            "frames_arrived": 806,
            "peak_rss_mb": 900.0,
        },
        {
            "frames": 798,
            "frames_tracked": 700,
            "initialized_at_frame": 30,
            "keyframes": 48,
            "landmarks": 3900,
            "lost_events": 1,
            "wall_s": 31.0,
            "track_ms_median": 24.0,
            "track_ms_p95": 41.0,
            "frame_ms_median": 36.0,
            "frame_ms_p95": 120.0,
            "frame_ms_max": 480.0,
            "fps": 25.7,
            "feed_fps": 29.0,
            "finish_s": 2.4,
            "realtime": True,
            "frames_dropped": 16,
            "frames_arrived": 814,
            "peak_rss_mb": 950.0,
        },
        {
            "frames": 798,
            "frames_tracked": 760,
            "initialized_at_frame": 20,
            "keyframes": 52,
            "landmarks": 4100,
            "lost_events": 0,
            "wall_s": 29.0,
            "track_ms_median": 22.0,
            "track_ms_p95": 39.0,
            "frame_ms_median": 31.0,
            "frame_ms_p95": 100.0,
            "frame_ms_max": 210.0,
            "fps": 27.5,
            "feed_fps": 31.2,
            "finish_s": 1.9,
            "realtime": True,
            "frames_dropped": 0,
            "frames_arrived": 798,
            "peak_rss_mb": 920.0,
        },
    ]
    records, want_ate, want_early, want_path_pct = [], [], [], []
    for k, summary in enumerate(summaries, start=1):
        poses = base.poses.copy()
        poses[:, :3, 3] = 2.0 * poses[:, :3, 3] + rng.normal(
            scale=0.005 * k, size=(len(base), 3)
        )  # mono scale
        run_dir = tmp_path / f"run{k}"
        _make_run(run_dir, Trajectory(base.timestamps, poses), gt, summary)
        want = evaluate_files(run_dir / "groundtruth.tum", run_dir / "trajectory.tum", EvalOptions(align="sim3"))
        want_ate.append(want.ate.stats.rmse)
        assert want.early is not None and want.early.early_poses == 200
        want_early.append(want.early.scale_ratio)
        want_path_pct.append(100.0 * want.ate.stats.rmse / want.association.reference.path_length())
        records.append(collect_run(entry, k, run_dir, wall_s=30.0))
    assert all(r.ok for r in records)
    row = aggregate(entry, records)
    assert row.runs == 3 and row.failed == 0 and row.frames == 798
    assert row.ate_m == pytest.approx([np.median(want_ate), min(want_ate), max(want_ate)], rel=1e-12)
    assert row.scale == pytest.approx(0.5, rel=0.01)
    tracked = [100 * 788 / 798, 100 * 700 / 798, 100 * 760 / 798]
    assert row.tracked_pct == pytest.approx([np.median(tracked), min(tracked), max(tracked)])
    assert row.tracked_after_init_pct == pytest.approx(
        np.median([100 * 788 / 788, 100 * 700 / 768, 100 * 760 / 778])
    )
    assert (row.track_ms_median, row.track_ms_p95, row.peak_rss_mb) == (22.0, 39.0, 950.0)
    cells = _row_cells(markdown_table([row], "abc1234"), "fr1")
    assert cells[5] == f"{np.median(want_ate):.4f} [{min(want_ate):.4f}-{max(want_ate):.4f}]"
    assert (row.frame_ms_median, row.frame_ms_p95, row.fps) == (31.0, 100.0, 26.6)
    assert (row.feed_fps, row.finish_s) == (30.1, 2.0)
    assert row.dropped_pct == pytest.approx(100 * 8 / 806)
    assert cells[1] == "mono, paced"  # the runs were vslam run --realtime
    assert cells[8:17] == ["22.0", "39.0", "31.0 / 100.0", "30.1", f"{100 * 8 / 806:.1f}", "2.0", "950", "3 (0)",
                           "abc1234"]
    # the early map: each run's first 200 poses against the rest, each aligned on its own, as the evaluator has it
    assert row.early_scale == pytest.approx([np.median(want_early), min(want_early), max(want_early)], rel=1e-12)
    med, lo, hi = row.early_scale
    assert cells[7].startswith(f"{med:.2f} [{lo:.2f}-{hi:.2f}] / ")
    # the worst run of each: the latest initialization, the ATE over the path length, the burstiest tracking
    # and the costliest frame
    assert (row.init_frame_max, row.frame_ms_max) == (30, 480.0)
    assert row.track_ms_p95_ratio_max == pytest.approx(39.0 / 22.0)
    assert row.ate_path_pct == pytest.approx([np.median(want_path_pct), min(want_path_pct), max(want_path_pct)])
    med, lo, hi = row.ate_path_pct
    worst = ["fr1", "3 (0)", "30", f"{med:.2f} [{lo:.2f}-{hi:.2f}]", "1.77", "480"]
    assert _row_cells(worst_case_table([row]), "fr1") == worst


def test_failed_runs_are_counted(tmp_path: Path) -> None:
    entry = SuiteEntry(name="x", path=tmp_path)
    missing = collect_run(entry, 1, tmp_path / "nothing")
    (tmp_path / "bad").mkdir()
    (tmp_path / "bad" / "summary.json").write_text('{"frames": 10}')
    no_gt = collect_run(entry, 2, tmp_path / "bad")
    assert not missing.ok and "summary.json: missing" in (missing.error or "")
    assert not no_gt.ok and "no ground truth" in (no_gt.error or "")
    row = aggregate(entry, [missing, no_gt])
    assert row.failed == 2 and row.ate_m is None
    assert "| x | mono | sim3 | - | - | - |" in markdown_table([row], "c0ffee1")


def test_run_command_follows_the_contract(tmp_path: Path) -> None:
    entry = SuiteEntry(
        name="s",
        path=tmp_path / "seq",
        camera=tmp_path / "cam.yaml",
        mode="mono",
        max_frames=50,
        extra_args=("--foo", "1"),
    )
    cmd = run_command(entry, 2, tmp_path / "out")
    assert cmd[1:5] == ["-m", "vslam", "run", str(tmp_path / "seq")]
    joined = " ".join(cmd)
    for part in (
        f"--out {tmp_path / 'out'}",
        "--no-viewer",
        "--seed 1",
        "--mode mono",
        f"--camera {tmp_path / 'cam.yaml'}",
        "--max-frames 50",
        "--foo 1",
    ):
        assert part in joined


def test_default_suite_paths_and_missing_entries(tmp_path: Path, caplog: pytest.LogCaptureFixture) -> None:
    entries = load_suite(REPO_ROOT / "tools" / "suites" / "default.yaml", REPO_ROOT)
    assert [e.name for e in entries] == ["tum_fr3_teddy_sample", "tum_fr3_teddy", "kitti_07"]
    assert entries[0].path == REPO_ROOT / "datasets" / "tum_fr3_teddy_sample"
    assert entries[1].path == (REPO_ROOT / ".." / "shared" / "data" / "tum_fr3_teddy").resolve()
    assert all(e.mode == "mono" and e.align == "sim3" for e in entries)
    suite = tmp_path / "s.yaml"
    suite.write_text("- {name: here, path: .}\n- {name: gone, path: no/such/dir}\n")
    with caplog.at_level(logging.WARNING):
        kept = select(load_suite(suite), None)
    assert [e.name for e in kept] == ["here"]
    assert "skipping gone" in caplog.text


@pytest.mark.parametrize(
    "text,match",
    [
        ("- {name: a, path: ., colour: red}\n", "unknown keys"),
        ("- {path: .}\n", "has no 'name'"),
        ("- {name: a, path: ., align: affine}\n", "align must be"),
        ("- {name: a}\n", "needs a 'path'"),
        ("- {name: a, path: .}\n- {name: a, path: .}\n", "duplicate entry names"),
        ("- {name: a, path: .\n", "not valid YAML"),
        ("[]\n", "non-empty YAML list"),
    ],
)
def test_bad_suites_exit_2(tmp_path: Path, capsys: pytest.CaptureFixture[str], text: str, match: str) -> None:
    suite = tmp_path / "suite.yaml"
    suite.write_text(text)
    assert main(["bench", str(suite), "--no-table", "--out", str(tmp_path / "o")]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and match in err


def test_unknown_only_name(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    suite = tmp_path / "suite.yaml"
    suite.write_text("- {name: a, path: .}\n")
    assert main(["bench", str(suite), "--only", "b", "--no-table"]) == 2
    assert "unknown suite entries: b" in capsys.readouterr().err


# ------------------------------------------------------------------------------------- root: cwd or --root


def _checkout(root: Path) -> Trajectory:
    """A fake checkout: ``tools/suites/default.yaml`` with one estimate-only entry whose files are under
    ``root/data`` (not beside the suite: they resolve from the root)."""
    stamps = np.arange(50) * 0.1
    poses = np.tile(np.eye(4), (50, 1, 1))
    poses[:, 0, 3] = np.sin(stamps)
    poses[:, 1, 3] = stamps
    gt = Trajectory(stamps, poses)
    (root / "data").mkdir(parents=True)
    write_trajectory(root / "data" / "gt.tum", gt, "tum")
    write_trajectory(root / "data" / "est.tum", _perturbed(gt, 1.0, 0.01, 5), "tum")
    (root / "tools" / "suites").mkdir(parents=True)
    (root / "tools" / "suites" / "default.yaml").write_text(
        "- {name: here, groundtruth: data/gt.tum, estimate: data/est.tum, align: se3}\n"
    )
    return gt


def test_default_suite_and_table_come_from_the_working_directory(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str]
) -> None:
    root = tmp_path / "checkout"
    _checkout(root)
    monkeypatch.chdir(root)
    assert main(["bench", "--out", str(tmp_path / "o")]) == 0
    assert "| here | eval | se3 |" in capsys.readouterr().out
    doc = (root / "docs" / "benchmarks.md").read_text()
    assert "`vslam bench tools/suites/default.yaml`" in doc and "| here | eval | se3 |" in doc
    results = json.loads((tmp_path / "o" / "results.json").read_text())
    assert results["runs"]["here"][0]["ok"] and results["root"] == str(root)

    # from elsewhere, --root names the checkout
    elsewhere = tmp_path / "elsewhere"
    elsewhere.mkdir()
    monkeypatch.chdir(elsewhere)
    (root / "docs" / "benchmarks.md").unlink()
    assert main(["bench", "--root", str(root), "--out", str(tmp_path / "o2")]) == 0
    assert (root / "docs" / "benchmarks.md").is_file() and not (elsewhere / "docs").exists()
    # a SUITE argument: its entries' paths still resolve from the root
    assert main(["bench", str(root / "tools" / "suites" / "default.yaml"), "--root", str(root), "--no-table",
                 "--out", str(tmp_path / "o3")]) == 0


def test_no_default_suite_away_from_a_checkout(tmp_path: Path) -> None:
    """Run from a folder without tools/suites/default.yaml and without a SUITE: one line, exit code 2."""
    env = {**os.environ, "PYTHONPATH": str(REPO_ROOT)}
    proc = subprocess.run([sys.executable, "-m", "vslam", "bench", "--no-table"], cwd=tmp_path,
                          capture_output=True, text=True, timeout=60, env=env)
    assert proc.returncode == 2, proc.stderr
    lines = [ln for ln in proc.stderr.splitlines() if ln.strip()]
    assert len(lines) == 1, proc.stderr
    assert lines[0].startswith("vslam bench: error: no default suite tools/suites/default.yaml under ")
    assert "run from the repository root or give SUITE" in lines[0]
    proc = subprocess.run([sys.executable, "-m", "vslam", "bench", "--root", str(tmp_path / "none")],
                          cwd=tmp_path, capture_output=True, text=True, timeout=60, env=env)
    assert proc.returncode == 2 and "--root: not a folder" in proc.stderr


def test_peer_script_default_is_beside_the_root(tmp_path: Path) -> None:
    peer, _ = _peer_tree(tmp_path)
    root = tmp_path / "checkout"
    root.mkdir()
    args = argparse.Namespace(peer_python=sys.executable, peer_script=None, peer_realtime=False, peer_vocab=None)
    config = peer_config(args, root)
    assert config is not None and config.script == peer.script.resolve()
    with pytest.raises(InputError, match="--peer-script: no such file"):
        peer_config(args, tmp_path)  # tmp_path/../shared/peer/run_peer.py does not exist


# --------------------------------------------------------------------------------------------- peer (ORB-SLAM3)
# The peer is never installed for these tests: its output is recorded in run_peer.py's layout in a tmp folder
# (or written there by a stand-in script), and our own evaluator, readers and aggregation run on it for real.


def _peer_run_summary(frames: int = 200, ok: int = 196, init: int | None = 4) -> dict:
    """``<config>/run1/summary.json`` as run_peer.py's worker writes it."""
    return {
        "frames": frames,
        "frames_ok": ok,
        "frames_lost": 0,
        "state_counts": {"NOT_INITIALIZED": frames - ok, "OK": ok},
        "init_frame": init,
        "map_changed_frames": [],
        "track_ms_median": 14.6,
        "track_ms_p95": 31.2,
        "track_ms_mean": 16.0,
        "track_ms_max": 60.0,
        "track_s_total": 3.2,
        "wall_s_loop": 5.0,
        "init_s_incl_vocab_load": 1.8,
        "saved": {"kf": "SaveKeyFrameTrajectoryTUM", "full": "SaveTrajectoryEuRoC converted to TUM (ns -> s)"},
    }


def _make_peer_output(
    out: Path,
    stamps: np.ndarray,
    estimate: Trajectory | None,
    run_summary: dict | None,
    config: str = "tum_fr3_teddy_mono",
    log_text: str = "",
) -> Path:
    """A recorded ``run_peer.py --runs 1 --out OUT`` in its layout; returns the run folder."""
    cdir = out / config
    rdir = cdir / "run1"
    rdir.mkdir(parents=True)
    fed = ["idx\tsrc_frame\tt\timage\tdepth"] + [f"{k}\t{k}\t{t:.6f}\t/x/{t:.6f}.png\t" for k, t in enumerate(stamps)]
    (cdir / "frames_fed.tsv").write_text("\n".join(fed) + "\n")
    (rdir / "log.txt").write_text(log_text)
    if run_summary is not None:
        (rdir / "summary.json").write_text(json.dumps(run_summary))
        log_counts = {"relocalized": 0, "loop_detected": 0, "merge_detected": 0, "new_maps": 1, "map_resets": 0}
        config_summary = {
            "name": config,
            "mode": "mono",
            "runs": [{"run": 1, "rc": 0, **run_summary, "log_counts": log_counts}],
            "frames_fed": len(stamps),
            "pyorbslam3": "0.1.1",
            "realtime": False,
            "vocab_md5": "94bdc70045e44335a34edfcd3278f155",
        }
        (cdir / "summary.json").write_text(json.dumps(config_summary))
        (rdir / "ate.json").write_text(json.dumps({"full": {"rmse": 0.0123, "poses": len(stamps)}}))
    if estimate is not None:
        write_trajectory(rdir / "traj_full_tum.txt", estimate, "tum")
    return rdir


def _peer_tree(tmp_path: Path) -> tuple[PeerConfig, Path]:
    """A peer script location with run_peer.py's ``../data`` beside it (no peer inside)."""
    script = tmp_path / "shared" / "peer" / "run_peer.py"
    script.parent.mkdir(parents=True)
    script.write_text("")
    data = tmp_path / "shared" / "data"
    (data / "tum_fr3_teddy").mkdir(parents=True)
    (data / "kitti_07" / "sequences" / "07").mkdir(parents=True)
    return PeerConfig(python=Path(sys.executable), script=script), data


def test_peer_knows_teddy_and_kitti_and_its_command(tmp_path: Path) -> None:
    peer, data = _peer_tree(tmp_path)
    assert peer.data == data.resolve()
    teddy = SuiteEntry(name="t", path=data / "tum_fr3_teddy", max_frames=50)
    kitti = SuiteEntry(name="k", path=data / "kitti_07" / "sequences" / "07")
    assert peer_sequence(teddy, peer) == "tum_fr3_teddy"
    assert peer_sequence(replace(teddy, mode="rgbd"), peer) == "tum_fr3_teddy"
    assert peer_sequence(kitti, peer) == "kitti_07"
    assert peer_sequence(replace(kitti, mode="rgbd"), peer) is None
    assert peer_sequence(SuiteEntry(name="s", path=REPO_ROOT / "datasets" / "tum_fr3_teddy_sample"), peer) is None
    gt = data / "gt.txt"
    assert peer_sequence(SuiteEntry(name="e", path=None, estimate=gt, groundtruth=gt), peer) is None

    cmd = peer_command(teddy, "tum_fr3_teddy", tmp_path / "o", peer)
    assert cmd[:2] == [sys.executable, str(peer.script)]
    joined = " ".join(cmd)
    for part in ("--sequence tum_fr3_teddy", "--mode mono", "--runs 1", f"--out {tmp_path / 'o'}", "--max-frames 50"):
        assert part in joined
    assert cmd.count("--no-realtime") == 1 and "--vocab" not in cmd  # fed flat out by default, as vslam run
    paced = peer_command(kitti, "kitti_07", tmp_path / "o", replace(peer, realtime=True, vocab=tmp_path / "v.txt"))
    assert "--no-realtime" not in paced and "--max-frames" not in paced
    assert paced[paced.index("--vocab") + 1] == str(tmp_path / "v.txt")


def _perturbed(traj: Trajectory, scale: float, sigma: float, seed: int) -> Trajectory:
    poses = traj.poses.copy()
    poses[:, :3, 3] = scale * poses[:, :3, 3] + np.random.default_rng(seed).normal(scale=sigma, size=(len(traj), 3))
    return Trajectory(traj.timestamps, poses)


@needs_samples
def test_recorded_peer_output_is_evaluated_with_our_evaluator_and_tabled(tmp_path: Path) -> None:
    gt = SAMPLES / "freiburg1_xyz-groundtruth.txt"
    base = read_trajectory(SAMPLES / "freiburg1_xyz-rgbdslam.txt")
    entry = SuiteEntry(name="fr1", path=tmp_path, align="sim3", groundtruth=gt)
    peer = PeerConfig(python=Path(sys.executable))
    est = _perturbed(base, 1.5, 0.004, 1)
    rdir = _make_peer_output(tmp_path / "peer", base.timestamps, est, _peer_run_summary(798, 788, 10))
    rec = collect_peer_run(entry, 1, tmp_path / "peer", wall_s=12.0, peak_rss_mb=290.0)
    assert rec.ok, rec.error
    want = evaluate_files(gt, rdir / "traj_full_tum.txt", EvalOptions(align="sim3", frames=798))
    assert rec.metrics["ate_rmse_m"] == pytest.approx(want.ate.stats.rmse, rel=1e-12)
    assert rec.metrics["scale"] == pytest.approx(1 / 1.5, rel=0.01)
    s = rec.summary
    assert (s["frames"], s["frames_tracked"], s["initialized_at_frame"]) == (798, 788, 10)
    assert (s["track_ms_median"], s["track_ms_p95"], s["peak_rss_mb"]) == (14.6, 31.2, 290.0)
    assert (s["pyorbslam3"], s["realtime"], s["relocalized"], s["peer_evo_ate_rmse_m"]) == ("0.1.1", False, 0, 0.0123)

    # ours, from a run folder of the `vslam run` layout, then the table with the peer row under it
    ours_dir = tmp_path / "ours"
    _make_run(ours_dir, _perturbed(base, 2.0, 0.008, 2), gt, {"frames": 798, "frames_tracked": 790,
              "initialized_at_frame": 8, "track_ms_median": 29.2, "track_ms_p95": 50.0, "peak_rss_mb": 400.0})
    ours_rec = collect_run(entry, 1, ours_dir)
    assert ours_rec.ok
    ours_row, peer_row = aggregate(entry, [ours_rec]), aggregate_peer(entry, [rec], peer)
    assert (peer_row.name, peer_row.mode, peer_row.peer_of) == (PEER_NAME, "mono, unpaced", "fr1")
    assert peer_row.tracked_after_init_pct == pytest.approx(100 * 788 / 788)
    q = ratios(ours_row, peer_row)
    assert q["ate"] == pytest.approx(ours_rec.metrics["ate_rmse_m"] / rec.metrics["ate_rmse_m"])
    assert q["track_ms"] == pytest.approx(2.0)
    table = markdown_table([ours_row, peer_row], "abc1234")
    lines = table.splitlines()
    assert PEER_COLUMN in lines[0] and lines[0].count("|") == lines[1].count("|")
    assert lines[2].startswith("| fr1 |") and lines[3].startswith(f"| {PEER_NAME} |")
    cells = _row_cells(table, PEER_NAME)
    assert cells[1:4] == ["mono, unpaced", "sim3", "798"]
    assert cells[5] == f"{rec.metrics['ate_rmse_m']:.4f}"
    # feed fps: frames / its frame loop's wall time (wall_s_loop); it drops no frame and has no final refinement
    assert cells[8:15] == ["14.6", "31.2", "14.6 / 31.2", f"{798 / 5.0:.1f}", "-", "-", "290"]
    assert cells[-2:] == [f"{q['ate']:.2f}, 2.00", "pyorbslam3 0.1.1"]
    assert _row_cells(table, "fr1")[-2:] == ["", "abc1234"]
    doc = benchmarks_markdown(table, "abc1234", TRAJ_SUITE, [ours_row, peer_row])
    assert "--no-realtime" in doc and "never imported" in doc
    # without peer rows the table keeps its columns
    assert PEER_COLUMN not in markdown_table([ours_row], "abc1234")


def test_peer_reference_from_the_dataset(tmp_path: Path) -> None:
    """Without a `groundtruth:` the peer is evaluated against the dataset's ground truth over the fed frames,
    read with our readers, as `vslam run` writes its groundtruth.tum."""
    sample = REPO_ROOT / "datasets" / "tum_fr3_teddy_sample"
    entry = SuiteEntry(name="teddy", path=sample, camera=REPO_ROOT / "calib" / "tum_fr3.yaml")
    stamps = np.array([float(ln.split()[0]) for ln in (sample / "rgb.txt").read_text().splitlines()
                       if ln.strip() and not ln.startswith("#")])
    full_gt = read_trajectory(sample / "groundtruth.txt")
    near = np.clip(np.searchsorted(full_gt.timestamps, stamps), 0, len(full_gt) - 1)
    close = np.abs(full_gt.timestamps[near] - stamps) < 0.01
    est = _perturbed(Trajectory(stamps[close], full_gt.poses[near[close]]), 0.7, 0.002, 3)
    rdir = _make_peer_output(tmp_path, stamps, est, _peer_run_summary(len(stamps), len(est), 0))
    rec = collect_peer_run(entry, 1, tmp_path)
    assert rec.ok, rec.error
    ref = read_trajectory(rdir / "groundtruth.tum")
    span = (full_gt.timestamps >= stamps.min() - 1.0) & (full_gt.timestamps <= stamps.max() + 1.0)
    np.testing.assert_array_equal(ref.timestamps, full_gt.timestamps[span])
    assert rec.metrics["matched"] == len(est) and rec.metrics["scale"] == pytest.approx(1 / 0.7, rel=0.01)
    assert rec.metrics["ate_rmse_m"] < 0.01


def test_peer_failures_are_counted(tmp_path: Path) -> None:
    entry = SuiteEntry(name="x", path=tmp_path, groundtruth=tmp_path / "gt.txt")
    stamps = np.arange(10) * 0.1
    empty = collect_peer_run(entry, 1, tmp_path / "nothing")
    _make_peer_output(tmp_path / "crash", stamps, None, None, log_text="loading\nSegmentation fault\n")
    crash = collect_peer_run(entry, 2, tmp_path / "crash")
    _make_peer_output(tmp_path / "lost", stamps, None, _peer_run_summary(10, 0, None))
    lost = collect_peer_run(entry, 3, tmp_path / "lost")
    rdir = _make_peer_output(tmp_path / "bad", stamps, None, None)
    (rdir / "summary.json").write_text("[1, 2]")
    bad = collect_peer_run(entry, 4, tmp_path / "bad")
    assert "no configuration folder" in (empty.error or "")
    assert "no run1/summary.json (Segmentation fault)" in (crash.error or "")
    assert "no trajectory (0 of 10 frames tracked)" in (lost.error or "")
    assert "not a JSON object" in (bad.error or "")
    row = aggregate_peer(entry, [empty, crash, lost, bad], PeerConfig(python=Path(sys.executable)))
    assert row.failed == 4 and row.ate_m is None and row.version == "pyorbslam3 0.1.1"
    ours = aggregate(entry, [])
    cells = _row_cells(markdown_table([ours, row], "c0ffee1"), PEER_NAME)
    assert cells[-3:] == ["4 (4)", "-, -", "pyorbslam3 0.1.1"]
    doc = benchmarks_markdown(markdown_table([ours, row], "c0ffee1"), "c0ffee1", TRAJ_SUITE, [ours, row])
    assert f"- x, {PEER_NAME}: peer: no trajectory (0 of 10 frames tracked)" in doc


STAND_IN = '''
import json, shutil, sys
from pathlib import Path
here = Path(__file__).parent
args = sys.argv[1:]
(here / "argv.json").write_text(json.dumps(args))
if (here / "fail").exists():
    sys.exit("vocabulary /nowhere/ORBvoc_peer.txt not found")
out = Path(args[args.index("--out") + 1])
shutil.copytree(here / "recorded", out, dirs_exist_ok=True)
'''


@needs_samples
def test_peer_runs_as_a_command(tmp_path: Path) -> None:
    """execute_peer_run with a stand-in run_peer.py that replays a recorded output (and one that fails)."""
    peer, data = _peer_tree(tmp_path)
    peer.script.write_text(STAND_IN)
    gt = SAMPLES / "freiburg1_xyz-groundtruth.txt"
    base = read_trajectory(SAMPLES / "freiburg1_xyz-rgbdslam.txt")
    _make_peer_output(peer.script.parent / "recorded", base.timestamps, _perturbed(base, 1.2, 0.003, 4),
                      _peer_run_summary(798, 788, 10))
    entry = SuiteEntry(name="teddy", path=data / "tum_fr3_teddy", groundtruth=gt)
    rec = execute_peer_run(entry, 2, tmp_path / "bench", peer)
    assert rec.ok, rec.error
    assert rec.out_dir == str(tmp_path / "bench" / "teddy" / "peer" / "run2")
    assert rec.summary["peak_rss_mb"] > 1 and rec.wall_s is not None and rec.wall_s > 0
    argv = json.loads((peer.script.parent / "argv.json").read_text())
    assert argv[:4] == ["--sequence", "tum_fr3_teddy", "--mode", "mono"] and "--no-realtime" in argv
    (peer.script.parent / "fail").write_text("")
    failed = execute_peer_run(entry, 3, tmp_path / "bench", peer)
    assert not failed.ok
    assert failed.error == "run_peer.py failed (1): vocabulary /nowhere/ORBvoc_peer.txt not found"


def test_runs_are_interleaved_with_the_peer(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    peer, data = _peer_tree(tmp_path)
    known = SuiteEntry(name="a", path=data / "tum_fr3_teddy")
    other = SuiteEntry(name="b", path=tmp_path)
    order: list[tuple[str, str, int]] = []

    def ours(e: SuiteEntry, k: int, out_root: Path, **_: object) -> RunRecord:
        order.append(("ours", e.name, k))
        return RunRecord(e.name, k, True)

    def theirs(e: SuiteEntry, k: int, out_root: Path, p: PeerConfig) -> RunRecord:
        order.append(("peer", e.name, k))
        return RunRecord(e.name, k, k == 1, None if k == 1 else "peer: failed")

    monkeypatch.setattr(bench_runner, "execute_run", ours)
    monkeypatch.setattr(bench_runner, "execute_peer_run", theirs)
    peer_records: dict[str, list[RunRecord]] = {}
    bench_runner.run_suite([known, other], 2, tmp_path, peer, peer_records)
    assert order == [("ours", "a", 1), ("peer", "a", 1), ("ours", "b", 1),
                     ("ours", "a", 2), ("peer", "a", 2), ("ours", "b", 2)]
    assert list(peer_records) == ["a"] and [r.ok for r in peer_records["a"]] == [True, False]


def test_paced_mode_reaches_our_runs_and_the_peer(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    """`vslam bench --realtime`: our runs get `vslam run --realtime`, the peer its paced mode (no --no-realtime)."""
    entry = SuiteEntry(name="s", path=tmp_path / "seq", max_frames=5)
    assert "--realtime" not in run_command(entry, 1, tmp_path / "o")
    assert run_command(entry, 1, tmp_path / "o", realtime=True)[-1] == "--realtime"
    peer, data = _peer_tree(tmp_path)
    args = argparse.Namespace(peer_python=sys.executable, peer_script=str(peer.script), peer_realtime=False,
                              peer_vocab=None, realtime=True)
    paced = peer_config(args, tmp_path)
    assert paced is not None and paced.realtime and paced.pacing == "paced"
    assert "--no-realtime" not in peer_command(entry, "tum_fr3_teddy", tmp_path / "p", paced)
    args.realtime = False
    unpaced = peer_config(args, tmp_path)
    assert unpaced is not None and not unpaced.realtime

    seen: list[bool] = []

    def ours(e: SuiteEntry, k: int, out_root: Path, cwd: Path | None = None, realtime: bool = False) -> RunRecord:
        seen.append(realtime)
        return RunRecord(e.name, k, True)

    monkeypatch.setattr(bench_runner, "execute_run", ours)
    suite = tmp_path / "suite.yaml"
    suite.write_text("- {name: a, path: .}\n")
    main(["bench", str(suite), "--runs", "1", "--no-table", "--out", str(tmp_path / "o1"), "--realtime"])
    main(["bench", str(suite), "--runs", "1", "--no-table", "--out", str(tmp_path / "o2")])
    assert seen == [True, False]
    assert json.loads((tmp_path / "o1" / "results.json").read_text())["realtime"] is True


def test_paced_table_columns() -> None:
    """dropped % is frames_dropped / frames_arrived; runs without the key (older summaries, the peer) show `-`."""
    entry = SuiteEntry(name="p", path=Path("."))
    recs = [RunRecord("p", k, True, summary={"frames": f, "frames_tracked": f, "frames_dropped": d,
                                             "frames_arrived": f + d, "realtime": True, "feed_fps": 29.0 + k,
                                             "finish_s": 1.0 * k})
            for k, (f, d) in enumerate([(90, 10), (95, 5), (99, 1)], start=1)]
    row = aggregate(entry, recs)
    assert row.mode == "mono, paced" and row.dropped_pct == pytest.approx(5.0)
    assert (row.feed_fps, row.finish_s) == (31.0, 2.0)
    old = aggregate(entry, [RunRecord("p", 1, True, summary={"frames": 10, "frames_tracked": 10, "fps": 9.0})])
    assert old.mode == "mono" and old.dropped_pct is None and old.feed_fps is None
    table = markdown_table([row, old], "abc1234")
    header = [c.strip() for c in table.splitlines()[0].strip("|").split("|")]
    cells = _row_cells(table, "p")
    assert [cells[header.index(c)] for c in ("feed fps", "dropped %", "finish s")] == ["31.0", "5.0", "2.0"]
    old_cells = [c.strip() for c in table.splitlines()[3].strip("|").split("|")]
    assert [old_cells[header.index(c)] for c in ("feed fps", "dropped %", "finish s")] == ["-", "-", "-"]
    doc = benchmarks_markdown(table, "abc1234", TRAJ_SUITE, [row, old])
    assert "final refinement excluded" in doc and "frames dropped / frames arrived" in doc


def test_bad_peer_options_exit_2(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    suite = tmp_path / "suite.yaml"
    suite.write_text("- {name: a, path: .}\n")
    args = ["bench", str(suite), "--no-table", "--out", str(tmp_path / "o")]
    assert main([*args, "--peer-python", str(tmp_path / "no_python")]) == 2
    assert "--peer-python is not an executable file" in capsys.readouterr().err
    assert main([*args, "--peer-python", sys.executable, "--peer-script", str(tmp_path / "none.py")]) == 2
    assert "--peer-script: no such file" in capsys.readouterr().err


@needs_samples
def test_kitti_groundtruth_gets_the_sequence_times(tmp_path: Path) -> None:
    """A KITTI poses file has no timestamps: both our rows and the peer's pair it through the sequence's
    times.txt, not by index (the first frames, before initialization, have no estimate)."""
    gt_file = SAMPLES / "KITTI_00_gt.txt"
    gt = read_trajectory(gt_file)
    n = 300
    seq = tmp_path / "sequences" / "00"
    seq.mkdir(parents=True)
    times = np.arange(n) * 0.1036
    (seq / "times.txt").write_text("".join(f"{t:.6e}\n" for t in times))
    poses = tmp_path / "00.txt"
    poses.write_text("".join(" ".join(f"{v:.9e}" for v in p[:3].ravel()) + "\n" for p in gt.poses[:n]))
    entry = SuiteEntry(name="k", path=seq, groundtruth=poses)
    assert reference_times(entry, poses) == seq / "times.txt"
    assert reference_times(entry, SAMPLES / "freiburg1_xyz-groundtruth.txt") is None
    assert reference_times(replace(entry, path=tmp_path), poses) is None
    # tracked from frame 4 on, at a monocular scale
    est = Trajectory(times[4:], gt.poses[4:n].copy())
    est.poses[:, :3, 3] *= 3.0
    ours_dir = tmp_path / "ours"
    ours_dir.mkdir()
    write_trajectory(ours_dir / "trajectory.tum", est, "tum")
    (ours_dir / "summary.json").write_text(json.dumps({"frames": n, "frames_tracked": n - 4}))
    _make_peer_output(tmp_path / "peer", times, est, _peer_run_summary(n, n - 4, 4), config="kitti_07_mono")
    for rec in (collect_run(entry, 1, ours_dir), collect_peer_run(entry, 1, tmp_path / "peer")):
        assert rec.ok, rec.error
        assert rec.metrics["matched"] == n - 4 and rec.metrics["ate_rmse_m"] < 1e-6
        assert rec.metrics["scale"] == pytest.approx(1 / 3.0, rel=1e-6)
