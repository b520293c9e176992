"""Projection uncertainty of a calibration: how far (in pixels, one standard deviation) the projection of a point
may be off because the calibration was estimated from noisy corners (after mrcal's idea; docs/calibration.md).

1. **Parameter covariance.** The residuals ``r = detected - project(pose_i * X; intrinsics)`` of all corners
   of the used views are linearised in the free intrinsics (the options' fixed ones, e.g. the aspect ratio or
   k3, stay fixed) and in a 6-vector per view (a rotation ``w`` and a translation ``v`` applied as
   ``exp(w) R``, ``t + v``). ``cov = sigma^2 (J^T J)^-1`` with ``sigma^2 = sum(r^2) / (2 N - P)`` (N corners,
   P parameters): intrinsics and poses jointly. The intrinsics block is the marginal covariance of the
   intrinsics.
2. **A point at a distance.** A pixel ``q`` is unprojected to the point ``p`` at ``distance`` along its ray.
   The camera frame is only known through the boards, so a perturbed calibration is compared with the
   nominal one through them: ``p`` is carried into every board's frame with the nominal pose and back with
   the perturbed one, the results are averaged, ``p' = mean_i T_i' T_i^-1 p``, and projected with the
   perturbed intrinsics. Linearised: ``dq = A dintrinsics + sum_i B_i dpose_i``, and the 2x2 covariance of
   ``q`` is ``[A B] cov [A B]^T``. Its deviation is the square root of the larger eigenvalue (the worst
   direction). Near the boards' distance the pose terms cancel much of the intrinsics' uncertainty; far from
   them (and at the image edges, where no corner constrained the distortion) they do not.
   ``through_boards=False`` projects the fixed ray with the marginal intrinsics covariance alone (no
   distance dependence): an upper bound over distances for the centre, usually.

The distance is in the unit of the board's square size (metres when ``--board`` gives the real size).
Derivatives of the projection are central differences of :meth:`Camera.project` (every model alike).
"""

from __future__ import annotations

import logging
from collections.abc import Sequence
from dataclasses import dataclass, field, replace

import numpy as np

from vslam.calibration.calibrate import CalibrationResult
from vslam.calibration.detect import Detection
from vslam.camera import Camera
from vslam.errors import InputError

log = logging.getLogger(__name__)

CORNERS = ("top-left corner", "top-right corner", "bottom-left corner", "bottom-right corner")


@dataclass(frozen=True)
class UncertaintyMap:
    """The projection uncertainty over a grid of the image."""

    distance: float
    """Distance of the projected points from the camera, in the board's unit."""
    u: np.ndarray = field(repr=False)
    """Grid columns, pixels ``(nx,)``."""
    v: np.ndarray = field(repr=False)
    """Grid rows, pixels ``(ny,)``."""
    std_px: np.ndarray = field(repr=False)
    """Standard deviation of the projection ``(ny, nx)``, pixels (worst direction; nan outside the model)."""
    centre_px: float
    """At the image centre, pixels."""
    corners_px: dict[str, float]
    """At the grid's corner cells: ``top-left corner`` ... -> pixels (where the model does not reach a corner
    cell, e.g. a fisheye's dark corners, at the first cell inward along the diagonal that it reaches)."""
    share_under_half_px: float
    """Share of the grid points under 0.5 px."""
    sigma_px: float
    """The corner noise estimated from the residuals, pixels (per coordinate)."""
    parameter_names: tuple[str, ...]
    """Names of the free intrinsics."""
    intrinsics_cov: np.ndarray = field(repr=False)
    """Marginal covariance of the free intrinsics."""
    through_boards: bool = True
    """Whether the point was carried through the boards' frames (see the module doc)."""

    @property
    def worst_corner(self) -> str:
        """The image corner with the largest uncertainty."""
        return max(self.corners_px, key=lambda k: (np.nan_to_num(self.corners_px[k], nan=-1.0), k))

    @property
    def worst_corner_px(self) -> float:
        """The largest of the four corners' uncertainties, pixels."""
        return self.corners_px[self.worst_corner]

    def summary(self) -> dict[str, float | str]:
        """The numbers of the camera YAML's report section."""
        return {"distance": float(self.distance), "centre_px": round(float(self.centre_px), 4),
                "worst_corner": self.worst_corner, "worst_corner_px": round(float(self.worst_corner_px), 4),
                "share_under_0_5px": round(float(self.share_under_half_px), 4)}


def _params(cam: Camera) -> np.ndarray:
    return np.array([cam.fx, cam.fy, cam.cx, cam.cy, *cam.distortion], dtype=float)


def _with(cam: Camera, theta: np.ndarray) -> Camera:
    return replace(cam, fx=float(theta[0]), fy=float(theta[1]), cx=float(theta[2]), cy=float(theta[3]),
                   distortion=tuple(float(x) for x in theta[4:]))


def free_intrinsics(result: CalibrationResult) -> tuple[np.ndarray, tuple[str, ...]]:
    """``(M, names)``: full parameters ``[fx fy cx cy dist...]`` change by ``M @ d_free``."""
    opt, cam = result.options, result.camera
    names_full = ("fx", "fy", "cx", "cy") + tuple(opt.coefficient_names[: len(cam.distortion)])
    cols: list[np.ndarray] = []
    names: list[str] = []
    n = len(names_full)

    def unit(*pairs: tuple[int, float]) -> np.ndarray:
        e = np.zeros(n)
        for i, w in pairs:
            e[i] = w
        return e

    if opt.model != "fisheye" and opt.fix_aspect_ratio:
        cols.append(unit((0, cam.fx / cam.fy), (1, 1.0)))
        names.append("f")
    else:
        cols += [unit((0, 1.0)), unit((1, 1.0))]
        names += ["fx", "fy"]
    if not opt.fix_principal_point:
        cols += [unit((2, 1.0)), unit((3, 1.0))]
        names += ["cx", "cy"]
    for i, name in enumerate(names_full[4:], start=4):
        if opt.model != "fisheye":
            if opt.fix_k3 and name == "k3":
                continue
            if opt.zero_tangent and name in ("p1", "p2"):
                continue
        cols.append(unit((i, 1.0)))
        names.append(name)
    return np.stack(cols, axis=1), tuple(names)


def _d_intrinsics(cam: Camera, m: np.ndarray, pts: np.ndarray) -> np.ndarray:
    """d project / d free intrinsics ``(N, 2, F)`` at camera-frame points ``(N, 3)``."""
    theta = _params(cam)
    out = np.zeros((len(pts), 2, m.shape[1]))
    for j in range(m.shape[1]):
        d = m[:, j]
        h = 1e-6 * max(float(np.abs(theta[d != 0]).max()), 1.0) / max(float(np.abs(d).max()), 1e-12)
        hi = _with(cam, theta + h * d).project(pts)
        lo = _with(cam, theta - h * d).project(pts)
        out[:, :, j] = (hi - lo) / (2 * h)
    return out


def _d_point(cam: Camera, pts: np.ndarray) -> np.ndarray:
    """d project / d point ``(N, 2, 3)`` at camera-frame points ``(N, 3)``."""
    out = np.zeros((len(pts), 2, 3))
    h = 1e-6 * np.maximum(np.linalg.norm(pts, axis=1), 1e-9)
    for k in range(3):
        e = np.zeros(3)
        e[k] = 1.0
        out[:, :, k] = (cam.project(pts + h[:, None] * e) - cam.project(pts - h[:, None] * e)) / (2 * h[:, None])
    return out


def _skew(p: np.ndarray) -> np.ndarray:
    """Skew matrices ``(N, 3, 3)`` of vectors ``(N, 3)``."""
    z = np.zeros(len(p))
    return np.stack([np.stack([z, -p[:, 2], p[:, 1]], 1), np.stack([p[:, 2], z, -p[:, 0]], 1),
                     np.stack([-p[:, 1], p[:, 0], z], 1)], 1)


def parameter_covariance(result: CalibrationResult, views: Sequence[Detection]
                         ) -> tuple[np.ndarray, tuple[str, ...], float, list[np.ndarray]]:
    """``(cov, intrinsic names, sigma, poses)``: covariance of the free intrinsics then 6 per used view."""
    by_name = {v.name: v for v in views}
    missing = [n for n in result.used_views if n not in by_name]
    if missing:
        raise InputError(f"no detection for view {missing[0]}")
    cam = result.camera
    m, names = free_intrinsics(result)
    nf, nv = m.shape[1], len(result.used_views)
    rows, sq = [], 0.0
    poses = []
    for i, name in enumerate(result.used_views):
        pose = result.cam_from_board[name]
        poses.append(pose)
        rx = by_name[name].object_points @ pose[:3, :3].T
        pc = rx + pose[:3, 3]
        jp = _d_point(cam, pc)
        block = np.zeros((len(pc), 2, nf + 6 * nv))
        block[:, :, :nf] = _d_intrinsics(cam, m, pc)
        block[:, :, nf + 6 * i: nf + 6 * i + 3] = -jp @ _skew(rx)
        block[:, :, nf + 6 * i + 3: nf + 6 * i + 6] = jp
        rows.append(block.reshape(-1, nf + 6 * nv))
        r = result.residuals[name]
        sq += float(np.sum(r**2))
    jac = np.concatenate(rows)
    dof = jac.shape[0] - jac.shape[1]
    if dof <= 0:
        raise InputError(f"too few corners ({jac.shape[0] // 2}) for {jac.shape[1]} parameters")
    sigma2 = sq / dof
    scale = np.linalg.norm(jac, axis=0)
    scale[scale == 0] = 1.0
    jn = jac / scale
    cov = np.linalg.pinv(jn.T @ jn) / np.outer(scale, scale) * sigma2
    return cov, names, float(np.sqrt(sigma2)), poses


def projection_std(result: CalibrationResult, views: Sequence[Detection], pixels: np.ndarray,
                   distance: float = 2.0, through_boards: bool = True,
                   covariance: tuple[np.ndarray, tuple[str, ...], float, list[np.ndarray]] | None = None
                   ) -> np.ndarray:
    """Standard deviation (pixels, worst direction) of the projection of the points at ``distance`` seen at
    ``pixels`` ``(N, 2)``; nan where the model does not invert."""
    cov, _names, _sigma, poses = covariance or parameter_covariance(result, views)
    cam = result.camera
    m, _ = free_intrinsics(result)
    nf, nv = m.shape[1], len(poses)
    q = np.asarray(pixels, dtype=float).reshape(-1, 2)
    rays = cam.unproject(q)
    with np.errstate(all="ignore"):
        ok = (rays[:, 2] > 1e-6) & (np.linalg.norm(cam.project(rays) - q, axis=1) < 0.01)
    out = np.full(len(q), np.nan)
    if not ok.any():
        return out
    p = distance * rays[ok]
    a = _d_intrinsics(cam, m, p)
    if through_boards:
        jp = _d_point(cam, p)
        full = np.zeros((len(p), 2, nf + 6 * nv))
        full[:, :, :nf] = a
        for i, pose in enumerate(poses):
            t = pose[:3, 3]
            full[:, :, nf + 6 * i: nf + 6 * i + 3] = -jp @ _skew(p - t) / nv
            full[:, :, nf + 6 * i + 3: nf + 6 * i + 6] = jp / nv
        c = full @ cov @ full.transpose(0, 2, 1)
    else:
        c = a @ cov[:nf, :nf] @ a.transpose(0, 2, 1)
    out[ok] = np.sqrt(np.clip(np.linalg.eigvalsh(c)[:, -1], 0, None))
    return out


def _corner_value(std: np.ndarray, bottom: int, right: int) -> float:
    """The value of a corner cell of the grid, or of the first finite cell inward along its diagonal."""
    rows, cols = std.shape
    for k in range(min(rows, cols)):
        value = std[rows - 1 - k if bottom else k, cols - 1 - k if right else k]
        if np.isfinite(value):
            return float(value)
    return float("nan")


def uncertainty_map(result: CalibrationResult, views: Sequence[Detection], distance: float = 2.0,
                    columns: int = 40, through_boards: bool = True) -> UncertaintyMap:
    """The projection uncertainty over a ``columns`` x (aspect) grid of cell centres of the image."""
    if not distance > 0:
        raise InputError("--uncertainty-distance must be positive")
    cam = result.camera
    w, h = cam.size
    rows = max(2, int(round(columns * h / w)))
    u = (np.arange(columns) + 0.5) * w / columns - 0.5
    v = (np.arange(rows) + 0.5) * h / rows - 0.5
    uu, vv = np.meshgrid(u, v)
    grid = np.column_stack([uu.ravel(), vv.ravel()])
    covariance = parameter_covariance(result, views)
    centre = np.array([[(w - 1) / 2, (h - 1) / 2]])
    std = projection_std(result, views, np.concatenate([grid, centre]), distance, through_boards, covariance)
    sm = std[:-1].reshape(rows, columns)
    corners = {name: _corner_value(sm, bottom, right)
               for name, (bottom, right) in zip(CORNERS, ((0, 0), (0, 1), (1, 0), (1, 1)), strict=True)}
    valid = np.isfinite(sm)
    share = float(np.mean(sm[valid] < 0.5)) if valid.any() else 0.0
    cov, names, sigma, _ = covariance
    return UncertaintyMap(distance, u, v, sm, float(std[-1]), {k: float(x) for k, x in corners.items()}, share,
                          sigma, names, cov[: len(names), : len(names)], through_boards)


def uncertainty_warnings(umap: UncertaintyMap, limit_px: float = 1.0, unit: str = "m") -> list[str]:
    """One message per image corner whose uncertainty exceeds ``limit_px`` (worst first)."""
    bad = sorted(((x, k) for k, x in umap.corners_px.items() if np.isfinite(x) and x > limit_px), reverse=True)
    return [f"projection uncertainty {x:.2f} px at the {k} of the image (points at {umap.distance:g} {unit}, "
            f"above {limit_px:g} px): add views with the board in the {k}" for x, k in bad]
