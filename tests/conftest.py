"""Fixtures shared by the test modules."""

from __future__ import annotations

from pathlib import Path

import pytest

import vslam

SAMPLE = Path(__file__).resolve().parents[1] / "datasets" / "tum_fr3_teddy_sample"


@pytest.fixture(scope="session")
def sample_run_dir(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """The output folder (map included) of one synchronous run, seed 0, of the bundled TUM sample, made once per
    test process. Read only: a test that damages or extends its files works on a copy."""
    out = tmp_path_factory.mktemp("sample_run") / "teddy"
    vslam.run(SAMPLE, out=out, asynchronous=False, seed=0)
    return out
