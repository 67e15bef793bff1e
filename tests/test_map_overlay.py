"""Convergence-map overlay in the app (app/map_overlay.py and its wiring in app/state.py,
app/panel.py): orientation of the ground image, background computation with progress,
cancellation, toggling and hostile client values."""

from __future__ import annotations

import io
import logging
import math
import threading
import time
from pathlib import Path
from typing import Iterator

import numpy as np
import pytest
import viser

from polarmpc_core import MPCConfig
from polarmpc_core.maps import ConvergenceMap, convergence_map, map_to_rgb

from app._testing import FakeClient
from app.map_overlay import MAP_NODE, MAP_Z, MapJob, MapUpdate, MapWorker, image_pixel_to_local, overlay_image
from app.server import AppHandle, start
from app.state import ComputeMap, SetMapOptions, SetPlaying, SetPose

TARGET = (0.0, 0.0, math.pi / 2)
TINY = dict(resolution=6, duration=8.0, solver="constant")


@pytest.fixture(scope="module")
def app() -> Iterator[AppHandle]:
    handle = start("127.0.0.1", 0, preview_duration=8.0, solver="constant", out=io.StringIO())
    assert handle.loop.wait_preview(30) is not None
    yield handle
    handle.stop()


@pytest.fixture(autouse=True)
def _map_off(request: pytest.FixtureRequest) -> Iterator[None]:
    yield
    if "app" in request.fixturenames:
        handle: AppHandle = request.getfixturevalue("app")
        handle.loop.submit(SetPlaying(playing=False))
        handle.loop.submit(SetMapOptions(show=False))
        handle.loop.submit(SetPose(kind="target", index=0, pose=TARGET))
        assert handle.loop.wait_for(lambda s: not s.map_on and s.targets[0] == TARGET, 10) is not None


@pytest.fixture
def app_errors(caplog: pytest.LogCaptureFixture) -> Iterator[None]:
    caplog.set_level(logging.WARNING)
    yield
    bad = [r.getMessage() for r in caplog.records if r.name.startswith("app") and r.levelno >= logging.ERROR]
    assert not bad, bad


def _wait(pred, timeout: float = 10.0) -> bool:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if pred():
            return True
        time.sleep(0.02)
    return bool(pred())


def _rendered(app: AppHandle, timeout: float = 15.0):
    snap = app.loop.wait_for(lambda s: s.map_on and s.map_generation > 0 and s.map_rendered == s.map_generation,
                             timeout)
    assert snap is not None, "the map was not rendered"
    return snap


# -- orientation ---------------------------------------------------------------------------------
def _pixel_world(m: ConvergenceMap, img: np.ndarray, row: int, col: int) -> tuple[float, float]:
    x0, x1, y0, y1 = m.bounds
    lx, ly = image_pixel_to_local(row, col, img.shape[0], img.shape[1], x1 - x0, y1 - y0)
    return 0.5 * (x0 + x1) + lx, 0.5 * (y0 + y1) + ly  # identity orientation at the map's centre


def test_viser_client_draws_images_as_modelled() -> None:
    # image_pixel_to_local models viser's client (PlaneGeometry + flipY texture, mesh rotated
    # by pi about x); fail loudly if a viser upgrade changes that.
    src = Path(viser.__file__).parent / "client" / "src" / "ThreeAssets.tsx"
    if not src.exists():
        pytest.skip("viser's client sources are not installed")
    text = src.read_text(encoding="utf-8")
    body = text[text.index("export const ViserImage"):][:1500]
    assert "rotation={new THREE.Euler(Math.PI, 0.0, 0.0)}" in body and "planeGeometry" in body


def test_one_converged_corner_lands_where_it_should() -> None:
    R = 5
    t = np.full((R, R), np.nan)
    t[0, R - 1] = 2.0  # cell (x[-1], y[0]): the south-east corner
    m = ConvergenceMap(x=np.linspace(-0.8, 0.8, R) + 1.0, y=np.linspace(-0.8, 0.8, R) - 2.0, t_conv=t,
                       lower_bound=np.ones((R, R)), final_pose=np.zeros((R, R, 3)), target=(1.0, -2.0, 0.0),
                       heading=0.0, extent=1.0, solver="constant", mode="continuous", duration=5.0,
                       early_stop=1.0)
    img = overlay_image(m, min_pixels=50)
    rows, cols = np.nonzero(img[..., 3] > 200)
    assert rows.size > 0
    pts = np.array([_pixel_world(m, img, r, c) for r, c in zip(rows, cols)])
    assert np.all(pts[:, 0] > 1.0 + 0.6) and np.all(pts[:, 1] < -2.0 - 0.6), "the corner is not south-east"
    # ... and the image row 0 is the southern row (viser flips it to -y).
    assert img[0, -1, 3] > 200 and img[-1, 0, 3] < 200


def test_every_cell_colour_lands_on_its_cell() -> None:
    m = convergence_map(TARGET, 1.0, 6, 0.0, solver="constant", duration=3.0, workers=1)
    assert 0 < m.converged.sum() < m.t_conv.size, "want a map with both converged and grey cells"
    img = overlay_image(m, min_pixels=30)
    expected = map_to_rgb(m.t_conv, origin="lower")
    k = img.shape[0] // m.resolution
    step = 2 * m.extent / m.resolution
    x0, _, y0, _ = m.bounds
    for row in range(0, img.shape[0], 3):
        for col in range(0, img.shape[1], 3):
            wx, wy = _pixel_world(m, img, row, col)
            i, j = int((wy - y0) // step), int((wx - x0) // step)
            assert tuple(img[row, col, :3]) == tuple(expected[i, j]), (row, col, i, j)
            assert (img[row, col, 3] > 200) == bool(np.isfinite(m.t_conv[i, j]))
    assert k >= 5


# -- the worker --------------------------------------------------------------------------------
def test_worker_new_job_cancels_old() -> None:
    got: list[MapUpdate] = []
    done = threading.Event()

    def deliver(u: MapUpdate) -> None:
        got.append(u)
        if u.generation == 2 and u.final:
            done.set()

    w = MapWorker(deliver)
    try:
        slow = MapJob(1, TARGET, 1.5, 20, 0.0, "exact", MPCConfig(), 20.0)  # minutes
        w.submit(slow)
        assert _wait(lambda: any(u.generation == 1 for u in got), 5)
        time.sleep(0.3)
        t0 = time.perf_counter()
        w.submit(MapJob(2, TARGET, 1.0, 6, 0.0, "constant", MPCConfig(), 8.0))
        assert done.wait(15)
        assert time.perf_counter() - t0 < 10
    finally:
        w.stop()
    assert w.cancelled == 1 and w.completed == 1
    assert not any(u.final for u in got if u.generation == 1), "the abandoned map completed"
    final = [u for u in got if u.generation == 2 and u.final][-1]
    assert final.error is None and final.result is not None and final.result.resolution == 6
    assert final.done == final.total == 36


# -- in the app ----------------------------------------------------------------------------------
def test_toggle_shows_and_hides_the_node(app: AppHandle, app_errors) -> None:
    loop = app.loop
    with FakeClient(app.port) as client:
        assert _wait(lambda: len(app.server.get_clients()) >= 1)
        loop.submit(SetMapOptions(show=False, **TINY))
        assert loop.wait_for(lambda s: s.map_resolution == 6, 5) is not None
        time.sleep(0.2)
        mark = client.mark()
        client.set_gui_value(app.panel.map_show, True)  # the checkbox, from a tab
        snap = _rendered(app)
        assert snap.map_visible and snap.map_progress == 100.0 and snap.map_cells == 36
        img = client.wait_for(lambda m: m.get("type") == "ImageMessage" and m.get("name") == MAP_NODE, since=mark)
        assert img is not None
        props = img.message["props"]
        assert props["render_width"] == pytest.approx(3.0) and props["render_height"] == pytest.approx(3.0)
        node = loop._map_overlay.node  # noqa: SLF001
        assert node is not None and tuple(node.position) == pytest.approx((0.0, 0.0, MAP_Z)) and MAP_Z < 0
        assert "converged" in app.panel.map_status.content and "Legend" in app.panel.map_legend.content
        mark = client.mark()
        client.set_gui_value(app.panel.map_show, False)
        assert loop.wait_for(lambda s: not s.map_visible and not s.map_on, 5) is not None
        hidden = client.wait_for(lambda m: m.get("type") == "SetSceneNodeVisibilityMessage"
                                 and m.get("name") == MAP_NODE and m.get("visible") is False, since=mark)
        assert hidden is not None
        # Shown again with nothing changed: the same map, no recomputation.
        gen = loop.snapshot().map_generation
        client.set_gui_value(app.panel.map_show, True)
        snap = _rendered(app)
        assert snap.map_generation == gen and snap.map_visible
        # A moved target recomputes the map around it.
        loop.submit(SetPose(kind="target", index=0, pose=(1.0, 0.5, 0.0)))
        snap = loop.wait_for(lambda s: s.map_generation > gen and s.map_rendered == s.map_generation, 15)
        assert snap is not None
        m = loop.map_result()
        assert m.target == (1.0, 0.5, 0.0) and m.bounds == pytest.approx((-0.5, 2.5, -1.0, 2.0))
        assert tuple(loop._map_overlay.node.position) == pytest.approx((1.0, 0.5, MAP_Z))  # noqa: SLF001


def test_map_computes_in_background_while_the_loop_steps(app: AppHandle, app_errors) -> None:
    loop = app.loop
    loop.submit(SetPlaying(playing=True))
    assert _wait(lambda: loop.snapshot().frames > 5, 5)
    s0 = loop.snapshot()
    t0 = time.perf_counter()
    loop.submit(SetMapOptions(show=True, resolution=20, duration=20.0, solver="constant"))
    seen: list[float] = []
    while time.perf_counter() - t0 < 15:
        s = loop.snapshot()
        seen.append(s.map_progress)
        if s.map_generation > 0 and s.map_rendered == s.map_generation:
            break
        time.sleep(0.02)
    elapsed = time.perf_counter() - t0
    s1 = loop.snapshot()
    assert s1.map_rendered == s1.map_generation and s1.map_progress == 100.0 and s1.map_done == s1.map_total == 400
    assert app.panel.map_progress.value == 100.0
    assert any(0.0 < p < 100.0 for p in seen), "no intermediate progress was shown"
    # The animation went on while the map was computed: frames rendered and the robot moved.
    assert elapsed > 0.3
    assert s1.frames - s0.frames >= 8 * elapsed, (s1.frames - s0.frames, elapsed)
    assert s1.k > s0.k + 2


def test_new_request_in_the_app_cancels_the_old(app: AppHandle, app_errors) -> None:
    loop = app.loop
    worker = loop._map_worker  # noqa: SLF001
    cancelled = worker.cancelled
    loop.submit(SetMapOptions(show=True, resolution=24, duration=20.0, solver="exact"))  # minutes
    assert loop.wait_for(lambda s: s.map_on and 0 < s.map_total == 576, 5) is not None
    time.sleep(0.5)
    assert "minutes" in app.panel.map_status.content  # the status warns about the slow solver
    loop.submit(SetMapOptions(show=True, **TINY))
    snap = _rendered(app)
    assert loop.map_result().solver == "constant" and snap.map_cells == 36
    assert _wait(lambda: worker.cancelled == cancelled + 1, 5)
    # "Compute" recomputes even when nothing changed.
    loop.submit(ComputeMap())
    assert loop.wait_for(lambda s: s.map_generation == snap.map_generation + 1
                         and s.map_rendered == s.map_generation, 15) is not None


def test_hostile_map_values_are_clamped_or_rejected(app: AppHandle, app_errors) -> None:
    p = app.panel
    loop = app.loop
    with FakeClient(app.port) as client:
        assert _wait(lambda: len(app.server.get_clients()) >= 1)
        client.set_gui_value(p.map_resolution, 10**9)
        assert _wait(lambda: p.map_resolution.value == 60 and loop.snapshot().map_resolution == 60)
        client.set_gui_value(p.map_resolution, 0)
        assert _wait(lambda: p.map_resolution.value == 4 and loop.snapshot().map_resolution == 4)
        client.set_gui_value(p.map_resolution, 7.6)
        assert _wait(lambda: p.map_resolution.value == 8 and loop.snapshot().map_resolution == 8)
        mark = client.mark()
        for bad in (float("nan"), float("-inf")):
            client.set_gui_value(p.map_resolution, bad)
            assert _wait(lambda: p.map_resolution.value == 8)
        assert _wait(lambda: any("Cells per side" in str(r.message.get("props", {}).get("body"))
                                 for r in client.received()[mark:] if r.type == "NotificationShowMessage"))
        assert loop.snapshot().map_resolution == 8
        mark = client.mark()
        for bad in (float("nan"), float("inf")):
            client.set_gui_value(p.map_extent, bad)
            assert _wait(lambda: p.map_extent.value == 1.5)
        assert _wait(lambda: any(r.type == "NotificationShowMessage" for r in client.received()[mark:]))
        client.set_gui_value(p.map_extent, -5.0)
        assert _wait(lambda: p.map_extent.value == 0.25 and loop.snapshot().map_extent == 0.25)
        client.set_gui_value(p.map_solver, "rm -rf")
        assert _wait(lambda: p.map_solver.value == "constant")
    # Server-side assignments and raw requests are validated too.
    p.map_resolution.value = float("nan")
    assert _wait(lambda: p.map_resolution.value == 8)
    loop.submit(SetMapOptions(show=True, resolution=float("nan")))  # type: ignore[arg-type]
    loop.submit(SetMapOptions(show="yes"))  # type: ignore[arg-type]
    loop.submit(SetMapOptions(show=True, resolution=6, extent=1e9, duration=-1.0, solver="constant"))
    snap = _rendered(app)
    assert snap.map_resolution == 6 and snap.map_extent == 5.0 and snap.map_cells == 36
    assert loop.map_result().duration == pytest.approx(2.0)
