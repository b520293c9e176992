"""``vslam view``: a saved map in the browser, with a keyframe slider replaying its growth.

At slider position ``k`` the keyframes up to the ``k``-th (in id order) are drawn, and the landmarks whose first
observing keyframe is among them (:meth:`~vslam.mapio.model.SavedMap.point_first_seen`); the trajectory is the
run's ``trajectory.tum`` when it sits beside the map (cut at the ``k``-th keyframe's time), else the keyframes'.
"""

from __future__ import annotations

import logging
from pathlib import Path
from typing import Any

import numpy as np

from vslam.mapio.model import SavedMap
from vslam.transforms import invert_pose
from vslam.viewer.scene import MapScene, ViewData

log = logging.getLogger(__name__)


class SavedMapViewer:
    """Serves one :class:`SavedMap` (see the module docstring); GUI callbacks redraw on viser's threads."""

    def __init__(self, saved: SavedMap, trajectory_centers: np.ndarray | None = None,
                 trajectory_times: np.ndarray | None = None, host: str = "127.0.0.1", port: int = 8080,
                 title: str = "vslam view") -> None:
        self.saved = saved
        self._first_seen = saved.point_first_seen()
        self._traj = trajectory_centers
        self._traj_t = trajectory_times
        self.slider: Any = None
        self.scene = MapScene(saved.camera, host, port, title=title, extra_controls=self._controls)
        self.slider.on_update(lambda _: self.show_upto(int(self.slider.value)))
        self.show_upto(saved.n_keyframes)

    @property
    def url(self) -> str:
        """The address to open in a browser."""
        return self.scene.url

    def _controls(self, gui: Any) -> None:
        n = max(self.saved.n_keyframes, 1)
        with gui.add_folder("Replay"):
            self.slider = gui.add_slider("keyframes", 1, n, 1, n)

    def show_upto(self, k: int) -> None:
        """Draw the map as it was with its first ``k`` keyframes."""
        s = self.saved
        k = int(np.clip(k, 0, s.n_keyframes))
        kf_ids = s.kf_ids[:k]
        last = int(kf_ids[-1]) if k else -1
        keep = self._first_seen <= last
        poses = s.kf_cam_from_world[:k]
        if self._traj is not None and self._traj_t is not None and k:
            centers = self._traj[self._traj_t <= s.kf_timestamps[k - 1] + 1e-9]
        else:
            centers = invert_pose(poses)[:, :3, 3] if k else np.zeros((0, 3))
        cov = s.covisibility_edges
        cov = cov[(cov[:, 0] <= last) & (cov[:, 1] <= last)] if len(cov) else cov
        self.scene.show(ViewData(
            kf_ids=kf_ids, kf_cam_from_world=poses, point_positions=s.point_positions[keep],
            point_colors=s.point_colors[keep], covisibility_edges=cov, loop_edges=s.loop_edges,
            trajectory_centers=centers, current_cam_from_world=poses[-1] if k else None,
            stats={"state": "saved map", "keyframes": f"{k} of {s.n_keyframes}",
                   "landmarks": f"{int(keep.sum())} of {s.n_landmarks}", "loops": len(s.loop_edges)}))

    def stop(self) -> None:
        """Stop the server."""
        self.scene.stop()


def trajectory_beside(map_dir: Path) -> tuple[np.ndarray, np.ndarray] | None:
    """``(centres (T, 3), times (T,))`` of the run's ``trajectory.tum`` next to ``map_dir``, or None."""
    from vslam.errors import InputError
    from vslam.trajectory.io import read_trajectory

    path = map_dir.parent / "trajectory.tum"
    if not path.is_file():
        return None
    try:
        traj = read_trajectory(path)
    except InputError as exc:
        log.warning("trajectory not shown: %s", exc)
        return None
    return traj.positions, traj.timestamps
