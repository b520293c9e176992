"""Viewer overhead: ``vslam run`` on the teddy sample with and without ``--viewer`` (a headless Chromium connected
to the viewer), N runs each; prints the median tracking ms of each run, the medians and their ratio.

    python tools/bench_viewer.py [--runs 3] [--sequence datasets/tum_fr3_teddy_sample] [--sync]

Needs /usr/bin/chromium (Debian package ``chromium``) and Playwright (the dev extra).
"""

from __future__ import annotations

import argparse
import json
import signal
import statistics
import subprocess
import sys
import tempfile
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
CHROMIUM = "/usr/bin/chromium"


def _run(sequence: Path, out: Path, viewer: bool, sync: bool, port: int, browser: str = CHROMIUM) -> float:
    cmd = [sys.executable, "-m", "vslam", "run", str(sequence), "--out", str(out), "--quiet"]
    cmd += ["--sync"] if sync else []
    if not viewer:
        subprocess.run(cmd, check=True, cwd=ROOT, stdout=subprocess.DEVNULL)
        return float(json.loads((out / "summary.json").read_text())["track_ms_median"])
    from playwright.sync_api import sync_playwright

    proc = subprocess.Popen(cmd + ["--viewer", "--port", str(port)], stdout=subprocess.PIPE, text=True, cwd=ROOT)
    assert proc.stdout is not None
    try:
        line = proc.stdout.readline()
        while line and not line.startswith("viewer: http"):  # viser's banner comes first
            line = proc.stdout.readline()
        url = line.split()[1]
        with sync_playwright() as p:
            browser = p.chromium.launch(executable_path=browser, args=[
                "--no-sandbox", "--use-gl=angle", "--use-angle=swiftshader", "--enable-unsafe-swiftshader"])
            page = browser.new_page(viewport={"width": 1280, "height": 800})
            page.goto(url)
            line = proc.stdout.readline()
            while line and not line.startswith("viewer:"):  # the run is over when the 2nd viewer line comes
                line = proc.stdout.readline()
            browser.close()
    finally:
        proc.send_signal(signal.SIGINT)
        proc.wait(60)
    return float(json.loads((out / "summary.json").read_text())["track_ms_median"])


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--runs", type=int, default=3)
    parser.add_argument("--sequence", type=Path, default=ROOT / "datasets" / "tum_fr3_teddy_sample")
    parser.add_argument("--sync", action="store_true", help="vslam run --sync")
    parser.add_argument("--port", type=int, default=8780)
    parser.add_argument("--browser-nice", type=int, default=0, metavar="N",
                        help="run Chromium at this niceness (0: as the run): its software rendering then takes "
                        "only the CPU that tracking leaves, as a browser on another machine or a GPU would")
    args = parser.parse_args()
    results: dict[str, list[float]] = {"without": [], "with": []}
    with tempfile.TemporaryDirectory() as tmp:
        browser = CHROMIUM
        if args.browser_nice:
            browser = str(Path(tmp) / "chromium-niced")
            Path(browser).write_text(f'#!/bin/sh\nexec nice -n {args.browser_nice} {CHROMIUM} "$@"\n')
            Path(browser).chmod(0o755)
        for i in range(args.runs):
            for name in ("without", "with"):  # interleaved, so that drifts of the machine hit both
                ms = _run(args.sequence, Path(tmp) / f"{name}{i}", name == "with", args.sync, args.port, browser)
                results[name].append(ms)
                print(f"run {i + 1} {name:7s} viewer: track ms median {ms:.2f}", flush=True)
    a, b = statistics.median(results["without"]), statistics.median(results["with"])
    print(f"tracking ms median without viewer {a:.2f}, with viewer {b:.2f}: ratio {b / a:.3f} "
          f"({100 * (b / a - 1):+.1f} %)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
