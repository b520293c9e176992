"""Monocular SLAM end to end on the real sequences in ../shared/data, against their ground truth.

Synchronous mode with a fixed seed, so each run is deterministic. The bounds are the acceptance figures of the
monocular SLAM issue (initialized by frame 30, >= 95 % of the frames after initialization tracked, Sim3 ATE
<= 10 mm on teddy and <= 0.40 m on KITTI 07); the benchmark (`vslam bench`) measures the same in asynchronous
mode over three seeds.
"""

from __future__ import annotations

from pathlib import Path

import pytest

import vslam

ROOT = Path(__file__).resolve().parents[1]
DATA = (ROOT.parent / "shared" / "data").resolve()  # CI may reach it through a symlink


def _need(path: Path) -> Path:
    if not path.exists():
        pytest.skip(f"shared data not available: {path}")
    return path


@pytest.mark.slow
@pytest.mark.parametrize(
    ("path", "camera", "max_ate_m"),
    [
        ("tum_fr3_teddy", "tum_fr3.yaml", 0.010),
        ("kitti_07/sequences/07", "kitti_04-12.yaml", 0.40),
    ],
    ids=["teddy", "kitti_07"],
)
def test_monocular_run_meets_the_accuracy_targets(path: str, camera: str, max_ate_m: float) -> None:
    result = vslam.run(_need(DATA / path), camera=ROOT / "calib" / camera, seed=0, asynchronous=False)
    summary = result.summary
    assert summary["initialized_at_frame"] is not None and summary["initialized_at_frame"] <= 30, summary
    after_init = summary["frames"] - summary["initialized_at_frame"]
    assert summary["frames_tracked_after_init"] >= 0.95 * after_init, summary
    assert summary["lost_events"] == 0, summary
    assert result.evaluation is not None and result.ate_rmse_m is not None
    assert result.ate_rmse_m <= max_ate_m, summary
