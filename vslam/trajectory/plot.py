"""A PNG of an evaluation: the aligned estimate over the ground truth seen from above, and the error in time.

matplotlib is imported only here, inside :func:`plot_evaluation`, and only its object-oriented API with the
Agg canvas is used (no pyplot, so no global backend state is touched).
"""

from __future__ import annotations

import logging
from pathlib import Path

import numpy as np

from vslam.errors import InputError
from vslam.trajectory.evaluate import Evaluation

log = logging.getLogger(__name__)

_AXES = "xyz"


def top_view_axes(positions: np.ndarray) -> tuple[int, int]:
    """The two world axes with the largest extent of ``positions (N, 3)``, in increasing order: the "top view"
    plane whatever the dataset's up axis (z for TUM / EuRoC, -y for KITTI's camera frame)."""
    extent = np.ptp(positions, axis=0) if len(positions) else np.zeros(3)
    first, second = sorted(int(i) for i in np.argsort(extent)[-2:])
    return first, second


def plot_evaluation(evaluation: Evaluation, path: str | Path, title: str | None = None) -> Path:
    """Write the PNG to ``path`` and return it."""
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    path = Path(path)
    ref = evaluation.association.reference.positions
    est = evaluation.aligned.positions
    a, b = top_view_axes(ref)
    fig = Figure(figsize=(12, 5.5), dpi=100)
    FigureCanvasAgg(fig)
    top, err = fig.subplots(1, 2, gridspec_kw={"width_ratios": [1, 1.3]})
    top.plot(ref[:, a], ref[:, b], "-", color="0.3", lw=1.5, label="ground truth")
    top.plot(
        est[:, a], est[:, b], "-", color="tab:blue", lw=1.0, label=f"estimate ({evaluation.alignment.method})"
    )
    top.plot(ref[:1, a], ref[:1, b], "o", color="0.3", ms=5)
    top.set_xlabel(f"{_AXES[a]} [m]")
    top.set_ylabel(f"{_AXES[b]} [m]")
    top.set_aspect("equal", adjustable="datalim")
    top.grid(True, alpha=0.3)
    top.legend(loc="best", fontsize=8)
    top.set_title("top view")
    stats = evaluation.ate.stats
    t = evaluation.ate.timestamps - evaluation.ate.timestamps[0]
    err.plot(t, evaluation.ate.errors, "-", color="tab:red", lw=1.0, label="ATE")
    err.axhline(stats.rmse, color="k", ls="--", lw=0.8, label=f"rmse {stats.rmse:.4f} m")
    err.axhline(stats.median, color="0.5", ls=":", lw=0.8, label=f"median {stats.median:.4f} m")
    has_time = evaluation.association.estimate.has_timestamps
    err.set_xlabel("time [s]" if has_time else "frame")
    err.set_ylabel("translation error [m]")
    err.set_ylim(bottom=0.0)
    err.grid(True, alpha=0.3)
    err.legend(loc="best", fontsize=8)
    err.set_title("error along the trajectory")
    fig.suptitle(title or f"ATE rmse {stats.rmse:.4f} m, {evaluation.association.matched} poses")
    fig.tight_layout()
    try:
        fig.savefig(path, format="png")
    except OSError as exc:
        raise InputError(f"cannot write the plot: {exc.strerror}", path=path) from None
    log.info("wrote %s", path)
    return path
