"""Generated graphs with known truth: chi2 equals gtsam batch LM, optimum beats odometry, GNC outliers."""

from __future__ import annotations

import importlib.util
import sys
from pathlib import Path
from types import ModuleType

import numpy as np
import pytest

from vslam.graph import format_g2o, read_g2o, write_g2o

TOOLS = Path(__file__).resolve().parents[1] / "tools"


def _load(name: str) -> ModuleType:
    if name in sys.modules:
        return sys.modules[name]
    spec = importlib.util.spec_from_file_location(name, TOOLS / f"{name}.py")
    assert spec is not None and spec.loader is not None
    module = importlib.util.module_from_spec(spec)
    sys.modules[name] = module
    spec.loader.exec_module(module)
    return module


gen_mod = _load("make_pose_graphs")
bench_mod = _load("bench_pose_graph")


@pytest.fixture(scope="module")
def manhattan() -> object:
    return gen_mod.manhattan_2d(400, seed=0)


@pytest.fixture(scope="module")
def sphere() -> object:
    return gen_mod.sphere_3d(rings=8, per_ring=20, seed=0)


def test_generator_is_seeded(manhattan: object) -> None:
    again = gen_mod.manhattan_2d(400, seed=0)
    assert format_g2o(again.graph) == format_g2o(manhattan.graph)  # type: ignore[attr-defined]
    other = gen_mod.manhattan_2d(400, seed=1)
    assert format_g2o(other.graph) != format_g2o(manhattan.graph)  # type: ignore[attr-defined]


def test_manhattan_truth_is_on_the_grid(manhattan: object) -> None:
    truth = np.array(list(manhattan.truth.values()))  # type: ignore[attr-defined]
    np.testing.assert_array_equal(truth[:, :2], np.round(truth[:, :2]))
    np.testing.assert_allclose(np.cos(4 * truth[:, 2]), 1.0, atol=1e-12)
    steps = np.abs(np.diff(truth[:, :2], axis=0)).sum(axis=1)
    np.testing.assert_array_equal(steps, 1.0)
    assert len(manhattan.loop_edges) > 50  # type: ignore[attr-defined]


@pytest.mark.parametrize("name", ["manhattan", "sphere"])
def test_chi2_matches_gtsam_batch_lm_and_beats_odometry(name: str, request: pytest.FixtureRequest,
                                                         tmp_path: Path) -> None:
    gen = request.getfixturevalue(name)
    path = tmp_path / "g.g2o"
    write_g2o(gen.graph, path)
    pg = gen_mod.GeneratedGraph(read_g2o(path), gen.truth, gen.odometry_edges, gen.loop_edges).pose_graph()
    ate_odometry = gen_mod.ate_rmse(pg.estimates(), gen.truth)
    res = pg.optimize()
    ref, _ = bench_mod.gtsam_batch_chi2(path, gen.graph.kind == "se3", 0, tight=True)
    assert abs(res.chi2_final - ref) <= 1e-6 * ref
    ate = gen_mod.ate_rmse(pg.estimates(), gen.truth)
    assert ate < 0.3 * ate_odometry
    # the optimum is statistically consistent: chi2 close to its degrees of freedom
    dof = len(gen.graph.edges) * pg.dim - (len(pg) - 1) * pg.dim
    assert 0.7 * dof < res.chi2_final < 1.3 * dof


def test_truth_file_round_trip(sphere: object, tmp_path: Path) -> None:
    write_g2o(sphere.truth_graph(), tmp_path / "t.g2o")  # type: ignore[attr-defined]
    g = read_g2o(tmp_path / "t.g2o")
    assert g.edges == () and len(g.vertices) == len(sphere.truth)  # type: ignore[attr-defined]


def test_gnc_keeps_ate_with_wrong_loops(manhattan: object) -> None:
    clean = manhattan.pose_graph()  # type: ignore[attr-defined]
    clean.optimize()
    ate_clean = gen_mod.ate_rmse(clean.estimates(), manhattan.truth)  # type: ignore[attr-defined]
    bad = gen_mod.inject_outliers(manhattan, 0.10, seed=1)
    assert len(bad.outlier_edges) == round(0.1 * len(manhattan.loop_edges))  # type: ignore[attr-defined]
    plain = bad.pose_graph()
    plain.optimize()
    assert gen_mod.ate_rmse(plain.estimates(), bad.truth) > 5 * ate_clean
    pg = bad.pose_graph()
    res = pg.optimize(robust="gnc", known_inliers="odometry")
    assert set(bad.outlier_edges) <= set(res.outlier_edges)
    assert gen_mod.ate_rmse(pg.estimates(), bad.truth) <= 1.5 * ate_clean
