"""Headless-Chromium helpers shared by ``tests/test_browser.py`` and the screenshot tool.

Playwright's own browser download does not work here, so Debian's ``/usr/bin/chromium``
is launched with software WebGL (SwiftShader through ANGLE). Run this module to
regenerate the README screenshot::

    python -m app._browser docs/app.png

Not used by the app at runtime.
"""

from __future__ import annotations

import io
import struct
import sys
import time
import zlib
from pathlib import Path
from typing import Any

import numpy as np

__all__ = ["CHROMIUM", "LAUNCH_ARGS", "launch", "wait_for_scene", "project", "png_to_array", "screenshot"]

CHROMIUM = "/usr/bin/chromium"
LAUNCH_ARGS = [
    "--no-sandbox",
    "--disable-gpu",
    "--disable-background-networking",
    "--disable-component-update",
    "--disable-sync",
    "--no-first-run",
    # No GPU: WebGL through ANGLE's SwiftShader backend (plain --use-gl=swiftshader is gone
    # from current Chromium; without "unsafe" it refuses software WebGL).
    "--use-angle=swiftshader",
    "--enable-unsafe-swiftshader",
]

_PROJECT_JS = """([name, lx, ly, lz]) => {
  const m = window.__viserMutable;
  const obj = m.nodeRefFromName[name];
  if (!obj || !m.camera || !m.canvas) return null;
  obj.updateWorldMatrix(true, false);
  const V = obj.position.constructor;  // THREE.Vector3, without a global THREE
  const p = obj.localToWorld(new V(lx, ly, lz));
  p.project(m.camera);
  const r = m.canvas.getBoundingClientRect();
  return [r.left + (p.x + 1) / 2 * r.width, r.top + (1 - p.y) / 2 * r.height];
}"""


def launch(playwright: Any) -> Any:
    """A headless Chromium browser from Debian's package."""
    return playwright.chromium.launch(executable_path=CHROMIUM, args=LAUNCH_ARGS, headless=True)


def wait_for_scene(page: Any, names: tuple[str, ...] = ("/robot", "/target", "/start"), timeout: float = 60.0) -> None:
    """Wait until viser's client has mounted the scene nodes ``names`` and shows the canvas.

    viser keeps the canvas at 5 % opacity until its environment map has loaded, which
    takes seconds with software WebGL; the wait includes that.
    """
    cond = " && ".join(f"m.nodeRefFromName[{n!r}] !== undefined" for n in names)
    page.wait_for_function(
        f"() => {{ const m = window.__viserMutable; return !!m && !!m.camera && !!m.canvas && {cond}"
        " && (m.canvas.style.opacity === '' || Number(m.canvas.style.opacity) >= 1); }",
        timeout=timeout * 1000,
    )


def project(page: Any, name: str, local: tuple[float, float, float] = (0.0, 0.0, 0.0)) -> tuple[float, float] | None:
    """Page coordinates of a point given in the local frame of scene node ``name``.

    Uses ``window.__viserMutable.nodeRefFromName`` (viser's client exposes it for E2E
    tests) and the live three.js camera, so it is right whatever the view.
    """
    out = page.evaluate(_PROJECT_JS, [name, *local])
    return None if out is None else (float(out[0]), float(out[1]))


def png_to_array(data: bytes) -> np.ndarray:
    """Decode an 8-bit RGB/RGBA, non-interlaced PNG (what Chromium writes) to ``(h, w, c)``.

    A few lines of zlib instead of a Pillow dependency.
    """
    if data[:8] != b"\x89PNG\r\n\x1a\n":
        raise ValueError("not a PNG")
    pos, idat, width = 8, [], 0
    height = ctype = 0
    while pos < len(data):
        (n,) = struct.unpack(">I", data[pos : pos + 4])
        kind = data[pos + 4 : pos + 8]
        body = data[pos + 8 : pos + 8 + n]
        pos += 12 + n
        if kind == b"IHDR":
            width, height, depth, ctype, _, _, interlace = struct.unpack(">IIBBBBB", body)
            if depth != 8 or ctype not in (2, 6) or interlace:
                raise ValueError("only 8-bit RGB/RGBA non-interlaced PNGs are supported")
        elif kind == b"IDAT":
            idat.append(body)
        elif kind == b"IEND":
            break
    ch = 3 if ctype == 2 else 4
    raw = zlib.decompress(b"".join(idat))
    stride = width * ch
    out = np.zeros((height, stride), dtype=np.int32)
    prev = np.zeros(stride, dtype=np.int32)
    for y in range(height):
        f = raw[y * (stride + 1)]
        line = np.frombuffer(raw, np.uint8, stride, y * (stride + 1) + 1).astype(np.int32)
        if f == 0:
            cur = line
        elif f == 2:
            cur = (line + prev) & 0xFF
        else:  # Sub, Average, Paeth depend on the left neighbour: per pixel
            cur = np.zeros(stride, dtype=np.int32)
            for i in range(stride):
                a = cur[i - ch] if i >= ch else 0
                b = prev[i]
                c = prev[i - ch] if i >= ch else 0
                if f == 1:
                    pred = a
                elif f == 3:
                    pred = (a + b) >> 1
                else:
                    p = a + b - c
                    pa, pb, pc = abs(p - a), abs(p - b), abs(p - c)
                    pred = a if pa <= pb and pa <= pc else (b if pb <= pc else c)
                cur[i] = (line[i] + pred) & 0xFF
        out[y] = cur
        prev = cur
    return out.reshape(height, width, ch).astype(np.uint8)


def screenshot(path: str | Path, *, width: int = 1600, height: int = 1300) -> None:
    """Start the app, drive a two-target run a few seconds in, and save a screenshot."""
    from playwright.sync_api import sync_playwright

    from .server import start
    from .state import AddTarget, SetPlaying

    handle = start("127.0.0.1", 0, out=io.StringIO())
    try:
        loop = handle.loop
        loop.submit(AddTarget())
        assert loop.wait_preview(60) is not None
        loop.submit(SetPlaying(playing=True))
        loop.wait_for(lambda s: s.t >= 3.2, timeout=60)
        loop.submit(SetPlaying(playing=False))
        time.sleep(0.5)
        with sync_playwright() as p:
            browser = launch(p)
            page = browser.new_page(viewport={"width": width, "height": height})
            page.goto(handle.url)
            wait_for_scene(page)
            # Hide the "software WebGL" warning that headless Chromium triggers.
            page.add_style_tag(content=".mantine-Notifications-root { display: none !important; }")
            time.sleep(1.0)
            Path(path).parent.mkdir(parents=True, exist_ok=True)
            page.screenshot(path=str(path))
            browser.close()
    finally:
        handle.stop()


if __name__ == "__main__":
    screenshot(sys.argv[1] if len(sys.argv) > 1 else "docs/app.png")
