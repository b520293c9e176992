"""PoseGraph on exact synthetic answers: the textbook 2-D example, loops, robust kernels, SE3/Sim3, iSAM2."""

from __future__ import annotations

import numpy as np
import pytest

from vslam.graph import PoseGraph
from vslam.transforms import invert_pose, make_pose, make_similarity, se2_between, se2_compose, so3_exp

STEP = np.array([1.0, 2.0, 0.1])


def textbook(loop: np.ndarray | None = None, loop_info: np.ndarray | None = None) -> PoseGraph:
    g = PoseGraph("se2")
    g.add_pose(0, [0.0, 0.0, 0.0])
    g.add_pose(1, [1.0, 2.0, 0.1])
    g.add_pose(2, [2.0, 4.0, 0.2])
    g.add_edge(0, 1, STEP)
    g.add_edge(1, 2, STEP)
    if loop is not None:
        g.add_edge(0, 2, loop, loop_info)
    return g


def test_textbook_chain_exact() -> None:
    g = textbook()
    res = g.optimize()
    e = g.estimates()
    np.testing.assert_array_equal(e[0], [0.0, 0.0, 0.0])
    np.testing.assert_allclose(e[1], [1.0, 2.0, 0.1], atol=1e-12)
    np.testing.assert_allclose(e[2], se2_compose(e[1], STEP), atol=1e-12)
    c, s = np.cos(0.1), np.sin(0.1)
    np.testing.assert_allclose(e[2], [1 + c - 2 * s, 2 + s + 2 * c, 0.2], atol=1e-12)
    assert res.gauge_fixed and res.gauge_fixed_ids == (0,) and res.fixed_ids == ()
    assert res.chi2_final < 1e-20 < res.chi2_initial
    assert res.method == "lm" and res.robust is None and res.num_poses == 3 and res.num_edges == 2
    assert g.chi2() == pytest.approx(res.chi2_final)


def test_textbook_as_matrices_and_gn() -> None:
    g = PoseGraph("se2")
    c, s = np.cos(0.1), np.sin(0.1)
    step = np.array([[c, -s, 1.0], [s, c, 2.0], [0, 0, 1]])
    for k in range(3):
        g.add_pose(k, [k, 2.0 * k, 0.1 * k])
    g.add_edge(0, 1, step)
    g.add_edge(1, 2, step)
    g.optimize("gn")
    np.testing.assert_allclose(g.estimates()[2], se2_compose(STEP, STEP), atol=1e-12)


def test_consistent_loop_changes_nothing() -> None:
    chain = textbook()
    chain.optimize()
    loop = se2_compose(STEP, STEP)
    g = textbook(loop, np.diag([100.0, 100.0, 1000.0]))
    res = g.optimize()
    for k, p in chain.estimates().items():
        np.testing.assert_allclose(g.estimates()[k], p, atol=1e-10)
    assert res.chi2_final < 1e-18


def _translation_chain(w1: float, w2: float, w_loop: float, loop: np.ndarray) -> PoseGraph:
    g = PoseGraph("se2")
    for k in range(3):
        g.add_pose(k, [1.0 * k, 2.0 * k, 0.0])
    info = lambda w: np.diag([w, w, 10.0])  # noqa: E731
    g.add_edge(0, 1, [1.0, 2.0, 0.0], info(w1))
    g.add_edge(1, 2, [1.0, 2.0, 0.0], info(w2))
    g.add_edge(0, 2, loop, info(w_loop))
    return g


def test_inconsistent_loop_spreads_error_by_information_exact() -> None:
    # pure translation along the motion direction: the optimum is the linear weighted least-squares answer
    w1, w2, wl = 4.0, 1.0, 2.0
    delta = np.array([0.3, 0.6])
    g = _translation_chain(w1, w2, wl, np.array([2.3, 4.6, 0.0]))
    g.optimize(relative_tolerance=0.0, absolute_tolerance=0.0)
    e = g.estimates()
    v1, v2, vl = 1 / w1, 1 / w2, 1 / wl
    k_chain = (v1 + v2) / (v1 + v2 + vl)  # share of the loop discrepancy taken by the chain
    t2 = np.array([2.0, 4.0]) + k_chain * delta
    t1 = np.array([1.0, 2.0]) + k_chain * delta * v1 / (v1 + v2)
    np.testing.assert_allclose(e[1], [*t1, 0.0], atol=1e-10)
    np.testing.assert_allclose(e[2], [*t2, 0.0], atol=1e-10)
    np.testing.assert_array_equal(e[0], [0.0, 0.0, 0.0])
    # chi2 of a linear problem: discrepancy^2 / total variance
    assert g.chi2() == pytest.approx(float(delta @ delta) / (v1 + v2 + vl), rel=1e-9)


def test_inconsistent_loop_textbook_is_stationary_and_weighted() -> None:
    loop = se2_compose(STEP, STEP) + np.array([0.2, -0.1, 0.05])
    residuals = []
    for w in (1.0, 10.0, 100.0):
        g = textbook(loop, w * np.eye(3))
        g.optimize()
        e = g.estimates()
        # stationary: central differences of chi2 in every free coordinate vanish
        base = g.chi2()
        for k in (1, 2):
            for d in range(3):
                h = np.zeros(3)
                h[d] = 1e-6
                g.set_estimates({k: e[k] + h})
                up = g.chi2()
                g.set_estimates({k: e[k] - h})
                down = g.chi2()
                g.set_estimates({k: e[k]})
                assert abs(up - down) / 2e-6 < 1e-5
                assert up >= base - 1e-12 and down >= base - 1e-12
        residuals.append(np.linalg.norm(se2_between(se2_compose(e[0], loop), e[2])))
    assert residuals[0] > residuals[1] > residuals[2]  # a heavier loop edge keeps its own error smaller


def _outlier_graph() -> tuple[PoseGraph, int, dict[int, np.ndarray]]:
    truth = {0: np.zeros(3)}
    for k in range(1, 6):
        truth[k] = se2_compose(truth[k - 1], STEP)
    g = PoseGraph("se2")
    for k, p in truth.items():
        g.add_pose(k, p + 0.05 * np.array([np.sin(k), np.cos(k), 0.1 * np.sin(2 * k)]) * (k > 0))
    info = np.diag([100.0, 100.0, 400.0])  # sigma 0.1 m, 0.05 rad
    for k in range(1, 6):
        g.add_edge(k - 1, k, STEP, info)
    for i, j in [(0, 2), (1, 3), (2, 4), (3, 5), (0, 5)]:
        g.add_edge(i, j, se2_between(truth[i], truth[j]), info)
    bad = g.add_edge(1, 4, [-3.0, 5.0, 2.0], info)
    return g, bad, truth


def test_outlier_breaks_least_squares() -> None:
    g, _, truth = _outlier_graph()
    g.optimize()
    assert max(np.abs(g.estimates()[k] - truth[k]).max() for k in truth) > 0.2


# plain least squares is off by ~1 (test above); Huber bounds the outlier's pull, Cauchy nearly removes it
@pytest.mark.parametrize(("robust", "tol"), [("huber", 0.15), ("cauchy", 0.01)])
def test_robust_kernel_downweights_outlier(robust: str, tol: float) -> None:
    g, _, truth = _outlier_graph()
    g.optimize(robust=robust)  # type: ignore[arg-type]
    assert max(np.abs(g.estimates()[k] - truth[k]).max() for k in truth) < tol


@pytest.mark.parametrize("method", ["lm", "gn"])
def test_gnc_rejects_outlier_exactly(method: str) -> None:
    g, bad, truth = _outlier_graph()
    res = g.optimize(method, robust="gnc")  # type: ignore[arg-type]
    assert res.outlier_edges == (bad,)
    assert res.edge_weights is not None and res.edge_weights[bad] < 0.5
    for k, p in truth.items():
        np.testing.assert_allclose(g.estimates()[k], p, atol=1e-9)
    assert res.chi2_inliers < 1e-15 < res.chi2_final


def test_user_fixed_pose_and_components() -> None:
    g = PoseGraph("se2")
    g.add_pose(0, [0.0, 0.0, 0.0])
    g.add_pose(1, [5.0, 5.0, 1.0], fixed=True)
    g.add_pose(2, [9.0, 9.0, 0.0])  # second component, no fixed pose
    g.add_pose(3, [0.0, 0.0, 0.0])
    g.add_edge(0, 1, [1.0, 0.0, 0.0])
    g.add_edge(2, 3, [0.0, 1.0, 0.5])
    res = g.optimize()
    e = g.estimates()
    assert res.fixed_ids == (1,) and res.gauge_fixed_ids == (2,)
    np.testing.assert_array_equal(e[1], [5.0, 5.0, 1.0])
    np.testing.assert_allclose(se2_compose(e[0], [1.0, 0.0, 0.0]), e[1], atol=1e-12)
    np.testing.assert_allclose(e[3], se2_compose(e[2], [0.0, 1.0, 0.5]), atol=1e-12)


def test_edge_between_two_fixed_poses_counts_in_chi2() -> None:
    g = PoseGraph("se2")
    g.add_pose(0, [0.0, 0.0, 0.0], fixed=True)
    g.add_pose(1, [1.0, 0.0, 0.0], fixed=True)
    g.add_edge(0, 1, [1.5, 0.0, 0.0], 2.0 * np.eye(3))
    res = g.optimize()
    assert res.chi2_final == pytest.approx(2.0 * 0.25) and res.iterations == 0


def _se3_anchor_graph(info_a: np.ndarray, info_b: np.ndarray, meas_b: np.ndarray) -> PoseGraph:
    g = PoseGraph("se3")
    g.add_pose(0, np.eye(4), fixed=True)
    g.add_pose(1, np.eye(4), fixed=True)
    g.add_pose(2, make_pose(so3_exp([0.01, 0.02, 0.03]), [0.1, 0.1, 0.1]))
    g.add_edge(0, 2, np.eye(4), info_a)
    g.add_edge(1, 2, meas_b, info_b)
    return g


def test_se3_information_order_translation_first() -> None:
    # z translation: weights 1 and 3 -> z = 0.75 (exact: the problem is linear in z)
    wa = np.diag([1.0, 1.0, 1.0, 1.0, 1.0, 1.0])
    wb = np.diag([1.0, 1.0, 3.0, 1.0, 1.0, 1.0])
    g = _se3_anchor_graph(wa, wb, make_pose(np.eye(3), [0.0, 0.0, 1.0]))
    g.optimize(relative_tolerance=0.0, absolute_tolerance=0.0)
    np.testing.assert_allclose(g.estimates()[2], make_pose(np.eye(3), [0, 0, 0.75]), atol=1e-9)
    # rotation about x: weights 1 and 3 on rx (index 3) -> angle 0.225
    wb = np.diag([1.0, 1.0, 1.0, 3.0, 1.0, 1.0])
    g = _se3_anchor_graph(wa, wb, make_pose(so3_exp([0.3, 0.0, 0.0]), [0.0, 0.0, 0.0]))
    g.optimize(relative_tolerance=0.0, absolute_tolerance=0.0)
    np.testing.assert_allclose(g.estimates()[2], make_pose(so3_exp([0.225, 0, 0]), [0, 0, 0]), atol=1e-9)


def test_se3_chi2_and_covariance_ordering() -> None:
    g = PoseGraph("se3")
    g.add_pose(0, np.eye(4))
    g.add_pose(1, make_pose(so3_exp([0.1, 0.0, 0.0]), [0.0, 0.0, 0.2]))
    info = np.diag([1.0, 2.0, 3.0, 4.0, 5.0, 6.0])
    g.add_edge(0, 1, np.eye(4), info)
    # pure translation and pure rotation residuals: chi2 picks the z weight (3) and the rx weight (4)
    g2 = PoseGraph("se3")
    g2.add_pose(0, np.eye(4))
    g2.add_pose(1, make_pose(np.eye(3), [0.0, 0.0, 0.2]))
    g2.add_edge(0, 1, np.eye(4), info)
    assert g2.chi2() == pytest.approx(3.0 * 0.04, rel=1e-12)
    g3 = PoseGraph("se3")
    g3.add_pose(0, np.eye(4))
    g3.add_pose(1, make_pose(so3_exp([0.1, 0.0, 0.0]), [0.0, 0.0, 0.0]))
    g3.add_edge(0, 1, np.eye(4), info)
    assert g3.chi2() == pytest.approx(4.0 * 0.01, rel=1e-12)
    g.optimize()
    cov = g.marginal_covariances([0, 1])
    np.testing.assert_allclose(cov[1], np.linalg.inv(info), atol=1e-12)
    np.testing.assert_array_equal(cov[0], np.zeros((6, 6)))


def _se2_adjoint(p: np.ndarray) -> np.ndarray:
    c, s = np.cos(p[2]), np.sin(p[2])
    return np.array([[c, -s, p[1]], [s, c, -p[0]], [0.0, 0.0, 1.0]])


def test_textbook_marginals_propagate() -> None:
    g = textbook()
    g.optimize()
    cov = g.marginal_covariances([1, 2])
    np.testing.assert_allclose(cov[1], np.eye(3), atol=1e-10)
    inv_step = se2_between(STEP, np.zeros(3))
    ad = _se2_adjoint(inv_step)
    np.testing.assert_allclose(cov[2], ad @ cov[1] @ ad.T + np.eye(3), atol=1e-10)


def test_sim3_chain_and_log_scale_information() -> None:
    step = make_similarity(1.1, so3_exp([0.0, 0.0, 0.2]), [1.0, 0.5, 0.0])
    g = PoseGraph("sim3")
    g.add_pose(0, np.eye(4))
    g.add_pose(1, make_similarity(1.0, np.eye(3), [1.0, 0.0, 0.0]))
    g.add_pose(2, make_similarity(1.0, np.eye(3), [2.0, 0.0, 0.0]))
    g.add_edge(0, 1, step)
    g.add_edge(1, 2, step)
    g.add_edge(0, 2, step @ step, 10 * np.eye(7))  # consistent loop
    res = g.optimize()
    e = g.estimates()
    np.testing.assert_allclose(e[1], step, atol=1e-9)
    np.testing.assert_allclose(e[2], step @ step, atol=1e-9)
    assert res.chi2_final < 1e-16
    # two anchors measuring scale 1 and 2 with equal log-scale weights: geometric mean
    h = PoseGraph("sim3")
    h.add_pose(0, np.eye(4), fixed=True)
    h.add_pose(1, np.eye(4), fixed=True)
    h.add_pose(2, make_similarity(1.3, np.eye(3), [0.0, 0.0, 0.0]))
    info = np.diag([1.0, 1.0, 1.0, 1.0, 1.0, 1.0, 5.0])
    h.add_edge(0, 2, np.eye(4), info)
    h.add_edge(1, 2, make_similarity(2.0, np.eye(3), [0.0, 0.0, 0.0]), info)
    h.optimize(relative_tolerance=0.0, absolute_tolerance=0.0)
    expected = make_similarity(np.sqrt(2.0), np.eye(3), [0, 0, 0])
    np.testing.assert_allclose(h.estimates()[2], expected, atol=1e-9)
    cov = h.marginal_covariances([2])[2]
    assert cov[6, 6] == pytest.approx(1.0 / 10.0, rel=1e-9)


def _grid_graph(n: int, seed: int) -> PoseGraph:
    rng = np.random.default_rng(seed)
    truth = [np.zeros(3)]
    for k in range(1, n):
        truth.append(se2_compose(truth[-1], [1.0, 0.0, np.pi / 2 if k % 5 == 0 else 0.0]))
    g = PoseGraph("se2")
    chain = [truth[0]]
    meas = []
    for k in range(1, n):
        m = se2_compose(se2_between(truth[k - 1], truth[k]), rng.normal(0, [0.05, 0.05, 0.02]))
        meas.append(m)
        chain.append(se2_compose(chain[-1], m))
    for k, p in enumerate(chain):
        g.add_pose(k, p)
    info = np.diag([400.0, 400.0, 2500.0])
    for k in range(1, n):
        g.add_edge(k - 1, k, meas[k - 1], info)
        if k >= 20 and k % 3 == 0:
            loop = se2_compose(se2_between(truth[k - 20], truth[k]), rng.normal(0, 0.02, 3))
            g.add_edge(k - 20, k, loop, info)
    return g


def test_isam2_matches_batch_and_continues_incrementally() -> None:
    batch = _grid_graph(120, seed=1)
    batch.optimize()
    full = _grid_graph(120, seed=1)
    # feed the first half, optimize incrementally, then the rest
    inc = PoseGraph("se2")
    initial = full.initial_poses()
    edges = full.edges
    half = 60
    for k in range(half):
        inc.add_pose(k, initial[k])
    for e in edges:
        if max(e.i, e.j) < half:
            inc.add_edge(e.i, e.j, e.measurement, e.information)
    first = inc.optimize("isam2")
    assert first.method == "isam2" and first.iterations >= half - 1
    for k in range(half, 120):
        inc.add_pose(k, initial[k])
    for e in edges:
        if max(e.i, e.j) >= half:
            inc.add_edge(e.i, e.j, e.measurement, e.information)
    res = inc.optimize("isam2")
    assert res.iterations >= 120 - half
    ref = batch.estimates()
    for k, p in inc.estimates().items():  # default relinearize threshold 0.01: agreement to about 1e-4
        np.testing.assert_allclose(p, ref[k], atol=1e-3)
    assert inc.chi2() == pytest.approx(batch.chi2(), rel=1e-5)


def test_isam2_tight_threshold_matches_batch_closely() -> None:
    batch = _grid_graph(120, seed=1)
    batch.optimize()
    inc = _grid_graph(120, seed=1)
    inc.optimize("isam2", relinearize_threshold=1e-4)
    for k, p in inc.estimates().items():
        np.testing.assert_allclose(p, batch.estimates()[k], atol=1e-5)
    assert inc.chi2() == pytest.approx(batch.chi2(), rel=1e-9)


def test_isam2_one_call_and_robust() -> None:
    batch = _grid_graph(80, seed=2)
    batch.optimize(robust="cauchy")
    inc = _grid_graph(80, seed=2)
    inc.optimize("isam2", robust="cauchy", relinearize_threshold=1e-3)
    for k, p in inc.estimates().items():
        np.testing.assert_allclose(p, batch.estimates()[k], atol=1e-3)


def test_se3_edge_frames() -> None:
    # the measurement is the pose of j in the frame of i: pose_j = pose_i @ measurement
    p0 = make_pose(so3_exp([0.3, -0.2, 0.5]), [1.0, 2.0, 3.0])
    m = make_pose(so3_exp([0.0, 0.4, 0.1]), [0.5, 0.0, -0.2])
    g = PoseGraph("se3")
    g.add_pose(0, p0, fixed=True)
    g.add_pose(1, np.eye(4))
    g.add_edge(1, 0, invert_pose(m))  # j = 0 fixed, i = 1 free
    g.optimize()
    np.testing.assert_allclose(g.estimates()[1], p0 @ m, atol=1e-10)


def test_api_errors() -> None:
    g = PoseGraph("se2")
    g.add_pose(0, [0, 0, 0])
    with pytest.raises(ValueError, match="already exists"):
        g.add_pose(0, [0, 0, 0])
    with pytest.raises(ValueError, match="does not exist"):
        g.add_edge(0, 7, [1, 0, 0])
    g.add_pose(1, [1, 0, 0])
    with pytest.raises(ValueError, match="positive definite"):
        g.add_edge(0, 1, [1, 0, 0], np.diag([1.0, 0.0, 1.0]))
    with pytest.raises(ValueError, match="3x3"):
        g.add_edge(0, 1, [1, 0, 0], np.eye(6))
    with pytest.raises(ValueError, match="unknown method"):
        g.optimize("dogleg")  # type: ignore[arg-type]
    with pytest.raises(ValueError, match="isam2"):
        g.optimize("isam2", robust="gnc")
    with pytest.raises(ValueError, match="rigid"):
        PoseGraph("se3").add_pose(0, make_similarity(2.0, np.eye(3), [0, 0, 0]))
    with pytest.raises(ValueError, match="unknown pose kind"):
        PoseGraph("se4")  # type: ignore[arg-type]
