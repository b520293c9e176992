"""The browser viewer: ``vslam view`` of a finished sample run in headless Chromium (Playwright), and the live
viewer of ``vslam run --viewer``."""

from __future__ import annotations

import io
import os
import shutil
import signal
import subprocess
import sys
import time
import urllib.request
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from vslam.viewer.scene import LAYERS, free_port

pytestmark = pytest.mark.xdist_group("servers")
"""These tests start servers and process trees (viser, a local Ray instance): they run one after another on one
xdist worker (``--dist loadgroup``), not beside each other, where each slowed the other past its timeouts."""

def _interruptible() -> None:
    """In the child before it runs: Ctrl-C (SIGINT) acts, even when this test process was started with it
    ignored (a background job of a non-interactive shell), which the child would inherit."""
    signal.signal(signal.SIGINT, signal.SIG_DFL)


ROOT = Path(__file__).resolve().parents[1]
SAMPLE = ROOT / "datasets" / "tum_fr3_teddy_sample"
CHROMIUM = "/usr/bin/chromium"


@pytest.fixture(scope="module")
def run_dir(sample_run_dir: Path) -> Path:
    """A synchronous run of the sample (shared, read only)."""
    return sample_run_dir


def _wait_for_line(proc: subprocess.Popen[str], prefix: str, timeout: float) -> str:
    assert proc.stdout is not None
    end = time.time() + timeout
    while time.time() < end:
        line = proc.stdout.readline()
        if line.startswith(prefix):
            return line
        if not line and proc.poll() is not None:
            break
    raise AssertionError(f"no line starting with {prefix!r}")


@pytest.fixture()
def served(run_dir: Path) -> Iterator[str]:
    port = free_port("127.0.0.1", 8600)
    proc = subprocess.Popen([sys.executable, "-m", "vslam", "view", str(run_dir), "--port", str(port)],
                            stdout=subprocess.PIPE, text=True, cwd=ROOT,
                            preexec_fn=_interruptible)
    try:
        line = _wait_for_line(proc, "viewer: http://", 60)
        yield line.split()[1]
    finally:
        proc.send_signal(signal.SIGINT)
        assert proc.wait(90) == 0


def test_view_serves_the_client(served: str) -> None:
    with urllib.request.urlopen(served, timeout=10) as r:
        assert r.status == 200 and b"<html" in r.read(2000).lower()


def _launch(playwright: Any) -> Any:
    """A headless Chromium with software WebGL (a fresh profile)."""
    return playwright.chromium.launch(executable_path=CHROMIUM, args=[
        "--no-sandbox", "--use-gl=angle", "--use-angle=swiftshader", "--enable-unsafe-swiftshader"])


def _canvas(page: object) -> np.ndarray:
    from PIL import Image

    png = page.locator("canvas").first.screenshot()  # type: ignore[attr-defined]
    return np.asarray(Image.open(io.BytesIO(png)).convert("L")).astype(int)


@pytest.mark.slow
@pytest.mark.skipif(not Path(CHROMIUM).is_file(), reason=f"Chromium is not installed ({CHROMIUM}; Debian package "
                    "'chromium', which .ci/run installs)")
def test_browser_draws_points_and_frustums(served: str, tmp_path: Path) -> None:
    from playwright.sync_api import sync_playwright

    with sync_playwright() as p:
        browser = _launch(p)
        try:
            page = browser.new_page(viewport={"width": 1280, "height": 800})
            page.goto(served)
            page.wait_for_selector("canvas", timeout=60000)
            page.get_by_text("landmarks", exact=True).last.wait_for(timeout=60000)
            time.sleep(5)  # the scene messages and a few software-rendered frames
            text = page.inner_text("body")
            assert all(name in text for name in LAYERS), text
            page.screenshot(path=str(tmp_path / "viewer.png"))
            if os.environ.get("VSLAM_VIEWER_SCREENSHOT"):
                shutil.copy(tmp_path / "viewer.png", os.environ["VSLAM_VIEWER_SCREENSHOT"])
            full = _canvas(page)
            assert (full < 200).sum() > 2000, "the canvas is blank"
            drawn = {}
            for layer in ("landmarks", "keyframes"):  # hide each layer: the pixels it drew change
                page.get_by_text(layer, exact=True).last.click()
                time.sleep(2)
                hidden = _canvas(page)
                drawn[layer] = int((np.abs(full - hidden) > 30).sum())
                page.get_by_text(layer, exact=True).last.click()
                time.sleep(2)
                full = _canvas(page)
            assert drawn["landmarks"] > 300, drawn
            assert drawn["keyframes"] > 300, drawn
        finally:
            browser.close()


@pytest.mark.slow
def test_live_viewer_during_a_run(tmp_path: Path) -> None:
    port = free_port("127.0.0.1", 8700)
    proc = subprocess.Popen([sys.executable, "-m", "vslam", "run", str(SAMPLE), "--out", str(tmp_path / "out"),
                             "--sync", "--max-frames", "40", "--viewer", "--port", str(port), "--quiet"],
                            stdout=subprocess.PIPE, text=True, cwd=ROOT,
                            preexec_fn=_interruptible)
    try:
        url = _wait_for_line(proc, "viewer: http://", 60).split()[1]
        assert url == f"http://127.0.0.1:{port}"
        with urllib.request.urlopen(url, timeout=10) as r:
            assert r.status == 200
        _wait_for_line(proc, "viewer: http://", 120)  # the second line: the run is over, the map stays up
        assert proc.poll() is None, "the viewer must stay up until Ctrl-C"
        with urllib.request.urlopen(url, timeout=10) as r:
            assert r.status == 200
    finally:
        proc.send_signal(signal.SIGINT)
        code = proc.wait(90)
    assert code == 0
    summary = (tmp_path / "out" / "summary.json").read_text()
    assert '"viewer_snapshot_ms_median": null' not in summary


@pytest.mark.slow
@pytest.mark.skipif(not Path(CHROMIUM).is_file(), reason=f"Chromium is not installed ({CHROMIUM}; Debian package "
                    "'chromium', which .ci/run installs)")
def test_run_waits_for_a_browser_when_asked(tmp_path: Path) -> None:
    from playwright.sync_api import sync_playwright

    port = free_port("127.0.0.1", 8750)
    out = tmp_path / "out"
    proc = subprocess.Popen([sys.executable, "-m", "vslam", "run", str(SAMPLE), "--out", str(out), "--sync",
                             "--max-frames", "5", "--viewer", "--wait-for-browser", "--port", str(port), "--quiet"],
                            stdout=subprocess.PIPE, text=True, cwd=ROOT, preexec_fn=_interruptible)
    try:
        url = _wait_for_line(proc, "viewer: waiting for a browser", 60).split()[-4]
        time.sleep(4)  # five frames in line take about a second
        assert proc.poll() is None and not (out / "summary.json").exists(), "the run began without a browser"
        with sync_playwright() as p:
            browser = _launch(p)
            try:
                browser.new_page().goto(url)
                _wait_for_line(proc, "viewer: http://", 120)  # the run is over, the map stays up
            finally:
                browser.close()
        assert (out / "summary.json").exists()
    finally:
        proc.send_signal(signal.SIGINT)
        code = proc.wait(90)
    assert code == 0


def test_wait_for_browser_needs_the_viewer(tmp_path: Path) -> None:
    done = subprocess.run([sys.executable, "-m", "vslam", "run", str(SAMPLE), "--out", str(tmp_path / "out"),
                           "--wait-for-browser"], capture_output=True, text=True, cwd=ROOT, timeout=120)
    assert done.returncode == 2
    assert done.stderr.strip().splitlines()[-1].endswith("--wait-for-browser needs --viewer"), done.stderr


def test_overlay_marks_the_landmarks_in_view(run_dir: Path) -> None:
    import cv2

    from vslam.mapio import load_map
    from vslam.viewer.scene import frustum_segments, height_colors, overlay_features

    saved = load_map(run_dir)
    gray = cv2.imread(str(saved.kf_image_paths[-1]), cv2.IMREAD_GRAYSCALE)
    rgb = overlay_features(gray, saved.camera, saved.kf_cam_from_world[-1], saved.point_positions)
    assert rgb.shape == (360, 480, 3)
    green = (rgb[..., 1] == 255) & (rgb[..., 0] == 0) & (rgb[..., 2] == 0)
    assert green.sum() > 500
    seg = frustum_segments(saved.kf_cam_from_world[:3], saved.camera, 0.1)
    assert seg.shape == (24, 2, 3)
    assert np.allclose(seg[0, 0], -saved.kf_cam_from_world[0][:3, :3].T @ saved.kf_cam_from_world[0][:3, 3])
    assert height_colors(saved.point_positions).shape == (saved.n_landmarks, 3)
