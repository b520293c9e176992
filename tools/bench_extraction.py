"""ORB extraction time per frame on real frames: our ``OrbExtractor`` against plain OpenCV ORB.

For TUM fr3 teddy (640x480) and KITTI 07 (1226x370) the first N images are read gray; each repeat runs every
extractor on every frame, the extractors in turn frame by frame (interleaved, so that load from other processes
hits them alike). A frame's time is its fastest repeat; the table gives the median and the 95th percentile of
those over the frames, and the mean keypoint count. Compared:

* ``OrbExtractor`` with ``SlamConfig.for_image(width, height)`` (1000 features on teddy, 2000 on KITTI);
* ``cv2.ORB_create(nfeatures=n).detectAndCompute`` with the same n (OpenCV defaults otherwise);
* optionally the ``OrbExtractor`` of an older ``vslam/slam/features.py`` (``--baseline-rev``, any git revision)
  or of another file (``--baseline``), with the same constructor and call.

Usage::

    .venv/bin/python tools/bench_extraction.py                      # writes docs/benchmarks_extraction.md
    .venv/bin/python tools/bench_extraction.py --baseline-rev a4b183c --frames 50 --no-write
"""

from __future__ import annotations

import argparse
import datetime
import importlib.util
import platform
import subprocess
import sys
import tempfile
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from vslam.bench.table import git_commit  # noqa: E402
from vslam.camera import Camera  # noqa: E402
from vslam.slam.config import SlamConfig  # noqa: E402
from vslam.slam.features import OrbExtractor  # noqa: E402

Extract = Callable[[np.ndarray], int]
"""Runs one extraction on a ``(H, W)`` uint8 image and returns the number of keypoints."""


@dataclass(frozen=True)
class Sequence:
    """One benchmark sequence: its images and its camera."""

    name: str
    images: Path
    camera: Path


def load_frames(folder: Path, n: int) -> list[np.ndarray]:
    """The first ``n`` images of ``folder`` in name order, each ``(H, W)`` uint8 gray."""
    files = sorted(p for p in folder.iterdir() if p.suffix.lower() in (".png", ".jpg", ".jpeg"))[:n]
    frames = [cv2.imread(str(p), cv2.IMREAD_GRAYSCALE) for p in files]
    if not frames or any(f is None for f in frames):
        raise SystemExit(f"cannot read images in {folder}")
    return frames


def _ours(camera: Camera, config: SlamConfig) -> Extract:
    extractor = OrbExtractor(camera, config)
    return lambda image: len(extractor(image))


def _plain(n: int) -> Extract:
    orb = cv2.ORB_create(nfeatures=n)

    def run(image: np.ndarray) -> int:
        keypoints, _ = orb.detectAndCompute(image, None)
        return len(keypoints)

    return run


def _baseline(path: Path, camera: Camera, config: SlamConfig) -> Extract:
    """``OrbExtractor`` of another ``features.py`` file (same constructor and call)."""
    spec = importlib.util.spec_from_file_location("baseline_features", path)
    if spec is None or spec.loader is None:
        raise SystemExit(f"cannot load {path}")
    module = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = module  # dataclasses look their module up
    spec.loader.exec_module(module)
    extractor = module.OrbExtractor(camera, config)
    return lambda image: len(extractor(image))


def time_interleaved(extractors: dict[str, Extract], frames: list[np.ndarray],
                     repeats: int) -> dict[str, tuple[np.ndarray, float]]:
    """Per extractor: ``(F,)`` fastest time of each frame over the repeats in ms, and the mean keypoint count."""
    names = list(extractors)
    for name in names:  # warm-up (allocations, OpenCV thread pool)
        extractors[name](frames[0])
    times = {name: np.full((repeats, len(frames)), np.inf) for name in names}
    counts = {name: np.zeros(len(frames)) for name in names}
    for r in range(repeats):
        for i, image in enumerate(frames):
            k = (r + i) % len(names)
            for name in names[k:] + names[:k]:  # rotate who goes first
                t0 = time.perf_counter()
                counts[name][i] = extractors[name](image)
                times[name][r, i] = (time.perf_counter() - t0) * 1e3
    return {name: (times[name].min(axis=0), float(counts[name].mean())) for name in names}


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--data", default=str(ROOT.parent / "shared" / "data"), help="folder of the datasets")
    ap.add_argument("--frames", type=int, default=100, help="frames per sequence (default 100)")
    ap.add_argument("--repeats", type=int, default=3, help="passes over the frames (default 3)")
    ap.add_argument("--baseline", type=Path, help="another features.py whose OrbExtractor is timed too")
    ap.add_argument("--baseline-rev", metavar="REV", help="time the OrbExtractor of vslam/slam/features.py at REV")
    ap.add_argument("--out", default=str(ROOT / "docs" / "benchmarks_extraction.md"))
    ap.add_argument("--no-write", action="store_true", help="print the table only")
    args = ap.parse_args()
    data = Path(args.data)
    baseline: tuple[str, Path] | None = None
    if args.baseline_rev:
        text = subprocess.run(["git", "show", f"{args.baseline_rev}:vslam/slam/features.py"], cwd=ROOT,
                              capture_output=True, text=True, check=True).stdout
        tmp = Path(tempfile.mkdtemp()) / "features.py"
        tmp.write_text(text)
        baseline = (f"OrbExtractor at {args.baseline_rev}", tmp)
    elif args.baseline is not None:
        baseline = (f"OrbExtractor of {args.baseline}", args.baseline)
    sequences = [
        Sequence("TUM fr3 teddy", data / "tum_fr3_teddy" / "rgb", ROOT / "calib" / "tum_fr3.yaml"),
        Sequence("KITTI 07", data / "kitti_07" / "sequences" / "07" / "image_0", ROOT / "calib" / "kitti_04-12.yaml"),
    ]
    rows = ["| sequence | size | n | extractor | median ms | p95 ms | median / OpenCV | keypoints |",
            "|---|---|---:|---|---:|---:|---:|---:|"]
    for seq in sequences:
        camera = Camera.load(seq.camera)
        config = SlamConfig.for_image(camera.width, camera.height)
        frames = load_frames(seq.images, args.frames)
        h, w = frames[0].shape
        n = config.n_features
        extractors = {"OrbExtractor": _ours(camera, config), f"cv2.ORB_create(nfeatures={n})": _plain(n)}
        if baseline is not None:
            extractors[baseline[0]] = _baseline(baseline[1], camera, config)
        result = time_interleaved(extractors, frames, args.repeats)
        plain_median = float(np.median(result[f"cv2.ORB_create(nfeatures={n})"][0]))
        for name, (ms, count) in result.items():
            median = float(np.median(ms))
            rows.append(f"| {seq.name} ({len(frames)} frames) | {w}x{h} | {n} | {name} | {median:.2f} | "
                        f"{np.percentile(ms, 95):.2f} | {median / plain_median:.2f} | {count:.0f} |")
        print("\n".join(rows[-len(result):]), flush=True)
    command = "tools/bench_extraction.py " + " ".join(sys.argv[1:])
    lines = [
        "# ORB extraction benchmark", "",
        f"Commit `{git_commit(ROOT)}`, {datetime.date.today().isoformat()}; `{command.strip()}`; "
        f"{platform.processor() or platform.machine()}, OpenCV {cv2.__version__} with {cv2.getNumThreads()} "
        "threads.", "",
        "A frame's time is its fastest of the repeats (extractors interleaved frame by frame); median and 95th "
        "percentile over the frames. Keypoints: mean per frame. Timings on a shared machine are noisy; compare "
        "rows of one run.", "",
        *rows, "",
    ]
    text = "\n".join(lines)
    print(text)
    if not args.no_write:
        Path(args.out).write_text(text)
        print(f"wrote {args.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
