"""Rich gray textures made of real photos: mosaics of textured crops of the frames in ``../shared/data``.

Sources (used in place, never copied): TUM fr3/teddy ``rgb/`` frames, KITTI 07 ``image_0/`` frames and the
chessboard calibration images. A texture is a power-of-two mosaic of square crops; each crop is the most textured
of a few random candidates (share of its 16 x 16 blocks with a gray-level spread, so no large uniform areas), at a
random scale, randomly flipped, and the mosaic is contrast-equalised locally (CLAHE) so that corners exist
everywhere. Without the data folder a seeded procedural texture (random rectangles and multi-scale noise) is
used instead, with a warning.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

log = logging.getLogger(__name__)

#: the photo folders under the data root, the glob of their images and how many a bank draws from each
SOURCES: tuple[tuple[str, str, int], ...] = (
    ("tum_fr3_teddy/rgb", "*.png", 10),
    ("kitti_07/sequences/07/image_0", "*.png", 10),
    ("calib_opencv_stereo_9x6", "*.jpg", 1),
    ("calib_stereo_ximea_9x6", "*.jpg", 1),
    ("calib_fisheye_stereo_9x6/imgs", "*", 1),
)


@dataclass(frozen=True)
class MosaicSettings:
    """How texture mosaics are made."""

    tile: int = 128
    """Side of one crop in the mosaic, texels (divides the texture sides)."""
    candidates: int = 12
    """Random crops tried per tile; the most textured one is kept."""
    min_scale: float = 0.6
    """Smallest resize factor applied to a source photo before cropping."""
    max_scale: float = 1.4
    """Largest resize factor."""
    clahe_clip: float = 3.0
    """CLAHE clip limit of the final local contrast equalisation."""


def find_photos(data_root: Path, rng: np.random.Generator) -> list[Path]:
    """Photos drawn (seeded) from each source folder under ``data_root``, its quota of :data:`SOURCES` each
    (the folders' files sorted, so a seed picks the same ones everywhere)."""
    found: list[Path] = []
    for folder, pattern, quota in SOURCES:
        d = data_root / folder
        if d.is_dir():
            files = sorted(p for p in d.glob(pattern) if p.suffix.lower() in (".png", ".jpg", ".jpeg", ".bmp"))
            picks = rng.choice(len(files), size=min(quota, len(files)), replace=False) if files else []
            found.extend(files[int(i)] for i in sorted(picks))
    return found


def texture_score(crop: np.ndarray) -> float:
    """Share of the 16 x 16 blocks of a ``(S, S)`` crop (S a multiple of 16) whose gray-level spread (std)
    exceeds 12."""
    c = crop.astype(np.float32)
    n = crop.shape[0] // 16
    mean = cv2.resize(c, (n, n), interpolation=cv2.INTER_AREA)
    mean_sq = cv2.resize(c * c, (n, n), interpolation=cv2.INTER_AREA)
    return float(np.mean(mean_sq - mean * mean > 144.0))


class PhotoBank:
    """Gray photos loaded once, from which mosaics are cut (seeded)."""

    def __init__(self, data_root: Path, rng: np.random.Generator, settings: MosaicSettings) -> None:
        self.settings: MosaicSettings = settings
        """How mosaics are made."""
        paths = find_photos(data_root, rng)
        self.photos: list[list[np.ndarray]] = []
        """Per photo its ``(H, W)`` uint8 gray versions at five scales of the settings' range (empty without
        the data folder: procedural textures then)."""
        scales = np.linspace(settings.min_scale, settings.max_scale, 5)
        for path in paths:
            img = cv2.imread(str(path), cv2.IMREAD_GRAYSCALE)
            if img is not None:
                self.photos.append([cv2.resize(img, None, fx=f, fy=f, interpolation=cv2.INTER_AREA) for f in scales])
        if not self.photos:
            log.warning("no photos under %s: using procedural textures", data_root)

    def crop(self, rng: np.random.Generator, size: int) -> np.ndarray:
        """The most textured of a few random ``(size, size)`` crops (uint8)."""
        st = self.settings
        best, best_score = None, -1.0
        for _ in range(st.candidates):
            versions = self.photos[int(rng.integers(len(self.photos)))]
            img = versions[int(rng.integers(len(versions)))]
            if min(img.shape) < size:
                img = versions[-1]
            y = int(rng.integers(0, img.shape[0] - size + 1))
            x = int(rng.integers(0, img.shape[1] - size + 1))
            c = img[y : y + size, x : x + size]
            if rng.random() < 0.5:
                c = c[:, ::-1]
            if rng.random() < 0.3:
                c = c[::-1, :]
            score = texture_score(c)
            if score > best_score:
                best, best_score = c, score
        assert best is not None
        return np.ascontiguousarray(best)

    def mosaic(self, rng: np.random.Generator, width: int, height: int) -> np.ndarray:
        """A ``(height, width)`` uint8 texture (sides multiples of the tile)."""
        st = self.settings
        if not self.photos:
            return procedural(rng, width, height)
        out = np.empty((height, width), np.uint8)
        for y in range(0, height, st.tile):
            for x in range(0, width, st.tile):
                out[y : y + st.tile, x : x + st.tile] = self.crop(rng, st.tile)
        clahe = cv2.createCLAHE(clipLimit=st.clahe_clip, tileGridSize=(max(1, width // 128), max(1, height // 128)))
        return clahe.apply(out)


def procedural(rng: np.random.Generator, width: int, height: int) -> np.ndarray:
    """A seeded ``(height, width)`` uint8 texture of random rectangles over multi-scale noise (fallback)."""
    img = np.zeros((height, width), np.float32)
    for octave in (4, 16, 64):
        small = rng.normal(0.0, 1.0, (max(2, height // octave), max(2, width // octave))).astype(np.float32)
        img += cv2.resize(small, (width, height), interpolation=cv2.INTER_CUBIC) * (octave / 16.0) ** 0.5
    img = 128 + 30 * img
    for _ in range(width * height // 2000):
        x, y = int(rng.integers(width)), int(rng.integers(height))
        w, h = int(rng.integers(4, 40)), int(rng.integers(4, 40))
        cv2.rectangle(img, (x, y), (x + w, y + h), float(rng.uniform(0, 255)), -1)
    return np.clip(img, 0, 255).astype(np.uint8)
