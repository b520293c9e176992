"""Place recognition on teddy played forward, then backward (issue 11's acceptance), as a Markdown table.

Usage (from the repository root)::

    nice -n 19 .venv/bin/python tools/eval_place_recognition.py                       # every 5, 6, 8, 10 frames
    nice -n 19 .venv/bin/python tools/eval_place_recognition.py --every 6 --vocabulary other.npz

The forward keyframes (every ``--every``-th frame) make a keyframe database; the backward pass's keyframes,
offset by half an interval, query it; a query is found when one of the ``--top`` (3) best candidates has its true
camera centre within ``--radius`` (0.1 m) of the query's (``vslam/bow/place_recognition.py``). Features are the
SLAM's (``SlamConfig.for_image``), the database query is the SLAM's (``KeyframeDatabase.query``, candidates
sharing at least 0.8 of the most shared words).
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parent.parent
if str(ROOT) not in sys.path:
    sys.path.insert(0, str(ROOT))

from vslam.bow import default_vocabulary, load_any  # noqa: E402
from vslam.bow.place_recognition import evaluate_place_recognition, tum_frames  # noqa: E402
from vslam.bow.train import extract_descriptors  # noqa: E402

TEDDY = ROOT.parent / "shared" / "data" / "tum_fr3_teddy"


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--data", type=Path, default=TEDDY, help=f"TUM folder (default {TEDDY})")
    parser.add_argument("--every", type=int, nargs="+", default=[5, 6, 8, 10], metavar="K",
                        help="keyframe intervals to evaluate (default 5 6 8 10)")
    parser.add_argument("--top", type=int, default=3, help="candidates per query (default 3)")
    parser.add_argument("--radius", type=float, default=0.1, help="metres (default 0.1)")
    parser.add_argument("--vocabulary", type=Path, help="vocabulary file (default: the shipped one)")
    parser.add_argument("--max-frames", type=int, help="only the first N frames")
    args = parser.parse_args(argv)
    vocab = default_vocabulary() if args.vocabulary is None else load_any(args.vocabulary)
    frames = tum_frames(args.data, args.max_frames)
    t = time.perf_counter()
    bows = [vocab.bow_vector(d) for d in extract_descriptors(frames.paths) if d is not None]
    if len(bows) != len(frames.paths):
        print("unreadable frames", file=sys.stderr)
        return 2
    print(f"{args.data.name}: {len(bows)} frames, features and BoW vectors in {time.perf_counter() - t:.1f} s; "
          f"vocabulary {args.vocabulary or 'default'} ({vocab.n_words} words)\n")
    print(f"| every | forward keyframes | backward queries (a keyframe within {args.radius} m) "
          f"| top-{args.top} within {args.radius} m | top-1 within | random top-{args.top} | mean top-1 distance |")
    print("|---|---|---|---|---|---|---|")
    misses = []
    for every in args.every:
        r = evaluate_place_recognition(bows, frames.positions, every, args.top, args.radius)
        top1 = np.mean([q.distances[0] for q in r.queries if q.distances])
        print(f"| {every} | {len(r.keyframes)} | {len(r.queries)} ({r.answerable}) | **{100 * r.rate:.1f} %** "
              f"({sum(q.found for q in r.queries)}) | {100 * r.top1_rate:.1f} % | {100 * r.chance:.1f} % "
              f"| {100 * top1:.1f} cm |")
        misses += [(every, q) for q in r.queries if not q.found]
    for every, q in misses:
        print(f"missed (every {every}): frame {q.frame}, candidates {q.candidates} at "
              f"{', '.join(f'{d:.3f}' for d in q.distances)} m, nearest keyframe {q.nearest:.3f} m")
    return 0


if __name__ == "__main__":
    sys.exit(main())
