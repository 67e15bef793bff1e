"""Recordings (app/record.py): .viser bytes and a self-contained HTML player.

The HTML test opens the file via file:// in headless Chromium with the network disabled
(offline context) and checks that the robot node moves over time (the animation plays).
"""

from __future__ import annotations

import os
import time

import pytest

from app.record import CLIENT_HTML, record_trajectories, recording_html
from polarmpc_core import MPCConfig, make_controller, simulate


@pytest.fixture(scope="module")
def recording():
    c = MPCConfig()
    a = simulate(make_controller("constant", c), (-1.5, -1.0, 0.0), (0.0, 0.0, 1.5708), duration=6.0)
    b = simulate(make_controller("constant", c.replace(T=0.2)), (-1.5, -1.0, 0.0), (0.0, 0.0, 1.5708), duration=6.0)
    return record_trajectories([a, b], ["T=0.1", "T=0.2"], fps=15.0)


def test_viser_bytes_and_html(recording, tmp_path):
    assert recording.frames > 10 and len(recording.data) > 500
    html = recording.html()
    assert "window.__VISER_EMBED_DATA__=" in html and html.count("</html>") == 1
    # Self-contained: no external script or stylesheet is referenced.
    assert "<script src=" not in html and 'rel="stylesheet"' not in html
    assert len(html) > CLIENT_HTML.stat().st_size
    p = recording.save(tmp_path / "run.viser")
    assert p.read_bytes() == recording.data
    assert recording_html(b"x") != recording_html(b"y")


def test_bad_arguments():
    with pytest.raises(ValueError):
        record_trajectories([])
    c = MPCConfig()
    tr = simulate(make_controller("constant", c), (-1, 0, 0), (0, 0, 0), duration=1.0)
    with pytest.raises(ValueError):
        record_trajectories([tr], fps=0.0)


@pytest.mark.browser
def test_html_plays_offline_in_chromium(recording, tmp_path):
    from app._browser import CHROMIUM, launch

    if not os.path.exists(CHROMIUM):
        pytest.skip(f"{CHROMIUM} is absent")
    sync_api = pytest.importorskip("playwright.sync_api")
    path = recording.save(tmp_path / "run.html")
    js_pos = ("() => { const o = window.__viserMutable.nodeRefFromName['/robot_0'];"
              " o.updateWorldMatrix(true, false); const e = o.matrixWorld.elements; return [e[12], e[13], e[14]]; }")
    with sync_api.sync_playwright() as p:
        browser = launch(p)
        try:
            ctx = browser.new_context(offline=True)
            page = ctx.new_page()
            errors: list[str] = []
            external: list[str] = []
            page.on("pageerror", lambda e: errors.append(str(e)))
            page.on("request", lambda r: external.append(r.url) if r.url.startswith("http") else None)
            page.goto(path.as_uri())
            page.wait_for_function(
                "() => { const m = window.__viserMutable; return !!m && m.nodeRefFromName['/robot_0'] !== undefined"
                " && m.nodeRefFromName['/robot_1'] !== undefined && m.nodeRefFromName['/target'] !== undefined; }",
                timeout=60_000,
            )
            seen = []
            for _ in range(8):
                seen.append(tuple(round(v, 4) for v in page.evaluate(js_pos)))
                time.sleep(0.3)
            assert len(set(seen)) >= 3, f"the robot did not move: {seen}"
            assert not errors, errors
            assert not external, f"the offline player fetched {external}"
        finally:
            browser.close()
