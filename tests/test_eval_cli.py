"""``vslam eval``: JSON against evo, the plot, and one-line errors with exit code 2 for bad files."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from vslam.cli import main

DATA = Path(__file__).resolve().parents[1].parent / "shared" / "data"
SAMPLES = DATA / "trajectories" / "tum_kitti_euroc_samples"
needs_samples = pytest.mark.skipif(not SAMPLES.is_dir(), reason="../shared/data not present")

REQUIRED = {
    "ate_rmse_m", "ate_mean_m", "ate_median_m", "ate_max_m", "rpe_trans_rmse_m", "rpe_rot_rmse_deg", "scale",
    "matched", "estimate_poses", "reference_poses", "align",
}  # fmt: skip


def _evo_ape_rpe(gt: Path, est: Path, sim3: bool) -> tuple[dict, dict, dict]:
    import copy

    from evo.core import metrics, sync
    from evo.tools import file_interface

    ref = file_interface.read_tum_trajectory_file(gt)
    traj = file_interface.read_tum_trajectory_file(est)
    ref, traj = sync.associate_trajectories(ref, traj, max_diff=0.02)
    traj = copy.deepcopy(traj)
    traj.align(ref, correct_scale=sim3)
    out = []
    for m in (
        metrics.APE(metrics.PoseRelation.translation_part),
        metrics.RPE(metrics.PoseRelation.translation_part, 1, metrics.Unit.frames),
        metrics.RPE(metrics.PoseRelation.rotation_angle_deg, 1, metrics.Unit.frames),
    ):
        m.process_data((ref, traj))
        out.append(m.get_all_statistics())
    return out[0], out[1], out[2]


@needs_samples
def test_eval_json_matches_evo_and_plot(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    gt = SAMPLES / "freiburg1_xyz-groundtruth.txt"
    est = SAMPLES / "freiburg1_xyz-ORB_kf_mono.txt"
    out_json, out_png = tmp_path / "r" / "eval.json", tmp_path / "eval.png"
    rc = main(["eval", str(gt), str(est), "--align", "sim3", "--json", str(out_json), "--plot", str(out_png)])
    assert rc == 0
    printed = capsys.readouterr().out
    assert "ATE" in printed and "matched 32 of 32" in printed
    data = json.loads(out_json.read_text())
    assert REQUIRED <= data.keys()
    ape, rpe_t, rpe_r = _evo_ape_rpe(gt, est, sim3=True)
    for key, evo_value in [
        ("ate_rmse_m", ape["rmse"]), ("ate_mean_m", ape["mean"]), ("ate_median_m", ape["median"]),
        ("ate_max_m", ape["max"]), ("rpe_trans_rmse_m", rpe_t["rmse"]), ("rpe_rot_rmse_deg", rpe_r["rmse"]),
    ]:  # fmt: skip
        assert data[key] == pytest.approx(evo_value, rel=1e-6), key
    assert data["matched"] == 32 and data["estimate_poses"] == 32 and data["reference_poses"] == 3000
    assert data["align"] == "sim3" and data["scale"] == pytest.approx(1.1056, abs=1e-3)
    png = out_png.read_bytes()
    assert png[:8] == b"\x89PNG\r\n\x1a\n" and len(png) > 20_000


@needs_samples
def test_eval_kitti_metric_and_se3(tmp_path: Path) -> None:
    out = tmp_path / "k.json"
    rc = main(["eval", str(SAMPLES / "KITTI_00_gt.txt"), str(SAMPLES / "KITTI_00_ORB.txt"), "--align", "se3",
               "--json", str(out), "--frames", "4541"])  # fmt: skip
    assert rc == 0
    data = json.loads(out.read_text())
    assert data["scale"] == 1.0 and data["matched"] == 4541
    assert round(data["kitti_t_err_pct"], 2) == 0.70 and round(data["kitti_r_err_deg_per_100m"], 2) == 0.25
    assert data["tracked_fraction"] == 1.0


@needs_samples
def test_eval_none_alignment_and_max_dt(tmp_path: Path) -> None:
    gt, est = SAMPLES / "freiburg1_xyz-groundtruth.txt", SAMPLES / "freiburg1_xyz-rgbdslam.txt"
    out = tmp_path / "n.json"
    assert main(["eval", str(gt), str(est), "--align", "none", "--max-dt", "0.001", "--json", str(out)]) == 0
    data = json.loads(out.read_text())
    assert data["align"] == "none" and data["scale"] == 1.0
    np.testing.assert_allclose(data["alignment_matrix"], np.eye(4))
    assert 0 < data["matched"] < 788 and data["unmatched_estimate_poses"] == 788 - data["matched"]


def _write(path: Path, text: str) -> Path:
    path.write_text(text)
    return path


GOOD = "".join(f"{1.0 + 0.1 * i} {0.01 * i} 0 0 0 0 0 1\n" for i in range(20))


@pytest.mark.parametrize(
    "estimate,match",
    [
        (GOOD.replace("1.5 0.05", "1.5 zz", 1), ":6: not a number"),
        ("", "no poses"),
        ("".join(f"{100.0 + i} 0 0 0 0 0 0 1\n" for i in range(5)), "no overlap in time"),
        ("1.0 0 0 0 0 0 0 1\n", "only 1 pose"),
        ("1.0 0 0 0 0 0 0 1\n1.1 0 0 0 0 0 1\n", ":2: expected 8 columns"),
    ],
    ids=["corrupt-line", "empty", "no-overlap", "one-pose", "columns"],
)
def test_bad_files_one_line_exit_2(
    tmp_path: Path, capsys: pytest.CaptureFixture[str], estimate: str, match: str
) -> None:
    gt = _write(tmp_path / "gt.txt", GOOD)
    est = _write(tmp_path / "est.txt", estimate)
    assert main(["eval", str(gt), str(est)]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and err.startswith("vslam eval: error: ")
    assert match in err


def test_bad_file_subprocess_no_traceback(tmp_path: Path) -> None:
    gt = _write(tmp_path / "gt.txt", GOOD)
    est = _write(tmp_path / "est.txt", GOOD.replace("1.2 0.02", "1.2 nan", 1))
    proc = subprocess.run(
        [sys.executable, "-m", "vslam", "eval", str(gt), str(est)], capture_output=True, text=True, timeout=60
    )
    assert proc.returncode == 2
    assert "Traceback" not in proc.stderr
    assert proc.stderr.strip() == f"vslam eval: error: {est}:3: value 'nan' is not a finite number"
