"""Loop closing: similarity estimation on exact synthetic matches, and the stress suite's room circled twice (at
half resolution, every frame): the loop is closed where the path returns, nowhere else, and it more than halves
the error of the run without loop closing."""

from __future__ import annotations

import sys
from pathlib import Path

import numpy as np
import pytest

import vslam
from vslam.mapio import load_map
from vslam.slam.sim3 import Sim3Matches, horn, invert_similarity, ransac_sim3, refine_sim3
from vslam.trajectory.io import read_trajectory
from vslam.transforms import make_similarity, rotation_angle, so3_exp

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "tools"))

from synthetic.scenarios import build  # noqa: E402
from synthetic.writer import write_scenario  # noqa: E402

K = np.array([[400.0, 0.0, 320.0], [0.0, 400.0, 240.0], [0.0, 0.0, 1.0]])


def _similarity(rng: np.random.Generator) -> np.ndarray:
    return make_similarity(float(rng.uniform(0.5, 2.0)), so3_exp(rng.normal(0, 0.3, 3)), rng.normal(0, 0.5, 3))


def _project(p: np.ndarray) -> np.ndarray:
    uv = p @ K.T
    return uv[:, :2] / uv[:, 2:]


def _matches(s12: np.ndarray, n: int, rng: np.random.Generator, noise_px: float = 0.0) -> Sim3Matches:
    """``n`` points in front of camera 2 and, through ``S12``, of camera 1, with their pixels in both."""
    p2 = np.column_stack([rng.uniform(-2, 2, n), rng.uniform(-1.5, 1.5, n), rng.uniform(4, 8, n)])
    p1 = p2 @ s12[:3, :3].T + s12[:3, 3]
    uv1 = _project(p1) + rng.normal(0, noise_px, (n, 2))
    uv2 = _project(p2) + rng.normal(0, noise_px, (n, 2))
    return Sim3Matches(p1, p2, uv1, uv2, np.ones(n), np.ones(n))


def _close(a: np.ndarray, b: np.ndarray) -> tuple[float, float, float]:
    """(rotation degrees, translation, log scale ratio) between similarities."""
    sa, sb = np.cbrt(np.linalg.det(a[:3, :3])), np.cbrt(np.linalg.det(b[:3, :3]))
    rot = float(np.degrees(rotation_angle((a[:3, :3] / sa) @ (b[:3, :3] / sb).T)))
    return rot, float(np.linalg.norm(a[:3, 3] - b[:3, 3])), float(abs(np.log(sa / sb)))


def test_horn_and_inverse_are_exact() -> None:
    rng = np.random.default_rng(0)
    for _ in range(20):
        s12 = _similarity(rng)
        m = _matches(s12, 10, rng)
        found = horn(m.p2, m.p1)
        assert found is not None
        np.testing.assert_allclose(found, s12, atol=1e-9)
        np.testing.assert_allclose(invert_similarity(s12) @ s12, np.eye(4), atol=1e-12)
    line = np.outer(np.arange(5.0), [1.0, 2.0, 3.0])
    assert horn(line, line) is None  # collinear: no unique rotation


def test_ransac_separates_outliers_and_refinement_reaches_the_truth() -> None:
    rng = np.random.default_rng(1)
    s12 = _similarity(rng)
    m = _matches(s12, 120, rng, noise_px=0.5)
    bad = rng.choice(120, 48, replace=False)  # 40 % wrong matches: their camera-1 points are elsewhere
    p1 = m.p1.copy()
    p1[bad] = np.column_stack([rng.uniform(-2, 2, 48), rng.uniform(-1.5, 1.5, 48), rng.uniform(4, 8, 48)]) * 2
    uv1 = m.uv1.copy()
    uv1[bad] = _project(p1[bad])
    m = Sim3Matches(p1, m.p2, uv1, m.uv2, m.sigma2_1, m.sigma2_2)
    found = ransac_sim3(m, K, np.random.default_rng(2))
    assert found is not None
    start, mask = found
    truth = np.ones(120, bool)
    truth[bad] = False
    assert (mask & ~truth).sum() <= 2 and mask[truth].mean() > 0.9
    refined, inliers = refine_sim3(start @ make_similarity(1.02, so3_exp([0.01, -0.01, 0.005]), [0.02, 0, 0]),
                                   m, K)
    rot, trans, log_s = _close(refined, s12)
    assert rot < 0.2 and trans < 0.02 * np.linalg.norm(s12[:3, 3]) + 0.01 and log_s < 0.005
    assert (inliers & ~truth).sum() <= 2


@pytest.fixture(scope="module")
def room_loop(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """The stress suite's room circled twice (420 frames at 30 Hz), rendered at half resolution."""
    folder = tmp_path_factory.mktemp("room_loop")
    write_scenario(build("room_loop", seed=0, scale=0.5), folder)
    return folder


@pytest.mark.slow
def test_room_circled_twice_closes_the_loop_where_it_returns(room_loop: Path, tmp_path: Path) -> None:
    runs = {}
    for closing in (True, False):
        out = tmp_path / ("on" if closing else "off")
        result = vslam.run(room_loop, camera=room_loop / "camera.yaml", out=out, asynchronous=False,
                           loop_closure=closing)
        runs[closing] = (result.summary, out)
    on, out_on = runs[True]
    off, _ = runs[False]
    assert off["loops_closed"] == 0
    assert on["loops_closed"] >= 1
    assert on["ate_rmse_m"] <= 0.5 * off["ate_rmse_m"], (on["ate_rmse_m"], off["ate_rmse_m"])
    # every loop joins two keyframes at the same place (true poses) on different rounds of the room
    saved = load_map(out_on / "map")
    assert len(saved.loop_edges) == on["loops_closed"]
    truth = read_trajectory(room_loop / "groundtruth.txt")
    stamp = dict(zip(saved.kf_ids.tolist(), saved.kf_timestamps.tolist(), strict=True))
    for a, b in saved.loop_edges.tolist():
        ia, ib = (int(np.argmin(np.abs(truth.timestamps - stamp[k]))) for k in (a, b))
        assert abs(stamp[a] - stamp[b]) > 4.0  # a round of the room takes about 7 s
        assert np.linalg.norm(truth.positions[ia] - truth.positions[ib]) < 0.5
        turn = np.degrees(rotation_angle(truth.rotations[ia].T @ truth.rotations[ib]))
        assert turn < 30.0


def test_a_metric_map_fits_rigid_transforms_only() -> None:
    """RGB-D / stereo loops are SE(3): the rigid fit recovers a rigid transform exactly and cannot explain a
    scaled one."""
    rng = np.random.default_rng(4)
    rigid = make_similarity(1.0, so3_exp(rng.normal(0, 0.3, 3)), rng.normal(0, 0.5, 3))
    m = _matches(rigid, 80, rng)
    found = ransac_sim3(m, K, np.random.default_rng(5), with_scale=False)
    assert found is not None and found[1].all()
    np.testing.assert_allclose(found[0], rigid, atol=1e-9)
    refined, _ = refine_sim3(found[0] @ make_similarity(1.0, so3_exp([0.01, 0, 0]), [0.01, 0, 0]), m, K,
                             with_scale=False)
    assert np.cbrt(np.linalg.det(refined[:3, :3])) == pytest.approx(1.0, abs=1e-12)
    np.testing.assert_allclose(refined, rigid, atol=1e-6)
    scaled = _matches(make_similarity(1.5, np.eye(3), [0.0, 0.0, 0.5]), 80, rng)
    assert ransac_sim3(scaled, K, np.random.default_rng(6), with_scale=False) is None
