"""``vslam bench``: estimate-only suites, aggregation of run folders made from real trajectories, suite
errors."""

from __future__ import annotations

import json
import logging
import re
from pathlib import Path

import numpy as np
import pytest

from vslam.bench import aggregate, collect_run, markdown_table, run_command, select
from vslam.bench_suite import REPO_ROOT, SuiteEntry, load_suite
from vslam.cli import main
from vslam.trajectory.evaluate import EvalOptions, evaluate_files
from vslam.trajectory.io import Trajectory, read_trajectory, write_trajectory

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
            "peak_rss_mb": 920.0,
        },
    ]
    records, want_ate = [], []
    for k, summary in enumerate(summaries, start=1):
        poses = base.poses.copy()
        poses[:, :3, 3] = 2.0 * poses[:, :3, 3] + rng.normal(
            scale=0.005 * k, size=(len(base), 3)
        )  # mono scale
        run_dir = tmp_path / f"run{k}"
        _make_run(run_dir, Trajectory(base.timestamps, poses), gt, summary)
        want_ate.append(
            evaluate_files(
                run_dir / "groundtruth.tum", run_dir / "trajectory.tum", EvalOptions(align="sim3")
            ).ate.stats.rmse
        )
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
    assert cells[7:11] == ["22.0", "39.0", "950", "3 (0)"]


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
    entries = load_suite(REPO_ROOT / "tools" / "suites" / "default.yaml")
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
