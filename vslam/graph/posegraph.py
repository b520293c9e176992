"""Pose graphs on gtsam: SE(2), SE(3) and Sim(3) poses tied by measured relative poses.

Frames and shapes at the API boundary (gtsam types stay inside this module):

* A pose with id ``i`` is ``world_from_i``.
  ``"se2"``: ``(3,)`` array ``(x, y, theta)`` (a ``(3, 3)`` homogeneous matrix is accepted on input).
  ``"se3"``: ``(4, 4)`` rigid matrix.
  ``"sim3"``: ``(4, 4)`` matrix ``[[s R, t], [0, 1]]`` mapping ``p_i`` to ``s R p_i + t`` (scale in the
  rotation block; see :func:`vslam.transforms.make_similarity`).
* An edge ``i -> j`` measures ``i_from_j`` (the pose of ``j`` in the frame of ``i``), in the same form.
* Its residual is gtsam's ``Local(measurement, inv(pose_i) * pose_j)``, the logarithm of
  ``inv(measurement) * inv(pose_i) * pose_j``, and ``chi2 = sum r^T Omega r`` over the edges (no 1/2 factor;
  gtsam's ``graph.error`` is ``chi2 / 2``).
* Information matrices (and the covariances returned by :meth:`PoseGraph.marginal_covariances`) are ordered
  translation first, as in g2o: ``se2`` ``(x, y, theta)``, ``se3`` ``(x, y, z, rx, ry, rz)``, ``sim3``
  ``(x, y, z, rx, ry, rz, log s)``. gtsam orders the Pose3 / Similarity3 tangent rotation first; the
  permutation is done here. Covariances are in the body (right-perturbation) tangent of each pose.

Gauge: fixed poses are constants, not variables (their edges become unary factors with the same residual up to
sign, so the cost is unchanged). Every connected component without a fixed pose gets its first pose (insertion
order) fixed; :attr:`OptimizeResult.gauge_fixed_ids` lists them.
"""

from __future__ import annotations

import logging
import time
from collections.abc import Iterable, Sequence
from dataclasses import dataclass
from typing import Any, Literal

import gtsam
import numpy as np

from vslam.graph.kinds import GtsamPose, PoseKind, PoseKindAdapter

logger = logging.getLogger(__name__)

Method = Literal["lm", "gn", "isam2"]
RobustKind = Literal["huber", "cauchy", "gnc"]

#: chi-square 95 % quantiles by residual dimension: default robust kernel width is sqrt of it
_CHI2_95 = {3: 7.814727903251178, 6: 12.591587243743977, 7: 14.067140449340169}
_ROBUST = (None, "huber", "cauchy", "gnc")
_METHODS = ("lm", "gn", "isam2")


@dataclass(frozen=True)
class OptimizeResult:
    """Summary of one :meth:`PoseGraph.optimize` call (the poses themselves: :meth:`PoseGraph.estimates`).

    ``chi2_initial`` / ``chi2_final`` are plain (non-robust) ``sum r^T Omega r`` over all edges before and
    after; ``chi2_inliers`` leaves out the edges GNC rejected (equal to ``chi2_final`` otherwise).
    ``iterations`` counts optimizer iterations (LM / GN; GNC: those of the final refinement on its inliers)
    or iSAM2 updates.
    ``edge_weights`` are GNC's final weights per edge (edge order), ``None`` for the other methods.
    """

    method: str
    robust: str | None
    chi2_initial: float
    chi2_final: float
    chi2_inliers: float
    iterations: int
    time_s: float
    gauge_fixed_ids: tuple[int, ...]
    fixed_ids: tuple[int, ...]
    num_poses: int
    num_edges: int
    outlier_edges: tuple[int, ...] = ()
    edge_weights: tuple[float, ...] | None = None

    @property
    def gauge_fixed(self) -> bool:
        """True when poses were fixed automatically because a component had no fixed pose."""
        return bool(self.gauge_fixed_ids)


@dataclass(frozen=True)
class Edge:
    """An edge ``i -> j``: ``measurement`` is ``i_from_j``, ``information`` in the module's ordering."""

    i: int
    j: int
    measurement: np.ndarray
    information: np.ndarray


class PoseGraph:
    """Poses and relative-pose edges of one kind, optimized with gtsam (see the module docstring for frames).

    ``optimize`` replaces the current estimates (first the poses given to :meth:`add_pose`) by the optimum.
    """

    def __init__(self, kind: PoseKind = "se2") -> None:
        self._kind = PoseKindAdapter(kind)
        self._order: list[int] = []
        self._initial: dict[int, np.ndarray] = {}
        self._estimate: dict[int, np.ndarray] = {}
        self._gt_estimate: dict[int, GtsamPose] = {}
        self._fixed: set[int] = set()
        self._edges: list[Edge] = []
        self._gt_edges: list[tuple[GtsamPose, Any]] = []  # (gtsam measurement, gtsam Gaussian noise)
        self._eval_graph = gtsam.NonlinearFactorGraph()
        self._last_robust: tuple[str | None, float | None] = (None, None)
        self._last_outliers: frozenset[int] = frozenset()
        self._isam: _IsamState | None = None

    # ----------------------------------------------------------------- building
    @property
    def kind(self) -> PoseKind:
        """``"se2"``, ``"se3"`` or ``"sim3"``."""
        return self._kind.name

    @property
    def dim(self) -> int:
        """Tangent dimension of a pose (3, 6 or 7): the size of information and covariance matrices."""
        return self._kind.dim

    @property
    def pose_ids(self) -> tuple[int, ...]:
        """Pose ids in insertion order."""
        return tuple(self._order)

    @property
    def fixed_ids(self) -> tuple[int, ...]:
        """Ids of the poses fixed by the user, in insertion order."""
        return tuple(i for i in self._order if i in self._fixed)

    @property
    def edges(self) -> tuple[Edge, ...]:
        """The edges in insertion order (edge index = position)."""
        return tuple(self._edges)

    def __len__(self) -> int:
        return len(self._order)

    def add_pose(self, pose_id: int, pose: np.ndarray, fixed: bool = False) -> None:
        """Add pose ``world_from_{pose_id}`` (initial estimate; kept unchanged when ``fixed``)."""
        pose_id = int(pose_id)
        if pose_id < 0:
            raise ValueError(f"pose ids must be non-negative, got {pose_id}")
        if pose_id in self._initial:
            raise ValueError(f"pose {pose_id} already exists")
        p = self._kind.canonical(pose)
        self._order.append(pose_id)
        self._initial[pose_id] = p
        self._estimate[pose_id] = p.copy()
        self._gt_estimate[pose_id] = self._kind.to_gtsam(p)
        if fixed:
            self._fixed.add(pose_id)

    def add_edge(self, i: int, j: int, measurement: np.ndarray, information: np.ndarray | None = None) -> int:
        """Add edge ``i -> j`` measuring ``i_from_j``; ``information`` ``(dim, dim)`` (default identity).

        Returns the edge index. ``ValueError`` for unknown poses or an information not positive definite.
        """
        i, j = int(i), int(j)
        for k in (i, j):
            if k not in self._initial:
                raise ValueError(f"edge {i} -> {j}: pose {k} does not exist")
        if i == j:
            raise ValueError(f"edge {i} -> {j} joins a pose to itself")
        d = self._kind.dim
        info = np.eye(d) if information is None else np.array(information, dtype=float)
        if info.shape != (d, d):
            raise ValueError(f"edge {i} -> {j}: information must be {d}x{d}, got {info.shape}")
        asymmetry = float(np.max(np.abs(info - info.T))) if np.all(np.isfinite(info)) else np.inf
        if asymmetry > 1e-9 * max(1.0, float(np.abs(info).max())):
            raise ValueError(f"edge {i} -> {j}: information must be finite and symmetric")
        info = 0.5 * (info + info.T)
        try:
            np.linalg.cholesky(info)
        except np.linalg.LinAlgError:
            raise ValueError(f"edge {i} -> {j}: information matrix is not positive definite") from None
        meas = self._kind.canonical(measurement)
        gm = self._kind.to_gtsam(meas)
        noise = gtsam.noiseModel.Gaussian.Information(self._kind.to_gtsam_matrix(info))
        self._edges.append(Edge(i, j, meas, info))
        self._gt_edges.append((gm, noise))
        self._eval_graph.add(self._kind.between(i, j, gm, noise))
        return len(self._edges) - 1

    # ---------------------------------------------------------------- reading
    def estimates(self) -> dict[int, np.ndarray]:
        """Current pose estimates ``world_from_i`` by id (copies, insertion order)."""
        return {i: self._estimate[i].copy() for i in self._order}

    def initial_poses(self) -> dict[int, np.ndarray]:
        """The poses as given to :meth:`add_pose` (copies, insertion order)."""
        return {i: self._initial[i].copy() for i in self._order}

    def set_estimates(self, poses: dict[int, np.ndarray]) -> None:
        """Overwrite current estimates of the given free poses (e.g. to restart); fixed poses are refused."""
        for i, p in poses.items():
            if i not in self._initial:
                raise ValueError(f"pose {i} does not exist")
            if i in self._fixed:
                raise ValueError(f"pose {i} is fixed")
            self._estimate[i] = self._kind.canonical(p)
            self._gt_estimate[i] = self._kind.to_gtsam(self._estimate[i])
        self._isam = None

    def _all_values(self) -> gtsam.Values:
        values = gtsam.Values()
        for i in self._order:
            values.insert(i, self._gt_estimate[i])
        return values

    def edge_chi2(self) -> np.ndarray:
        """Per-edge ``r^T Omega r`` at the current estimates, ``(num_edges,)``."""
        values = self._all_values()
        return np.array([2.0 * self._eval_graph.at(k).error(values) for k in range(self._eval_graph.size())])

    def chi2(self) -> float:
        """``sum r^T Omega r`` over all edges at the current estimates (no robust kernel)."""
        return 2.0 * float(self._eval_graph.error(self._all_values())) if self._edges else 0.0

    # ------------------------------------------------------------- factor graph
    def gauge_ids(self) -> tuple[int, ...]:
        """Poses :meth:`optimize` fixes for the gauge: first pose of each component without a fixed pose."""
        parent = {i: i for i in self._order}

        def find(a: int) -> int:
            while parent[a] != a:
                parent[a] = parent[parent[a]]
                a = parent[a]
            return a

        for e in self._edges:
            ra, rb = find(e.i), find(e.j)
            if ra != rb:
                parent[rb] = ra
        anchored = {find(i) for i in self._fixed}
        out: list[int] = []
        for i in self._order:
            r = find(i)
            if r not in anchored:
                anchored.add(r)
                out.append(i)
        return tuple(out)

    def _noise(self, k: int, robust: str | None, scale: float | None) -> Any:
        base = self._gt_edges[k][1]
        if robust in (None, "gnc"):
            return base
        width = float(scale) if scale is not None else float(np.sqrt(_CHI2_95[self._kind.dim]))
        m_estimator = gtsam.noiseModel.mEstimator
        kernel = m_estimator.Huber if robust == "huber" else m_estimator.Cauchy
        return gtsam.noiseModel.Robust.Create(kernel.Create(width), base)

    def _factor(self, k: int, fixed: set[int], robust: str | None, scale: float | None) -> Any:
        """Factor of edge ``k`` with fixed poses as constants; ``None`` when both ends are fixed."""
        e = self._edges[k]
        gm = self._gt_edges[k][0]
        noise = self._noise(k, robust, scale)
        fi, fj = e.i in fixed, e.j in fixed
        if fi and fj:
            return None
        if fi:  # Local(m, inv(Xi) Xj) == Local(Xi m, Xj)
            return self._kind.prior(e.j, self._gt_estimate[e.i].compose(gm), noise)
        if fj:  # Local(Xj inv(m), Xi) == -Local(m, inv(Xi) Xj): same cost
            return self._kind.prior(e.i, self._gt_estimate[e.j].compose(gm.inverse()), noise)
        return self._kind.between(e.i, e.j, gm, noise)

    def _build(
        self, fixed: set[int], robust: str | None, scale: float | None, skip: frozenset[int] = frozenset()
    ) -> tuple[gtsam.NonlinearFactorGraph, gtsam.Values, list[int]]:
        """Factor graph over the free poses, their current values, and the edge index of each factor."""
        graph = gtsam.NonlinearFactorGraph()
        factor_edges: list[int] = []
        for k in range(len(self._edges)):
            if k in skip:
                continue
            f = self._factor(k, fixed, robust, scale)
            if f is not None:
                graph.add(f)
                factor_edges.append(k)
        values = gtsam.Values()
        for i in self._order:
            if i not in fixed:
                values.insert(i, self._gt_estimate[i])
        return graph, values, factor_edges

    def _take(self, values: gtsam.Values, fixed: set[int]) -> None:
        at = getattr(values, self._kind.at)
        for i in self._order:
            if i not in fixed:
                g = at(i)
                self._gt_estimate[i] = g
                self._estimate[i] = self._kind.from_gtsam(g)

    # ----------------------------------------------------------------- optimize
    def optimize(
        self,
        method: Method = "lm",
        robust: RobustKind | None = None,
        max_iterations: int = 100,
        *,
        robust_scale: float | None = None,
        relative_tolerance: float = 1e-10,
        absolute_tolerance: float = 1e-10,
        known_inliers: Iterable[int] | Literal["odometry"] | None = None,
        relinearize_threshold: float = 0.01,
    ) -> OptimizeResult:
        """Optimize the free poses from the current estimates; the estimates become the optimum.

        ``method``: ``"lm"`` Levenberg-Marquardt, ``"gn"`` Gauss-Newton, ``"isam2"`` incremental (poses and
        edges are fed one pose at a time; later calls feed only what was added since, as long as the fixed
        poses and the robust setting stay the same). ``robust``: ``"huber"`` / ``"cauchy"`` kernels on the
        whitened residual norm (width ``robust_scale``, default the square root of the 95 % chi-square
        quantile of the pose dimension), or ``"gnc"``: graduated non-convexity (Geman-McClure) over LM or GN,
        then a final solve on the edges it kept (weight >= 0.5). ``known_inliers``: edge indices GNC must
        keep, or ``"odometry"`` for the edges between consecutive ids (``j == i + 1``). ``max_iterations``
        bounds the optimizer iterations (GNC: also its outer iterations; iSAM2: the extra updates after
        feeding). ``relative_tolerance`` / ``absolute_tolerance``: LM / GN stop on the relative / absolute
        decrease of gtsam's error (chi2 / 2); iSAM2 stops when chi2 changes by less than
        ``relative_tolerance``. ``relinearize_threshold``: iSAM2's relinearization threshold on the tangent
        delta (checked at every update); the iSAM2 answer matches the batch one to about 1 % of it.
        """
        if method not in _METHODS:
            raise ValueError(f"unknown method {method!r} (choose {', '.join(_METHODS)})")
        if robust not in _ROBUST:
            raise ValueError(f"unknown robust kernel {robust!r} (choose huber, cauchy, gnc)")
        if robust == "gnc" and method == "isam2":
            raise ValueError("robust='gnc' works with method 'lm' or 'gn', not 'isam2'")
        if not self._order:
            raise ValueError("the pose graph is empty")
        t0 = time.perf_counter()
        gauge = self.gauge_ids()
        if gauge:
            logger.info("no fixed pose in %d component(s): fixing %s for the gauge", len(gauge), gauge)
        fixed = set(self._fixed) | set(gauge)
        chi2_initial = self.chi2()
        outliers: tuple[int, ...] = ()
        weights: tuple[float, ...] | None = None
        if method == "isam2":
            iterations = self._optimize_isam2(
                fixed, robust, robust_scale, max_iterations, relative_tolerance, relinearize_threshold
            )
        else:
            self._isam = None
            graph, values, factor_edges = self._build(fixed, robust, robust_scale)
            if robust == "gnc":
                weights, outliers = self._gnc(
                    method, graph, values, factor_edges, known_inliers, max_iterations
                )
                graph, values, _ = self._build(fixed, None, None, skip=frozenset(outliers))
            if graph.size() > 0:
                result, iterations = _batch(method, graph, values, max_iterations, relative_tolerance,
                                            absolute_tolerance)
                self._take(result, fixed)
            else:
                iterations = 0
        self._last_robust = (robust, robust_scale)
        self._last_outliers = frozenset(outliers)
        chi2_final = self.chi2()
        chi2_inliers = chi2_final
        if outliers:
            chi2_inliers = chi2_final - float(self.edge_chi2()[list(outliers)].sum())
        res = OptimizeResult(
            method=method, robust=robust, chi2_initial=chi2_initial, chi2_final=chi2_final,
            chi2_inliers=chi2_inliers, iterations=iterations, time_s=time.perf_counter() - t0,
            gauge_fixed_ids=gauge, fixed_ids=self.fixed_ids, num_poses=len(self._order),
            num_edges=len(self._edges), outlier_edges=outliers, edge_weights=weights,
        )
        logger.info("optimize %s robust=%s: chi2 %.6g -> %.6g in %d iterations, %.3f s", method, robust,
                    chi2_initial, chi2_final, iterations, res.time_s)
        return res

    def _gnc(
        self,
        method: str,
        graph: gtsam.NonlinearFactorGraph,
        values: gtsam.Values,
        factor_edges: list[int],
        known_inliers: Iterable[int] | str | None,
        max_iterations: int,
    ) -> tuple[tuple[float, ...], tuple[int, ...]]:
        if method == "lm":
            params = gtsam.GncLMParams(gtsam.LevenbergMarquardtParams())
        else:
            params = gtsam.GncGaussNewtonParams(gtsam.GaussNewtonParams())
        if max_iterations != 100:
            params.setMaxIterations(max_iterations)
        if known_inliers == "odometry":
            known_inliers = [k for k, e in enumerate(self._edges) if e.j == e.i + 1]
        if known_inliers is not None:
            position = {k: n for n, k in enumerate(factor_edges)}
            params.setKnownInliers(sorted(position[k] for k in set(known_inliers) if k in position))
        if method == "lm":
            opt = gtsam.GncLMOptimizer(graph, values, params)
        else:
            opt = gtsam.GncGaussNewtonOptimizer(graph, values, params)
        opt.optimize()
        w = np.asarray(opt.getWeights(), dtype=float).ravel()
        weights = np.ones(len(self._edges))
        weights[factor_edges] = w
        outliers = tuple(int(k) for k in np.flatnonzero(weights < 0.5))
        logger.info("GNC rejected %d of %d edges", len(outliers), len(self._edges))
        return tuple(float(x) for x in weights), outliers

    def _optimize_isam2(
        self,
        fixed: set[int],
        robust: str | None,
        scale: float | None,
        max_iterations: int,
        tol: float,
        relinearize_threshold: float,
    ) -> int:
        state = self._isam
        key = (frozenset(fixed), robust, scale, relinearize_threshold)
        if state is None or state.key != key:
            params = gtsam.ISAM2Params()
            params.setRelinearizeThreshold(relinearize_threshold)
            params.relinearizeSkip = 1
            state = _IsamState(key=key, isam=gtsam.ISAM2(params), known=set(fixed), fed=set())
            self._isam = state
        adjacency: dict[int, list[int]] = {}
        for k, e in enumerate(self._edges):
            if k not in state.fed:
                adjacency.setdefault(e.i, []).append(k)
                adjacency.setdefault(e.j, []).append(k)
        updates = 0

        def feed(edge_ids: list[int], new_pose: int | None) -> None:
            nonlocal updates
            graph = gtsam.NonlinearFactorGraph()
            for k in edge_ids:
                f = self._factor(k, fixed, robust, scale)
                state.fed.add(k)
                if f is not None:
                    graph.add(f)
            values = gtsam.Values()
            if new_pose is not None:
                values.insert(new_pose, self._gt_estimate[new_pose])
                state.known.add(new_pose)
            if graph.size() or values.size():
                state.isam.update(graph, values)
                updates += 1

        def ready_edges(p: int) -> list[int]:
            out = []
            for k in adjacency.get(p, []):
                e = self._edges[k]
                other = e.j if e.i == p else e.i
                if k not in state.fed and other in state.known:
                    out.append(k)
            return out

        # edges between poses already in the system, then one pose at a time with its edges to known poses
        old = [
            k for k, e in enumerate(self._edges)
            if k not in state.fed and e.i in state.known and e.j in state.known
        ]
        if old:
            feed(old, None)
        pending: set[int] = set()  # poses skipped because not connected yet: added when a neighbour arrives
        for p in self._order:
            if p in state.known:
                continue
            stack = [p]
            while stack:
                q = stack.pop()
                if q in state.known:
                    continue
                edges_q = ready_edges(q)
                if not edges_q:
                    pending.add(q)
                    continue
                pending.discard(q)
                feed(edges_q, q)
                for k in adjacency.get(q, []):
                    e = self._edges[k]
                    other = e.j if e.i == q else e.i
                    if other in pending:
                        stack.append(other)
        # relinearize what is left above the threshold; full back-substitution (no wildfire) for the estimate
        self._take(state.isam.calculateBestEstimate(), fixed)
        previous = self.chi2()
        for _ in range(max_iterations):
            state.isam.update()
            updates += 1
            self._take(state.isam.calculateBestEstimate(), fixed)
            current = self.chi2()
            if abs(previous - current) <= tol * max(previous, 1e-12):
                break
            previous = current
        return updates

    # --------------------------------------------------------------- marginals
    def marginal_covariances(self, ids: Sequence[int] | None = None) -> dict[int, np.ndarray]:
        """Marginal covariances ``(dim, dim)`` of the chosen poses at the current estimates (default: all).

        Ordered like information matrices (translation first); body-frame tangent of each pose. Uses the
        edges and robust kernel of the last :meth:`optimize` (GNC outliers left out); fixed and gauge poses
        get zeros.
        """
        chosen = list(self._order if ids is None else ids)
        for i in chosen:
            if i not in self._initial:
                raise ValueError(f"pose {i} does not exist")
        fixed = set(self._fixed) | set(self.gauge_ids())
        robust, scale = self._last_robust
        graph, values, _ = self._build(fixed, None if robust == "gnc" else robust, scale, self._last_outliers)
        marginals = gtsam.Marginals(graph, values) if values.size() else None
        d = self._kind.dim
        out: dict[int, np.ndarray] = {}
        for i in chosen:
            if i in fixed or marginals is None:
                out[i] = np.zeros((d, d))
            else:
                out[i] = self._kind.to_gtsam_matrix(np.asarray(marginals.marginalCovariance(i), dtype=float))
        return out


@dataclass
class _IsamState:
    """Mutable iSAM2 session of a :class:`PoseGraph` (private)."""

    key: tuple[frozenset[int], str | None, float | None, float]
    isam: gtsam.ISAM2
    known: set[int]
    fed: set[int]


def _batch(
    method: str, graph: gtsam.NonlinearFactorGraph, values: gtsam.Values, max_iterations: int, rel: float,
    absolute: float
) -> tuple[gtsam.Values, int]:
    if method == "lm":
        params = gtsam.LevenbergMarquardtParams()
        params.setMaxIterations(max_iterations)
        params.setRelativeErrorTol(rel)
        params.setAbsoluteErrorTol(absolute)
        opt = gtsam.LevenbergMarquardtOptimizer(graph, values, params)
    else:
        params = gtsam.GaussNewtonParams()
        params.setMaxIterations(max_iterations)
        params.setRelativeErrorTol(rel)
        params.setAbsoluteErrorTol(absolute)
        opt = gtsam.GaussNewtonOptimizer(graph, values, params)
    result = opt.optimize()
    return result, int(opt.iterations())
