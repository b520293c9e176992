"""g2o pose-graph files: ``VERTEX_SE2`` / ``EDGE_SE2``, ``VERTEX_SE3:QUAT`` / ``EDGE_SE3:QUAT`` and ``FIX``.

One record per line; blank lines and lines starting with ``#`` are skipped::

    VERTEX_SE2 id x y theta
    EDGE_SE2 i j dx dy dtheta I11 I12 I13 I22 I23 I33
    VERTEX_SE3:QUAT id x y z qx qy qz qw
    EDGE_SE3:QUAT i j x y z qx qy qz qw I11 I12 ... I16 I22 ... I66
    FIX id [id ...]

A vertex is ``world_from_id``; an edge ``i j`` measures ``i_from_j``. The information matrix is given as its
upper triangle row by row, ordered ``(x, y, theta)`` or ``(x, y, z, rx, ry, rz)``: the ordering of
:class:`vslam.graph.PoseGraph`, which permutes it to gtsam's rotation-first tangent. As in gtsam's
``readG2o``, the rotation block applies to the rotation-vector residual (g2o itself uses the quaternion
vector part, half as large for small errors).

:class:`G2oGraph` keeps the numbers exactly as read and :func:`format_g2o` writes them with ``repr``, so
``parse_g2o(format_g2o(g)) == g`` and ``format_g2o(parse_g2o(format_g2o(g))) == format_g2o(g)`` hold exactly.
Mistakes in a file raise :class:`vslam.errors.InputError` naming the file and line.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Literal

import numpy as np

from vslam.errors import InputError
from vslam.graph.posegraph import PoseGraph
from vslam.transforms import make_pose, matrix_to_quat_xyzw, quat_xyzw_to_matrix

G2oKind = Literal["se2", "se3"]

#: tag -> (graph kind, record type, number of pose values, number of information values)
_TAGS: dict[str, tuple[G2oKind, str, int, int]] = {
    "VERTEX_SE2": ("se2", "vertex", 3, 0),
    "EDGE_SE2": ("se2", "edge", 3, 6),
    "VERTEX_SE3:QUAT": ("se3", "vertex", 7, 0),
    "EDGE_SE3:QUAT": ("se3", "edge", 7, 21),
}
_VERTEX_TAG = {"se2": "VERTEX_SE2", "se3": "VERTEX_SE3:QUAT"}
_EDGE_TAG = {"se2": "EDGE_SE2", "se3": "EDGE_SE3:QUAT"}
_DIM = {"se2": 3, "se3": 6}


@dataclass(frozen=True)
class G2oVertex:
    """``VERTEX_*`` record: ``values`` ``(x, y, theta)`` or ``(x, y, z, qx, qy, qz, qw)`` as in the file."""

    id: int
    values: tuple[float, ...]


@dataclass(frozen=True)
class G2oEdge:
    """``EDGE_*`` record ``i -> j``: measurement ``values`` like a vertex, ``information`` upper triangle."""

    i: int
    j: int
    values: tuple[float, ...]
    information: tuple[float, ...]

    def information_matrix(self) -> np.ndarray:
        """The symmetric information matrix ``(3, 3)`` or ``(6, 6)`` from the stored upper triangle."""
        return _full_information(self.information)


@dataclass(frozen=True)
class G2oGraph:
    """The records of a g2o file, numbers exactly as written (see the module docstring)."""

    kind: G2oKind
    vertices: tuple[G2oVertex, ...]
    edges: tuple[G2oEdge, ...]
    fixed: tuple[int, ...] = ()

    def replace_poses(self, poses: dict[int, np.ndarray]) -> G2oGraph:
        """Copy with the given vertices replaced by poses (``(3,)`` or ``(4, 4)``), edges untouched."""
        vertices = tuple(
            G2oVertex(v.id, _pose_values(self.kind, poses[v.id])) if v.id in poses else v
            for v in self.vertices
        )
        return replace(self, vertices=vertices)


def _full_information(upper: tuple[float, ...]) -> np.ndarray:
    n = int(round((math.sqrt(8 * len(upper) + 1) - 1) / 2))
    m = np.zeros((n, n))
    m[np.triu_indices(n)] = upper
    return m + np.triu(m, 1).T


def _pose_values(kind: str, pose: np.ndarray) -> tuple[float, ...]:
    p = np.asarray(pose, dtype=float)
    if kind == "se2":
        return tuple(float(x) for x in p)
    q = matrix_to_quat_xyzw(p[:3, :3])
    return tuple(float(x) for x in (*p[:3, 3], *q))


def _values_pose(kind: str, values: tuple[float, ...]) -> np.ndarray:
    if kind == "se2":
        return np.array(values, dtype=float)
    return make_pose(quat_xyzw_to_matrix(np.array(values[3:7])), np.array(values[:3]))


def _number(text: str, path: str | Path | None, line: int) -> float:
    try:
        x = float(text)
    except ValueError:
        raise InputError(f"not a number: {text!r}", path=path, line=line) from None
    if not math.isfinite(x):
        raise InputError(f"non-finite number: {text!r}", path=path, line=line)
    return x


def _index(text: str, path: str | Path | None, line: int) -> int:
    try:
        k = int(text)
    except ValueError:
        raise InputError(f"not a vertex id: {text!r}", path=path, line=line) from None
    if k < 0:
        raise InputError(f"negative vertex id {k}", path=path, line=line)
    return k


def parse_g2o(text: str, path: str | Path | None = None) -> G2oGraph:
    """Parse the text of a g2o file (``path`` only names the source in error messages)."""
    kind: G2oKind | None = None
    kind_line = 0
    vertices: list[G2oVertex] = []
    vertex_ids: set[int] = set()
    edges: list[G2oEdge] = []
    edge_lines: list[int] = []
    fixed: list[tuple[int, int]] = []
    for n, raw in enumerate(text.splitlines(), start=1):
        fields = raw.split()
        if not fields or fields[0].startswith("#"):
            continue
        tag, rest = fields[0], fields[1:]
        if tag == "FIX":
            if not rest:
                raise InputError("FIX needs at least one vertex id", path=path, line=n)
            fixed += [(_index(t, path, n), n) for t in rest]
            continue
        if tag not in _TAGS:
            raise InputError(f"unknown tag {tag!r} (supported: {', '.join(_TAGS)}, FIX)", path=path, line=n)
        tag_kind, record, n_pose, n_info = _TAGS[tag]
        if kind is None:
            kind, kind_line = tag_kind, n
        elif tag_kind != kind:
            raise InputError(f"{tag} in a {kind.upper()} graph (set by line {kind_line})", path=path, line=n)
        n_ids = 1 if record == "vertex" else 2
        if len(rest) != n_ids + n_pose + n_info:
            need = n_ids + n_pose + n_info
            raise InputError(f"{tag} needs {need} values, got {len(rest)}", path=path, line=n)
        ids = [_index(t, path, n) for t in rest[:n_ids]]
        nums = tuple(_number(t, path, n) for t in rest[n_ids:])
        pose = nums[:n_pose]
        if kind == "se3" and math.fsum(x * x for x in pose[3:7]) < 1e-12:
            raise InputError("quaternion has zero norm", path=path, line=n)
        if record == "vertex":
            if ids[0] in vertex_ids:
                raise InputError(f"duplicate vertex {ids[0]}", path=path, line=n)
            vertex_ids.add(ids[0])
            vertices.append(G2oVertex(ids[0], pose))
            continue
        if ids[0] == ids[1]:
            raise InputError(f"edge joins vertex {ids[0]} to itself", path=path, line=n)
        info = nums[n_pose:]
        eig = np.linalg.eigvalsh(_full_information(info))
        if eig[0] <= 1e-12 * max(1.0, float(eig[-1])):
            message = f"information matrix is not positive definite (smallest eigenvalue {eig[0]:.3g})"
            raise InputError(message, path=path, line=n)
        edges.append(G2oEdge(ids[0], ids[1], pose, info))
        edge_lines.append(n)
    if kind is None or not vertices:
        raise InputError("no vertices (expected VERTEX_SE2 or VERTEX_SE3:QUAT lines)", path=path)
    for e, n in zip(edges, edge_lines, strict=True):
        for k in (e.i, e.j):
            if k not in vertex_ids:
                raise InputError(f"edge {e.i} -> {e.j} refers to missing vertex {k}", path=path, line=n)
    for k, n in fixed:
        if k not in vertex_ids:
            raise InputError(f"FIX refers to missing vertex {k}", path=path, line=n)
    unique_fixed = tuple(dict.fromkeys(k for k, _ in fixed))
    return G2oGraph(kind, tuple(vertices), tuple(edges), unique_fixed)


def read_g2o(path: str | Path) -> G2oGraph:
    """Read a g2o file; :class:`InputError` for a missing file or a bad line."""
    try:
        text = Path(path).read_text(encoding="utf-8")
    except OSError as exc:
        raise InputError(f"cannot read: {exc.strerror}", path=path) from None
    except UnicodeDecodeError:
        raise InputError("not a text file", path=path) from None
    return parse_g2o(text, path)


def _fmt(x: float) -> str:
    return repr(float(x))


def format_g2o(graph: G2oGraph) -> str:
    """g2o text of a graph: vertices, one ``FIX`` line (when any), then edges; numbers with ``repr``."""
    vtag, etag = _VERTEX_TAG[graph.kind], _EDGE_TAG[graph.kind]
    lines = [" ".join([vtag, str(v.id), *map(_fmt, v.values)]) for v in graph.vertices]
    if graph.fixed:
        lines.append(" ".join(["FIX", *map(str, graph.fixed)]))
    lines += [" ".join([etag, str(e.i), str(e.j), *map(_fmt, e.values), *map(_fmt, e.information)])
              for e in graph.edges]
    return "\n".join(lines) + "\n"


def write_g2o(graph: G2oGraph, path: str | Path) -> None:
    """Write :func:`format_g2o` of ``graph`` to ``path``."""
    Path(path).write_text(format_g2o(graph), encoding="utf-8")


def to_pose_graph(graph: G2oGraph) -> PoseGraph:
    """A :class:`PoseGraph` (``se2`` or ``se3``) with the file's vertices as initial poses, FIX as fixed."""
    pg = PoseGraph(graph.kind)
    fixed = set(graph.fixed)
    for v in graph.vertices:
        pg.add_pose(v.id, _values_pose(graph.kind, v.values), fixed=v.id in fixed)
    for e in graph.edges:
        pg.add_edge(e.i, e.j, _values_pose(graph.kind, e.values), e.information_matrix())
    return pg


def from_pose_graph(pg: PoseGraph) -> G2oGraph:
    """The g2o records of a ``se2`` / ``se3`` :class:`PoseGraph` at its current estimates."""
    if pg.kind not in _DIM:
        raise ValueError(f"g2o files hold se2 or se3 graphs, not {pg.kind}")
    kind: G2oKind = "se2" if pg.kind == "se2" else "se3"
    iu = np.triu_indices(_DIM[kind])
    vertices = tuple(G2oVertex(i, _pose_values(kind, p)) for i, p in pg.estimates().items())
    edges = tuple(
        G2oEdge(e.i, e.j, _pose_values(kind, e.measurement), tuple(float(x) for x in e.information[iu]))
        for e in pg.edges
    )
    return G2oGraph(kind, vertices, edges, pg.fixed_ids)
