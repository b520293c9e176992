"""g2o files: exact round trips, FIX lines, information ordering against gtsam's readG2o, errors by line."""

from __future__ import annotations

from pathlib import Path

import gtsam
import numpy as np
import pytest

from vslam.errors import InputError
from vslam.graph import G2oGraph, format_g2o, from_pose_graph, parse_g2o, read_g2o, to_pose_graph, write_g2o
from vslam.graph.g2o import G2oEdge, G2oVertex
from vslam.transforms import make_pose, matrix_to_quat_xyzw, so3_exp

SE2_TEXT = """# a comment
VERTEX_SE2 0 0.0 0.0 0.0
VERTEX_SE2 1 1.0 2.0 0.1
VERTEX_SE2 2 2.0 4.0 0.2

FIX 0
EDGE_SE2 0 1 1.0 2.0 0.1 100.0 0.0 0.0 100.0 0.0 400.0
EDGE_SE2 1 2 1.0 2.0 0.1 100.0 1.5 0.25 90.0 0.5 400.0
"""


def _random_graph(kind: str, seed: int) -> G2oGraph:
    rng = np.random.default_rng(seed)
    n_pose, n_info = (3, 6) if kind == "se2" else (7, 21)
    vertices = tuple(
        G2oVertex(i, tuple(float(x) for x in rng.normal(size=n_pose) * 10.0 ** rng.integers(-8, 8)))
        for i in range(5)
    )
    edges = []
    for i, j in [(0, 1), (1, 2), (2, 3), (3, 4), (0, 4)]:
        values = tuple(float(x) for x in rng.normal(size=n_pose) / 3.0)
        a = rng.normal(size=(n_pose - (0 if kind == "se2" else 1),) * 2)
        info = a @ a.T + np.eye(a.shape[0])
        edges.append(G2oEdge(i, j, values, tuple(float(x) for x in info[np.triu_indices(a.shape[0])])))
    return G2oGraph(kind, vertices, tuple(edges), (0, 3))  # type: ignore[arg-type]


@pytest.mark.parametrize("kind", ["se2", "se3"])
def test_exact_round_trip(kind: str, tmp_path: Path) -> None:
    g = _random_graph(kind, seed=3)
    text = format_g2o(g)
    assert parse_g2o(text) == g
    assert format_g2o(parse_g2o(text)) == text
    write_g2o(g, tmp_path / "g.g2o")
    assert read_g2o(tmp_path / "g.g2o") == g
    assert (tmp_path / "g.g2o").read_text() == text


def test_parse_se2_text_and_fix() -> None:
    g = parse_g2o(SE2_TEXT)
    assert g.kind == "se2" and g.fixed == (0,) and len(g.vertices) == 3 and len(g.edges) == 2
    np.testing.assert_array_equal(g.edges[1].information_matrix(),
                                  [[100.0, 1.5, 0.25], [1.5, 90.0, 0.5], [0.25, 0.5, 400.0]])
    pg = to_pose_graph(g)
    assert pg.fixed_ids == (0,)
    res = pg.optimize()
    assert res.gauge_fixed_ids == ()
    back = from_pose_graph(pg)
    assert back.fixed == (0,) and back.edges == g.edges  # SE2 edges come back bit-exact


def test_replace_poses_keeps_edges() -> None:
    g = parse_g2o(SE2_TEXT)
    h = g.replace_poses({1: np.array([7.0, 8.0, 0.5])})
    assert h.vertices[1] == G2oVertex(1, (7.0, 8.0, 0.5)) and h.vertices[0] == g.vertices[0]
    assert h.edges == g.edges and h.fixed == g.fixed


def _num(x: float) -> str:
    return repr(float(x))


def _se3_file(tmp_path: Path) -> Path:
    rng = np.random.default_rng(0)
    lines = []
    poses = [make_pose(so3_exp(rng.normal(0, 0.3, 3)), rng.normal(0, 1, 3)) for _ in range(4)]
    for i, p in enumerate(poses):
        q = matrix_to_quat_xyzw(p[:3, :3])
        lines.append(" ".join(["VERTEX_SE3:QUAT", str(i), *map(_num, [*p[:3, 3], *q])]))
    # anisotropic information: translation 1..3, rotation 40..60 with some coupling
    info = np.diag([1.0, 2.0, 3.0, 40.0, 50.0, 60.0])
    info[0, 4] = info[4, 0] = 0.5
    upper = info[np.triu_indices(6)]
    for i, j in [(0, 1), (1, 2), (2, 3), (0, 3)]:
        m = make_pose(so3_exp(rng.normal(0, 0.2, 3)), rng.normal(0, 1, 3))
        q = matrix_to_quat_xyzw(m[:3, :3])
        lines.append(" ".join(["EDGE_SE3:QUAT", str(i), str(j), *map(_num, [*m[:3, 3], *q, *upper])]))
    path = tmp_path / "se3.g2o"
    path.write_text("\n".join(lines) + "\n")
    return path


def test_se3_information_permutation_matches_gtsam_readg2o(tmp_path: Path) -> None:
    path = _se3_file(tmp_path)
    pg = to_pose_graph(read_g2o(path))
    graph, values = gtsam.readG2o(str(path), True)
    # same cost at the (inconsistent) initial poses: our (x,y,z,rx,ry,rz) information is permuted like gtsam's
    assert pg.chi2() == pytest.approx(2.0 * graph.error(values), rel=1e-12)
    noise = graph.at(0).noiseModel()
    r = noise.R()
    gtsam_info = r.T @ r  # gtsam order (rx, ry, rz, x, y, z)
    np.testing.assert_allclose(gtsam_info[3:, 3:], np.diag([1.0, 2.0, 3.0]), atol=1e-12)
    np.testing.assert_allclose(gtsam_info[:3, :3], np.diag([40.0, 50.0, 60.0]), atol=1e-12)
    assert gtsam_info[1, 3] == pytest.approx(0.5)  # gtsam (ry, x) is g2o (x, ry) = info[0, 4]


def test_se3_pose_conversion_round_trip(tmp_path: Path) -> None:
    g = read_g2o(_se3_file(tmp_path))
    pg = to_pose_graph(g)
    back = from_pose_graph(pg)
    for a, b in zip(g.vertices, back.vertices, strict=True):
        np.testing.assert_allclose(a.values, b.values, atol=1e-14)
    for a, b in zip(g.edges, back.edges, strict=True):
        assert a.information == b.information
        np.testing.assert_allclose(a.values, b.values, atol=1e-14)


BAD = [
    ("VERTEX_SE2 0 0 0 0\nVERTEX_XYZ 1 0 0 0\n", 2, "unknown tag"),
    ("VERTEX_SE2 0 0 0 0\nEDGE_SE2 0 5 1 0 0 1 0 0 1 0 1\n", 2, "missing vertex 5"),
    ("VERTEX_SE2 0 0 0 0\nVERTEX_SE2 1 0 0 0\n\nEDGE_SE2 0 1 1 0 0 1 0 0 -1 0 1\n", 4, "not positive def"),
    ("VERTEX_SE2 0 0 0 0\nVERTEX_SE2 1 0 0 0\nEDGE_SE2 0 1 1 0 0 1 2 0 1 0 1\n", 3, "not positive definite"),
    ("VERTEX_SE2 0 0 0\n", 1, "needs 4 values"),
    ("VERTEX_SE2 0 0 zero 0\n", 1, "not a number"),
    ("VERTEX_SE2 0 0 nan 0\n", 1, "non-finite"),
    ("VERTEX_SE2 0 0 0 0\nVERTEX_SE2 0 1 0 0\n", 2, "duplicate vertex 0"),
    ("VERTEX_SE2 0 0 0 0\nVERTEX_SE3:QUAT 1 0 0 0 0 0 0 1\n", 2, "SE2 graph"),
    ("VERTEX_SE2 0 0 0 0\nFIX 3\n", 2, "missing vertex 3"),
    ("VERTEX_SE3:QUAT 0 0 0 0 0 0 0 0\n", 1, "zero norm"),
    ("VERTEX_SE2 0 0 0 0\nEDGE_SE2 0 0 1 0 0 1 0 0 1 0 1\n", 2, "itself"),
]


@pytest.mark.parametrize(("text", "line", "message"), BAD)
def test_bad_files_name_the_line(text: str, line: int, message: str, tmp_path: Path) -> None:
    path = tmp_path / "bad.g2o"
    path.write_text(text)
    with pytest.raises(InputError, match=message) as info:
        read_g2o(path)
    assert info.value.line == line
    assert str(info.value).startswith(f"{path}:{line}: ")
    assert "\n" not in str(info.value)


def test_empty_and_missing_files(tmp_path: Path) -> None:
    (tmp_path / "empty.g2o").write_text("# nothing\n")
    with pytest.raises(InputError, match="no vertices"):
        read_g2o(tmp_path / "empty.g2o")
    with pytest.raises(InputError, match="cannot read"):
        read_g2o(tmp_path / "absent.g2o")
