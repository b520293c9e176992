"""Seeded generator of benchmark pose graphs with known true poses.

* ``manhattan``: a 2-D walk on a unit grid (Manhattan world, headings multiples of 90 degrees) inside a
  square, odometry edges between consecutive poses and loop edges where the walk revisits a grid cell.
* ``sphere``: a 3-D walk around the circles of latitude of a sphere, one ring after the other (like the
  classic sphere2500 graph), loop edges between the same longitude on neighbouring rings.

Measurements are true relative poses perturbed by Gaussian tangent noise (translation sigma, rotation sigma)
and carry the matching diagonal information. The vertices of the written graph are the odometry chain (dead
reckoning from the true first pose); the truth goes to a second g2o file (same vertices, no edges).
:func:`inject_outliers` replaces a fraction of the loop edges by wrong ones (perceptual aliasing: the
measurement of a real loop between two poses that are far apart).

Usage::

    python tools/make_pose_graphs.py manhattan --poses 3500 --seed 0 --out m.g2o --truth m_truth.g2o
    python tools/make_pose_graphs.py sphere --rings 25 --per-ring 40 --outliers 0.1 --out s.g2o
"""

from __future__ import annotations

import argparse
import sys
from dataclasses import dataclass, replace
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from vslam.graph.g2o import G2oGraph, from_pose_graph, write_g2o  # noqa: E402
from vslam.graph.posegraph import PoseGraph  # noqa: E402
from vslam.transforms import invert_pose, make_pose, se2_between, se2_compose, so3_exp  # noqa: E402

_HEADINGS = np.array([[1, 0], [0, 1], [-1, 0], [0, -1]])


@dataclass(frozen=True)
class GeneratedGraph:
    """A generated graph: ``graph`` holds the odometry-chain vertices and the noisy edges.

    ``truth`` maps ids to true poses (``(3,)`` se2, ``(4, 4)`` se3); the other fields are edge indices.
    """

    graph: G2oGraph
    truth: dict[int, np.ndarray]
    odometry_edges: tuple[int, ...]
    loop_edges: tuple[int, ...]
    outlier_edges: tuple[int, ...] = ()

    def pose_graph(self) -> PoseGraph:
        """A fresh :class:`PoseGraph` of :attr:`graph`."""
        from vslam.graph.g2o import to_pose_graph

        return to_pose_graph(self.graph)

    def truth_graph(self) -> G2oGraph:
        """The true poses as g2o vertices (no edges)."""
        return replace(self.graph, edges=()).replace_poses(self.truth)


def _noisy_se2(rel: np.ndarray, sigma: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    return se2_compose(rel, rng.normal(0.0, sigma))


def _noisy_se3(rel: np.ndarray, sigma_t: float, sigma_r: float, rng: np.random.Generator) -> np.ndarray:
    noise = make_pose(so3_exp(rng.normal(0.0, sigma_r, 3)), rng.normal(0.0, sigma_t, 3))
    return rel @ noise


def _assemble(
    kind: str,
    truth: list[np.ndarray],
    pairs: list[tuple[int, int]],
    loop_flags: list[bool],
    sigma: np.ndarray,
    rng: np.random.Generator,
) -> GeneratedGraph:
    """Noisy measurements for ``pairs`` (already in feeding order) and the odometry chain as vertices."""
    info = np.diag(1.0 / sigma**2)
    meas: list[np.ndarray] = []
    for i, j in pairs:
        if kind == "se2":
            meas.append(_noisy_se2(se2_between(truth[i], truth[j]), sigma, rng))
        else:
            meas.append(_noisy_se3(invert_pose(truth[i]) @ truth[j], float(sigma[0]), float(sigma[3]), rng))
    chain = [truth[0]]
    odometry = {j: m for (i, j), m, loop in zip(pairs, meas, loop_flags, strict=True) if not loop}
    for k in range(1, len(truth)):
        chain.append(se2_compose(chain[-1], odometry[k]) if kind == "se2" else chain[-1] @ odometry[k])
    pg = PoseGraph(kind)  # type: ignore[arg-type]
    for k, p in enumerate(chain):
        pg.add_pose(k, p)
    for (i, j), m in zip(pairs, meas, strict=True):
        pg.add_edge(i, j, m, info)
    loops = tuple(n for n, f in enumerate(loop_flags) if f)
    odo = tuple(n for n, f in enumerate(loop_flags) if not f)
    return GeneratedGraph(from_pose_graph(pg), dict(enumerate(truth)), odo, loops)


def manhattan_2d(
    num_poses: int = 3500,
    num_loops: int | None = None,
    seed: int = 0,
    sigma_xy: float = 0.05,
    sigma_theta: float = 0.01,
    half_width: int | None = None,
    min_gap: int = 10,
    turn_probability: float = 0.3,
) -> GeneratedGraph:
    """Manhattan-world grid walk of ``num_poses`` poses; ``num_loops`` loop edges (default: one per revisit).

    The walk stays in ``[-half_width, half_width]^2`` (default ``ceil(sqrt(num_poses) / 4)``). A loop edge
    joins a pose to a random earlier visit of the same cell at least ``min_gap`` poses back.
    """
    rng = np.random.default_rng(seed)
    w = half_width if half_width is not None else max(2, int(np.ceil(np.sqrt(num_poses) / 4)))
    cell = np.zeros(2, dtype=int)
    heading = 0
    truth = [np.zeros(3)]
    visits: dict[tuple[int, int], list[int]] = {(0, 0): [0]}
    candidates: list[tuple[int, int]] = []
    for k in range(1, num_poses):
        if rng.random() < turn_probability:
            heading = (heading + rng.choice([1, 3])) % 4
        if np.any(np.abs(cell + _HEADINGS[heading]) > w):
            allowed = [h for h in range(4) if np.all(np.abs(cell + _HEADINGS[h]) <= w)]
            heading = int(rng.choice(allowed))
        cell = cell + _HEADINGS[heading]
        truth.append(np.array([cell[0], cell[1], np.pi / 2 * heading], dtype=float))
        earlier = [i for i in visits.get((int(cell[0]), int(cell[1])), []) if i <= k - min_gap]
        if earlier:
            candidates.append((int(rng.choice(earlier)), k))
        visits.setdefault((int(cell[0]), int(cell[1])), []).append(k)
    for p in truth:
        p[2] = (p[2] + np.pi) % (2 * np.pi) - np.pi
    if num_loops is not None:
        if num_loops > len(candidates):
            raise ValueError(f"only {len(candidates)} loop candidates for {num_loops} loops")
        keep = np.sort(rng.choice(len(candidates), size=num_loops, replace=False))
        candidates = [candidates[n] for n in keep]
    pairs, flags = _interleave(num_poses, candidates)
    return _assemble("se2", truth, pairs, flags, np.array([sigma_xy, sigma_xy, sigma_theta]), rng)


def _interleave(num_poses: int, loops: list[tuple[int, int]]) -> tuple[list[tuple[int, int]], list[bool]]:
    """Edges in feeding order: odometry edge into pose j, then the loop edges into j."""
    into: dict[int, list[tuple[int, int]]] = {}
    for i, j in loops:
        into.setdefault(j, []).append((i, j))
    pairs: list[tuple[int, int]] = []
    flags: list[bool] = []
    for j in range(1, num_poses):
        pairs.append((j - 1, j))
        flags.append(False)
        for pair in into.get(j, []):
            pairs.append(pair)
            flags.append(True)
    return pairs, flags


def sphere_3d(
    rings: int = 25,
    per_ring: int = 40,
    radius: float = 10.0,
    seed: int = 0,
    sigma_t: float = 0.05,
    sigma_r: float = 0.01,
    loop_probability: float = 1.0,
) -> GeneratedGraph:
    """Walk around ``rings`` circles of latitude of ``per_ring`` poses each; loops to the ring below.

    Pose frames: x along the direction of travel (east), z the outward normal, y north.
    """
    rng = np.random.default_rng(seed)
    truth: list[np.ndarray] = []
    for a in range(rings):
        phi = -np.pi / 2 + np.pi * (a + 1) / (rings + 1)
        for b in range(per_ring):
            lam = 2 * np.pi * b / per_ring
            n = np.array([np.cos(phi) * np.cos(lam), np.cos(phi) * np.sin(lam), np.sin(phi)])
            x = np.array([-np.sin(lam), np.cos(lam), 0.0])
            y = np.cross(n, x)
            truth.append(make_pose(np.stack([x, y, n], axis=1), radius * n))
    loops = [(k - per_ring, k) for k in range(per_ring, len(truth)) if rng.random() < loop_probability]
    pairs, flags = _interleave(len(truth), loops)
    sigma = np.array([sigma_t] * 3 + [sigma_r] * 3)
    return _assemble("se3", truth, pairs, flags, sigma, rng)


def inject_outliers(
    gen: GeneratedGraph, fraction: float = 0.1, seed: int = 0, min_gap: int = 50
) -> GeneratedGraph:
    """Replace ``round(fraction * loops)`` loop edges by wrong ones between random far-apart poses.

    A wrong edge keeps the measurement and information of the loop edge it replaces but joins two random poses
    at least ``min_gap`` ids apart (so it claims a small motion between distant places).
    """
    rng = np.random.default_rng(seed)
    n_out = int(round(fraction * len(gen.loop_edges)))
    chosen = sorted(int(k) for k in rng.choice(np.array(gen.loop_edges), size=n_out, replace=False))
    ids = [v.id for v in gen.graph.vertices]
    edges = list(gen.graph.edges)
    for k in chosen:
        while True:
            i, j = sorted(int(x) for x in rng.choice(len(ids), size=2, replace=False))
            if j - i >= min_gap:
                break
        edges[k] = replace(edges[k], i=ids[i], j=ids[j])
    return replace(gen, graph=replace(gen.graph, edges=tuple(edges)), outlier_edges=tuple(chosen))


def ate_rmse(estimate: dict[int, np.ndarray], truth: dict[int, np.ndarray]) -> float:
    """Absolute trajectory error: RMSE of positions after the best rigid alignment (Kabsch, 2-D or 3-D)."""
    ids = sorted(truth)
    est = np.array([_position(estimate[i]) for i in ids])
    ref = np.array([_position(truth[i]) for i in ids])
    mu_e, mu_r = est.mean(0), ref.mean(0)
    u, _, vt = np.linalg.svd((ref - mu_r).T @ (est - mu_e))
    d = np.ones(est.shape[1])
    d[-1] = np.sign(np.linalg.det(u @ vt))
    rot = u @ np.diag(d) @ vt
    aligned = (est - mu_e) @ rot.T + mu_r
    return float(np.sqrt(np.mean(np.sum((aligned - ref) ** 2, axis=1))))


def _position(p: np.ndarray) -> np.ndarray:
    p = np.asarray(p, dtype=float)
    return p[:2] if p.shape == (3,) else p[:3, 3]


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("kind", choices=["manhattan", "sphere"])
    parser.add_argument("--poses", type=int, default=3500, help="manhattan: number of poses")
    parser.add_argument("--loops", type=int, default=None, help="manhattan: number of loop edges")
    parser.add_argument("--rings", type=int, default=25, help="sphere: number of rings")
    parser.add_argument("--per-ring", type=int, default=40, help="sphere: poses per ring")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--outliers", type=float, default=0.0, help="fraction of loop edges made wrong")
    parser.add_argument("--out", type=Path, required=True, help="output g2o (odometry vertices, all edges)")
    parser.add_argument("--truth", type=Path, default=None, help="output g2o with the true poses")
    args = parser.parse_args(argv)
    if args.kind == "manhattan":
        gen = manhattan_2d(args.poses, args.loops, seed=args.seed)
    else:
        gen = sphere_3d(args.rings, args.per_ring, seed=args.seed)
    if args.outliers > 0:
        gen = inject_outliers(gen, args.outliers, seed=args.seed)
    write_g2o(gen.graph, args.out)
    if args.truth is not None:
        write_g2o(gen.truth_graph(), args.truth)
    print(f"{args.out}: {len(gen.graph.vertices)} poses, {len(gen.odometry_edges)} odometry edges, "
          f"{len(gen.loop_edges)} loop edges ({len(gen.outlier_edges)} wrong)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
