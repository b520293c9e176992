"""Bag-of-words speed on real descriptors: vocabulary transform and keyframe-database query (issue 11's targets).

Usage (from the repository root)::

    nice -n 19 .venv/bin/python tools/bench_bow.py                 # writes docs/bow_bench.md
    nice -n 19 .venv/bin/python tools/bench_bow.py --no-write --keyframes 1000
    nice -n 19 .venv/bin/python tools/bench_bow.py --baseline-rev 98bfd84   # and database.py of that commit

Descriptors: the SLAM's ORB features (``SlamConfig.for_image``: 1000 on teddy's 640x480 frames, 2000 on KITTI's
1226x370) of ``../shared/data/tum_fr3_teddy`` (200 frames) and ``../shared/data/kitti_07`` (160 frames), with the
default vocabulary.

* **transform of 1,000 features** (target <= 5 ms): ``Vocabulary.transform`` of each teddy frame's 1000
  descriptors and of 1000 drawn from each KITTI frame's 2000, each call timed ``--repeats`` times; also the whole
  ``bow_vector`` (transform and TF-IDF vector) and KITTI's 2000.
* **query at 5,000 keyframes** (target <= 5 ms): a :class:`KeyframeDatabase` of ``--keyframes`` BoW vectors of
  real frames. 360 frames do not make 5,000 keyframes, so each keyframe is a random 80 % of one frame's
  features, every frame used about 14 times: the keyframes that share a query's words are many more than in a
  map of 5,000 different places (a pessimistic case). Each of the 360 frames' full vectors queries it as the SLAM
  does (``exclude`` 20 keyframes of the same frame, as loop detection leaves out covisible ones; the candidates
  sharing 0.8 of the most shared words scored), then all of them again.

Each call is timed by ``time.perf_counter`` (wall) and ``time.thread_time`` (CPU of this thread: on a shared,
loaded machine the wall time also counts the waits for a core); median and 95th percentile over the calls. The
load average is written beside the table.
"""

from __future__ import annotations

import argparse
import datetime
import os
import platform
import subprocess
import sys
import time
import types
from collections.abc import Callable
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parent.parent
if str(ROOT) not in sys.path:
    sys.path.insert(0, str(ROOT))

from vslam.bow import KeyframeDatabase, default_vocabulary  # noqa: E402
from vslam.bow.train import extract_descriptors  # noqa: E402
from vslam.bow.vocabulary import BowVector, Vocabulary  # noqa: E402

DATA = ROOT.parent / "shared" / "data"
SEQUENCES = {"teddy": DATA / "tum_fr3_teddy" / "rgb", "kitti": DATA / "kitti_07" / "sequences" / "07" / "image_0"}
TRANSFORM_TARGET_MS = 5.0
"""Issue 11: BoW transform of 1,000 features."""
QUERY_TARGET_MS = 5.0
"""Issue 11: a database query at 5,000 keyframes."""


def commit() -> str:
    """Short HEAD, with ``-dirty`` when the bag-of-words code (``vslam/bow``) differs from it."""
    def git(*args: str) -> str:
        return subprocess.run(["git", *args], cwd=ROOT, capture_output=True, text=True, check=True).stdout.strip()

    try:
        head = git("rev-parse", "--short", "HEAD")
        dirty = git("status", "--porcelain", "--untracked-files=no", "--", "vslam/bow")
    except (OSError, subprocess.SubprocessError):
        return "unknown"
    return head + ("-dirty" if dirty else "")


Timing = tuple[float, float]
"""Wall and CPU (this thread's) milliseconds of one call."""


def timed(fn: Callable[[], object], repeats: int = 1) -> list[Timing]:
    """Wall and CPU milliseconds of ``repeats`` calls of ``fn``."""
    out = []
    for _ in range(repeats):
        c = time.thread_time()
        t = time.perf_counter()
        fn()
        out.append((1000.0 * (time.perf_counter() - t), 1000.0 * (time.thread_time() - c)))
    return out


def row(what: str, calls: list[Timing], target: float | None) -> str:
    """A table row: wall median, p95, fastest; CPU median, p95; whether the wall median meets ``target``."""
    wall = np.array([w for w, _ in calls])
    cpu = np.array([c for _, c in calls])
    met = "" if target is None else f"<= {target:g}: {'yes' if np.median(wall) <= target else 'NO'}"
    return (f"| {what} | {len(calls)} | {np.median(wall):.2f} | {np.percentile(wall, 95):.2f} | {wall.min():.2f} "
            f"| {np.median(cpu):.2f} | {np.percentile(cpu, 95):.2f} | {met} |")


def descriptors(rng: np.random.Generator) -> dict[str, list[np.ndarray]]:
    """The ORB descriptors of every frame of each sequence."""
    out = {}
    for name, folder in SEQUENCES.items():
        if not folder.is_dir():
            raise SystemExit(f"bench_bow: {folder} not found (../shared/data beside the repository)")
        paths = sorted(p for p in folder.iterdir() if p.suffix == ".png")
        out[name] = [d for d in extract_descriptors(paths) if d is not None]
    return out


def bench_transform(vocab: Vocabulary, desc: dict[str, list[np.ndarray]], rng: np.random.Generator,
                    repeats: int) -> list[tuple[str, list[Timing]]]:
    """Rows ``(what, ms per call)``."""
    thousand = {name: [d[np.sort(rng.choice(len(d), 1000, replace=False))] if len(d) > 1000 else d for d in ds]
                for name, ds in desc.items()}
    rows = []
    for name, ds in thousand.items():
        rows.append((f"transform, 1000 features of a {name} frame",
                     [t for d in ds for t in timed(lambda d=d: vocab.transform(d), repeats)]))
    for name, ds in thousand.items():
        rows.append((f"bow_vector, 1000 features of a {name} frame",
                     [t for d in ds for t in timed(lambda d=d: vocab.bow_vector(d), repeats)]))
    rows.append(("transform, 2000 features of a kitti frame",
                 [t for d in desc["kitti"] for t in timed(lambda d=d: vocab.transform(d), repeats)]))
    return rows


def keyframe_vectors(vocab: Vocabulary, frames: list[np.ndarray], n_keyframes: int,
                     rng: np.random.Generator) -> tuple[list[BowVector], dict[int, list[int]], float]:
    """``n_keyframes`` BoW vectors, keyframe ``k`` made of 80 % of the features of frame ``k % len(frames)``; the
    keyframes of each frame; the mean ms of a ``bow_vector``."""
    bows, of_frame, t_bow = [], {}, 0.0
    for k in range(n_keyframes):
        d = frames[k % len(frames)]
        sub = d[np.sort(rng.choice(len(d), int(0.8 * len(d)), replace=False))]
        t = time.perf_counter()
        bows.append(vocab.bow_vector(sub))
        t_bow += time.perf_counter() - t
        of_frame.setdefault(k % len(frames), []).append(k)
    return bows, of_frame, 1000 * t_bow / n_keyframes


def baseline_database(rev: str) -> type:
    """The ``KeyframeDatabase`` class of ``vslam/bow/database.py`` at git revision ``rev``."""
    source = subprocess.run(["git", "show", f"{rev}:vslam/bow/database.py"], cwd=ROOT, capture_output=True,
                            text=True, check=True).stdout
    module = types.ModuleType(f"database_at_{rev}")
    exec(compile(source, f"{rev}:vslam/bow/database.py", "exec"), module.__dict__)  # noqa: S102 - our own file
    return module.KeyframeDatabase  # type: ignore[no-any-return]


Passes = dict[str, list[list[Timing]]]
"""Database name -> [first pass, second pass] timings of the queries."""


def bench_databases(classes: dict[str, type], bows: list[BowVector], queries: list[BowVector],
                    of_frame: dict[int, list[int]]) -> tuple[Passes, dict[str, float], list[int]]:
    """Each class's database of ``bows``, built and queried interleaved (one add or query of each in turn):
    ``(name -> [first pass, second pass] of the queries, name -> mean add ms, candidates returned)``. Every
    database must return the same candidates (checked)."""
    dbs = {name: cls() for name, cls in classes.items()}
    adds = {name: 0.0 for name in classes}
    for k, bow in enumerate(bows):
        for name, db in dbs.items():
            adds[name] += timed(lambda db=db, k=k, bow=bow: db.add(k, bow))[0][0] / len(bows)
    passes: Passes = {name: [[], []] for name in classes}
    found: list[int] = []
    for rep in range(2):
        for f, bow in enumerate(queries):
            exclude = of_frame.get(f, [])[:20]
            results = []
            for name, db in dbs.items():
                out: list[list[tuple[int, float]]] = []
                passes[name][rep] += timed(lambda db=db, bow=bow, exclude=exclude, out=out:
                                           out.append(db.query(bow, exclude=exclude)))
                results.append(out[0])
            if any(r != results[0] for r in results):
                raise SystemExit(f"bench_bow: the databases disagree on the query of frame {f}")
            if rep == 0:
                found.append(len(results[0]))
    return passes, adds, found


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--keyframes", type=int, default=5000, help="database size (default 5000)")
    parser.add_argument("--repeats", type=int, default=5, help="timed calls per frame for transform (default 5)")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--out", type=Path, default=ROOT / "docs" / "bow_bench.md")
    parser.add_argument("--no-write", action="store_true", help="print the table only")
    parser.add_argument("--baseline-rev", metavar="REV", help="also time vslam/bow/database.py of this git "
                        "revision, interleaved with the current one on the same keyframes and queries")
    args = parser.parse_args(argv)
    rng = np.random.default_rng(args.seed)
    t0 = time.perf_counter()
    vocab = default_vocabulary()
    desc = descriptors(rng)
    load = [os.getloadavg()[0]]
    print(f"features of {sum(len(d) for d in desc.values())} frames in {time.perf_counter() - t0:.0f} s", flush=True)
    rows: list[str] = []
    for what, calls in bench_transform(vocab, desc, rng, args.repeats):
        rows.append(row(what, calls, TRANSFORM_TARGET_MS if what.startswith("transform, 1000") else None))
        print(rows[-1], flush=True)
    load.append(os.getloadavg()[0])
    frames = desc["teddy"] + desc["kitti"]
    bows, of_frame, ms_bow = keyframe_vectors(vocab, frames, args.keyframes, rng)
    postings = sum(len(b) for b in bows)
    classes = {"": KeyframeDatabase}
    if args.baseline_rev:
        classes[f" (database.py at {args.baseline_rev})"] = baseline_database(args.baseline_rev)
    queries = [vocab.bow_vector(d) for d in frames]
    passes, adds, found = bench_databases(classes, bows, queries, of_frame)
    load.append(os.getloadavg()[0])
    n_teddy = len(desc["teddy"])
    for name in classes:
        for rep, label in enumerate(("first pass", "second pass")):
            rows.append(row(f"query at {len(bows)} keyframes, {label}{name}", passes[name][rep],
                            QUERY_TARGET_MS))
            print(rows[-1], flush=True)
        for label, part in (("teddy queries (1000 features)", slice(0, n_teddy)),
                            ("kitti queries (2000 features)", slice(n_teddy, None))):
            rows.append(row(f"query at {len(bows)} keyframes, second pass, {label}{name}", passes[name][1][part],
                            QUERY_TARGET_MS))
            print(rows[-1], flush=True)
    command = "tools/bench_bow.py " + " ".join(sys.argv[1:] if argv is None else argv)
    lines = [
        "# Bag-of-words benchmark", "",
        f"Commit `{commit()}`, {datetime.date.today().isoformat()}; `{command.strip()}`; "
        f"{platform.machine()}, {os.cpu_count()} cores, numpy {np.__version__}; default vocabulary "
        f"({vocab.n_words} words); load average {', '.join(f'{x:.1f}' for x in load)} (start, after transform, "
        "end).", "",
        "Real descriptors: the SLAM's ORB features of the 200 teddy frames (1000 each) and 160 KITTI 07 frames "
        "(2000 each; 1000 of them drawn for the 1000-feature rows). Per call: wall time (median, 95th percentile, "
        "fastest) and this thread's CPU time (median, 95th percentile), which leaves out the time the process "
        "waited for a core on this shared machine; the target is checked on the wall median. "
        f"The database holds {len(bows)} keyframes made of 80 % of one frame's features each, every "
        f"frame about {len(bows) // len(frames)} times ({postings} postings): a query shares words with far more "
        f"keyframes than in a map of {len(bows)} different places. Each frame's full vector queries it, 20 keyframes "
        f"of the same frame excluded; {np.median(found):.0f} candidates returned (median); then all the queries "
        "again (warm CPU caches)"
        + (f"; the database.py of {args.baseline_rev} is timed interleaved with the current one (one call of each "
           "in turn) and returned the same candidates and scores for every query (checked)" if args.baseline_rev
           else "") + ". The method: `tools/bench_bow.py`'s docstring.", "",
        "| what | calls | wall median ms | wall p95 ms | fastest ms | CPU median ms | CPU p95 ms | target (wall) |",
        "|---|---:|---:|---:|---:|---:|---:|---|",
        *rows, "",
        f"Building the database: `bow_vector` {ms_bow:.2f} ms per keyframe, `add` "
        + ", ".join(f"{ms:.2f} ms{name}" for name, ms in adds.items()) + " (mean).", "",
    ]
    text = "\n".join(lines)
    print(text)
    if not args.no_write:
        args.out.write_text(text)
        print(f"wrote {args.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
