"""The calibration report: ``report.md`` and PNG figures (matplotlib, Agg backend, imported only here).

Per camera: RMS and per-view errors (outliers flagged), the standard deviation of every intrinsic, a coverage
map of the detected corners, a residual vector plot, the split-half cross-check and the projection
uncertainty heat map. Stereo adds ``cam1_from_cam0``, the baseline (with its split-half check) and the
epipolar error; a sequence adds the chosen views and why every other sampled frame was dropped.
"""

from __future__ import annotations

import logging
from pathlib import Path
from typing import Any

import numpy as np

from vslam.calibration.calibrate import INTRINSICS, CalibrationResult, SplitHalfCheck
from vslam.calibration.sequence import STATUSES, SequenceViews
from vslam.calibration.stereo import StereoResult
from vslam.calibration.uncertainty import UncertaintyMap, uncertainty_warnings

log = logging.getLogger(__name__)


def _plt() -> Any:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def _short(name: str) -> str:
    return Path(name).name


def plot_coverage(result: CalibrationResult, path: Path, cells: int = 8) -> None:
    """Corners of the used views over the image, with the share of grid cells that hold a corner."""
    plt = _plt()
    w, h = result.camera.size
    fig, ax = plt.subplots(figsize=(7, 7 * h / w + 0.6))
    counts = np.zeros((cells, cells))
    for name in result.used_views:
        pts = result.image_points[name]
        ax.plot(pts[:, 0], pts[:, 1], ".", ms=3)
        ix = np.clip((pts[:, 0] / w * cells).astype(int), 0, cells - 1)
        iy = np.clip((pts[:, 1] / h * cells).astype(int), 0, cells - 1)
        np.add.at(counts, (iy, ix), 1)
    ax.imshow(counts > 0, extent=(-0.5, w - 0.5, h - 0.5, -0.5), cmap="Greens", alpha=0.15, vmin=0, vmax=1)
    ax.set_xlim(-0.5, w - 0.5)
    ax.set_ylim(h - 0.5, -0.5)
    ax.set_aspect("equal")
    ax.set_title(f"detected corners, {len(result.used_views)} views; "
                 f"{coverage_fraction(result, cells):.0%} of "
                 f"{cells}x{cells} cells covered")
    fig.tight_layout()
    fig.savefig(path, dpi=90)
    plt.close(fig)


def coverage_fraction(result: CalibrationResult, cells: int = 8) -> float:
    """Share of the ``cells`` x ``cells`` image grid cells that contain at least one used corner."""
    w, h = result.camera.size
    pts = np.concatenate([result.image_points[n] for n in result.used_views])
    ix = np.clip((pts[:, 0] / w * cells).astype(int), 0, cells - 1)
    iy = np.clip((pts[:, 1] / h * cells).astype(int), 0, cells - 1)
    return len(set(zip(ix.tolist(), iy.tolist(), strict=True))) / cells**2


def plot_residuals(result: CalibrationResult, path: Path) -> None:
    """Reprojection residual vectors at the corners (scaled), outlier views in red."""
    plt = _plt()
    w, h = result.camera.size
    all_res = np.concatenate([result.residuals[n] for n in result.used_views])
    scale = 0.04 * max(w, h) / max(float(np.percentile(np.linalg.norm(all_res, axis=1), 95)), 1e-9)
    fig, ax = plt.subplots(figsize=(7, 7 * h / w + 0.6))
    for name, res in result.residuals.items():
        pts = result.image_points[name]
        color = "tab:red" if name in result.outlier_views else "tab:blue"
        ax.quiver(pts[:, 0], pts[:, 1], res[:, 0] * scale, res[:, 1] * scale, angles="xy", scale_units="xy",
                  scale=1, color=color, width=0.002)
    ax.set_xlim(-0.5, w - 0.5)
    ax.set_ylim(h - 0.5, -0.5)
    ax.set_aspect("equal")
    ax.set_title(f"residuals (detected - projected) x{scale:.0f}; red: outlier views")
    fig.tight_layout()
    fig.savefig(path, dpi=90)
    plt.close(fig)


def plot_per_view(result: CalibrationResult, path: Path) -> None:
    """Bar chart of per-view RMS errors with the outlier threshold."""
    plt = _plt()
    names = list(result.per_view_rms)
    vals = [result.per_view_rms[n] for n in names]
    colors = ["tab:red" if n in result.outlier_views else "tab:blue" for n in names]
    fig, ax = plt.subplots(figsize=(max(6, 0.3 * len(names)), 3.5))
    ax.bar(range(len(names)), vals, color=colors)
    ax.axhline(result.outlier_threshold_px, color="tab:red", ls="--", lw=1, label="outlier threshold")
    ax.axhline(result.rms_px, color="k", ls=":", lw=1, label=f"RMS {result.rms_px:.3f} px")
    ax.set_xticks(range(len(names)), [_short(n) for n in names], rotation=90, fontsize=7)
    ax.set_ylabel("RMS error, px")
    ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=90)
    plt.close(fig)


def _fmt(v: float) -> str:
    return f"{v:.6g}"


def camera_section(result: CalibrationResult, check: SplitHalfCheck | None, out: Path, tag: str) -> list[str]:
    """Markdown lines (and PNG files ``{tag}_*.png`` in ``out``) for one calibrated camera."""
    cam = result.camera
    for kind, fn in (("coverage", plot_coverage), ("residuals", plot_residuals), ("per_view", plot_per_view)):
        fn(result, out / f"{tag}_{kind}.png")
    model = ("Kannala-Brandt fisheye" if cam.model == "fisheye"
             else f"pinhole radtan ({len(cam.distortion)} coef.)")
    lines = [f"## {tag}", "", f"Model: {model}, {cam.width}x{cam.height}. "
             f"RMS reprojection error **{result.rms_px:.3f} px** over {len(result.used_views)} views.", "",
             "| parameter | value | std |", "|---|---:|---:|"]
    values = {"fx": cam.fx, "fy": cam.fy, "cx": cam.cx, "cy": cam.cy}
    values.update(zip(result.options.coefficient_names, cam.distortion, strict=False))
    for k, v in values.items():
        lines.append(f"| {k} | {_fmt(v)} | {_fmt(result.std_intrinsics.get(k, float('nan')))} |")
    lines += ["", "Standard deviations: OpenCV's (sigma^2 (J^T J)^-1 at the solution), computed the same "
              "way for the fisheye model; they assume independent corner noise, so they are a lower bound "
              "on the real "
              "uncertainty.", "", f"![per-view errors]({tag}_per_view.png)", "",
              "| view | RMS px | status |", "|---|---:|---|"]
    for name, e in result.per_view_rms.items():
        status = "used" if name in result.used_views else "outlier, dropped"
        if name in result.outlier_views and name in result.used_views:
            status = "outlier, kept"
        lines.append(f"| {_short(name)} | {e:.3f} | {status} |")
    unusable = {n: r for n, r in result.rejected_views.items() if n not in result.outlier_views}
    for name, why in unusable.items():
        lines.append(f"| {_short(name)} | - | not usable: {why} |")
    lines += ["", f"Outlier rule: a view's RMS above max({result.options.outlier_factor:g} x median, "
              f"median + "
              f"{result.options.outlier_floor_px:g} px) = {result.outlier_threshold_px:.3f} px.", "",
              f"![coverage]({tag}_coverage.png) ![residuals]({tag}_residuals.png)", ""]
    if check is not None:
        lines += split_half_lines(check)
    return lines


def split_half_lines(check: SplitHalfCheck) -> list[str]:
    """Markdown of the split-half cross-check."""
    a, b = check.half_a, check.half_b
    lines = ["### Split-half cross-check", "",
             f"Two calibrations from the interleaved halves of the views ({len(a.used_views)} even-position, "
             f"{len(b.used_views)} odd-position). sigma_diff = sqrt(std_a^2 + std_b^2) is the standard "
             "deviation of the difference of two independent estimates; a difference within 3 sigma_diff is "
             "consistent with the reported deviations.", "",
             "| | half A | half B | A - B | sigma_diff | |A-B| / sigma_diff |",
             "|---|---:|---:|---:|---:|---:|"]
    sig = check.sigmas
    for k in INTRINSICS:
        lines.append(f"| {k} | {getattr(a.camera, k):.3f} | {getattr(b.camera, k):.3f} | "
                     f"{check.difference[k]:+.3f} | {check.sigma_difference[k]:.3f} | {sig[k]:.2f} |")
    verdict = "within 3 sigma" if check.within_3_sigma else "**NOT within 3 sigma**"
    lines += ["", f"Result: {verdict}. Largest projection difference between the halves: "
              f"{check.max_projection_diff_covered_px:.2f} px where corners were seen, "
              f"{check.max_projection_diff_px:.2f} px over the whole image.", ""]
    return lines


def plot_uncertainty(umap: UncertaintyMap, result: CalibrationResult, path: Path) -> None:
    """Heat map of the projection uncertainty, its 0.5 and 1 px contours and the used corners."""
    plt = _plt()
    w, h = result.camera.size
    fig, ax = plt.subplots(figsize=(7, 7 * h / w + 0.8))
    extent = (-0.5, w - 0.5, h - 0.5, -0.5)
    vmax = max(1.0, float(np.nanpercentile(umap.std_px, 98)))
    im = ax.imshow(umap.std_px, extent=extent, cmap="viridis", vmin=0, vmax=vmax, interpolation="bilinear")
    cs = ax.contour(umap.u, umap.v, umap.std_px, levels=[0.5, 1.0], colors=["white", "red"], linewidths=1)
    ax.clabel(cs, fmt="%.1f px", fontsize=7)
    pts = np.concatenate([result.image_points[n] for n in result.used_views])
    ax.plot(pts[:, 0], pts[:, 1], ".", color="k", ms=1, alpha=0.4)
    ax.set_xlim(-0.5, w - 0.5)
    ax.set_ylim(h - 0.5, -0.5)
    ax.set_aspect("equal")
    fig.colorbar(im, ax=ax, shrink=0.8, label="projection std, px")
    ax.set_title(f"projection uncertainty at {umap.distance:g} (board unit); dots: used corners")
    fig.tight_layout()
    fig.savefig(path, dpi=90)
    plt.close(fig)


def uncertainty_lines(umap: UncertaintyMap, result: CalibrationResult, out: Path, tag: str,
                      square_m: float) -> list[str]:
    """Markdown (and ``{tag}_uncertainty.png``) of the projection uncertainty."""
    plot_uncertainty(umap, result, out / f"{tag}_uncertainty.png")
    how = ("the point carried through the boards' frames (mrcal's idea)" if umap.through_boards
           else "the ray projected with the intrinsics alone")
    lines = ["### Projection uncertainty", "",
             f"Standard deviation (worst direction) of the projection of a point at distance {umap.distance:g} "
             f"seen at each pixel, from the covariance of the intrinsics and the {len(result.used_views)} view "
             f"poses (sigma^2 (J^T J)^-1, corner noise sigma {umap.sigma_px:.3f} px from the residuals), "
             f"{how}. The distance is in the unit of the board's square size ({square_m:g} given: metres if "
             "that is the board's real size).", "",
             f"![projection uncertainty]({tag}_uncertainty.png)", "",
             "| where | std px |", "|---|---:|", f"| centre | {umap.centre_px:.3f} |"]
    lines += [f"| {k} | {x:.3f} |" for k, x in umap.corners_px.items()]
    lines += ["", f"{umap.share_under_half_px:.0%} of the image is under 0.5 px."]
    for message in uncertainty_warnings(umap):
        lines += ["", f"**Warning:** {message}."]
    return lines + [""]


def sequence_lines(seq: SequenceViews) -> list[str]:
    """Markdown of a sequence: sampling, blur threshold, the chosen views and every dropped frame."""
    how = ("from the sequence: max(1.5 x, + 1 px) of the 10th percentile of the detected frames' widths, "
           f"{seq.edge_width_reference_px:.2f} px" if seq.threshold_from_sequence else "given")
    counts = ", ".join(f"{seq.count(s)} {s}" for s in STATUSES if seq.count(s))
    lines = ["## Sequence", "", f"`{seq.source}`: {seq.total_frames} frames"
             f"{f' at {seq.fps:g} fps' if seq.fps else ''}; every {seq.every}th examined: {counts}.", "",
             f"Blurred: edge width at the corners above **{seq.edge_width_threshold_px:.2f} px** ({how}). "
             f"Redundant: the board within {seq.still_px:.1f} px (2 % of the diagonal) of a kept frame's "
             "position; one view per held position. Chosen greedily for the coverage of the image cells and "
             "of the board poses (tilt, tilt direction, distance); order of choice: "
             + ", ".join(_short(n) for n in seq.choice_order) + ".", "",
             "| frame | time s | edge width px | tilt deg | status | why |", "|---|---:|---:|---:|---|---|"]
    for f in seq.frames:
        t = f"{f.time_s:.2f}" if f.time_s is not None else "-"
        wdt = f"{f.edge_width_px:.2f}" if np.isfinite(f.edge_width_px) else "-"
        tilt = f"{f.pose.tilt_deg:.0f}" if f.pose is not None else "-"
        lines.append(f"| {_short(f.name)} | {t} | {wdt} | {tilt} | {f.status} | {f.reason} |")
    return lines + [""]


def write_report(out_dir: str | Path, results: list[tuple[str, CalibrationResult, SplitHalfCheck | None]],
                 stereo: StereoResult | None = None, title: str = "Camera calibration",
                 uncertainty: dict[str, UncertaintyMap] | None = None, sequence: SequenceViews | None = None,
                 square_m: float = 1.0) -> Path:
    """Write ``report.md`` and its PNGs into ``out_dir``; returns the Markdown path.

    ``uncertainty``: tag -> projection uncertainty map of that camera; ``sequence``: the sequence the views
    were chosen from; ``square_m``: the board's square size (states the distance unit).
    """
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    lines = [f"# {title}", ""]
    for tag, result, check in results:
        lines += camera_section(result, check, out, tag)
        if uncertainty and tag in uncertainty:
            lines += uncertainty_lines(uncertainty[tag], result, out, tag, square_m)
    if sequence is not None:
        lines += sequence_lines(sequence)
    if stereo is not None:
        lines += stereo_lines(stereo)
    path = out / "report.md"
    path.write_text("\n".join(lines) + "\n")
    log.info("report written to %s", path)
    return path


def stereo_lines(s: StereoResult) -> list[str]:
    """Markdown of the stereo extrinsics and epipolar error."""
    pose = s.cam1_from_cam0
    rows = [" ".join(f"{v:+.6f}" for v in row) for row in pose]
    a, b = s.split_baselines_m
    lines = ["## Stereo", "", f"{len(s.pairs)} pairs used. Stereo RMS reprojection error {s.rms_px:.3f} px "
             "(intrinsics fixed to the mono calibrations).", "",
             "cam1_from_cam0 (pose of camera 0 in camera 1):",
             "", "```", *rows, "```", "", f"Baseline **{s.baseline_m * 1000:.2f} mm**. Split-half: "
             f"{a * 1000:.2f} mm / {b * 1000:.2f} mm, difference {s.baseline_split_diff_pct:.2f} % of the "
             "baseline.",
             "", f"Epipolar error RMS **{s.epipolar_rms_px:.3f} px** (distance of each corner to its "
             "partner's "
             "epipolar line, both images).", "", "| pair | epipolar RMS px |", "|---|---:|"]
    lines += [f"| {_short(n)} | {e:.3f} |" for n, e in s.per_pair_epipolar_rms.items()]
    lines += [f"| {_short(n)} | not usable: {why} |" for n, why in s.rejected_pairs.items()]
    return lines + [""]
