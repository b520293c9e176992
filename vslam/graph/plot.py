"""Before / after picture of a pose graph (matplotlib Agg, imported only when a plot is drawn).

Uses matplotlib's object API (``Figure`` + ``FigureCanvasAgg``), so no pyplot state and no backend switch.
"""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path

import numpy as np

#: edges drawn per panel at most (evenly subsampled beyond)
MAX_LOOP_EDGES = 3000


def _positions(poses: dict[int, np.ndarray]) -> dict[int, np.ndarray]:
    """Positions ``(2,)`` or ``(3,)`` of ``(3,)`` se2 or ``(4, 4)`` se3 / sim3 poses."""
    out = {}
    for i, p in poses.items():
        p = np.asarray(p, dtype=float)
        out[i] = p[:2] if p.shape == (3,) else p[:3, 3]
    return out


def plot_before_after(
    before: dict[int, np.ndarray],
    after: dict[int, np.ndarray],
    edges: Sequence[tuple[int, int]],
    path: str | Path,
    titles: tuple[str, str] = ("initial", "optimized"),
    outliers: Sequence[int] = (),
) -> None:
    """Write a PNG with two panels: the graph at ``before`` and at ``after`` (``world_from_i`` poses by id).

    ``edges`` are ``(i, j)`` pairs in edge order; those between consecutive ids are drawn as the trajectory
    (black), the others as loop edges (blue), edge indices in ``outliers`` in red. 3-D graphs get 3-D axes.
    """
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.collections import LineCollection
    from matplotlib.figure import Figure

    outlier_set = set(outliers)
    style = {"odometry": ("black", 0.8, 1.0), "loop": ("tab:blue", 0.3, 0.4), "outlier": ("red", 0.6, 0.8)}
    three_d = any(np.asarray(p).shape == (4, 4) for p in before.values())
    fig = Figure(figsize=(12, 6), dpi=100)
    FigureCanvasAgg(fig)
    for panel, (poses, title) in enumerate(zip((before, after), titles, strict=True)):
        pos = _positions(poses)
        groups: dict[str, list[np.ndarray]] = {"odometry": [], "loop": [], "outlier": []}
        loops = [n for n, (i, j) in enumerate(edges) if abs(i - j) != 1]
        step = max(1, len(loops) // MAX_LOOP_EDGES)
        drawn = set(loops[::step]) | (outlier_set & set(loops))
        for n, (i, j) in enumerate(edges):
            segment = np.stack([pos[i], pos[j]])
            if n in outlier_set:
                groups["outlier"].append(segment)
            elif abs(i - j) == 1:
                groups["odometry"].append(segment)
            elif n in drawn:
                groups["loop"].append(segment)
        if three_d:
            from mpl_toolkits.mplot3d.art3d import Line3DCollection

            ax = fig.add_subplot(1, 2, panel + 1, projection="3d")
            for name, segs in groups.items():
                if segs:
                    color, width, alpha = style[name]
                    ax.add_collection3d(Line3DCollection(segs, colors=color, linewidths=width, alpha=alpha))
            xyz = np.array(list(pos.values()))
            lo, hi = xyz.min(0), xyz.max(0)
            mid, half = (lo + hi) / 2, max(float((hi - lo).max()) / 2, 1e-9)
            ax.set_xlim(mid[0] - half, mid[0] + half)
            ax.set_ylim(mid[1] - half, mid[1] + half)
            ax.set_zlim(mid[2] - half, mid[2] + half)
            ax.scatter(*xyz.T, s=1, c="gray")
        else:
            ax = fig.add_subplot(1, 2, panel + 1)
            for name, segs in groups.items():
                if segs:
                    color, width, alpha = style[name]
                    lines = LineCollection(segs, colors=color, linewidths=width, alpha=alpha, label=name)
                    ax.add_collection(lines)
            xy = np.array(list(pos.values()))
            ax.plot(xy[:, 0], xy[:, 1], ".", ms=1, color="gray")
            ax.set_aspect("equal", adjustable="datalim")
            ax.autoscale_view()
            ax.legend(loc="upper right", fontsize=8)
        ax.set_title(title)
    fig.tight_layout()
    fig.savefig(str(path))
