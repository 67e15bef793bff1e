"""End-to-end test in a real headless Chromium (Debian's ``chromium``, driven by Playwright).

The page loads, the WebGL canvas renders the scene (checked on its pixels), moving a
slider with the keyboard changes the server-side configuration, and dragging the
``/target`` gizmo with the mouse changes the target. The gizmo's screen position is found
by projecting its scene node (``window.__viserMutable.nodeRefFromName``) through the live
camera. Skipped with a reason when Chromium or Playwright is absent.
"""

from __future__ import annotations

import io
import math
import os
import time
from typing import Iterator

import numpy as np
import pytest

from app._browser import CHROMIUM, launch, png_to_array, project, wait_for_scene
from app.server import AppHandle, start

pytestmark = pytest.mark.browser

if not os.path.exists(CHROMIUM):
    pytest.skip(f"{CHROMIUM} is absent (apt-get install chromium)", allow_module_level=True)
sync_api = pytest.importorskip("playwright.sync_api", reason="playwright is not installed (pip install playwright)")


def _wait(pred, timeout: float = 15.0) -> bool:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if pred():
            return True
        time.sleep(0.05)
    return bool(pred())


@pytest.fixture(scope="module")
def app() -> Iterator[AppHandle]:
    # Constant gains keep every preview to milliseconds; this test is about the page.
    handle = start("127.0.0.1", 0, solver="constant", preview_duration=12.0, out=io.StringIO())
    # Without the HDR environment map: SwiftShader takes 10-20 s to decode it (viser keeps
    # the canvas at 5 % opacity until then); the scene is lit by the default lights.
    handle.server.scene.configure_environment_map(hdri=None)
    assert handle.loop.wait_preview(30) is not None
    yield handle
    handle.stop()


@pytest.fixture(scope="module")
def page(app: AppHandle):
    with sync_api.sync_playwright() as p:
        browser = launch(p)
        pg = browser.new_page(viewport={"width": 960, "height": 640})
        pg.goto(app.url)
        wait_for_scene(pg)
        yield pg
        browser.close()


def test_page_loads_and_canvas_renders_the_scene(app: AppHandle, page) -> None:
    assert page.get_by_text("Q α", exact=True).count() == 1
    assert page.get_by_role("button", name="Play").count() >= 1
    # Software WebGL fades the scene in; poll until the robot's blue and the preview's
    # purple show up in the canvas pixels.
    # Only the part of the view between the start and the target: decoding stays cheap.
    a, z = project(page, "/start"), project(page, "/target")
    assert a is not None and z is not None
    x0, x1 = sorted((a[0], z[0]))
    y0, y1 = sorted((a[1], z[1]))
    clip = {"x": max(0.0, x0 - 60), "y": max(0.0, y0 - 60), "width": x1 - x0 + 120, "height": y1 - y0 + 120}
    img = None
    for _ in range(60):
        img = png_to_array(page.screenshot(clip=clip))[..., :3].astype(int)
        r, g, b = img[..., 0], img[..., 1], img[..., 2]
        blue = np.count_nonzero((b > r + 60) & (b > g + 30))
        purple = np.count_nonzero((r > g + 50) & (b > g + 50))
        if blue > 200 and purple > 50:
            break
        time.sleep(0.25)
    assert img is not None
    colours = np.unique(img.reshape(-1, 3), axis=0).shape[0]
    assert colours > 50, "the canvas looks blank"
    assert blue > 200 and purple > 50, (blue, purple)


def test_moving_a_slider_in_the_page_changes_the_server_config(app: AppHandle, page) -> None:
    before = app.loop.snapshot().config.Q[1, 1]
    row = page.get_by_text("Q α", exact=True).locator("xpath=ancestor::div[.//*[@role='slider']][1]")
    thumb = row.locator("[role=slider]").first
    thumb.focus()
    for _ in range(5):
        page.keyboard.press("ArrowRight")  # 5 steps of 0.1
    assert _wait(lambda: app.loop.snapshot().config.Q[1, 1] == pytest.approx(before + 0.5))
    assert app.panel.params["Q1"].value == pytest.approx(before + 0.5)


def _frames(page, n: int = 2) -> None:
    """Let the page render ``n`` animation frames (the gizmo is hit-tested on rendered geometry)."""
    page.evaluate("n => new Promise(r => { const f = k => k ? requestAnimationFrame(() => f(k - 1)) : r(); f(n); })", n)


def _drag_x_arrow(page, name: str, pixels: float) -> None:
    origin = project(page, name)
    tip = project(page, name, (0.3, 0.0, 0.0))  # on the gizmo's local x arrow
    assert origin is not None and tip is not None
    dx, dy = tip[0] - origin[0], tip[1] - origin[1]
    n = math.hypot(dx, dy)
    assert n > 5, "the gizmo is not on screen"
    page.mouse.move(*tip)
    _frames(page)
    page.mouse.down()
    # Few, large moves: every input event waits for a software-rendered frame.
    for i in range(1, 5):
        page.mouse.move(tip[0] + dx / n * pixels * i / 4, tip[1] + dy / n * pixels * i / 4)
    page.mouse.up()


def test_dragging_the_target_gizmo_changes_the_target(app: AppHandle, page) -> None:
    before = app.loop.snapshot().targets[0]
    _frames(page, 3)
    for _attempt in range(3):  # a loaded machine can drop the first pointer events
        _drag_x_arrow(page, "/target", 60.0)
        if _wait(lambda: app.loop.snapshot().targets[0] != before, 8.0):
            break
    assert _wait(lambda: app.loop.snapshot().targets[0] != before)
    # The drag arrives as several throttled updates: wait for the last one.
    after, since = app.loop.snapshot().targets[0], time.monotonic()
    while time.monotonic() - since < 0.8:
        time.sleep(0.1)
        now = app.loop.snapshot().targets[0]
        if now != after:
            after, since = now, time.monotonic()
    # Dragged along the target's heading (its local x axis), yaw unchanged.
    moved = (after[0] - before[0], after[1] - before[1])
    assert math.hypot(*moved) > 0.1
    heading = (math.cos(before[2]), math.sin(before[2]))
    assert abs(moved[0] * heading[1] - moved[1] * heading[0]) < 0.02
    assert after[2] == pytest.approx(before[2], abs=1e-6)
    # And the preview follows the new target.
    snap = app.loop.wait_preview(30)
    assert snap is not None and snap.preview_poses is not None
    end = snap.preview_poses[-1]
    assert math.hypot(end[0] - after[0], end[1] - after[1]) < 0.05
