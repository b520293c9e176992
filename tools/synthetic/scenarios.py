"""The stress scenarios: their settings, and the assembly of camera, trajectory, world and renderer.

=================  =========  ======  ======  =================================================================
scenario           size       rate    frames  what
=================  =========  ======  ======  =================================================================
``car_turn``       1241x376   10 Hz   200     street: ~6 m/s, a 90-degree left turn at 3.3-3.8 deg/frame, then
                                              acceleration to 8 m/s; facades, parked cars, poles
``desk_plane``     752x480    30 Hz   300     hand-held over a desk (mostly one plane), 1.1-1.9 cm/frame, slow
                                              yaw, radial distortion k1 = -0.3, k2 = 0.1
``highway``        1241x376   10 Hz   60      25 m/s, most of the view far away (terrain, distant buildings),
                                              sparse roadside objects, strong forward flow
``walk_rotation``  640x480    30 Hz   240     walk in a courtyard, stop, turn 40-50 degrees on the spot (centre
                                              fixed), walk on
``shake``          640x480    30 Hz   200     the courtyard walk with a fast shake: 10 frames at 3x the motion,
                                              motion blur
``room_loop``      640x480    30 Hz   420     a furnished room circled twice, looking forward and outward
=================  =========  ======  ======  =================================================================

Every scenario is seeded: the same seed gives the same trajectory, world, textures, noise and files. The *small*
version of a scenario (:meth:`ScenarioSettings.small`) is a window of 24-40 of its frames, containing the motion
it claims, at a quarter of the resolution: the same trajectory and world, for tests.
"""

from __future__ import annotations

import logging
import zlib
from collections.abc import Callable
from dataclasses import dataclass, replace
from pathlib import Path

import numpy as np

from vslam.camera import Camera

from . import motion as motions
from . import worlds
from .render import Backdrop, Face, Render, Renderer, Texture
from .textures import MosaicSettings, PhotoBank

log = logging.getLogger(__name__)

_KITTI_LIKE = Camera(1241, 376, 718.856, 718.856, 607.1928, 185.2157, fps=10.0)
_EUROC_LIKE = Camera(752, 480, 458.654, 457.296, 367.215, 248.375, (-0.3, 0.1, 0.0, 0.0, 0.0), fps=30.0)
_TUM_LIKE = Camera(640, 480, 525.0, 525.0, 319.5, 239.5, fps=30.0)


@dataclass(frozen=True)
class ScenarioSettings:
    """Everything that defines one scenario besides its seed-driven content."""

    name: str
    """Folder and suite-entry name."""
    camera: Camera
    """The camera of the images (written as ``camera.yaml``); its ``fps`` is the frame rate."""
    frames: int
    """Number of frames of the full scenario."""
    noise_sigma: float = 2.0
    """Standard deviation of the Gaussian sensor noise, gray levels (0: none)."""
    blur_samples: int = 1
    """Sub-frame renders averaged per frame for motion blur (1: none; odd, so that the middle one is at the
    frame's timestamp)."""
    exposure: float = 0.0
    """Exposure time, seconds: the sub-frames span ``[t - exposure / 2, t + exposure / 2]``."""
    supersample: int = 1
    """Render samples per pixel along each axis (anti-aliasing of face edges; textures are mip-mapped anyway).
    2 looks better and costs ~3x the time."""
    near: float = 0.1
    """Near clipping plane, metres."""
    textures: int = 8
    """Number of texture mosaics of the world."""
    first: int = 0
    """First frame of the full scenario written (the small version is a window)."""
    small_first: int = 0
    """First frame of the small version's window."""
    small_frames: int = 30
    """Frames of the small version."""
    small_scale: float = 0.25
    """Image scale of the small version."""

    @property
    def fps(self) -> float:
        """Frames per second."""
        assert self.camera.fps is not None
        return float(self.camera.fps)

    def small(self) -> ScenarioSettings:
        """The small version: the window of ``small_frames`` frames at ``small_scale``, no supersampling."""
        return replace(
            self,
            camera=self.camera.scaled(self.small_scale),
            first=self.small_first,
            frames=self.small_first + self.small_frames,
            supersample=1,
        )


#: the scenarios: settings, trajectory, world (from the rng, the texture count and the trajectory)
WorldFn = Callable[[np.random.Generator, int, motions.Motion], list[Face]]
MotionFn = Callable[[np.random.Generator, int, float], motions.Motion]


def _path_xy(m: motions.Motion) -> np.ndarray:
    return m.track.positions[:, :2]


def _street(rng: np.random.Generator, n: int, m: motions.Motion) -> list[Face]:
    """The street world placed around the car's turn: the crossing's centre is 2 m left of the car's lane
    before the turn and 2 m left of it after."""
    p, yaw = m.track.positions, m.track.angles[:, 0]
    before = p[yaw < 1e-9]
    after = p[yaw >= yaw.max() - 1e-9]  # the heading is constant after the turn
    corner = (float(after[0, 0]) - 2.0, float(before[0, 1]) + 2.0)
    return worlds.street(rng, n, corner, _path_xy(m)[:: motions.OVERSAMPLE])


SCENARIOS: dict[str, tuple[ScenarioSettings, MotionFn, WorldFn]] = {
    "car_turn": (
        ScenarioSettings("car_turn", _KITTI_LIKE, 200, noise_sigma=1.5, small_first=56, small_frames=30),
        motions.car_turn,
        _street,
    ),
    "desk_plane": (
        ScenarioSettings("desk_plane", _EUROC_LIKE, 300, near=0.01, small_frames=30),
        motions.desk,
        lambda rng, n, m: worlds.desk(rng, n),
    ),
    "highway": (
        ScenarioSettings("highway", _KITTI_LIKE, 60, noise_sigma=1.5, small_frames=24),
        motions.highway,
        lambda rng, n, m: worlds.highway(rng, n, float(m.track.positions[-1, 0])),
    ),
    "walk_rotation": (
        ScenarioSettings("walk_rotation", _TUM_LIKE, 240, small_first=100, small_frames=30),
        motions.walk_rotation,
        lambda rng, n, m: worlds.courtyard(rng, n, _path_xy(m)[:: motions.OVERSAMPLE]),
    ),
    "shake": (
        ScenarioSettings("shake", _TUM_LIKE, 200, blur_samples=3, exposure=0.012, small_first=95, small_frames=30),
        motions.shake,
        lambda rng, n, m: worlds.courtyard(rng, n, _path_xy(m)[:: motions.OVERSAMPLE]),
    ),
    "room_loop": (
        ScenarioSettings("room_loop", _TUM_LIKE, 420, near=0.05, small_frames=30),
        motions.room_loop,
        lambda rng, n, m: worlds.room(rng, n),
    ),
}


def _rng(seed: int, name: str, stream: int, *more: int) -> np.random.Generator:
    """An independent seeded generator per (seed, scenario, purpose[, frame])."""
    return np.random.default_rng([seed, zlib.crc32(name.encode()), stream, *more])


class Scenario:
    """A built scenario: its camera, trajectory, world and renderer; frames are rendered on request."""

    def __init__(self, settings: ScenarioSettings, seed: int, data_root: Path, full_frames: int) -> None:
        self.settings: ScenarioSettings = settings
        """The scenario's settings (the small version's, for a small one)."""
        self.seed: int = seed
        """The seed of all its random content."""
        _, motion_fn, world_fn = SCENARIOS[settings.name]
        self.motion: motions.Motion = motion_fn(_rng(seed, settings.name, 0), full_frames, settings.fps)
        """The trajectory of the full scenario (a small version uses a window of it)."""
        bank = PhotoBank(data_root, _rng(seed, settings.name, 1), MosaicSettings())
        tex_rng = _rng(seed, settings.name, 2)
        textures = [Texture.from_image(bank.mosaic(tex_rng, 1024, 1024)) for _ in range(settings.textures)]
        backdrop = Backdrop(Texture.from_image(bank.mosaic(tex_rng, 2048, 1024)))
        faces = world_fn(_rng(seed, settings.name, 3), settings.textures, self.motion)
        self.renderer: Renderer = Renderer(
            faces, textures, backdrop, settings.camera, settings.supersample, settings.near
        )
        """Renders the world for the scenario's camera."""
        log.info("%s: %d faces, %d frames", settings.name, len(faces), len(self.indices))

    @property
    def indices(self) -> range:
        """The frame numbers written (of the full scenario's numbering)."""
        return range(self.settings.first, self.settings.frames)

    def timestamp(self, i: int) -> float:
        """Time of frame ``i``, seconds (rounded to microseconds, as written to the files)."""
        return round(i / self.settings.fps, 6)

    def world_from_cam(self, i: int) -> np.ndarray:
        """The ground-truth ``(4, 4)`` pose of frame ``i``."""
        return self.motion.track.world_from_cam(self.timestamp(i))

    def render(self, i: int) -> tuple[np.ndarray, Render]:
        """Frame ``i``: the ``(H, W)`` uint8 image with blur and noise, and the noiseless render at its
        timestamp (face ids)."""
        s = self.settings
        t = self.timestamp(i)
        if s.blur_samples > 1:  # an odd count: the middle sub-frame is the frame's own pose
            offsets = ((np.arange(s.blur_samples) + 0.5) / s.blur_samples - 0.5) * s.exposure
            subs = [
                self.renderer.render(self.world_from_cam(i) if dt == 0 else self.motion.track.world_from_cam(t + dt))
                for dt in offsets
            ]
            centre = subs[s.blur_samples // 2]
            image = np.mean([r.image for r in subs], axis=0)
        else:
            centre = self.renderer.render(self.world_from_cam(i))
            image = centre.image
        if s.noise_sigma > 0:
            image = image + _rng(self.seed, s.name, 4, i).normal(0.0, s.noise_sigma, image.shape)
        return np.clip(np.rint(image), 0, 255).astype(np.uint8), centre


def build(
    name: str,
    seed: int = 0,
    small: bool = False,
    data_root: Path | None = None,
    supersample: int | None = None,
    scale: float | None = None,
) -> Scenario:
    """The scenario ``name`` (a key of :data:`SCENARIOS`), full or small, with textures from ``data_root``
    (default: ``../shared/data`` beside the repository); ``supersample`` overrides the settings' one; ``scale``
    renders every frame of the full scenario at that image scale (e.g. 0.5: the whole room loop for a test)."""
    if name not in SCENARIOS:
        raise KeyError(f"unknown scenario {name!r} (known: {', '.join(SCENARIOS)})")
    settings = SCENARIOS[name][0]
    root = data_root if data_root is not None else Path(__file__).resolve().parents[3] / "shared" / "data"
    chosen = settings.small() if small else settings
    if scale is not None:
        chosen = replace(chosen, camera=chosen.camera.scaled(scale), supersample=1)
    if supersample is not None:
        chosen = replace(chosen, supersample=int(supersample))
    return Scenario(chosen, seed, root, settings.frames)
