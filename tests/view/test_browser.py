"""``torchpt view`` in a real browser: headless Chromium (Debian's ``chromium``) driven
by Playwright opens the page, waits for samples, moves a denoiser slider, checks that
the image changed and stayed finite, switches to the normal view and keeps a
screenshot.

Skipped where Chromium, Playwright or viser is missing (a developer's machine); CI
(``CI`` set) installs them, and there a missing one is a failure. The screenshot is
kept in the test's tmp folder; with ``TORCHPT_UPDATE_DOCS_IMAGES=1`` the test renders
a larger image for longer and also writes ``docs/images/viewer.png`` (the README's)::

    TORCHPT_UPDATE_DOCS_IMAGES=1 pytest tests/view/test_browser.py
"""

from __future__ import annotations

import math
import os
import re
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from torchpt.denoise import DenoiseSettings

ROOT = Path(__file__).resolve().parents[2]
CHROMIUM = Path("/usr/bin/chromium")
ARGS = ["--headless", "--no-sandbox", "--disable-gpu", "--disable-quic", "--no-first-run",
        "--disable-background-networking", "--disable-component-update", "--disable-sync"]
UPDATE_DOCS = bool(os.environ.get("TORCHPT_UPDATE_DOCS_IMAGES"))
# The README's screenshot is taken larger; software WebGL draws a smaller page faster.
VIEWPORT = {"width": 1280, "height": 720} if UPDATE_DOCS else {"width": 960, "height": 540}
# What the page's small print says about the frame it shows (see ViewerPage._show).
FRAME_INFO = re.compile(r"view (\w+) · mean ([-+0-9.eE]+|nan|inf) · non-finite (\d+) · frame (\d+)")


def _requirements():
    missing = [] if CHROMIUM.exists() else [f"{CHROMIUM} (apt-get install chromium)"]
    for module in ("playwright", "viser"):
        try:
            __import__(module)
        except ImportError:
            missing.append(f"{module} (pip install -e \".[test]\")")
    if missing:
        if os.environ.get("CI"):
            pytest.fail(f"the browser test must run in CI; missing: {', '.join(missing)}")
        pytest.skip(f"missing: {', '.join(missing)}")


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@pytest.fixture
def viewer():
    """A ``torchpt view`` process on a free port; yields its URL."""
    _requirements()
    port = _free_port()
    height = "160" if UPDATE_DOCS else "40"
    env = {**os.environ, "PYTHONPATH": str(ROOT), "OMP_NUM_THREADS": "1"}
    proc = subprocess.Popen([sys.executable, "-m", "torchpt", "view", "cornell", "--port", str(port), "--device", "cpu",
                             "--height", height], stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                            env=env, cwd=ROOT)
    try:
        line = proc.stdout.readline()
        assert line.strip() == f"torchpt: viewer at http://localhost:{port}", (line, proc.stderr.read())
        yield f"http://127.0.0.1:{port}"
    finally:
        proc.send_signal(signal.SIGINT)
        try:
            _, err = proc.communicate(timeout=20)
        except subprocess.TimeoutExpired:
            proc.kill()
            raise
    assert proc.returncode == 0 and "Traceback" not in err, err


def _frame_info(page) -> tuple[str, float, int, int]:
    m = FRAME_INFO.search(page.inner_text("body"))
    assert m, "the page shows no frame information"
    return m.group(1), float(m.group(2)), int(m.group(3)), int(m.group(4))


def _canvas_pixels(page) -> np.ndarray:
    """The image part of a screenshot: the canvas left of the control panel (which
    floats over the right 400 pixels) and below the software-WebGL notice."""
    from torchpt.io.images import read_image_info

    shot = np.round(read_image_info(page.screenshot())[0][..., :3] * 255).astype(np.int16)
    w, h = VIEWPORT["width"], VIEWPORT["height"]
    return shot[h // 4:, w // 5: w - 420]


def _changed(a: np.ndarray, b: np.ndarray) -> float:
    """The share of pixels that differ by more than JPEG noise."""
    return float((np.abs(a - b).max(axis=-1) > 8).mean())


def _wait_for_canvas_change(page, ref: np.ndarray, timeout_ms: int = 20_000) -> np.ndarray:
    """Screenshots until the canvas differs from ``ref`` in over 1% of its pixels (the
    frame has to travel and be drawn by software WebGL); the last one."""
    end = time.monotonic() + timeout_ms / 1000
    while True:
        now = _canvas_pixels(page)
        if _changed(now, ref) > 0.01:
            return now
        if time.monotonic() > end:
            raise AssertionError(f"the image on the page did not change ({_changed(now, ref):.2%} of pixels)")
        page.wait_for_timeout(250)


def _dismiss_notice(page) -> None:
    """Close viser's "software WebGL" notice (it covers the image's corner)."""
    close = page.locator(".mantine-Notification-closeButton")
    if close.count():
        close.first.click()


def _choose(page, label: str, option: str) -> None:
    page.get_by_label(label, exact=True).click()
    page.get_by_role("option", name=option, exact=True).click()


def test_page_renders_denoises_and_shows_the_normal_view(viewer, tmp_path):
    from playwright.sync_api import sync_playwright

    with sync_playwright() as p:
        ctx = p.chromium.launch_persistent_context(str(tmp_path / "profile"), executable_path=str(CHROMIUM),
                                                   headless=True, args=ARGS, viewport=VIEWPORT)
        try:
            page = ctx.new_page()
            page.goto(viewer)
            want = 48 if UPDATE_DOCS else 2
            page.wait_for_function(f"() => {{ const m = /spp (\\d+)/.exec(document.body.innerText); "
                                   f"return m && +m[1] >= {want}; }}", timeout=(300_000 if UPDATE_DOCS else 40_000))

            _dismiss_notice(page)
            # Stop adding samples, so that only the denoiser changes the image from here on.
            page.get_by_role("button", name="Pause", exact=True).click()
            page.get_by_role("button", name="Resume", exact=True).wait_for(timeout=10_000)
            beauty = _canvas_pixels(page)
            _choose(page, "view", "split")
            page.wait_for_function("() => /view split .*frame/.test(document.body.innerText)", timeout=20_000)
            view, mean_before, nonfinite, _ = _frame_info(page)
            assert view == "split" and nonfinite == 0 and np.isfinite(mean_before)
            split = _wait_for_canvas_change(page, beauty)  # the denoised half and the line between the halves
            if UPDATE_DOCS:
                page.wait_for_timeout(1000)
                page.screenshot(path=str(ROOT / "docs" / "images" / "viewer.png"))
            # The denoised image alone: the panel hides much of a split view's right half.
            _choose(page, "view", "denoised")
            page.wait_for_function("() => /view denoised .*frame/.test(document.body.innerText)", timeout=20_000)
            view, mean_before, nonfinite, _ = _frame_info(page)
            assert view == "denoised" and nonfinite == 0 and np.isfinite(mean_before)
            _wait_for_canvas_change(page, split)  # the left half is denoised now too
            page.wait_for_timeout(500)
            before = _canvas_pixels(page)

            # The colour weight φ_c to its low end (log10 φ_c = -5): every colour difference stops
            # the filter, so the denoised image turns as noisy as the input.
            slider = page.locator("[role=slider]").nth(2)
            default = DenoiseSettings().phi("phi_color")  # the slider starts at the default φ_c
            assert slider.get_attribute("aria-valuenow") == f"{round(math.log10(default), 2):g}"
            slider.focus()
            slider.press("Home")
            page.wait_for_function(
                f"() => {{ const m = /view denoised · mean ([-+0-9.eE]+)/.exec(document.body.innerText); "
                f"return m && +m[1] != {mean_before!r}; }}", timeout=20_000)
            view, mean_after, nonfinite, _ = _frame_info(page)
            assert view == "denoised" and nonfinite == 0 and np.isfinite(mean_after) and mean_after != mean_before
            assert "φ_c 1e-05" in page.inner_text("body")
            after = _wait_for_canvas_change(page, before)
            shot = tmp_path / "viewer.png"
            page.screenshot(path=str(shot))

            _choose(page, "view", "normal")
            page.wait_for_function("() => /view normal .*frame/.test(document.body.innerText)", timeout=20_000)
            view, mean, nonfinite, _ = _frame_info(page)
            assert view == "normal" and nonfinite == 0 and 0 < mean < 1
            _wait_for_canvas_change(page, after)
            page.screenshot(path=str(tmp_path / "viewer_normal.png"))
            print(f"screenshots: {shot}, {tmp_path / 'viewer_normal.png'}")
        finally:
            ctx.close()
