"""Viewer overhead: ``vslam run`` on the teddy sample with and without ``--viewer`` (a headless Chromium connected
to the viewer), N runs each; prints the median tracking ms of each run, the medians and their ratio.

    python tools/bench_viewer.py [--runs 3] [--sequence datasets/tum_fr3_teddy_sample] [--sync] [--control]
                                 [--no-browser-arm]

``--control`` adds a third arm that tells the viewer's own cost from the browser's: a run without the viewer while
a *separate process* serves the map of the previous "with" run to the same kind of browser, replaying its growth
at the live viewer's update rate. When this arm is as slow as "with", the slowdown is the browser's rendering
competing for the machine, not anything in the run's process. ``--no-browser-arm`` adds the run with its viewer
on and no browser connected: the viewer thread still builds and draws every snapshot.

Needs /usr/bin/chromium (Debian package ``chromium``) and Playwright (the dev extra).
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import signal
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

ROOT = Path(__file__).resolve().parents[1]
CHROMIUM = "/usr/bin/chromium"


def _connect(playwright: Any, browser: str, url: str, nice: int = 0) -> Any:
    """A headless Chromium (executable ``browser``, software WebGL) with ``url`` open; returns the browser. With
    ``nice``, its scheduling groups are given that niceness once the page is open (:func:`_nice_sessions`)."""
    chromium = playwright.chromium.launch(executable_path=browser, args=[
        "--no-sandbox", "--use-gl=angle", "--use-angle=swiftshader", "--enable-unsafe-swiftshader"])
    page = chromium.new_page(viewport={"width": 1280, "height": 800})
    page.add_init_script(_COUNT_FRAMES)
    page.goto(url)
    if nice:
        _nice_sessions(nice)
    return chromium


_COUNT_FRAMES = "window.__vslamFrames = 0; (function f() { window.__vslamFrames++; requestAnimationFrame(f); })();"
"""Counts the page's animation frames (what it drew), read back by :func:`_frames_drawn`."""


def _frames_drawn(chromium: Any) -> int:
    """Animation frames the browser's page has drawn so far."""
    return int(chromium.contexts[0].pages[0].evaluate("window.__vslamFrames"))


def _nice_sessions(nice: int) -> int:
    """Give the scheduler autogroup of every running Chromium process (an executable named ``chrom*``) the
    niceness ``nice``; returns how many processes were found.

    Playwright starts the browser in a session of its own, and Chromium's zygotes start more. With the kernel's
    autogroup scheduling (``/proc/sys/kernel/sched_autogroup_enabled``), each session is a scheduling group that
    gets its fair share of the CPUs against the run's session whatever its processes' own niceness: a browser at
    ``nice -n 19`` still took half of the run's CPU time (docs/viewer.md). The autogroup's own niceness
    (``/proc/PID/autogroup``) is what ranks the groups."""
    found = 0
    for proc in Path("/proc").iterdir():
        if not proc.name.isdigit():
            continue
        try:
            if not Path(os.readlink(proc / "exe")).name.startswith("chrom"):
                continue
            (proc / "autogroup").write_text(str(nice))
            found += 1
        except OSError:  # gone, or not ours, or no autogroup support
            continue
    return found


def _run(sequence: Path, out: Path, viewer: bool, options: tuple[str, ...], port: int,
         browser: str | None = CHROMIUM, nice: int = 0) -> float:
    """One run (``vslam run`` with ``options``); with ``viewer``, a headless Chromium (``browser``, at niceness
    ``nice``) connected to it, or none (``None``)."""
    cmd = [sys.executable, "-m", "vslam", "run", str(sequence), "--out", str(out), "--quiet"]
    cmd += list(options)
    if not viewer:
        subprocess.run(cmd, check=True, cwd=ROOT, stdout=subprocess.DEVNULL)
        return float(json.loads((out / "summary.json").read_text())["track_ms_median"])
    from playwright.sync_api import sync_playwright

    wait = ["--wait-for-browser"] if browser is not None else []  # tracking starts once the page is open
    proc = subprocess.Popen(cmd + ["--viewer", "--port", str(port)] + wait, stdout=subprocess.PIPE, text=True,
                            cwd=ROOT)
    assert proc.stdout is not None
    try:
        line = proc.stdout.readline()
        while line and not line.startswith("viewer: http"):  # viser's banner comes first
            line = proc.stdout.readline()
        url = line.split()[1]
        with sync_playwright() as p:
            chromium = None if browser is None else _connect(p, browser, url, nice)
            frames0, t0 = (0 if chromium is None else _frames_drawn(chromium)), time.perf_counter()
            line = proc.stdout.readline()
            while line and (not line.startswith("viewer:") or line.startswith("viewer: waiting")):
                # the run is over when the viewer's line after the URL (and the wait) comes
                line = proc.stdout.readline()
            if chromium is not None:
                frames, seconds = _frames_drawn(chromium) - frames0, time.perf_counter() - t0
                print(f"  the browser drew {frames} frames in the run's {seconds:.1f} s ({frames / seconds:.1f} "
                      "per second)", flush=True)
                chromium.close()
    finally:
        proc.send_signal(signal.SIGINT)
        proc.wait(60)
    return float(json.loads((out / "summary.json").read_text())["track_ms_median"])


def _control(sequence: Path, out: Path, map_from: Path, options: tuple[str, ...], port: int, browser: str,
             nice: int = 0) -> float:
    """A run without the viewer while another process replays ``map_from`` at 5 Hz to a connected browser."""
    from playwright.sync_api import sync_playwright

    server = subprocess.Popen([sys.executable, __file__, "--replay", str(map_from), "--port", str(port + 1)],
                              stdout=subprocess.PIPE, text=True, cwd=ROOT)
    assert server.stdout is not None
    try:
        url = server.stdout.readline().split()[-1]
        with sync_playwright() as p:
            chromium = _connect(p, browser, url, nice)
            ms = _run(sequence, out, False, options, port, browser)
            chromium.close()
    finally:
        server.send_signal(signal.SIGINT)
        server.wait(60)
    return ms


def _replay(map_dir: Path, port: int) -> int:
    """Serve ``map_dir`` and redraw it at the live viewer's rate, one keyframe more each time, until Ctrl-C."""
    from vslam.mapio import load_map
    from vslam.viewer.live import UPDATE_INTERVAL_S
    from vslam.viewer.saved import SavedMapViewer

    viewer = SavedMapViewer(load_map(map_dir), port=port)
    print(f"replaying {viewer.url}", flush=True)
    k = 1
    try:
        while True:
            viewer.show_upto(k)
            k = k % viewer.saved.n_keyframes + 1
            time.sleep(UPDATE_INTERVAL_S)
    except KeyboardInterrupt:
        pass
    finally:
        viewer.stop()
    return 0


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--runs", type=int, default=3)
    parser.add_argument("--sequence", type=Path, default=ROOT / "datasets" / "tum_fr3_teddy_sample")
    parser.add_argument("--sync", action="store_true", help="vslam run --sync")
    parser.add_argument("--mode", help="vslam run --mode (default: the run's own choice)")
    parser.add_argument("--port", type=int, default=8780)
    parser.add_argument("--browser-nice", type=int, default=0, metavar="N",
                        help="run Chromium at this niceness (0: as the run), its processes' and their scheduling "
                        "groups' (autogroups): its software rendering then takes only the CPU that the run leaves, "
                        "as a browser on another machine or a GPU would")
    parser.add_argument("--control", action="store_true",
                        help="add the arm where a separate process serves the map to the browser (see above)")
    parser.add_argument("--no-browser-arm", action="store_true",
                        help="add the arm with the viewer on and no browser connected (the run's own cost)")
    parser.add_argument("--replay", type=Path, help=argparse.SUPPRESS)  # the control arm's server
    args = parser.parse_args()
    if args.replay is not None:
        return _replay(args.replay, args.port)
    arms = ("without", "with") + (("control",) if args.control else ()) + \
        (("unwatched",) if args.no_browser_arm else ())
    results: dict[str, list[float]] = {name: [] for name in arms}
    options = (("--sync",) if args.sync else ()) + (("--mode", args.mode) if args.mode else ())
    with tempfile.TemporaryDirectory() as tmp:
        browser = CHROMIUM
        if args.browser_nice:
            browser = str(Path(tmp) / "chromium-niced")
            # without CAP_SYS_NICE: Chromium run as root raises its GPU process to nice -8 by itself
            drop = "setpriv --inh-caps=-sys_nice --bounding-set=-sys_nice " if shutil.which("setpriv") else ""
            Path(browser).write_text(f'#!/bin/sh\nexec {drop}nice -n {args.browser_nice} {CHROMIUM} "$@"\n')
            Path(browser).chmod(0o755)
        for i in range(args.runs):
            for name in arms:  # interleaved, so that drifts of the machine hit each arm alike
                out = Path(tmp) / f"{name}{i}"
                if name == "control":
                    ms = _control(args.sequence, out, Path(tmp) / f"with{i}", options, args.port, browser,
                                  args.browser_nice)
                elif name == "unwatched":
                    ms = _run(args.sequence, out, True, options, args.port, None)
                else:
                    ms = _run(args.sequence, out, name == "with", options, args.port, browser, args.browser_nice)
                results[name].append(ms)
                print(f"run {i + 1} {name:7s} viewer: track ms median {ms:.2f}", flush=True)
    a, b = statistics.median(results["without"]), statistics.median(results["with"])
    print(f"tracking ms median without viewer {a:.2f}, with viewer {b:.2f}: ratio {b / a:.3f} "
          f"({100 * (b / a - 1):+.1f} %)")
    pairs = [w / o for w, o in zip(results["with"], results["without"], strict=True)]
    print(f"with / without, run by run (each pair one after the other): median {statistics.median(pairs):.3f} "
          f"[{min(pairs):.3f}-{max(pairs):.3f}]")
    if args.no_browser_arm:
        u = statistics.median(results["unwatched"])
        print(f"viewer on, no browser connected {u:.2f}: ratio {u / a:.3f} ({100 * (u / a - 1):+.1f} %)")
    if args.control:
        c = statistics.median(results["control"])
        print(f"control (no viewer in the run, the browser served by another process) {c:.2f}: ratio {c / a:.3f} "
              f"({100 * (c / a - 1):+.1f} %)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
