"""Exact rendering of textured planar faces seen by a pinhole or radially distorted camera.

The world is a set of rectangular planar :class:`Face` objects (walls, roads, box sides) with a photo texture
tiled by mirroring, plus a backdrop panorama at infinity that fills every pixel no face covers. Frames follow
the project's conventions: world points in metres, camera frame x right, y down, z forward (OpenCV), pixel
centres at integer coordinates, poses ``a_from_b``.

How a frame is made (:meth:`Renderer.render`):

1. The ideal (undistorted) image is rendered on a *canvas*: larger than the output when the camera is distorted
   (so that the distorted image's border is covered), and ``supersample`` times finer (anti-aliasing).
2. Each face is clipped in 3-D against the near plane ``z = near`` (Sutherland-Hodgman), the clipped polygon is
   projected and gives the pixel box to draw. Inside it every pixel's ray is intersected with the face's plane
   exactly: the face coordinates ``(a, b)`` in metres give the texel, the inverse depth gives the depth test
   (a z-buffer: per pixel the nearest face wins, so the depth order is exact even where boxes interpenetrate).
   Faces are drawn near to far, which only saves work. The texture is sampled trilinearly from a box-filtered
   mip pyramid at the pixel's own footprint (texels per pixel from the homography's derivative).
3. Pixels no face covers get the backdrop: the ray's azimuth / elevation index a mirrored panorama.
4. The canvas is box-averaged down to the camera's resolution and, for a distorted camera, remapped through the
   inverse of the distortion (exact: the map is the Newton-solved undistortion of every output pixel).

So a 3-D point on a face projected with ``Camera.project`` of the ground-truth pose lands on the pixel that shows
the face's texel at that point (tests check it to a fraction of a pixel).
"""

from __future__ import annotations

import logging
import math
from dataclasses import dataclass

import cv2
import numpy as np

from vslam.camera import Camera

log = logging.getLogger(__name__)

#: largest map size cv2.remap accepts along one axis; longer sample lists are folded into rows of this width
_REMAP_ROW = 4096


@dataclass(frozen=True)
class Face:
    """A textured rectangle in the world: ``origin + a * u_axis + b * v_axis`` for ``0 <= a <= size[0]``,
    ``0 <= b <= size[1]``. It is seen from the side its normal ``u_axis x v_axis`` points to (one-sided)."""

    origin: tuple[float, float, float]
    """Corner of the rectangle, world frame, metres."""
    u_axis: tuple[float, float, float]
    """Unit vector along the first edge, world frame."""
    v_axis: tuple[float, float, float]
    """Unit vector along the second edge, world frame, orthogonal to ``u_axis``."""
    size: tuple[float, float]
    """Edge lengths along ``u_axis`` and ``v_axis``, metres."""
    texture: int
    """Index of the face's texture in the renderer's texture list."""
    texels_per_metre: float
    """Texture resolution on the face: texel ``(s, t)`` lies at ``a = (s - offset[0]) / texels_per_metre``."""
    offset: tuple[float, float] = (0.0, 0.0)
    """Texel coordinates of the face's origin (texel centres at integers)."""
    gain: float = 1.0
    """Brightness factor of the face (shading)."""
    label: str = ""
    """What the face is (``"desk"``, ``"road"``, ...), for statistics and tests."""


def face_from_edges(
    origin: np.ndarray,
    edge_u: np.ndarray,
    edge_v: np.ndarray,
    texture: int,
    texels_per_metre: float,
    offset: tuple[float, float] = (0.0, 0.0),
    gain: float = 1.0,
    label: str = "",
) -> Face:
    """A :class:`Face` from its corner ``(3,)`` and two orthogonal edge vectors ``(3,)`` (world frame, metres)."""
    lu, lv = float(np.linalg.norm(edge_u)), float(np.linalg.norm(edge_v))
    u, v = np.asarray(edge_u, float) / lu, np.asarray(edge_v, float) / lv
    if abs(float(u @ v)) > 1e-9:
        raise ValueError("face edges must be orthogonal")
    return Face(
        tuple(float(x) for x in origin),
        tuple(float(x) for x in u),
        tuple(float(x) for x in v),
        (lu, lv),
        texture,
        float(texels_per_metre),
        (float(offset[0]), float(offset[1])),
        float(gain),
        label,
    )


@dataclass(frozen=True)
class Texture:
    """A gray texture and its box-filtered mip pyramid (power-of-two sizes)."""

    levels: tuple[np.ndarray, ...]
    """``levels[k]``: ``(H / 2**k, W / 2**k)`` float32 gray values 0..255; level 0 is the full texture."""

    @staticmethod
    def from_image(image: np.ndarray) -> Texture:
        """A texture of a ``(H, W)`` gray image whose sides are powers of two (uint8 or float)."""
        img = np.asarray(image, dtype=np.float32)
        h, w = img.shape
        if h & (h - 1) or w & (w - 1):
            raise ValueError(f"texture sides must be powers of two, got {w}x{h}")
        levels = [img]
        while min(levels[-1].shape) > 4:
            hh, ww = levels[-1].shape
            levels.append(cv2.resize(levels[-1], (ww // 2, hh // 2), interpolation=cv2.INTER_AREA))
        return Texture(tuple(levels))


@dataclass(frozen=True)
class Render:
    """One rendered frame before sensor noise."""

    image: np.ndarray
    """``(H, W)`` float32 gray values 0..255 at the camera's resolution (distorted when the camera is)."""
    face_id: np.ndarray
    """``(H, W)`` uint16: ``k + 1`` where face ``k`` is seen at the pixel centre, 0 for the backdrop."""
    empty: int
    """Canvas samples that nothing was drawn on (always 0: the backdrop covers every ray)."""


def mirror(coord: np.ndarray, length: int) -> np.ndarray:
    """Texel coordinates folded into ``[-0.5, length - 0.5]`` by mirrored tiling (period ``2 * length``).

    The fold lines are the texture's outer edges (OpenCV's BORDER_REFLECT), which stay the outer edges at every
    mip level, so all levels tile alike."""
    return (length - 0.5) - np.abs(np.mod(coord + 0.5, 2.0 * length) - length)


def _sample(level: np.ndarray, s: np.ndarray, t: np.ndarray) -> np.ndarray:
    """Bilinear samples ``(N,)`` of a texture level at texel coordinates ``s, t`` ``(N,)`` (inside the level)."""
    n = s.size
    rows = -(-n // _REMAP_ROW)
    pad = rows * _REMAP_ROW - n
    mx = np.pad(s.astype(np.float32), (0, pad)).reshape(rows, _REMAP_ROW)
    my = np.pad(t.astype(np.float32), (0, pad)).reshape(rows, _REMAP_ROW)
    out = cv2.remap(level, mx, my, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REFLECT)
    return out.reshape(-1)[:n]


def sample_trilinear(texture: Texture, s: np.ndarray, t: np.ndarray, footprint: np.ndarray) -> np.ndarray:
    """Trilinear samples ``(N,)`` of ``texture`` at level-0 texel coordinates ``s, t`` ``(N,)`` (any values:
    tiled by mirroring) for pixels covering ``footprint`` ``(N,)`` texels each."""
    h0, w0 = texture.levels[0].shape
    s = mirror(s, w0)
    t = mirror(t, h0)
    top = len(texture.levels) - 1
    lam = np.clip(np.log2(np.maximum(footprint, 1.0)), 0.0, top - 1e-6)
    base = np.floor(lam).astype(np.int32)
    frac = (lam - base).astype(np.float32)
    out = np.empty(s.shape, np.float32)
    for level in np.unique(base):
        sel = base == level
        values = []
        for k in (int(level), min(int(level) + 1, top)):
            scale = 2.0**k
            values.append(_sample(texture.levels[k], (s[sel] + 0.5) / scale - 0.5, (t[sel] + 0.5) / scale - 0.5))
        out[sel] = values[0] + frac[sel] * (values[1] - values[0])
    return out


def clip_near(polygon: np.ndarray, near: float) -> np.ndarray:
    """The part ``(M, 3)`` of a convex polygon ``(N, 3)`` (camera frame) with ``z >= near`` (Sutherland-Hodgman
    against one plane); ``(0, 3)`` when nothing is in front."""
    out: list[np.ndarray] = []
    n = len(polygon)
    for i in range(n):
        p, q = polygon[i], polygon[(i + 1) % n]
        p_in, q_in = p[2] >= near, q[2] >= near
        if p_in:
            out.append(p)
        if p_in != q_in:
            alpha = (near - p[2]) / (q[2] - p[2])
            out.append(p + alpha * (q - p))
    return np.array(out, dtype=float).reshape(-1, 3)


def radial_undistort(camera: Camera, pixels: np.ndarray) -> np.ndarray:
    """Ideal normalized coordinates ``(N, 2)`` of distorted pixels ``(N, 2)`` for a radial ``(k1, k2[, k3])``
    pinhole camera, by Newton on the radius (exact to ~1e-13); ValueError for tangential terms or a distortion
    that folds (not monotonic) within the image."""
    d = list(camera.distortion) + [0.0] * (5 - len(camera.distortion))
    k1, k2, p1, p2, k3 = d[:5]
    if camera.model != "pinhole" or p1 or p2 or len(camera.distortion) > 5:
        raise ValueError("the renderer supports pinhole cameras with radial distortion (k1, k2, k3) only")
    xd = (pixels[:, 0] - camera.cx) / camera.fx
    yd = (pixels[:, 1] - camera.cy) / camera.fy
    rd = np.hypot(xd, yd)
    r = rd.copy()
    for _ in range(50):
        r2 = r * r
        f = r * (1 + r2 * (k1 + r2 * (k2 + r2 * k3))) - rd
        df = 1 + r2 * (3 * k1 + r2 * (5 * k2 + r2 * 7 * k3))
        if np.any(df <= 0):
            raise ValueError("the camera's distortion folds inside the image (not invertible)")
        r = r - f / df
    scale = np.where(rd > 0, r / np.maximum(rd, 1e-300), 1.0)
    xy = np.stack([xd * scale, yd * scale], axis=1)
    check = camera.distort_normalized(xy)
    if not np.allclose(check, np.stack([xd, yd], 1), atol=1e-9):
        raise ValueError("undistortion did not converge")
    return xy


@dataclass(frozen=True)
class Canvas:
    """Where the ideal image is rendered for a camera: its pinhole intrinsics and the distortion map."""

    width: int
    """Canvas width in render pixels (ideal width times ``supersample``)."""
    height: int
    """Canvas height in render pixels."""
    fx: float
    """Focal length along x of the canvas, render pixels."""
    fy: float
    """Focal length along y of the canvas, render pixels."""
    cx: float
    """Principal point x of the canvas, render pixels (pixel-centre convention)."""
    cy: float
    """Principal point y of the canvas, render pixels."""
    supersample: int
    """Render pixels per output pixel along each axis."""
    map_x: np.ndarray | None
    """``(H, W)`` float32: for each output pixel the x of its ideal point on the downsampled canvas; ``None``
    for an undistorted camera (the canvas is then the output image)."""
    map_y: np.ndarray | None
    """``(H, W)`` float32: the same for y."""

    @staticmethod
    def for_camera(camera: Camera, supersample: int = 2, margin: int = 3) -> Canvas:
        """The canvas of ``camera``: padded to the undistorted extent of the image when it is distorted."""
        ss = int(supersample)
        if not camera.is_distorted:
            return Canvas(
                camera.width * ss,
                camera.height * ss,
                camera.fx * ss,
                camera.fy * ss,
                (camera.cx + 0.5) * ss - 0.5,
                (camera.cy + 0.5) * ss - 0.5,
                ss,
                None,
                None,
            )
        u, v = np.meshgrid(np.arange(camera.width, dtype=float), np.arange(camera.height, dtype=float))
        xy = radial_undistort(camera, np.stack([u.ravel(), v.ravel()], 1))
        ideal_u = camera.fx * xy[:, 0] + camera.cx
        ideal_v = camera.fy * xy[:, 1] + camera.cy
        left = int(math.ceil(max(0.0, -ideal_u.min()))) + margin
        top = int(math.ceil(max(0.0, -ideal_v.min()))) + margin
        right = int(math.ceil(max(0.0, ideal_u.max() - (camera.width - 1)))) + margin
        bottom = int(math.ceil(max(0.0, ideal_v.max() - (camera.height - 1)))) + margin
        wi, hi = camera.width + left + right, camera.height + top + bottom
        map_x = (ideal_u + left).reshape(camera.height, camera.width).astype(np.float32)
        map_y = (ideal_v + top).reshape(camera.height, camera.width).astype(np.float32)
        return Canvas(
            wi * ss,
            hi * ss,
            camera.fx * ss,
            camera.fy * ss,
            (camera.cx + left + 0.5) * ss - 0.5,
            (camera.cy + top + 0.5) * ss - 0.5,
            ss,
            map_x,
            map_y,
        )


@dataclass(frozen=True)
class Backdrop:
    """A panorama at infinity: azimuth and elevation (world frame, z up) index a mirrored gray image."""

    texture: Texture
    """The panorama; its width spans 180 degrees of azimuth, its height 180 degrees of elevation."""

    def sample(self, directions: np.ndarray, texels_per_pixel_of_radian: float) -> np.ndarray:
        """Gray values ``(N,)`` of world-frame ray directions ``(N, 3)``; ``texels_per_pixel_of_radian`` is the
        canvas's radians per pixel (1 / focal) used to pick the mip level."""
        h, w = self.texture.levels[0].shape
        az = np.arctan2(directions[:, 1], directions[:, 0])
        el = np.arctan2(directions[:, 2], np.hypot(directions[:, 0], directions[:, 1]))
        s = (az + math.pi) * (w / math.pi)
        t = (0.5 * math.pi - el) * (h / math.pi)
        footprint = np.full(s.shape, (w / math.pi) * texels_per_pixel_of_radian)
        return sample_trilinear(self.texture, s, t, footprint)


class Renderer:
    """Renders the faces and the backdrop of a world for one camera (see the module docstring)."""

    def __init__(
        self,
        faces: list[Face],
        textures: list[Texture],
        backdrop: Backdrop,
        camera: Camera,
        supersample: int = 2,
        near: float = 0.05,
    ) -> None:
        self.faces: tuple[Face, ...] = tuple(faces)
        """The world's faces; ``Render.face_id`` is the index here plus one."""
        self.textures: tuple[Texture, ...] = tuple(textures)
        """Textures the faces index."""
        self.backdrop: Backdrop = backdrop
        """What rays that hit no face see."""
        self.camera: Camera = camera
        """The output camera."""
        self.canvas: Canvas = Canvas.for_camera(camera, supersample)
        """Where the ideal image is rendered."""
        self.near: float = near
        """Near plane, metres: faces are clipped at ``z = near`` in the camera frame."""
        if any(f.texture >= len(textures) or f.texture < 0 for f in faces):
            raise ValueError("a face indexes a texture that does not exist")
        f = len(faces)
        self._origin = np.array([x.origin for x in faces], float).reshape(f, 3)
        self._u = np.array([x.u_axis for x in faces], float).reshape(f, 3)
        self._v = np.array([x.v_axis for x in faces], float).reshape(f, 3)
        self._n = np.cross(self._u, self._v)
        size = np.array([x.size for x in faces], float).reshape(f, 2)
        self._size = size
        o, u, v = self._origin, self._u * size[:, :1], self._v * size[:, 1:]
        self._corners = np.stack([o, o + u, o + u + v, o + v], axis=1)  # (F, 4, 3) world

    def render(self, world_from_cam: np.ndarray) -> Render:
        """The frame seen from ``world_from_cam`` ``(4, 4)`` (before noise)."""
        c = self.canvas
        rot_wc = np.asarray(world_from_cam, float)[:3, :3]
        centre = np.asarray(world_from_cam, float)[:3, 3]
        rot_cw = rot_wc.T
        image = np.full((c.height, c.width), np.nan, np.float32)
        inv_depth = np.zeros((c.height, c.width), np.float32)
        ids = np.zeros((c.height, c.width), np.uint16)
        corners_cam = (self._corners - centre) @ rot_wc  # (F, 4, 3): rot_cw @ (X - centre)
        # faces seen from their front side, with a corner in front of the near plane, nearest first
        front = np.einsum("fi,fi->f", centre - self._origin, self._n) > 1e-12
        ahead = corners_cam[:, :, 2].max(axis=1) >= self.near
        candidates = np.flatnonzero(front & ahead)
        distance = np.linalg.norm(corners_cam[candidates].mean(axis=1), axis=1)
        for k in candidates[np.argsort(distance, kind="stable")]:
            self._draw_face(int(k), corners_cam[k], rot_cw, centre, image, inv_depth, ids)
        self._draw_backdrop(rot_wc, image, ids)
        empty = int(np.count_nonzero(np.isnan(image)))
        image = np.nan_to_num(image, nan=0.0)
        ss = c.supersample
        if ss > 1:
            image = cv2.resize(image, (c.width // ss, c.height // ss), interpolation=cv2.INTER_AREA)
            ids = ids[ss // 2 :: ss, ss // 2 :: ss]
        if c.map_x is not None and c.map_y is not None:
            image = cv2.remap(image, c.map_x, c.map_y, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)
            ids = cv2.remap(ids, c.map_x, c.map_y, cv2.INTER_NEAREST, borderMode=cv2.BORDER_REPLICATE)
        return Render(np.ascontiguousarray(image), np.ascontiguousarray(ids), empty)

    def _draw_face(
        self,
        k: int,
        corners_cam: np.ndarray,
        rot_cw: np.ndarray,
        centre: np.ndarray,
        image: np.ndarray,
        inv_depth: np.ndarray,
        ids: np.ndarray,
    ) -> None:
        """Draw face ``k`` (corners ``(4, 3)`` in the camera frame) where it is nearer than what is drawn."""
        c = self.canvas
        poly = clip_near(corners_cam, self.near) if corners_cam[:, 2].min() < self.near else corners_cam
        if len(poly) < 3:
            return
        u_img = c.fx * poly[:, 0] / poly[:, 2] + c.cx
        v_img = c.fy * poly[:, 1] / poly[:, 2] + c.cy
        x0, x1 = max(0, int(math.floor(u_img.min()))), min(c.width - 1, int(math.ceil(u_img.max())))
        y0, y1 = max(0, int(math.floor(v_img.min()))), min(c.height - 1, int(math.ceil(v_img.max())))
        if x0 > x1 or y0 > y1:
            return
        face = self.faces[k]
        n = rot_cw @ self._n[k]
        u_ax = rot_cw @ self._u[k]
        v_ax = rot_cw @ self._v[k]
        o = rot_cw @ (self._origin[k] - centre)
        d = float(n @ o)  # plane: n . X = d, d < 0 for a face seen from the front
        xn = (np.arange(x0, x1 + 1) - c.cx) / c.fx
        yn = (np.arange(y0, y1 + 1) - c.cy) / c.fy
        # the depth test first, over the box in float32 (inverse depth is affine in the pixel coordinates)
        denom = (n[0] * xn).astype(np.float32)[None, :] + (n[1] * yn + n[2]).astype(np.float32)[:, None]
        inv_z = denom * np.float32(1.0 / d)
        window = inv_depth[y0 : y1 + 1, x0 : x1 + 1]
        rows, cols = np.nonzero((inv_z > window) & (inv_z <= np.float32(1.0 / self.near)))
        if rows.size == 0:
            return
        # then the exact ray-plane intersection of the candidates, in float64: face coordinates a, b (metres)
        xs, ys = xn[cols], yn[rows]
        den = n[0] * xs + n[1] * ys + n[2]
        z = d / den
        rus = u_ax[0] * xs + u_ax[1] * ys + u_ax[2]
        rvs = v_ax[0] * xs + v_ax[1] * ys + v_ax[2]
        a = z * rus - float(o @ u_ax)
        b = z * rvs - float(o @ v_ax)
        lu, lv = self._size[k]
        inside = (a >= 0) & (a <= lu) & (b >= 0) & (b <= lv)
        if not inside.any():
            return
        rows, cols, den, rus, rvs, a, b = (x[inside] for x in (rows, cols, den, rus, rvs, a, b))
        scale = d / (den * den)
        # derivatives of the face coordinates along one render pixel in x and in y
        da_x = (u_ax[0] * den - rus * n[0]) * scale / c.fx
        db_x = (v_ax[0] * den - rvs * n[0]) * scale / c.fx
        da_y = (u_ax[1] * den - rus * n[1]) * scale / c.fy
        db_y = (v_ax[1] * den - rvs * n[1]) * scale / c.fy
        footprint = face.texels_per_metre * np.maximum(np.hypot(da_x, db_x), np.hypot(da_y, db_y))
        s = a * face.texels_per_metre + face.offset[0]
        t = b * face.texels_per_metre + face.offset[1]
        values = sample_trilinear(self.textures[face.texture], s, t, footprint)
        gy, gx = rows + y0, cols + x0
        image[gy, gx] = values * np.float32(face.gain)
        inv_depth[gy, gx] = (den / d).astype(np.float32)
        ids[gy, gx] = k + 1

    def depth(self, world_from_cam: np.ndarray) -> np.ndarray:
        """The exact depth image of the frame seen from ``world_from_cam`` ``(4, 4)``: ``(H, W)`` float64, the
        camera-frame ``z`` in metres of the nearest face along each output pixel centre's ray (the ray-plane
        intersection of every face that contains it, a z-buffer in float64), 0 where only the backdrop is seen.
        An undistorted camera only (a depth image is registered to an ideal colour camera)."""
        cam = self.camera
        if cam.is_distorted:
            raise ValueError("depth images are rendered for undistorted cameras only")
        rot_wc = np.asarray(world_from_cam, float)[:3, :3]
        centre = np.asarray(world_from_cam, float)[:3, 3]
        rot_cw = rot_wc.T
        out = np.full((cam.height, cam.width), np.inf)
        corners_cam = (self._corners - centre) @ rot_wc
        front = np.einsum("fi,fi->f", centre - self._origin, self._n) > 1e-12
        ahead = corners_cam[:, :, 2].max(axis=1) >= self.near
        for k in np.flatnonzero(front & ahead).tolist():
            poly = corners_cam[k]
            poly = clip_near(poly, self.near) if poly[:, 2].min() < self.near else poly
            if len(poly) < 3:
                continue
            u_img = cam.fx * poly[:, 0] / poly[:, 2] + cam.cx
            v_img = cam.fy * poly[:, 1] / poly[:, 2] + cam.cy
            x0, x1 = max(0, int(math.floor(u_img.min()))), min(cam.width - 1, int(math.ceil(u_img.max())))
            y0, y1 = max(0, int(math.floor(v_img.min()))), min(cam.height - 1, int(math.ceil(v_img.max())))
            if x0 > x1 or y0 > y1:
                continue
            n, u_ax, v_ax = rot_cw @ self._n[k], rot_cw @ self._u[k], rot_cw @ self._v[k]
            o = rot_cw @ (self._origin[k] - centre)
            d = float(n @ o)
            xs = ((np.arange(x0, x1 + 1) - cam.cx) / cam.fx)[None, :]
            ys = ((np.arange(y0, y1 + 1) - cam.cy) / cam.fy)[:, None]
            with np.errstate(divide="ignore", invalid="ignore"):
                z = d / (n[0] * xs + n[1] * ys + n[2])
            a = z * (u_ax[0] * xs + u_ax[1] * ys + u_ax[2]) - float(o @ u_ax)
            b = z * (v_ax[0] * xs + v_ax[1] * ys + v_ax[2]) - float(o @ v_ax)
            lu, lv = self._size[k]
            hit = (z >= self.near) & (a >= 0) & (a <= lu) & (b >= 0) & (b <= lv)
            window = out[y0 : y1 + 1, x0 : x1 + 1]
            np.copyto(window, z, where=hit & (z < window))
        return np.where(np.isfinite(out), out, 0.0)

    def _draw_backdrop(self, rot_wc: np.ndarray, image: np.ndarray, ids: np.ndarray) -> None:
        """Fill the pixels no face covers with the backdrop seen along their rays."""
        c = self.canvas
        rows, cols = np.nonzero(ids == 0)
        if rows.size == 0:
            return
        rays = np.stack([(cols - c.cx) / c.fx, (rows - c.cy) / c.fy, np.ones(rows.size)], axis=1)
        image[rows, cols] = self.backdrop.sample(rays @ rot_wc.T, 1.0 / c.fx)
