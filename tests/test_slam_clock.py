"""Where a frame's time goes: the stage clock, and the log line of a slow frame."""

from __future__ import annotations

import logging
from pathlib import Path

import pytest

import vslam
from vslam.slam import system
from vslam.slam.clock import StageClock
from vslam.sources import open_sequence

SAMPLE = Path(__file__).resolve().parents[1] / "datasets" / "tum_fr3_teddy_sample"


def test_stages_add_up_and_are_described_largest_first() -> None:
    clock = StageClock()
    clock.add("a", 0.002)
    clock.add("b", 0.010)
    clock.add("a", 0.003)
    with clock.stage("c"):
        pass
    assert clock.seconds["a"] == pytest.approx(0.005) and list(clock.seconds) == ["a", "b", "c"]
    assert clock.total() == pytest.approx(0.015, abs=1e-3)
    assert clock.describe().startswith("b 10.0 ms, a 5.0 ms, c ")


def test_a_slow_frame_is_logged_with_its_stages(monkeypatch: pytest.MonkeyPatch,
                                                caplog: pytest.LogCaptureFixture) -> None:
    monkeypatch.setattr(system, "SLOW_FRAME_S", 0.0)  # every frame counts as slow
    sequence = open_sequence(SAMPLE, max_frames=8)
    slam = vslam.Slam(sequence.camera)
    with caplog.at_level(logging.INFO, logger="vslam.slam.system"):
        results = [slam.track(f.image, f.timestamp) for f in sequence]
    slam.close()
    lines = [r.getMessage() for r in caplog.records if " took " in r.getMessage()]
    assert len(lines) == len(results)
    tracked = [line for line, r in zip(lines, results, strict=True)
               if r.state == vslam.TrackingState.OK and not r.keyframe]
    assert tracked and all("extraction" in line and "motion model" in line and "local map" in line
                           for line in tracked)
    assert any("initialization" in line for line in lines)
