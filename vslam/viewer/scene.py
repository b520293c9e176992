"""The viewer's scene: what is drawn (:class:`ViewData`) and the viser server with its layers and controls
(:class:`MapScene`). Only the viewer thread calls :class:`MapScene` methods; each update is one
``server.atomic()`` batch.

Layers (scene nodes): ``/landmarks`` (point cloud: image colour or colour by height), ``/keyframes`` (frustums as
line segments), ``/current`` (the latest camera, highlighted), ``/trajectory``, ``/covisibility``, ``/loops``.
The world frame is the first keyframe's camera (OpenCV axes: y down), so the scene's up direction is ``-y``.
"""

from __future__ import annotations

import contextlib
import io
import logging
import socket
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any

import numpy as np

from vslam.camera import Camera
from vslam.transforms import invert_pose, matrix_to_quat_xyzw, xyzw_to_wxyz

if TYPE_CHECKING:
    import viser

log = logging.getLogger(__name__)

LAYERS: tuple[str, ...] = ("landmarks", "keyframes", "current", "trajectory", "covisibility", "loops")
#: colours (RGB) of the layers
KEYFRAME_RGB = (40, 90, 220)
CURRENT_RGB = (230, 40, 40)
TRAJECTORY_RGB = (20, 160, 60)
COVIS_RGB = (150, 150, 150)
LOOP_RGB = (230, 140, 0)


@dataclass(frozen=True, eq=False)
class ViewData:
    """What the viewer draws at one moment (world frame; poses ``cam_from_world``)."""

    kf_ids: np.ndarray
    """``(K,)`` keyframe ids."""
    kf_cam_from_world: np.ndarray
    """``(K, 4, 4)`` keyframe poses."""
    point_positions: np.ndarray
    """``(P, 3)`` landmark positions."""
    point_colors: np.ndarray
    """``(P, 3)`` uint8 RGB colours."""
    covisibility_edges: np.ndarray
    """``(E, 2)`` keyframe id pairs."""
    loop_edges: np.ndarray
    """``(L, 2)`` keyframe id pairs."""
    trajectory_centers: np.ndarray
    """``(T, 3)`` camera centres along the trajectory."""
    current_cam_from_world: np.ndarray | None = None
    """``(4, 4)`` the latest camera, or None (then the newest keyframe is highlighted)."""
    image: np.ndarray | None = None
    """``(H, W)`` gray or ``(H, W, 3)`` RGB current image, or None."""
    stats: dict[str, Any] = field(default_factory=dict)
    """Panel lines: name -> value (state, fps, keyframes, landmarks, loops, ...)."""
    map_version: int | None = None
    """The map version drawn (``MapSnapshot.version``): when it equals the one drawn last, only the current
    camera, the trajectory, the image and the panel are sent again. None: always draw everything."""


def free_port(host: str, port: int, tries: int = 50) -> int:
    """``port`` when it can be bound on ``host``, else the next free one."""
    for p in range(port, port + tries):
        with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
            try:
                s.bind((host, p))
            except OSError:
                continue
            return p
    raise OSError(f"no free port in {port}-{port + tries - 1}")


def frustum_segments(cam_from_world: np.ndarray, camera: Camera, scale: float) -> np.ndarray:
    """``(8 K, 2, 3)`` line segments of ``K`` camera frustums (apex to 4 corners, and the image rectangle)."""
    poses = np.asarray(cam_from_world).reshape(-1, 4, 4)
    w, h = camera.width, camera.height
    corners = np.array([[0, 0], [w, 0], [w, h], [0, h]], dtype=float)
    rays = np.column_stack([(corners[:, 0] - camera.cx) / camera.fx, (corners[:, 1] - camera.cy) / camera.fy,
                            np.ones(4)]) * scale
    world_from_cam = invert_pose(poses)
    apex = world_from_cam[:, :3, 3]  # (K, 3)
    pts = np.einsum("kij,cj->kci", world_from_cam[:, :3, :3], rays) + apex[:, None, :]  # (K, 4, 3)
    seg = np.zeros((len(poses), 8, 2, 3))
    seg[:, :4, 0] = apex[:, None, :]
    seg[:, :4, 1] = pts
    seg[:, 4:, 0] = pts
    seg[:, 4:, 1] = np.roll(pts, -1, axis=1)
    return seg.reshape(-1, 2, 3)


def height_colors(positions: np.ndarray) -> np.ndarray:
    """``(P, 3)`` uint8 colours by height (``-y``, the world's up), blue low to red high (5-95 % range)."""
    if len(positions) == 0:
        return np.zeros((0, 3), np.uint8)
    hgt = -positions[:, 1]
    lo, hi = np.percentile(hgt, [5, 95])
    t = np.clip((hgt - lo) / max(hi - lo, 1e-9), 0, 1)
    return np.column_stack([255 * t, 255 * (1 - np.abs(2 * t - 1)), 255 * (1 - t)]).astype(np.uint8)


def overlay_features(image: np.ndarray, camera: Camera, cam_from_world: np.ndarray | None,
                     points: np.ndarray, max_width: int = 480) -> np.ndarray:
    """The image as ``(h, w, 3)`` uint8 RGB, downscaled to ``max_width``, with the landmarks that project into it
    from ``cam_from_world`` marked (the features tracked against the map)."""
    import cv2

    rgb = cv2.cvtColor(image, cv2.COLOR_GRAY2RGB) if image.ndim == 2 else np.ascontiguousarray(image[..., :3])
    f = min(1.0, max_width / rgb.shape[1])
    if cam_from_world is not None and len(points):
        cam = points @ cam_from_world[:3, :3].T + cam_from_world[:3, 3]
        front = cam[:, 2] > 1e-6
        px = camera.project(cam[front])
        ok = camera.in_image(px)
        for x, y in px[ok].tolist():
            cv2.circle(rgb, (int(x), int(y)), 3, (0, 255, 0), 1)
    if f < 1.0:
        rgb = cv2.resize(rgb, (int(rgb.shape[1] * f), int(rgb.shape[0] * f)), interpolation=cv2.INTER_AREA)
    return rgb


def _wxyz(world_from_cam: np.ndarray) -> np.ndarray:
    return xyzw_to_wxyz(matrix_to_quat_xyzw(world_from_cam[:3, :3]))


class MapScene:
    """A viser server showing :class:`ViewData` with layer toggles, point size, colour mode and follow camera.

    ``extra_controls`` (called with the server's GUI API once, before the layer controls) lets the live and the
    saved-map viewers add their own (pause / step, the keyframe slider).
    """

    def __init__(self, camera: Camera, host: str = "127.0.0.1", port: int = 8080, title: str = "vslam",
                 extra_controls: Any = None) -> None:
        import viser

        self.camera = camera
        self.port = free_port(host, port)
        self.host = host
        with contextlib.redirect_stdout(io.StringIO()):  # viser prints a banner; the callers print the URL
            self.server: viser.ViserServer = viser.ViserServer(host=host, port=self.port, label=title,
                                                               verbose=False)
        self.port = int(self.server.get_port())
        log.info("viewer serving on %s", self.url)
        self.server.scene.set_up_direction("-y")
        self._data: ViewData | None = None
        self._scale = 0.1
        gui = self.server.gui
        self.panel = gui.add_markdown("**state** starting")
        if extra_controls is not None:
            extra_controls(gui)
        with gui.add_folder("Display"):
            self.point_size = gui.add_slider("point size", 0.001, 0.05, 0.001, 0.01)
            self.color_mode = gui.add_dropdown("colour", ("image", "height"), initial_value="image")
            self.follow = gui.add_checkbox("follow camera", False)
            self.show_features = gui.add_checkbox("tracked features", True)
        with gui.add_folder("Layers"):
            self.layer_boxes = {name: gui.add_checkbox(name, name != "covisibility") for name in LAYERS}
        self.image = gui.add_image(np.zeros((48, 64, 3), np.uint8), label="current image")
        self._handles: dict[str, Any] = {}
        self._framed = False
        self._drawn_version: int | None = None
        for box in self.layer_boxes.values():
            box.on_update(lambda _: self.redraw())
        self.point_size.on_update(lambda _: self._set_point_size())
        self.color_mode.on_update(lambda _: self.redraw())

    @property
    def url(self) -> str:
        """The address to open in a browser."""
        return f"http://{self.host}:{self.port}"

    def _set_point_size(self) -> None:
        h = self._handles.get("landmarks")
        if h is not None:
            h.point_size = float(self.point_size.value)

    def show(self, data: ViewData) -> None:
        """Draw ``data`` (replacing what was drawn)."""
        self._data = data
        self._redraw(force=False)

    def redraw(self) -> None:
        """Draw the last :class:`ViewData` again with the current controls."""
        self._redraw(force=True)

    def _redraw(self, force: bool) -> None:
        data = self._data
        if data is None:
            return
        with self.server.atomic():
            self._draw(data, force)

    def _draw(self, d: ViewData, force: bool = True) -> None:
        on = {name: bool(box.value) for name, box in self.layer_boxes.items()}
        centers = invert_pose(d.kf_cam_from_world)[:, :3, 3] if len(d.kf_ids) else np.zeros((0, 3))
        map_changed = force or d.map_version is None or d.map_version != self._drawn_version
        self._drawn_version = d.map_version
        if map_changed:
            self._draw_map(d, on, centers)
        current = d.current_cam_from_world
        if current is None and len(d.kf_ids):
            current = d.kf_cam_from_world[-1]
        self._draw_current(d, on, centers, current)

    def _draw_map(self, d: ViewData, on: dict[str, bool], centers: np.ndarray) -> None:
        scene = self.server.scene
        if len(centers) > 1:
            self._scale = float(0.05 * np.linalg.norm(np.ptp(centers, axis=0)) + 1e-3)
        colors = d.point_colors if self.color_mode.value == "image" else height_colors(d.point_positions)
        if len(d.point_positions):
            self._handles["landmarks"] = scene.add_point_cloud(
                "/landmarks", d.point_positions.astype(np.float32), colors, point_size=float(self.point_size.value),
                point_shape="circle", visible=on["landmarks"])
        if len(d.kf_ids):
            scene.add_line_segments("/keyframes", frustum_segments(d.kf_cam_from_world, self.camera, self._scale),
                                    KEYFRAME_RGB, thickness=2.0, thickness_units="screen", visible=on["keyframes"])
        for name, edges, rgb in (("covisibility", d.covisibility_edges, COVIS_RGB),
                                 ("loops", d.loop_edges, LOOP_RGB)):
            seg = _edge_segments(edges, d.kf_ids, centers)
            if len(seg):
                scene.add_line_segments(f"/{name}", seg, rgb, thickness=1.0, thickness_units="screen",
                                        visible=on[name])
            elif f"/{name}" not in self._handles:  # an empty layer still shows up in the scene tree
                self._handles[f"/{name}"] = scene.add_frame(f"/{name}", show_axes=False, visible=on[name])
        if not self._framed and len(d.point_positions) and len(centers):
            self._framed = True
            target = np.median(d.point_positions, axis=0)
            eye = centers[0] + (centers[0] - target) * 1.5 - np.array([0.0, 0.5, 0.0]) * np.linalg.norm(
                centers[0] - target)
            self.server.initial_camera.position = tuple(float(v) for v in eye)
            self.server.initial_camera.look_at = tuple(float(v) for v in target)

    def _draw_current(self, d: ViewData, on: dict[str, bool], centers: np.ndarray,
                      current: np.ndarray | None) -> None:
        scene = self.server.scene
        if current is not None:
            world_from_cam = invert_pose(current)
            scene.add_camera_frustum("/current", fov=2 * np.arctan2(self.camera.height / 2, self.camera.fy),
                                     aspect=self.camera.width / self.camera.height, scale=2 * self._scale,
                                     color=CURRENT_RGB, wxyz=_wxyz(world_from_cam),
                                     position=world_from_cam[:3, 3], visible=on["current"])
            if self.follow.value:
                self._follow(world_from_cam)
        t = d.trajectory_centers
        if len(t) > 1:
            scene.add_line_segments("/trajectory", np.stack([t[:-1], t[1:]], axis=1), TRAJECTORY_RGB,
                                    thickness=2.0, thickness_units="screen", visible=on["trajectory"])
        self.image.visible = d.image is not None
        if d.image is not None:
            pts = d.point_positions if self.show_features.value else np.zeros((0, 3))
            self.image.image = overlay_features(d.image, self.camera, current, pts)
        self.panel.content = "  \n".join(f"**{k}** {v}" for k, v in d.stats.items())

    def _follow(self, world_from_cam: np.ndarray) -> None:
        behind = world_from_cam[:3, :3] @ np.array([0.0, -1.0, -4.0]) * self._scale + world_from_cam[:3, 3]
        ahead = world_from_cam[:3, :3] @ np.array([0.0, 0.0, 4.0]) * self._scale + world_from_cam[:3, 3]
        for client in self.server.get_clients().values():
            client.camera.position = tuple(behind)
            client.camera.look_at = tuple(ahead)

    def stop(self) -> None:
        """Stop the server."""
        self.server.stop()


def _edge_segments(edges: np.ndarray, kf_ids: np.ndarray, centers: np.ndarray) -> np.ndarray:
    """``(E', 2, 3)`` segments between the centres of edge ends that are both among ``kf_ids``."""
    edges = np.asarray(edges, dtype=np.int64).reshape(-1, 2)
    if len(edges) == 0 or len(kf_ids) == 0:
        return np.zeros((0, 2, 3))
    ia = np.searchsorted(kf_ids, edges[:, 0]).clip(0, len(kf_ids) - 1)
    ib = np.searchsorted(kf_ids, edges[:, 1]).clip(0, len(kf_ids) - 1)
    ok = (kf_ids[ia] == edges[:, 0]) & (kf_ids[ib] == edges[:, 1])
    return np.stack([centers[ia[ok]], centers[ib[ok]]], axis=1)
