"""Save -> load -> localize, and continuing a saved map, on the bundled TUM sample (synchronous runs).

Localization mode tracks the same frames against the map the first run saved: every frame relocalizes or is
tracked, no keyframe is added, the map is not changed, and the trajectory is as accurate as the mapping run's
(the acceptance bound of the map-files issue: ATE within 1.2x). Continuing a map made of the first half of the
sample with the whole sample keeps its keyframes (but for those culled as redundant) and adds new ones that reach
the end of the sample."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

import vslam
from vslam.errors import InputError
from vslam.mapio import load_map

SAMPLE = Path(__file__).resolve().parents[1] / "datasets" / "tum_fr3_teddy_sample"


@pytest.mark.slow
def test_localization_tracks_the_same_frames_without_changing_the_map(sample_run_dir: Path, tmp_path: Path) -> None:
    first_out = sample_run_dir
    first_ate = json.loads((first_out / "summary.json").read_text())["ate_rmse_m"]
    saved = load_map(first_out)
    result = vslam.run(SAMPLE, out=tmp_path / "loc", asynchronous=False, seed=0, map=first_out, localize=True)
    s = result.summary
    assert s["localize"] and s["maps"] == 1
    assert s["frames_tracked"] >= 0.95 * s["frames"], s
    assert s["keyframes"] == saved.n_keyframes
    assert first_ate is not None and result.ate_rmse_m is not None
    assert result.ate_rmse_m <= 1.2 * first_ate, (result.ate_rmse_m, first_ate)
    again = load_map(tmp_path / "loc")  # the map this run saved is the one it loaded
    assert np.array_equal(again.kf_ids, saved.kf_ids)
    assert np.allclose(again.kf_cam_from_world, saved.kf_cam_from_world)
    assert np.allclose(again.point_positions, saved.point_positions)


@pytest.mark.slow
def test_a_saved_map_is_extended(tmp_path: Path) -> None:
    half = vslam.run(SAMPLE, out=tmp_path / "half", asynchronous=False, seed=0, max_frames=50)
    saved = load_map(tmp_path / "half")
    more = vslam.run(SAMPLE, out=tmp_path / "more", asynchronous=False, seed=0, map=tmp_path / "half")
    extended = load_map(tmp_path / "more")
    assert more.summary["maps"] == 1
    kept = set(saved.kf_ids.tolist()) & set(extended.kf_ids.tolist())
    assert len(kept) >= 0.5 * saved.n_keyframes  # the rest culled as redundant by the new keyframes
    new = extended.kf_ids[extended.kf_ids > saved.kf_ids.max()]
    assert len(new) > 0 and extended.n_keyframes > saved.n_keyframes
    assert extended.kf_frame_index[np.isin(extended.kf_ids, new)].max() >= 90  # the map reaches the last frames
    assert more.summary["frames_tracked"] >= 0.95 * more.summary["frames"]
    assert half.ate_rmse_m is not None and more.ate_rmse_m is not None and more.ate_rmse_m <= 0.015


def test_localize_without_a_map_is_a_one_line_error(tmp_path: Path) -> None:
    with pytest.raises(InputError, match="--map"):
        vslam.run(SAMPLE, out=tmp_path / "o", asynchronous=False, localize=True)
