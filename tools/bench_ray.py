"""Wall time of ``vslam bench`` serially and with ``--ray`` (a local Ray instance) on the same suite.

    python tools/bench_ray.py [--suite tools/suites/default.yaml] [--only tum_fr3_teddy_sample] [--runs 6]
                              [--repeats 2] [--md docs/benchmarks_ray.md]

Each repeat runs the whole command both ways, as a user would (``python -m vslam bench SUITE --runs N
--no-table`` and the same with ``--ray``), alternating which goes first, and measures its wall time from
outside: Python start-up, Ray start-up and shut-down included. It also measures a local Ray instance's
start-up and shut-down alone (``ray.init`` as ``vslam bench --ray`` calls it, then ``ray.shutdown``) so the
overhead beyond start-up can be read off. Prints a Markdown table (``--md`` also writes it to a file).
On a machine with 2 CPUs the runs of 2 CPUs each run one at a time under Ray too: the best Ray can do there is
the serial time plus its start-up.
"""

from __future__ import annotations

import argparse
import datetime as dt
import os
import platform
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]

_STARTUP = """
import time
t = time.perf_counter()
from vslam.bench.ray_runner import ray_session
with ray_session(None) as ray:
    up = time.perf_counter() - t
    t = time.perf_counter()
print(up, time.perf_counter() - t)
"""


def _env() -> dict[str, str]:
    env = {k: v for k, v in os.environ.items() if k != "RAY_ADDRESS"}
    env["PYTHONPATH"] = str(ROOT) + (os.pathsep + env["PYTHONPATH"] if env.get("PYTHONPATH") else "")
    return env


def _bench(suite: Path, only: list[str], runs: int, out: Path, ray: bool) -> float:
    cmd = [sys.executable, "-m", "vslam", "bench", str(suite), "--runs", str(runs), "--no-table", "--out", str(out)]
    cmd += ["--only", *only] if only else []
    cmd += ["--ray"] if ray else []
    start = time.perf_counter()
    proc = subprocess.run(cmd, cwd=ROOT, env=_env(), capture_output=True, text=True)
    wall = time.perf_counter() - start
    if proc.returncode != 0:
        raise SystemExit(f"{' '.join(cmd)} failed ({proc.returncode}):\n{proc.stderr[-2000:]}")
    return wall


def _startup() -> tuple[float, float]:
    proc = subprocess.run([sys.executable, "-c", _STARTUP], cwd=ROOT, env=_env(), capture_output=True, text=True,
                          check=True)
    up, down = (float(x) for x in proc.stdout.split())
    return up, down


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--suite", default=str(ROOT / "tools" / "suites" / "default.yaml"))
    parser.add_argument("--only", nargs="*", default=["tum_fr3_teddy_sample"], help="suite entries (default: the "
                        "bundled sample)")
    parser.add_argument("--runs", type=int, default=6, help="runs per entry (default 6)")
    parser.add_argument("--repeats", type=int, default=2, help="serial / Ray pairs (default 2)")
    parser.add_argument("--md", help="also write the table to this Markdown file")
    args = parser.parse_args()
    serial: list[float] = []
    on_ray: list[float] = []
    startup: list[float] = []
    with tempfile.TemporaryDirectory(prefix="bench_ray_") as tmp:
        for i in range(args.repeats):
            order = (False, True) if i % 2 == 0 else (True, False)
            for ray in order:
                wall = _bench(Path(args.suite), args.only, args.runs, Path(tmp) / f"{i}_{ray}", ray)
                (on_ray if ray else serial).append(wall)
                print(f"repeat {i + 1}: {'ray   ' if ray else 'serial'} {wall:6.1f} s", file=sys.stderr)
            up, down = _startup()
            startup.append(up + down)
            print(f"repeat {i + 1}: ray start-up {up:.1f} s, shut-down {down:.1f} s", file=sys.stderr)
    s, r, u = statistics.median(serial), statistics.median(on_ray), statistics.median(startup)
    n_runs = args.runs * max(len(args.only), 1)
    lines = [
        f"`python tools/bench_ray.py --runs {args.runs} --repeats {args.repeats}` on {platform.node()} "
        f"({os.cpu_count()} CPUs), {dt.datetime.now(dt.UTC):%Y-%m-%d %H:%M} UTC; {n_runs} runs of "
        f"{', '.join(args.only) or Path(args.suite).name} per bench; wall time of the whole command, median of "
        f"{args.repeats}.",
        "",
        "| | serial | --ray (local) | ratio | Ray start-up + shut-down alone | ratio without it |",
        "|---|---|---|---|---|---|",
        f"| wall s | {s:.1f} | {r:.1f} | {r / s:.3f} | {u:.1f} | {(r - u) / s:.3f} |",
        "",
        "Each: serial " + ", ".join(f"{x:.1f}" for x in serial) + " s; Ray " + ", ".join(f"{x:.1f}" for x in on_ray)
        + " s; start-up + shut-down " + ", ".join(f"{x:.1f}" for x in startup) + " s.",
    ]
    text = "\n".join(lines)
    print(text)
    if args.md:
        Path(args.md).write_text(text + "\n", encoding="utf-8")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
