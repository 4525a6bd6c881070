"""The exported viewer of a robot run in a real browser: headless Chromium (the
distribution's ``chromium``, driven by playwright, never a downloaded browser), offline, a
fresh profile. No console errors, the robot on the canvas, the time slider moves it.

Screenshots are kept under the test's ``tmp_path`` and, when ``TORCHIKKT_ARTIFACTS`` names a
folder, copied there. The test skips only where Chromium (or playwright) is missing and the
run is not CI (``CI`` unset); in CI a missing browser fails it.
"""

from __future__ import annotations

import os
import shutil
from pathlib import Path

import numpy as np
import pytest

CHROMIUM_FLAGS = [
    "--headless",
    "--no-sandbox",
    "--disable-gpu",
    "--disable-background-networking",
    "--disable-component-update",
    "--disable-sync",
    "--no-first-run",
    # WebGL without a GPU: ANGLE on SwiftShader (CPU)
    "--use-angle=swiftshader",
    "--enable-unsafe-swiftshader",
]
VIEWPORT = {"width": 1000, "height": 700}


def chromium_path() -> str | None:
    for name in ("chromium", "chromium-browser"):
        found = shutil.which(name)
        if found:
            return found
    return "/usr/bin/chromium" if Path("/usr/bin/chromium").is_file() else None


def browser_or_skip():
    """``(sync_playwright, chromium path)``; skips (printing why) only outside CI."""
    why = None
    try:
        from playwright.sync_api import sync_playwright
    except ImportError:
        sync_playwright, why = (
            None,
            "the playwright package is not installed (pip install -e '.[dev]')",
        )
    path = chromium_path()
    if path is None:
        why = why or "no chromium on PATH (apt-get install -y chromium)"
    if why is not None:
        if os.environ.get("CI"):
            pytest.fail(f"CI must run the browser test: {why}")
        print(f"skipping the browser test: {why}")
        pytest.skip(why)
    return sync_playwright, path


def keep(path: Path) -> None:
    folder = os.environ.get("TORCHIKKT_ARTIFACTS")
    if folder:
        Path(folder).mkdir(parents=True, exist_ok=True)
        shutil.copy(path, Path(folder) / path.name)


def orange_pixels(png: Path, box: tuple[float, float, float, float]) -> int:
    """Pixels of the arm's orange (URDF colour 1.0 0.42 0.04, shaded) in a region given as
    fractions ``(left, top, right, bottom)`` of the image."""
    from PIL import Image

    img = np.asarray(Image.open(png).convert("RGB")).astype(int)
    h, w, _ = img.shape
    left, top, right, bottom = box
    r, g, b = np.moveaxis(
        img[int(top * h) : int(bottom * h), int(left * w) : int(right * w)], -1, 0
    )
    return int(((r > 120) & (r > 1.6 * g) & (g > 1.5 * b)).sum())


def test_robot_run_viewer_in_chromium(robot_run, tmp_path):
    sync_playwright, chromium = browser_or_skip()
    _, run = robot_run
    page_file = run / "viewer.html"
    problems: list[str] = []
    requests: list[str] = []
    shots = {k: tmp_path / f"viewer_step_{k}.png" for k in ("first", "last")}
    with sync_playwright() as pw:
        context = pw.chromium.launch_persistent_context(
            str(tmp_path / "profile"),  # a fresh user-data dir
            executable_path=chromium,
            headless=True,
            args=CHROMIUM_FLAGS,
            viewport=VIEWPORT,
            offline=True,
        )
        try:
            page = context.new_page()
            page.on("console", lambda m: problems.append(m.text) if m.type == "error" else None)
            page.on("pageerror", lambda e: problems.append(str(e)))
            page.on("request", lambda r: requests.append(r.url))
            page.goto(page_file.resolve().as_uri())
            page.wait_for_function("window.torchikkt && window.torchikkt.ready", timeout=30000)
            page.wait_for_timeout(300)  # a few animation frames
            page.screenshot(path=str(shots["first"]))
            slider = page.locator("#torchikkt-time")
            slider.focus()
            page.keyboard.press("End")  # the last step, as a user would
            page.wait_for_function("window.torchikkt.step === 16", timeout=10000)
            page.wait_for_timeout(300)
            page.screenshot(path=str(shots["last"]))
            label = page.locator("#torchikkt-step").inner_text()
            active = page.locator("#torchikkt-active").inner_text()
            lines = page.locator("#torchikkt-multipliers polyline.multiplier").count()
        finally:
            context.close()
    for shot in shots.values():
        keep(shot)
    assert problems == []
    assert [u for u in requests if not u.startswith("file://")] == []
    assert label.startswith("step 16 / 16") and "touch (equality)" in active
    assert lines >= 1  # the fitted contact force of the touch
    scene = (0.3, 0.05, 0.8, 0.75)  # the middle of the 3-D pane, above the panel
    first, last = orange_pixels(shots["first"], scene), orange_pixels(shots["last"], scene)
    assert first > 2000 and last > 2000, (first, last)
    from PIL import Image

    a = np.asarray(Image.open(shots["first"]).convert("RGB")).astype(int)
    b = np.asarray(Image.open(shots["last"]).convert("RGB")).astype(int)
    changed = (np.abs(a - b).sum(-1) > 30).sum()
    assert changed > 2000, changed  # the arms moved
