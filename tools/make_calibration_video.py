"""Assemble a calibration video from a set of board images: each view held still, motion-blurred transitions.

Each image is held for ``--hold`` seconds at ``--fps`` (the same frame repeated, as a camera sees a board held
still), and consecutive views are joined by ``--transition`` frames that blend the two views and smear them with
a directional (motion) blur. Transition frame ``k`` of ``T`` blends ``a = (k + 1) / (T + 1)`` of the next view
into the current one and is blurred by a line of ``min + (max - min) sin(pi k / (T - 1))`` pixels, at an angle
drawn per transition from a seeded generator: every transition frame is blurred by at least ``--min-blur``
pixels (the first and the last exactly). The video is MJPG in an ``.avi`` (OpenCV writes it headless); beside
it ``NAME.json`` lists every frame: its kind (``hold`` / ``transition``), the view it shows (holds) or leaves
(transitions), and its blur length.

    python tools/make_calibration_video.py ../shared/data/calib_stereo_ximea_9x6/left*.jpg --out /tmp/calib.avi
"""

from __future__ import annotations

import argparse
import json
import logging
import sys
from dataclasses import asdict, dataclass
from pathlib import Path

import cv2
import numpy as np

log = logging.getLogger("make_calibration_video")


@dataclass(frozen=True)
class VideoFrame:
    """One frame of the assembled video."""

    index: int
    """Frame index in the video."""
    kind: str
    """``"hold"`` (a view held still) or ``"transition"`` (blended and motion-blurred)."""
    view: int
    """Hold: index of the image shown. Transition: index of the image it leaves."""
    blur_px: float
    """Length of the motion blur, pixels (0 for holds)."""


def motion_kernel(length: float, angle_rad: float, supersample: int = 8) -> np.ndarray:
    """A normalised line kernel of ``length`` pixels at ``angle_rad`` (anti-aliased by supersampling)."""
    size = int(np.ceil(length)) | 1
    big = np.zeros((size * supersample, size * supersample), np.float32)
    c = (size * supersample - 1) / 2
    dx, dy = 0.5 * length * supersample * np.cos(angle_rad), 0.5 * length * supersample * np.sin(angle_rad)
    cv2.line(big, (int(round(c - dx)), int(round(c - dy))), (int(round(c + dx)), int(round(c + dy))), 1.0,
             thickness=supersample)
    k = cv2.resize(big, (size, size), interpolation=cv2.INTER_AREA)
    return k / k.sum()


def assemble(images: list[np.ndarray], fps: float = 30.0, hold_s: float = 1.0, transition: int = 8,
             min_blur: float = 4.0, max_blur: float = 30.0, seed: int = 0) -> tuple[list[np.ndarray],
                                                                                   list[VideoFrame]]:
    """The frames (grey uint8) and their manifest; deterministic for a seed."""
    rng = np.random.default_rng(seed)
    hold = int(round(hold_s * fps))
    frames: list[np.ndarray] = []
    manifest: list[VideoFrame] = []
    for i, img in enumerate(images):
        for _ in range(hold):
            manifest.append(VideoFrame(len(frames), "hold", i, 0.0))
            frames.append(img)
        if i + 1 == len(images):
            break
        nxt = images[i + 1].astype(np.float32)
        angle = float(rng.uniform(0, np.pi))
        for k in range(transition):
            a = (k + 1) / (transition + 1)
            length = min_blur + (max_blur - min_blur) * float(np.sin(np.pi * k / max(transition - 1, 1)))
            mix = (1 - a) * img.astype(np.float32) + a * nxt
            out = cv2.filter2D(mix, -1, motion_kernel(length, angle), borderType=cv2.BORDER_REFLECT)
            manifest.append(VideoFrame(len(frames), "transition", i, round(length, 3)))
            frames.append(np.clip(np.round(out), 0, 255).astype(np.uint8))
    return frames, manifest


def write_video(path: str | Path, frames: list[np.ndarray], fps: float = 30.0, quality: int = 95) -> None:
    """Write grey frames as an MJPG ``.avi``."""
    h, w = frames[0].shape[:2]
    writer = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"MJPG"), fps, (w, h), True)
    if not writer.isOpened():
        raise RuntimeError(f"{path}: OpenCV cannot write an MJPG video here")
    writer.set(cv2.VIDEOWRITER_PROP_QUALITY, quality)
    for f in frames:
        writer.write(cv2.cvtColor(f, cv2.COLOR_GRAY2BGR))
    writer.release()


def make_video(image_paths: list[str | Path], out: str | Path, fps: float = 30.0, hold_s: float = 1.0,
               transition: int = 8, min_blur: float = 4.0, max_blur: float = 30.0, seed: int = 0,
               quality: int = 95) -> list[VideoFrame]:
    """Read the images, write the video and ``out.json`` (the manifest); returns the manifest."""
    images = []
    for p in image_paths:
        img = cv2.imread(str(p), cv2.IMREAD_GRAYSCALE)
        if img is None:
            raise FileNotFoundError(f"{p}: cannot read the image")
        images.append(img)
    Path(out).parent.mkdir(parents=True, exist_ok=True)
    frames, manifest = assemble(images, fps, hold_s, transition, min_blur, max_blur, seed)
    write_video(out, frames, fps, quality)
    meta = {"fps": fps, "images": [str(p) for p in image_paths], "frames": [asdict(m) for m in manifest]}
    Path(out).with_suffix(".json").write_text(json.dumps(meta, indent=1))
    return manifest


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("images", nargs="+", help="board images, in the order to show them")
    parser.add_argument("--out", required=True, help="video to write (.avi)")
    parser.add_argument("--fps", type=float, default=30.0)
    parser.add_argument("--hold", type=float, default=1.0, help="seconds each view is held")
    parser.add_argument("--transition", type=int, default=8, help="blurred frames between two views")
    parser.add_argument("--min-blur", type=float, default=4.0, help="shortest motion blur, pixels")
    parser.add_argument("--max-blur", type=float, default=30.0, help="longest motion blur, pixels")
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(message)s")
    manifest = make_video(args.images, args.out, args.fps, args.hold, args.transition, args.min_blur,
                          args.max_blur, args.seed)
    log.info("wrote %s: %d frames (%d transition frames)", args.out, len(manifest),
             sum(m.kind == "transition" for m in manifest))
    return 0


if __name__ == "__main__":
    sys.exit(main())
