"""The live viewer of ``vslam run --viewer``: the tracking thread hands over map snapshots, the viewer thread
draws them.

The run loop calls :meth:`LiveViewer.due` after each frame and, when it says so (at most every
:attr:`LiveViewer.interval_s`), takes ``Slam.snapshot()`` and calls :meth:`LiveViewer.publish`: a one-slot
handoff where the latest snapshot wins (an older one not yet drawn is dropped). Everything else (building
:class:`~vslam.viewer.scene.ViewData`, drawing the image overlay, all viser calls) happens on the viewer thread.
:meth:`LiveViewer.gate` is where the run loop waits while the viewer is paused (the pause / step buttons).
"""

from __future__ import annotations

import logging
import threading
import time
from typing import TYPE_CHECKING, Any

import numpy as np

from vslam.camera import Camera
from vslam.transforms import invert_pose
from vslam.viewer.scene import MapScene, ViewData

if TYPE_CHECKING:
    from vslam.slam.snapshot import MapSnapshot

log = logging.getLogger(__name__)


UPDATE_INTERVAL_S = 0.2
"""Default shortest time between two snapshots the run loop hands to the viewer, seconds (5 updates a second)."""


class LiveViewer:
    """A viser server drawing the latest published snapshot on its own thread (see the module docstring)."""

    def __init__(self, camera: Camera, host: str = "127.0.0.1", port: int = 8080,
                 interval_s: float = UPDATE_INTERVAL_S) -> None:
        self.interval_s = interval_s
        """Shortest time between two snapshots taken by the run loop, seconds."""
        self.published = 0
        """Snapshots handed over."""
        self.drawn = 0
        """Snapshots drawn (the others were superseded first)."""
        self.cpu_s = 0.0
        """CPU time of the viewer thread building and sending the updates, seconds."""
        self._cond = threading.Condition()
        self._slot: tuple[MapSnapshot, np.ndarray | None, dict[str, Any]] | None = None
        self._closed = False
        self._last_publish = -np.inf
        self._paused = False
        self._steps = 0
        self._centers: list[np.ndarray] = []
        self.scene = MapScene(camera, host, port, title="vslam run", extra_controls=self._controls)
        self._thread = threading.Thread(target=self._loop, name="vslam-viewer", daemon=True)
        self._thread.start()

    @property
    def url(self) -> str:
        """The address to open in a browser."""
        return self.scene.url

    def _controls(self, gui: Any) -> None:
        with gui.add_folder("Run"):
            pause = gui.add_button("pause / resume")
            step = gui.add_button("step")
        pause.on_click(lambda _: self.toggle_pause())
        step.on_click(lambda _: self.step())

    # ------------------------------------------------------------ run loop side
    def due(self) -> bool:
        """Whether the run loop should take a snapshot now (rate limit)."""
        return time.perf_counter() - self._last_publish >= self.interval_s

    def publish(self, snapshot: MapSnapshot, image: np.ndarray | None = None, **stats: Any) -> None:
        """Hand over a snapshot (and the current image, never written afterwards) to the viewer thread."""
        self._last_publish = time.perf_counter()
        with self._cond:
            self._slot = (snapshot, image, stats)
            self.published += 1
            self._cond.notify_all()

    def gate(self, should_stop: Any = None) -> None:
        """Return at once unless paused; while paused, wait for resume or a step (or ``should_stop()``)."""
        with self._cond:
            while self._paused and self._steps == 0 and not self._closed:
                if should_stop is not None and should_stop():
                    return
                self._cond.wait(0.1)
            if self._paused and self._steps:
                self._steps -= 1

    def wait_for_browser(self) -> None:
        """Block until a browser is connected (at once if one is): viser counts a client once its page has sent
        its first camera, i.e. once it has drawn. Ctrl-C interrupts the wait (``KeyboardInterrupt``)."""
        while not self.scene.server.get_clients():
            time.sleep(0.05)

    def toggle_pause(self) -> None:
        """Pause or resume the run."""
        with self._cond:
            self._paused = not self._paused
            self._cond.notify_all()

    def step(self) -> None:
        """While paused: let one frame through."""
        with self._cond:
            self._steps += 1
            self._cond.notify_all()

    # ------------------------------------------------------------ viewer side
    def _loop(self) -> None:
        while True:
            with self._cond:
                self._cond.wait_for(lambda: self._slot is not None or self._closed)
                if self._slot is None:
                    return
                item, self._slot = self._slot, None
            start = time.thread_time()
            try:
                self.scene.show(self._view_data(*item))
                self.drawn += 1
                self.cpu_s += time.thread_time() - start
            except Exception:  # the viewer must never stop the run
                log.exception("viewer update failed")

    def _view_data(self, snap: MapSnapshot, image: np.ndarray | None, stats: dict[str, Any]) -> ViewData:
        current = snap.current_cam_from_world
        if current is not None:
            c = invert_pose(current)[:3, 3]
            if not self._centers or not np.allclose(self._centers[-1], c):
                self._centers.append(c)
        if self._paused:
            stats = {**stats, "state": f"{stats.get('state', '')} (paused)"}
        stats = {**stats, "keyframes": len(snap.kf_ids), "landmarks": len(snap.point_ids),
                 "loops": stats.get("loops", 0)}
        return ViewData(
            kf_ids=snap.kf_ids, kf_cam_from_world=snap.kf_cam_from_world, point_positions=snap.point_positions,
            point_colors=snap.point_colors, covisibility_edges=snap.covisibility_edges,
            loop_edges=snap.loop_edges,
            trajectory_centers=np.array(self._centers).reshape(-1, 3), current_cam_from_world=current,
            image=image, stats=stats, map_version=snap.version)

    def close_updates(self) -> None:
        """Draw what is pending and stop the viewer thread (the server stays up: :meth:`serve_until_interrupt`)."""
        with self._cond:
            self._closed = True
            self._cond.notify_all()
        self._thread.join()
        log.info("viewer: %d snapshots published, %d drawn, %.2f s CPU in the viewer thread", self.published,
                 self.drawn, self.cpu_s)

    def show_final(self, data: ViewData) -> None:
        """Draw the finished map (after :meth:`close_updates`; on the calling thread)."""
        self.scene.show(data)

    def serve_until_interrupt(self, announce: str | None = None) -> None:
        """Keep the server up until Ctrl-C, then stop it. ``announce`` is printed once Ctrl-C is caught here (a
        Ctrl-C right after the line then stops the viewer, never the command)."""
        try:
            if announce is not None:
                print(announce, flush=True)
            while True:
                time.sleep(0.5)
        except KeyboardInterrupt:
            pass
        finally:
            self.stop()

    def stop(self) -> None:
        """Stop the viewer thread and the server."""
        if self._thread.is_alive():
            self.close_updates()
        self.scene.stop()
