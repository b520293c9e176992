"""Exports of a saved map to other tools: PLY point cloud, COLMAP model (pycolmap), nerfstudio ``transforms.json``,
TUM and KITTI trajectories."""

from __future__ import annotations

import json
import logging
from pathlib import Path

import numpy as np

from vslam.camera import Camera
from vslam.errors import InputError
from vslam.mapio.model import SavedMap
from vslam.outputs import write_text
from vslam.trajectory.io import Trajectory, write_trajectory
from vslam.transforms import invert_pose

log = logging.getLogger(__name__)

#: OpenCV camera axes (x right, y down, z forward) -> OpenGL / nerfstudio (x right, y up, z backward)
OPENCV_TO_OPENGL = np.diag([1.0, -1.0, -1.0, 1.0])


def write_ply_points(path: str | Path, points: np.ndarray, colors: np.ndarray, binary: bool = True) -> None:
    """Points ``(P, 3)`` with ``(P, 3)`` uint8 RGB colours as a PLY file (binary little-endian or ascii)."""
    from vslam.outputs import write_ply

    path = Path(path)
    if binary:
        write_ply(path, points, colors)
        return
    rgb = np.clip(np.asarray(colors).reshape(-1, 3), 0, 255).astype(np.uint8)
    xyz = np.asarray(points, dtype=float).reshape(-1, 3)
    header = ["ply", "format ascii 1.0", "comment vslam landmarks (world frame)", f"element vertex {len(xyz)}",
              "property float x", "property float y", "property float z", "property uchar red",
              "property uchar green", "property uchar blue", "end_header"]
    lines = [f"{x:.7g} {y:.7g} {z:.7g} {r} {g} {b}" for (x, y, z), (r, g, b) in zip(xyz.tolist(), rgb.tolist(),
                                                                                    strict=True)]
    write_text(path, "\n".join(header + lines) + "\n")


def keyframe_trajectory(saved: SavedMap) -> Trajectory:
    """The keyframes' ``world_from_cam`` poses, in time order."""
    return Trajectory(saved.kf_timestamps.astype(float), invert_pose(saved.kf_cam_from_world).reshape(-1, 4, 4))


def write_trajectory_file(path: str | Path, trajectory: Trajectory, fmt: str) -> None:
    """A trajectory as a TUM or KITTI file (vslam's writer; KITTI loses the timestamps)."""
    path = Path(path)
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        write_trajectory(path, trajectory, fmt=fmt)  # type: ignore[arg-type]
    except OSError as exc:
        raise InputError(f"cannot write: {exc.strerror}", path=path) from None


def _warn_correction(camera: Camera, fmt: str) -> None:
    """Log that ``fmt``'s camera models cannot hold ``camera``'s correction field (the run's self-calibration,
    :mod:`vslam.slam.camera_field`), when it has one: the export has the rest of the camera."""
    if camera.correction:
        log.warning("the camera's correction field (%d coefficients, from the run's self-calibration) has no %s "
                    "camera model: exported without it, so its points are off by up to the field's size (a few "
                    "pixels)", len(camera.correction), fmt)


def image_name(saved: SavedMap, i: int) -> str:
    """The name of keyframe ``i``'s image: its file name when known, else ``kf_<id>.png``."""
    path = str(saved.kf_image_paths[i])
    return Path(path).name if path else f"kf_{int(saved.kf_ids[i]):06d}.png"


def colmap_camera_params(saved: SavedMap) -> tuple[str, list[float]]:
    """COLMAP model name and parameters of the map's camera (``PINHOLE``, ``OPENCV``, ``FULL_OPENCV`` or
    ``OPENCV_FISHEYE``)."""
    c = saved.camera
    _warn_correction(c, "COLMAP")
    d = list(c.distortion)
    base = [c.fx, c.fy, c.cx, c.cy]
    if c.model == "fisheye":
        return "OPENCV_FISHEYE", base + (d or [0.0] * 4)
    if not any(d):
        return "PINHOLE", base
    if len(d) == 4 or (len(d) == 5 and d[4] == 0.0):
        return "OPENCV", base + d[:4]
    if len(d) <= 8:
        return "FULL_OPENCV", base + (d + [0.0] * 8)[:8]
    raise InputError(f"a camera with {len(d)} distortion coefficients has no COLMAP model")


def export_colmap(saved: SavedMap, directory: str | Path, binary: bool = True) -> Path:
    """Write a COLMAP model (``cameras``, ``images``, ``points3D``, binary or text) with pycolmap.

    Every keyframe is an image with its keypoints (distorted pixels, the camera's model) as 2-D points, each
    linked to the landmark it observes; landmark ids become 3-D point ids + 1 (COLMAP ids start at 1), keyframe
    ids image ids + 1. Poses are COLMAP's ``cam_from_world`` (the same OpenCV convention as vslam's).
    """
    import pycolmap

    out = Path(directory)
    model, params = colmap_camera_params(saved)
    rec = pycolmap.Reconstruction()
    cam = pycolmap.Camera.create_from_model_name(1, model, float(saved.camera.fx), saved.camera.width,
                                                 saved.camera.height)
    cam.params = np.asarray(params, dtype=float)
    rec.add_camera_with_trivial_rig(cam)
    off = saved.kf_offsets
    for i, kf_id in enumerate(saved.kf_ids.tolist()):
        rows = slice(int(off[i]), int(off[i + 1]))
        image = pycolmap.Image(name=image_name(saved, i), keypoints=saved.kp_pixels[rows].astype(np.float64),
                               camera_id=1, image_id=kf_id + 1)
        rec.add_image_with_trivial_frame(image, _rigid(pycolmap, saved.kf_cam_from_world[i]))
    row_of = {int(p): j for j, p in enumerate(saved.point_ids.tolist())}
    order = np.argsort(saved.obs_point, kind="stable")
    obs_p, obs_k, obs_kp = saved.obs_point[order], saved.obs_kf[order], saved.obs_keypoint[order]
    starts = np.searchsorted(obs_p, saved.point_ids)
    ends = np.searchsorted(obs_p, saved.point_ids, side="right")
    for pid, s, e in zip(saved.point_ids.tolist(), starts.tolist(), ends.tolist(), strict=True):
        track = pycolmap.Track()
        for k, kp in zip(obs_k[s:e].tolist(), obs_kp[s:e].tolist(), strict=True):
            track.add_element(k + 1, kp)
        point = pycolmap.Point3D()
        j = row_of[pid]
        point.xyz = saved.point_positions[j].astype(np.float64)
        point.color = saved.point_colors[j].astype(np.uint8)
        point.track = track
        rec.add_point3D_with_id(pid + 1, point)
        for el in track.elements:
            rec.image(el.image_id).set_point3D_for_point2D(el.point2D_idx, pid + 1)
    rec.update_point_3d_errors()
    try:
        out.mkdir(parents=True, exist_ok=True)
        if binary:
            rec.write_binary(str(out))
        else:
            rec.write_text(str(out))
    except OSError as exc:
        raise InputError(f"cannot write the COLMAP model: {exc}", path=out) from None
    log.info("COLMAP model %s: %d images, %d points", out, rec.num_images(), rec.num_points3D())
    return out


def _rigid(pycolmap: object, cam_from_world: np.ndarray) -> object:
    return pycolmap.Rigid3d(np.asarray(cam_from_world[:3, :4], dtype=np.float64))  # type: ignore[attr-defined]


def nerfstudio_transforms(saved: SavedMap) -> dict[str, object]:
    """The ``transforms.json`` mapping: shared intrinsics, one frame per keyframe with its ``file_path`` (the
    image's absolute path, or ``images/<name>`` when the run did not know it) and ``transform_matrix``: the
    camera-to-world 4x4 in nerfstudio's OpenGL camera axes (``world_from_cam @ diag(1, -1, -1, 1)``)."""
    c = saved.camera
    _warn_correction(c, "nerfstudio")
    data: dict[str, object] = {"camera_model": "OPENCV_FISHEYE" if c.model == "fisheye" else "OPENCV",
                               "fl_x": c.fx, "fl_y": c.fy, "cx": c.cx, "cy": c.cy, "w": c.width, "h": c.height}
    d = list(c.distortion)
    if c.model == "fisheye" and d:
        data.update(dict(zip(("k1", "k2", "k3", "k4"), d, strict=False)))
    elif d:
        data.update(dict(zip(("k1", "k2", "p1", "p2"), d[:4], strict=False)))
        if len(d) > 4:
            data["k3"] = d[4]
    world_from_cam = invert_pose(saved.kf_cam_from_world).reshape(-1, 4, 4)
    frames = []
    for i in range(saved.n_keyframes):
        path = str(saved.kf_image_paths[i])
        frames.append({
            "file_path": str(Path(path).resolve()) if path else f"images/{image_name(saved, i)}",
            "transform_matrix": (world_from_cam[i] @ OPENCV_TO_OPENGL).tolist(),
            "colmap_im_id": int(saved.kf_ids[i]) + 1,
            "timestamp": float(saved.kf_timestamps[i]),
        })
    data["frames"] = frames
    return data


def export_nerfstudio(saved: SavedMap, directory: str | Path) -> Path:
    """Write ``DIR/transforms.json`` (:func:`nerfstudio_transforms`) and ``DIR/sparse_pc.ply``; returns the
    json's path."""
    out = Path(directory)
    path = out / "transforms.json"
    data = nerfstudio_transforms(saved)
    data["ply_file_path"] = "sparse_pc.ply"
    write_text(path, json.dumps(data, indent=2) + "\n")
    write_ply_points(out / "sparse_pc.ply", saved.point_positions, saved.point_colors)
    return path
