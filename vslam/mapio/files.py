"""Map folders: :func:`save_map` writes one atomically, :func:`load_map` reads and checks one.

A map folder (``OUT/map/``) holds

* ``map.json``: the manifest: ``format`` (``"vslam-map"``), ``version`` (:data:`FORMAT_VERSION`), the counts, and
  the sha256 of every other file (a file whose bytes changed is refused);
* ``camera.yaml``: the camera (:meth:`vslam.camera.Camera.to_dict`);
* ``config.json``: the resolved :class:`~vslam.slam.config.SlamConfig` (``dataclasses.asdict``);
* ``keyframes.npz``, ``landmarks.npz``, ``graph.npz``: the arrays of :class:`~vslam.mapio.model.SavedMap`
  (numpy ``.npz``, no pickled objects; read with ``allow_pickle=False``).

A save writes a temporary sibling folder, fsyncs its files and itself, renames the old folder to ``map.old``, the
new one to ``map``, fsyncs the parent and deletes ``map.old``: at every instant ``map`` or ``map.old`` is a
complete map, and :func:`load_map` falls back to ``map.old`` when ``map`` is missing.
"""

from __future__ import annotations

import contextlib
import hashlib
import io
import json
import logging
import os
import shutil
import zipfile
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np
import yaml

from vslam.camera import Camera
from vslam.errors import InputError
from vslam.mapio.model import FORMAT_VERSION, MapCopy, SavedMap, take_map

if TYPE_CHECKING:
    from vslam.slam.system import Slam

log = logging.getLogger(__name__)

MANIFEST = "map.json"
FORMAT_NAME = "vslam-map"
#: file -> the SavedMap fields it holds (arrays)
ARRAY_FILES: dict[str, tuple[str, ...]] = {
    "keyframes.npz": ("kf_ids", "kf_frame_index", "kf_timestamps", "kf_cam_from_world", "kf_offsets",
                      "kf_has_words", "kf_image_paths", "kp_pixels", "kp_undistorted", "kp_octaves", "kp_angles",
                      "kp_descriptors", "kp_point_ids", "kp_colors", "kp_words", "kp_nodes"),
    "landmarks.npz": ("point_ids", "point_positions", "point_descriptors", "point_colors", "point_normals",
                      "point_min_distance", "point_max_distance", "point_first_kf", "obs_point", "obs_kf",
                      "obs_keypoint"),
    "graph.npz": ("covisibility_edges", "covisibility_weights", "tree_edges", "loop_edges"),
}
CAMERA_FILE = "camera.yaml"
CONFIG_FILE = "config.json"


# ----------------------------------------------------------------------------------------------- save


def save_map(source: Slam | MapCopy | SavedMap, directory: str | Path) -> Path:
    """Write the map folder ``directory`` (e.g. ``OUT/map``) atomically; returns it.

    ``source`` is a :class:`~vslam.slam.system.Slam` (copied on the calling thread, which must be its owner),
    a :class:`MapCopy` from :func:`~vslam.mapio.model.take_map` or a :class:`SavedMap`. Raises InputError when
    the folder cannot be written.
    """
    if isinstance(source, SavedMap):
        saved = source
    elif isinstance(source, MapCopy):
        saved = source.assemble()
    else:
        saved = take_map(source).assemble()
    target = Path(directory)
    try:
        return _write_atomic(saved, target)
    except OSError as exc:
        raise InputError(f"cannot write the map: {exc.strerror or exc}", path=target) from None


def _file_bytes(saved: SavedMap) -> dict[str, bytes]:
    out: dict[str, bytes] = {}
    for name, fields in ARRAY_FILES.items():
        buf = io.BytesIO()
        np.savez(buf, **{f: np.asarray(getattr(saved, f)) for f in fields})
        out[name] = buf.getvalue()
    out[CAMERA_FILE] = yaml.safe_dump(saved.camera.to_dict(), sort_keys=False).encode("utf-8")
    out[CONFIG_FILE] = (json.dumps(saved.config, indent=1, sort_keys=True) + "\n").encode("utf-8")
    return out


def _write_atomic(saved: SavedMap, target: Path) -> Path:
    parent = target.parent
    parent.mkdir(parents=True, exist_ok=True)
    for stale in parent.glob(f".{target.name}.tmp-*"):  # a save killed half way
        shutil.rmtree(stale, ignore_errors=True)
    tmp = parent / f".{target.name}.tmp-{os.getpid()}"
    tmp.mkdir()
    files = _file_bytes(saved)
    manifest = {
        "format": FORMAT_NAME,
        "version": FORMAT_VERSION,
        "keyframes": saved.n_keyframes,
        "landmarks": saved.n_landmarks,
        "observations": len(saved.obs_point),
        "n_point_ids": saved.n_point_ids,
        "files": {name: hashlib.sha256(data).hexdigest() for name, data in files.items()},
    }
    files[MANIFEST] = (json.dumps(manifest, indent=1) + "\n").encode("utf-8")
    for name, data in files.items():
        with open(tmp / name, "wb") as f:
            f.write(data)
            f.flush()
            os.fsync(f.fileno())
    _fsync_dir(tmp)
    old = parent / f"{target.name}.old"
    if target.exists():
        if old.exists():
            shutil.rmtree(old)  # ``target`` is complete: nothing is lost
        os.replace(target, old)
    os.replace(tmp, target)
    _fsync_dir(parent)
    if old.exists():
        shutil.rmtree(old)
    log.debug("saved map %s (%d keyframes, %d landmarks)", target, saved.n_keyframes, saved.n_landmarks)
    return target


def _fsync_dir(path: Path) -> None:
    fd = os.open(path, os.O_RDONLY)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


# ----------------------------------------------------------------------------------------------- load


def find_map_dir(path: str | Path) -> Path:
    """The map folder meant by ``path``: ``path`` itself when it holds ``map.json``, else ``path/map`` (a run's
    output folder); ``map.old`` beside it when a save was interrupted between its two renames."""
    p = Path(path)
    candidates = [p, p / "map", p / "map.old"]
    if p.name == "map":
        candidates.append(p.with_name("map.old"))
    for c in candidates:
        if (c / MANIFEST).is_file():
            return c
    if not p.exists():
        raise InputError("no such map folder", path=p)
    raise InputError(f"not a map folder (no {MANIFEST} in it or in its map/ folder)", path=p)


def load_map(path: str | Path) -> SavedMap:
    """Read and check a map folder (see :func:`find_map_dir`); every problem raises a one-line InputError
    naming the file: missing, truncated, not of this format or version, or changed since it was written."""
    folder = find_map_dir(path)
    manifest = _read_manifest(folder / MANIFEST)
    sums = manifest["files"]
    data = {name: _checked_bytes(folder / name, sums.get(name)) for name in (*ARRAY_FILES, CAMERA_FILE,
                                                                             CONFIG_FILE)}
    fields: dict[str, Any] = {}
    for name, names in ARRAY_FILES.items():
        fields.update(_read_arrays(folder / name, data[name], names))
    try:
        camera_dict = yaml.safe_load(data[CAMERA_FILE].decode("utf-8"))
    except (yaml.YAMLError, UnicodeDecodeError) as exc:
        raise InputError(f"not valid YAML ({str(exc).splitlines()[0]})", path=folder / CAMERA_FILE) from None
    camera = Camera.from_dict(camera_dict, source=folder / CAMERA_FILE)
    try:
        config = json.loads(data[CONFIG_FILE].decode("utf-8"))
    except (ValueError, UnicodeDecodeError) as exc:
        raise InputError(f"not valid JSON ({exc})", path=folder / CONFIG_FILE) from None
    if not isinstance(config, dict):
        raise InputError("not a JSON object", path=folder / CONFIG_FILE)
    n_ids = manifest.get("n_point_ids")
    if not isinstance(n_ids, int):
        raise InputError("n_point_ids missing or not an integer", path=folder / MANIFEST)
    saved = SavedMap(camera=camera, config=config, n_point_ids=n_ids, **fields)
    _check_shapes(saved, folder)
    return saved


def _read_manifest(path: Path) -> dict[str, Any]:
    if not path.is_file():
        raise InputError("missing", path=path)
    try:
        manifest = json.loads(path.read_text(encoding="utf-8"))
    except (ValueError, UnicodeDecodeError) as exc:
        raise InputError(f"not valid JSON, truncated or damaged ({exc})", path=path) from None
    if not isinstance(manifest, dict) or manifest.get("format") != FORMAT_NAME:
        raise InputError(f"not a vslam map manifest (format is not '{FORMAT_NAME}')", path=path)
    version = manifest.get("version")
    if version != FORMAT_VERSION:
        raise InputError(f"map format version {version!r}; this vslam reads version {FORMAT_VERSION}", path=path)
    if not isinstance(manifest.get("files"), dict):
        raise InputError("no 'files' checksums", path=path)
    return manifest


def _checked_bytes(path: Path, expected: object) -> bytes:
    if not path.is_file():
        raise InputError("missing from the map folder", path=path)
    if not isinstance(expected, str):
        raise InputError(f"not listed in {MANIFEST}", path=path)
    data = path.read_bytes()
    if hashlib.sha256(data).hexdigest() != expected:
        raise InputError(f"sha256 differs from {MANIFEST}: the file was changed or truncated", path=path)
    return data


def _read_arrays(path: Path, data: bytes, names: tuple[str, ...]) -> dict[str, np.ndarray]:
    try:
        with np.load(io.BytesIO(data), allow_pickle=False) as npz:
            missing = [n for n in names if n not in npz.files]
            if missing:
                raise InputError(f"missing array(s) {', '.join(missing)}", path=path)
            return {n: npz[n] for n in names}
    except InputError:
        raise
    except (ValueError, OSError, EOFError, zipfile.BadZipFile) as exc:
        raise InputError(f"not a readable .npz file, truncated or damaged ({exc})", path=path) from None


def _check_shapes(s: SavedMap, folder: Path) -> None:
    k, n, p, m = len(s.kf_ids), len(s.kp_pixels), len(s.point_ids), len(s.obs_point)
    problems = []
    checks = [
        ("keyframes.npz", s.kf_cam_from_world.shape == (k, 4, 4), "kf_cam_from_world"),
        ("keyframes.npz", s.kf_offsets.shape == (k + 1,) and (k == 0 or int(s.kf_offsets[-1]) == n), "kf_offsets"),
        ("keyframes.npz", all(len(a) == k for a in (s.kf_frame_index, s.kf_timestamps, s.kf_has_words,
                                                     s.kf_image_paths)), "keyframe arrays"),
        ("keyframes.npz", all(len(a) == n for a in (s.kp_undistorted, s.kp_octaves, s.kp_angles, s.kp_descriptors,
                                                     s.kp_point_ids, s.kp_colors, s.kp_words, s.kp_nodes)),
         "keypoint arrays"),
        ("landmarks.npz", all(len(a) == p for a in (s.point_positions, s.point_descriptors, s.point_colors,
                                                     s.point_normals, s.point_min_distance, s.point_max_distance,
                                                     s.point_first_kf)), "landmark arrays"),
        ("landmarks.npz", len(s.obs_kf) == m and len(s.obs_keypoint) == m, "observation arrays"),
        ("landmarks.npz", p == 0 or int(s.point_ids.max()) < s.n_point_ids, "point_ids"),
        ("graph.npz", s.covisibility_edges.shape == (len(s.covisibility_weights), 2), "covisibility arrays"),
        ("graph.npz", s.tree_edges.ndim == 2 and s.loop_edges.ndim == 2, "tree / loop edges"),
    ]
    for name, ok, what in checks:
        if not ok:
            problems.append((name, what))
    if problems:
        name, what = problems[0]
        raise InputError(f"inconsistent shapes ({what})", path=folder / name)


def remove_map(directory: str | Path) -> None:
    """Delete a map folder and its ``.old`` sibling (tests, tools)."""
    d = Path(directory)
    for p in (d, d.with_name(d.name + ".old")):
        with contextlib.suppress(FileNotFoundError):
            shutil.rmtree(p)
