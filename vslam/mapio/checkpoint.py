"""Map checkpoints written beside tracking: the owner thread takes the copy, a writer thread writes the files.

:meth:`CheckpointWriter.submit` is called on the map owner's thread with a :class:`~vslam.mapio.model.MapCopy`
(:func:`~vslam.mapio.model.take_map`, the only work done there); the writer thread assembles the arrays and saves
them with :func:`~vslam.mapio.files.save_map`. A checkpoint submitted while the previous one is still being
written is skipped and counted (:attr:`CheckpointWriter.skipped`): the next one will carry its changes.
"""

from __future__ import annotations

import logging
import threading
import time
from pathlib import Path

from vslam.errors import InputError
from vslam.mapio.files import save_map
from vslam.mapio.model import MapCopy

log = logging.getLogger(__name__)


class CheckpointWriter:
    """One writer thread saving map copies into ``directory``, one at a time (see the module docstring)."""

    def __init__(self, directory: str | Path) -> None:
        self.directory = Path(directory)
        self.written = 0
        """Checkpoints written."""
        self.skipped = 0
        """Checkpoints skipped because the previous one was still being written."""
        self.write_s: list[float] = []
        """Wall time of each write (assemble + files), seconds."""
        self.error: str | None = None
        """The last write error, if any (a failed checkpoint does not stop the run)."""
        self._cond = threading.Condition()
        self._pending: MapCopy | None = None
        self._busy = False
        self._closed = False
        self._thread = threading.Thread(target=self._loop, name="vslam-map-writer", daemon=True)
        self._thread.start()

    def submit(self, copy: MapCopy) -> bool:
        """Hand a copy to the writer; ``False`` (and counted as skipped) when it is still writing one."""
        with self._cond:
            if self._busy or self._pending is not None:
                self.skipped += 1
                return False
            self._pending = copy
            self._cond.notify_all()
            return True

    def wait_idle(self, timeout: float | None = None) -> bool:
        """Wait until nothing is pending or being written; ``False`` on timeout."""
        with self._cond:
            return self._cond.wait_for(lambda: not self._busy and self._pending is None, timeout)

    def close(self) -> None:
        """Finish the write in progress (and a pending one), then stop the thread."""
        with self._cond:
            self._closed = True
            self._cond.notify_all()
        self._thread.join()

    def _loop(self) -> None:
        while True:
            with self._cond:
                self._cond.wait_for(lambda: self._pending is not None or self._closed)
                if self._pending is None:
                    return
                copy, self._pending, self._busy = self._pending, None, True
            start = time.perf_counter()
            try:
                save_map(copy, self.directory)
                self.written += 1
                self.write_s.append(time.perf_counter() - start)
            except InputError as exc:
                self.error = str(exc)
                log.warning("checkpoint not written: %s", exc)
            finally:
                with self._cond:
                    self._busy = False
                    self._cond.notify_all()
