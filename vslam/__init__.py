"""vslam: visual graph-SLAM for camera sequences.

The Python API, imported lazily (``import vslam`` loads nothing heavy):

* :class:`vslam.Slam`: the SLAM system; ``track(image, timestamp)`` returns the state and ``cam_from_world``.
* :func:`vslam.run`: a whole run over a sequence (see :mod:`vslam.pipeline`), returning a ``RunResult``.
* :class:`vslam.Camera`: camera models and the camera YAML file.
"""

from __future__ import annotations

import importlib
from typing import TYPE_CHECKING, Any

__version__ = "0.1.0"

#: public name -> module that defines it
_LAZY: dict[str, str] = {
    "Slam": "vslam.slam.system",
    "SlamConfig": "vslam.slam.config",
    "TrackingState": "vslam.slam.system",
    "run": "vslam.pipeline",
    "RunConfig": "vslam.pipeline",
    "RunResult": "vslam.pipeline",
    "Camera": "vslam.camera",
}

__all__ = ["Camera", "RunConfig", "RunResult", "Slam", "SlamConfig", "TrackingState", "__version__", "run"]

if TYPE_CHECKING:
    from vslam.camera import Camera
    from vslam.pipeline import RunConfig, RunResult, run
    from vslam.slam.config import SlamConfig
    from vslam.slam.system import Slam, TrackingState


def __getattr__(name: str) -> Any:
    module = _LAZY.get(name)
    if module is None:
        raise AttributeError(f"module 'vslam' has no attribute {name!r}")
    return getattr(importlib.import_module(module), name)


def __dir__() -> list[str]:
    return sorted(set(globals()) | set(_LAZY))
