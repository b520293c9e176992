"""Map files: save a map folder atomically, load and check one, rebuild a :class:`~vslam.slam.map.Map` from it,
and export it to other tools (``docs/viewer.md``)."""

from vslam.mapio.checkpoint import CheckpointWriter
from vslam.mapio.files import find_map_dir, load_map, save_map
from vslam.mapio.model import FORMAT_VERSION, MapCopy, SavedMap, take_map

__all__ = ["FORMAT_VERSION", "CheckpointWriter", "MapCopy", "SavedMap", "find_map_dir", "load_map", "save_map",
           "take_map"]
