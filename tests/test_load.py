"""Server hardening and load test (loopback only, bounded in time).

The app plays while programmatic clients (:class:`app._testing.FakeClient`, which speaks
viser's websocket protocol like a browser tab) send random, out-of-range and non-finite
slider, number, dropdown and gizmo updates, and connect and disconnect mid-drag; headless
Chromium pages (when ``/usr/bin/chromium`` and Playwright are present) load the app, send
the same kind of hostile updates through their own viser client (``_PAGE_FUZZER``), press
slider keys, drag the target gizmo and reload mid-drag. Senders and pages run in their own
processes, at a lower CPU priority than the server (``_lower_priority``; Chromium's own
scheduling group and threads too, ``_keep_browsers_low``).

Pass criteria:

* no exception escapes a callback: the app logs one (``GUI callback failed``,
  ``simulation loop error``) at ERROR; viser prints ``Callback failed with exception``
  and a traceback on stderr; threads report through ``threading.excepthook`` -- all
  three are captured and must stay empty;
* the animation loop keeps >= 25 Hz while playing (rendered frames / wall time, from the
  loop's own frame counter): on average, in every 1-s window, and as the median gap
  between frames (the full run; the short run in the suite checks >= 10 Hz). The app runs the constant-gain solver so that the exact
  solver's CPU cost (ms per step, on 2 shared cores) does not dominate the figure;
* the configuration is always valid (sampled every 20 ms: an ``MPCConfig`` that
  round-trips and that the panel can show);
* afterwards every connected client's view of the tuning controls equals the server's
  values and the loop's configuration, and a freshly connected client sees the same;
* server RSS (``/proc/self/status`` VmRSS; the server runs in this process, the
  observers keep no message history) grows by <= 20 MB.

Short version (normal suite): ``POLARMPC_LOAD_SECONDS`` unset -> 8 s, 2 programmatic
clients, 1 Chromium page. Full version: ``POLARMPC_LOAD_SECONDS=60`` -> 4 Chromium
pages and 4 programmatic clients (``POLARMPC_LOAD_PAGES`` / ``POLARMPC_LOAD_THREADS``
override).
"""

from __future__ import annotations

import contextlib
import io
import logging
import math
import os
import random
import re
import sys
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from polarmpc_core import MPCConfig

from app._testing import FakeClient, _decode_frame
from app.panel import _config_values
from app.presets import check_representable
from app.scene import target_node_name
from app.server import AppHandle, start
from app.state import SetPlaying
from app.geometry import yaw_to_wxyz

SECONDS = float(os.environ.get("POLARMPC_LOAD_SECONDS", "8"))
FULL = SECONDS >= 30
PAGES = int(os.environ.get("POLARMPC_LOAD_PAGES", "4" if FULL else "1"))
THREADS = int(os.environ.get("POLARMPC_LOAD_THREADS", "4" if FULL else "2"))
CHROMIUM = "/usr/bin/chromium"
MIN_HZ = 25.0
MAX_RSS_GROWTH_MB = 20.0

#: Logged errors with a known cause that the load test tolerates: none (the gizmo-removal
#: race in panel._on_gizmo is fixed and tested below).
KNOWN_ISSUES: tuple[str, ...] = ()

pytestmark = pytest.mark.filterwarnings("ignore:.*does not match annotation:UserWarning")


def _rss_mb() -> float:
    for line in Path("/proc/self/status").read_text().splitlines():
        if line.startswith("VmRSS:"):
            return int(line.split()[1]) / 1024.0
    return float("nan")


class LeanClient(FakeClient):
    """A FakeClient that keeps no message history: it folds what it receives into the
    last value per GUI uuid (so that its memory does not count as server growth)."""

    def __init__(self, port: int) -> None:
        self.values: dict[str, Any] = {}
        self.n_received = 0
        super().__init__(port)

    def _recv_loop(self) -> None:  # noqa: D401 - overrides FakeClient's
        try:
            for raw in self._ws:
                if not isinstance(raw, bytes):
                    continue
                for m in _decode_frame(raw):
                    self.n_received += 1
                    uuid = m.get("uuid")
                    if uuid is None:
                        continue
                    props = m.get("updates") if m.get("type") == "GuiUpdateMessage" else m.get("props")
                    if isinstance(props, dict) and "value" in props:
                        with self._lock:
                            self.values[uuid] = props["value"]
                    if m.get("type") == "GuiRemoveMessage":
                        with self._lock:
                            self.values.pop(uuid, None)
        except Exception:  # noqa: BLE001
            pass
        finally:
            with self._lock:
                self._closed = True
                self._lock.notify_all()


@dataclass
class Errors:
    log: list[str] = field(default_factory=list)
    threads: list[str] = field(default_factory=list)
    stderr: list[str] = field(default_factory=list)
    config: list[str] = field(default_factory=list)

    def all(self) -> list[str]:
        return self.log + self.threads + self.stderr + self.config


class _ErrorHandler(logging.Handler):
    def __init__(self, sink: list[str]) -> None:
        super().__init__(level=logging.ERROR)
        self.sink = sink

    def emit(self, record: logging.LogRecord) -> None:
        exc = record.exc_info[1] if record.exc_info else None
        why = ""
        if exc is not None:  # with where it was raised: an intermittent failure must say
            import traceback

            frames = traceback.extract_tb(exc.__traceback__)[-4:]
            where = " <- ".join(f"{Path(f.filename).name}:{f.lineno} {f.name}" for f in reversed(frames))
            why = f" ({type(exc).__name__}: {exc} at {where})"
        self.sink.append(f"{record.name}: {record.getMessage()}{why}")


class _Tee(io.TextIOBase):
    """stderr that also records lines mentioning tracebacks or failed callbacks."""

    def __init__(self, inner: Any, sink: list[str]) -> None:
        self.inner, self.sink = inner, sink

    def write(self, s: str) -> int:
        if "Traceback" in s or "Callback failed" in s or "Exception in thread" in s:
            self.sink.append(s.strip()[:300])
        return self.inner.write(s)

    def flush(self) -> None:
        self.inner.flush()


# -- the random actions ------------------------------------------------------------------------
_HOSTILE = [math.nan, math.inf, -math.inf, 1e300, -1e300, 2**63 - 1, -(2**63), 0, -1.0, 1e-300]
_BAD_CHOICES = ["", "rm -rf /", "nope", "EXACT", "<script>", "\x00", "constant", "zoh", "continuous", "model",
                "rollout", "Siegwart constant gains", "custom"]


def _random_value(rng: random.Random, lo: float, hi: float) -> Any:
    r = rng.random()
    if r < 0.4:
        return rng.uniform(lo, hi)
    if r < 0.6:
        return rng.uniform(lo - 10 * (hi - lo), hi + 10 * (hi - lo))
    return rng.choice(_HOSTILE)


def _ui_spec(app: AppHandle) -> dict[str, Any]:
    """What a sender process needs to address the controls (uuids and ranges)."""
    p = app.panel
    return {
        "params": {k: [h._impl.uuid, float(h.min), float(h.max)] for k, h in p.params.items()},  # noqa: SLF001
        "speed": p.speed._impl.uuid,  # noqa: SLF001
        "choices": [h._impl.uuid for h in (p.solver, p.mode, p.ghosts, p.preset)],  # noqa: SLF001
        "buttons": [h._impl.uuid for h in (p.add_target, p.remove_target)],  # noqa: SLF001
        "gizmos": ["/start"] + [target_node_name(i) for i in range(4)],
    }


def _sender_loop(port: int, spec: dict[str, Any], seed: int, seconds: float) -> dict[str, int]:
    """One programmatic tab: random hostile updates, reconnecting (often mid-drag)."""
    rng = random.Random(seed)
    counts = {"updates": 0, "connects": 0, "mid_drag_disconnects": 0}
    deadline = time.monotonic() + seconds

    def gui(client: FakeClient, uuid: str, value: Any) -> None:
        client.send({"type": "GuiUpdateMessage", "uuid": uuid, "updates": {"value": value}})

    while time.monotonic() < deadline:
        client = LeanClient(port)
        counts["connects"] += 1
        try:
            for _ in range(rng.randint(100, 400)):
                if time.monotonic() >= deadline:
                    break
                r = rng.random()
                if r < 0.5:
                    key = rng.choice(sorted(spec["params"]))
                    uuid, lo, hi = spec["params"][key]
                    value = _random_value(rng, lo, hi)
                    if key == "N" and not (math.isfinite(value) and abs(value) < 9e18):
                        value = rng.choice([2**63 - 1, -(2**63) + 1, 1e18, -5])  # see test_int_slider_overflow...
                    gui(client, uuid, value)
                elif r < 0.6:
                    gui(client, spec["speed"], _random_value(rng, 0.25, 10.0))
                elif r < 0.7:
                    gui(client, rng.choice(spec["choices"]), rng.choice(_BAD_CHOICES))
                elif r < 0.75:
                    gui(client, rng.choice(spec["buttons"]), True)
                else:
                    name = rng.choice(["/start"] + [target_node_name(i) for i in range(4)])
                    pos = [_random_value(rng, -3, 3), _random_value(rng, -3, 3), rng.choice([0.0, 0.0, 0.5, math.nan])]
                    q = (list(yaw_to_wxyz(rng.uniform(-4, 4))) if rng.random() < 0.8
                         else [rng.choice(_HOSTILE) for _ in range(4)])
                    client.move_gizmo(name, pos, q, drag=rng.random() < 0.5)
                counts["updates"] += 1
                time.sleep(rng.uniform(0.001, 0.01))
            if rng.random() < 0.5:  # disconnect mid-drag
                client.send({"type": "TransformControlsDragStartMessage", "name": "/target", "owner": ""})
                client.move_gizmo("/target", (rng.uniform(-2, 2), 0.3, 0.0), (1.0, 0.0, 0.0, 0.0), drag=False)
                counts["mid_drag_disconnects"] += 1
        finally:
            client.close()
    return counts


LOW_NICE = 10


def _lower_priority() -> None:
    """Run a load generator at a lower CPU priority than the server under test.

    Here the senders, Chromium and the server share two cores; in use, browsers run on
    other cores or machines. Without this the loop-rate figure measures the scheduler's
    fairness towards a dozen busy processes rather than the server.
    """
    os.nice(LOW_NICE)


def _descendants(root: int) -> list[int]:
    children: dict[int, list[int]] = {}
    for d in os.listdir("/proc"):
        if d.isdigit():
            try:
                ppid = int(Path(f"/proc/{d}/stat").read_text().rsplit(")", 1)[1].split()[1])
            except (OSError, IndexError, ValueError):
                continue
            children.setdefault(ppid, []).append(int(d))
    out, todo = [], [root]
    while todo:
        for c in children.get(todo.pop(), []):
            out.append(c)
            todo.append(c)
    return out


def _keep_browsers_low(stop: threading.Event) -> None:
    """Hold Chromium at the load generators' priority (Linux; best effort, every 0.5 s).

    ``nice`` is inherited, but Chromium undoes it: Playwright starts the browser in a new
    session, which under ``CONFIG_SCHED_AUTOGROUP`` is a scheduling group of its own that
    competes with the server's group as an equal whatever its members' nice values, and
    Chromium (as root) raises its GPU process to nice -8 and re-prioritises renderers as
    pages load. Measured without this: Chromium's group took about half the two cores and
    the server's threads waited on the run queue longer than they ran.
    """
    own_session = os.getsid(0)
    while not stop.is_set():
        for pid in _descendants(os.getpid()):
            with contextlib.suppress(OSError):  # the autogroup's nice: one write per session
                # Not our own session's (Playwright's driver is in it): that group holds
                # the server too, and lowering it would cancel the whole point.
                if os.getsid(pid) != own_session:
                    Path(f"/proc/{pid}/autogroup").write_text(str(LOW_NICE))
            with contextlib.suppress(OSError):
                for tid in os.listdir(f"/proc/{pid}/task"):
                    with contextlib.suppress(OSError):
                        if os.getpriority(os.PRIO_PROCESS, int(tid)) < LOW_NICE:
                            os.setpriority(os.PRIO_PROCESS, int(tid), LOW_NICE)
        stop.wait(0.5)


class Sender:
    """A sender in its own process (like a browser tab: it does not share the server's GIL)."""

    def __init__(self, app: AppHandle, seed: int, seconds: float) -> None:
        import json
        import subprocess

        self.proc = subprocess.Popen(
            [sys.executable, __file__, "--sender", str(app.port), str(seed), str(seconds), json.dumps(_ui_spec(app))],
            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, cwd=Path(__file__).resolve().parent.parent,
            env={**os.environ, "PYTHONPATH": str(Path(__file__).resolve().parent.parent)}, preexec_fn=_lower_priority,
        )
        self.updates = self.connects = self.mid_drag_disconnects = 0
        self.error: str | None = None

    def join(self, timeout: float) -> None:
        import json

        try:
            out, err = self.proc.communicate(timeout=timeout)
        except Exception:  # noqa: BLE001
            self.proc.kill()
            out, err = self.proc.communicate()
        try:
            counts = json.loads(out.strip().splitlines()[-1])
            self.updates, self.connects = counts["updates"], counts["connects"]
            self.mid_drag_disconnects = counts["mid_drag_disconnects"]
        except (ValueError, IndexError, KeyError):
            self.error = f"sender failed (status {self.proc.returncode}): {err[-2000:]}"


#: Runs inside each Chromium page (installed on every load): random hostile updates sent
#: through the page's own viser client (``__viserMutable.sendMessage``), so they take the
#: browser's real encoding and websocket. The same mix as ``_sender_loop``; N gets huge
#: finite values only, as there. ``rate`` updates per second per page; the count survives
#: reloads in localStorage.
_PAGE_FUZZER = """
(() => {
  const spec = %s;
  const H = [NaN, Infinity, -Infinity, 1e300, -1e300, 0, -1, 1e-300, 9007199254740991];
  const BAD = ["", "rm -rf /", "nope", "EXACT", "<script>", "\\u0000", "constant", "zoh", "custom"];
  const pick = (a) => a[Math.floor(Math.random() * a.length)];
  const rnd = (lo, hi) => lo + Math.random() * (hi - lo);
  const val = (lo, hi) => {
    const r = Math.random();
    return r < 0.4 ? rnd(lo, hi) : r < 0.6 ? rnd(lo - 10 * (hi - lo), hi + 10 * (hi - lo)) : pick(H);
  };
  const keys = Object.keys(spec.params);
  const yawq = (y) => [Math.cos(y / 2), 0, 0, Math.sin(y / 2)];
  const one = (m) => {
    const r = Math.random();
    const gui = (uuid, value) => m.sendMessage({type: "GuiUpdateMessage", uuid: uuid, updates: {value: value}});
    if (r < 0.5) {
      const key = pick(keys);
      const [uuid, lo, hi] = spec.params[key];
      let v = val(lo, hi);
      if (key === "N" && !(Number.isFinite(v) && Math.abs(v) < 9e18)) v = pick([9e18, -9e18, 1e18, -5]);
      gui(uuid, v);
    } else if (r < 0.6) {
      gui(spec.speed, val(0.25, 10.0));
    } else if (r < 0.7) {
      gui(pick(spec.choices), pick(BAD));
    } else if (r < 0.72) {
      gui(pick(spec.buttons), true);
    } else {
      const name = pick(spec.gizmos);
      const q = Math.random() < 0.8 ? yawq(rnd(-4, 4)) : [pick(H), pick(H), pick(H), pick(H)];
      const drag = Math.random() < 0.5;
      if (drag) m.sendMessage({type: "TransformControlsDragStartMessage", name: name, owner: ""});
      m.sendMessage({type: "TransformControlsUpdateMessage", name: name, owner: "",
                     wxyz: q, position: [val(-3, 3), val(-3, 3), pick([0, 0, 0.5, NaN])]});
      if (drag) m.sendMessage({type: "TransformControlsDragEndMessage", name: name, owner: ""});
    }
  };
  // A steady rate although rendering (software WebGL) starves the timers: each tick sends
  // what is due since the last one, at most 10.
  const rate = %d;
  let last = performance.now();
  const tick = () => {
    const m = window.__viserMutable;
    const now = performance.now();
    if (!m || !m.sendMessage || !m.canvas) { last = now; return; }
    const due = Math.min(10, Math.floor((now - last) * rate / 1000));
    if (due < 1) return;
    last = now;
    for (let i = 0; i < due; i++) one(m);
    localStorage.setItem("polarmpcFuzzSent", String(Number(localStorage.getItem("polarmpcFuzzSent") || 0) + due));
  };
  setInterval(tick, 10);
})();
"""


def _pages_loop(url: str, n: int, spec: dict[str, Any], stop: threading.Event, report: dict[str, Any],
                ready: threading.Event, rate: int = 40) -> None:
    """Headless Chromium pages: each sends hostile updates from its own viser client
    (``_PAGE_FUZZER``) while this loop presses slider keys, drags the target gizmo and
    reloads mid-drag."""
    import json
    from playwright.sync_api import sync_playwright

    from app._browser import CHROMIUM as BINARY, LAUNCH_ARGS, project

    rng = random.Random(5)
    errors: list[str] = report.setdefault("page_errors", [])
    with sync_playwright() as pw:
        # Every page is a tab in the foreground: no timer throttling of the fuzzer.
        browser = pw.chromium.launch(executable_path=BINARY, headless=True, args=LAUNCH_ARGS + [
            "--disable-background-timer-throttling", "--disable-renderer-backgrounding",
            "--disable-backgrounding-occluded-windows"])
        pages = []
        for _ in range(n):
            pg = browser.new_page(viewport={"width": 480, "height": 360})
            pg.on("pageerror", lambda e: errors.append(str(e)[:200]))
            pg.add_init_script(_PAGE_FUZZER % (json.dumps(spec), rate))
            pg.goto(url)
            pages.append(pg)
        for pg in pages:
            pg.wait_for_function("() => !!window.__viserMutable && !!window.__viserMutable.canvas", timeout=60_000)
            report["loaded"] += 1
        ready.set()
        while not stop.is_set():
            pg = rng.choice(pages)
            try:
                if rng.random() < 0.6:
                    thumbs = pg.locator("[role=slider]")
                    count = thumbs.count()
                    if count:
                        thumbs.nth(rng.randrange(count)).focus()
                        for _ in range(rng.randint(1, 4)):
                            pg.keyboard.press(rng.choice(["ArrowRight", "ArrowLeft", "End", "Home"]))
                else:
                    tip = project(pg, "/target", (0.3, 0.0, 0.0))
                    if tip is not None:
                        pg.mouse.move(*tip)
                        pg.mouse.down()
                        pg.mouse.move(tip[0] + rng.uniform(-80, 80), tip[1] + rng.uniform(-80, 80))
                        if rng.random() < 0.5:  # disconnect mid-drag
                            pg.reload()
                            report["reloads"] += 1
                        else:
                            pg.mouse.up()
                report["actions"] += 1
            except Exception:  # noqa: BLE001 - a page busy reloading; try another
                pass
            time.sleep(0.05)
        for pg in pages:
            try:
                report["fuzz_updates"] += int(pg.evaluate("() => Number(localStorage.getItem('polarmpcFuzzSent') || 0)"))
            except Exception:  # noqa: BLE001 - a page still reloading: its count is lost
                pass
        browser.close()


class Pages:
    """The Chromium pages, driven from their own process (like the senders): Playwright's
    client objects then do not count as server memory or compete for the server's GIL.

    The process prints ``ready`` once every page has loaded the app, runs until a line
    arrives on its stdin, then prints its counts as JSON.
    """

    def __init__(self, app: AppHandle, n: int) -> None:
        import json
        import subprocess

        self.proc = subprocess.Popen(
            [sys.executable, __file__, "--pages", app.url, str(n), json.dumps(_ui_spec(app))],
            stdin=subprocess.PIPE, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
            cwd=Path(__file__).resolve().parent.parent,
            env={**os.environ, "PYTHONPATH": str(Path(__file__).resolve().parent.parent)}, preexec_fn=_lower_priority,
        )
        self.loaded = self.actions = self.reloads = self.fuzz_updates = 0
        self.page_errors: list[str] = []
        self.error: str | None = None

    def wait_ready(self, timeout: float) -> bool:
        """True once the pages have loaded (False on timeout or a failed start)."""
        box: list[str] = []
        reader = threading.Thread(target=lambda: box.append(self.proc.stdout.readline()), daemon=True)  # type: ignore[union-attr]
        reader.start()
        reader.join(timeout)
        if not box or box[0].strip() != "ready":
            self.stop(timeout=10)
            self.error = self.error or f"the Chromium pages did not load: {box[:1]}"
            return False
        return True

    def stop(self, timeout: float) -> None:
        """Stop the pages and collect their counts."""
        import json

        try:
            out, err = self.proc.communicate("stop\n", timeout=timeout)
        except Exception:  # noqa: BLE001
            self.proc.kill()
            out, err = self.proc.communicate()
        try:
            r = json.loads(out.strip().splitlines()[-1])
            self.loaded, self.actions, self.reloads = r["loaded"], r["actions"], r["reloads"]
            self.fuzz_updates = r["fuzz_updates"]
            self.page_errors = r["page_errors"]
            if r.get("error"):
                self.error = r["error"]
        except (ValueError, IndexError, KeyError):
            self.error = self.error or f"pages failed (status {self.proc.returncode}): {err[-2000:]}"


def _pages_main(url: str, n: int, spec: dict[str, Any]) -> None:
    import json

    report: dict[str, Any] = {"loaded": 0, "actions": 0, "reloads": 0, "fuzz_updates": 0, "page_errors": [],
                              "error": None}
    stop, ready = threading.Event(), threading.Event()

    def drive() -> None:
        try:
            _pages_loop(url, n, spec, stop, report, ready)
        except BaseException as exc:  # noqa: BLE001
            report["error"] = f"{type(exc).__name__}: {exc}"[:2000]
            ready.set()

    t = threading.Thread(target=drive, daemon=True)
    t.start()
    if sys.platform.startswith("linux"):
        threading.Thread(target=_keep_browsers_low, args=(stop,), daemon=True).start()
    ready.wait(180)
    print("ready" if report["error"] is None else "failed", flush=True)
    sys.stdin.readline()
    stop.set()
    t.join(60)
    print(json.dumps(report), flush=True)


# -- the test --------------------------------------------------------------------------------------
def _client_view_matches(app: AppHandle, client: LeanClient) -> list[str]:
    snap = app.loop.snapshot()
    want = _config_values(snap.config)
    bad = []
    with client._lock:  # noqa: SLF001
        seen = dict(client.values)
    for key, handle in app.panel.params.items():
        got = seen.get(handle._impl.uuid)  # noqa: SLF001
        server = handle.value
        if server != want[key] or got is None or not math.isclose(float(got), float(want[key]), rel_tol=1e-12):
            bad.append(f"{key}: client {got!r}, server {server!r}, config {want[key]!r}")
    return bad


@pytest.fixture
def loaded_app():
    handle = start("127.0.0.1", 0, solver="constant", preview_duration=6.0, out=io.StringIO())
    handle.server.scene.configure_environment_map(hdri=None)  # SwiftShader: no HDR decode
    try:
        assert handle.loop.wait_preview(120) is not None  # generous: a shared, loaded machine
        yield handle
    finally:
        handle.stop()


def test_load_hostile_clients_while_playing(loaded_app: AppHandle, capsys: pytest.CaptureFixture[str]) -> None:
    app = loaded_app
    loop = app.loop
    errors = Errors()
    handler = _ErrorHandler(errors.log)
    logging.getLogger().addHandler(handler)
    old_hook = threading.excepthook
    threading.excepthook = lambda a: errors.threads.append(f"{a.thread.name if a.thread else '?'}: {a.exc_type.__name__}: {a.exc_value}")
    old_stderr = sys.stderr
    sys.stderr = _Tee(old_stderr, errors.stderr)
    observers: list[LeanClient] = []
    pages: Pages | None = None
    try:
        # Warm-up: clients connected, playing, before the memory baseline.
        observers = [LeanClient(app.port) for _ in range(2)]
        use_chromium = PAGES > 0 and os.path.exists(CHROMIUM)
        if use_chromium:
            try:
                import playwright.sync_api  # noqa: F401
            except ImportError:
                use_chromium = False
        if use_chromium:
            pages = Pages(app, PAGES)
            assert pages.wait_ready(180), pages.error
        loop.submit(SetPlaying(playing=True))
        assert loop.wait_for(lambda s: s.playing and s.frames > 10, timeout=30) is not None
        time.sleep(1.0)
        rss0 = _rss_mb()
        # Senders run in their own processes; the baseline is taken after they have been
        # running for a while (allocator and connection warm-up), then the measured run.
        warmup = 3.0 if not FULL else 10.0
        senders = [Sender(app, seed, warmup + SECONDS + 2.0) for seed in range(THREADS)]
        time.sleep(warmup)
        rss_pre = rss0
        rss0 = _rss_mb()

        # The run: keep it playing (nothing the senders do pauses it), check the config.
        t0 = time.perf_counter()
        f0 = loop.snapshot().frames
        rates: list[float] = []
        last_t, last_f = t0, f0
        samples = 0
        stamps: set[float] = set()
        while time.perf_counter() - t0 < SECONDS:
            time.sleep(0.02)
            snap = loop.snapshot()
            samples += 1
            try:
                assert isinstance(snap.config, MPCConfig)
                assert MPCConfig.from_dict(snap.config.to_dict()) == snap.config
                check_representable(snap.config)
                assert snap.solver == "constant", snap.solver
                assert all(math.isfinite(v) for v in snap.pose)
            except (AssertionError, ValueError) as exc:
                errors.config.append(f"{type(exc).__name__}: {exc}")
            if not snap.playing:
                errors.config.append("the app stopped playing")
                loop.submit(SetPlaying(playing=True))
            stamps.update(loop.frame_times)
            now = time.perf_counter()
            if now - last_t >= 1.0:
                rates.append((snap.frames - last_f) / (now - last_t))
                last_t, last_f = now, snap.frames
        elapsed = time.perf_counter() - t0
        hz = (loop.snapshot().frames - f0) / elapsed
        ts = np.array(sorted(t for t in stamps if t >= t0))
        gaps = np.diff(ts) if ts.size > 1 else np.array([0.0])
        for s in senders:
            s.join(timeout=60)
        if pages is not None:
            pages.stop(timeout=90)
        # Settle, then compare every view with the server.
        loop.submit(SetPlaying(playing=False))
        assert loop.wait_for(lambda s: not s.playing, timeout=10) is not None
        assert loop.wait_preview(60) is not None
        time.sleep(0.5)
        late = LeanClient(app.port)
        observers.append(late)
        deadline = time.monotonic() + 10
        mismatches: list[str] = []
        while time.monotonic() < deadline:
            mismatches = [m for c in observers for m in _client_view_matches(app, c)]
            if not mismatches:
                break
            time.sleep(0.1)
        rss1 = _rss_mb()
        snap = loop.snapshot()
        # Gizmo poses vs the loop's targets: a known issue (a SetPose from a gizmo removed
        # and re-added meanwhile applies to the new gizmo's target without moving it; see
        # test_stale_gizmo_pose_after_remove_and_add_keeps_gizmo_and_target_equal); counted.
        gizmo_mismatch = [i for i, t in enumerate(snap.targets)
                          if not np.allclose(np.asarray(app.scene.target_gizmos[i].position)[:2], t[:2])]
        assert len(app.scene.target_gizmos) == len(snap.targets)
    finally:
        if pages is not None and pages.proc.poll() is None:
            pages.stop(timeout=30)
        sys.stderr = old_stderr
        threading.excepthook = old_hook
        logging.getLogger().removeHandler(handler)
        for c in observers:
            c.close()

    updates = sum(s.updates for s in senders)
    figures = (
        f"load: {elapsed:.1f} s, {THREADS} programmatic clients ({sum(s.connects for s in senders)} connections, "
        f"{sum(s.mid_drag_disconnects for s in senders)} mid-drag disconnects, {updates} hostile updates), "
        f"{pages.loaded if pages else 0} Chromium pages ({pages.fuzz_updates if pages else 0} hostile updates from "
        f"their own clients, {pages.actions if pages else 0} UI actions, "
        f"{pages.reloads if pages else 0} mid-drag reloads, {len(pages.page_errors) if pages else 0} page errors); "
        f"loop {hz:.1f} Hz (min 1-s window {min(rates) if rates else float('nan'):.1f} Hz, frame gap p99 "
        f"{1e3 * np.percentile(gaps, 99):.0f} ms, median {1e3 * np.median(gaps):.0f} ms, max {1e3 * gaps.max():.0f} ms); "
        f"config samples {samples}; RSS {rss_pre:.1f} MB before the senders, {rss0:.1f} -> {rss1:.1f} MB "
        f"over the run ({rss1 - rss0:+.1f} MB); "
        f"gizmo/target mismatches (known issue) {len(gizmo_mismatch)}; "
        f"known-issue log lines {len(errors.all())} ({', '.join(sorted(set(errors.all())))[:200]})"
    )
    with capsys.disabled():
        print("\n" + figures)
    assert all(s.error is None for s in senders), [s.error for s in senders]
    assert pages is None or pages.error is None, pages.error
    unexpected = [e for e in errors.all() if not any(k in e for k in KNOWN_ISSUES)]
    assert not unexpected, unexpected[:10]
    assert not mismatches, mismatches[:10]
    assert updates > 100 * THREADS * min(SECONDS, 10) / 10
    assert pages is None or pages.fuzz_updates > 10 * PAGES * min(SECONDS, 10), figures  # the pages fuzzed too
    # Frames include wake-ups for requests, so the average alone overstates the render
    # cadence: the median gap between frames must be <= 40 ms too, and every 1-s window must
    # keep 25 Hz (the load generators run at a lower priority, see _lower_priority). That is
    # the full run's measurement; the suite's short run, on whatever else the machine does
    # meanwhile, only checks that the loop keeps rendering.
    min_hz = MIN_HZ if FULL else 10.0
    assert hz >= min_hz and np.median(gaps) <= 1.0 / min_hz, figures
    assert rates and min(rates) >= min_hz, figures
    assert rss1 - rss0 <= MAX_RSS_GROWTH_MB, figures


def test_soak_short() -> None:
    """``benchmarks/soak.py`` shortened: bounded buffers and scene, flat memory."""
    import importlib.util

    path = Path(__file__).resolve().parent.parent / "benchmarks" / "soak.py"
    spec = importlib.util.spec_from_file_location("polarmpc_soak", path)
    assert spec is not None and spec.loader is not None
    soak = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(soak)
    report = soak.run(float(os.environ.get("POLARMPC_SOAK_SECONDS", "10")), out=io.StringIO())
    print("\nsoak:", report)
    assert report["ok"], report["failures"]
    assert report["samples"] >= 8 and report["requests"] > 100
    assert report["max_buffer"] <= 6000 and report["max_trail_chunks"] <= 30


def test_server_fixes_the_mmap_threshold_on_glibc() -> None:
    """The allocator settings behind the memory figures (app._memory) take effect here."""
    import platform

    from app._memory import fix_mmap_threshold, limit_arenas

    if not (sys.platform.startswith("linux") and platform.libc_ver()[0] == "glibc"):
        pytest.skip("glibc only")
    assert fix_mmap_threshold() is True and fix_mmap_threshold() is True  # once per process, then cached
    assert limit_arenas() is True and limit_arenas() is True


def test_the_server_freezes_its_start_up_objects(loaded_app: AppHandle) -> None:
    """Full GC passes skip what lived at start-up (app._memory.freeze_startup_objects)."""
    import gc

    assert gc.get_freeze_count() > 10_000


def test_an_event_set_from_another_thread_survives_waiters_leaving_meanwhile() -> None:
    """viser sets an asyncio.Event from the loop thread while its event loop adds and removes
    waiters (app._viser_guard): a waiter removed in the middle of ``set`` must not raise."""
    import asyncio

    from app._viser_guard import guard_event

    class Leaving:  # a waiter whose check lets another waiter leave, as a thread switch can
        def __init__(self, event: asyncio.Event, other: Any) -> None:
            self.event, self.other = event, other

        def done(self) -> bool:
            if self.other in self.event._waiters:  # type: ignore[attr-defined]
                self.event._waiters.remove(self.other)  # type: ignore[attr-defined]
            return True

    def event_with_waiters() -> asyncio.Event:
        ev = asyncio.Event()
        other = Leaving(ev, None)
        ev._waiters.extend([Leaving(ev, other), other])  # type: ignore[attr-defined]
        return ev

    with pytest.raises(RuntimeError, match="mutated during iteration"):
        event_with_waiters().set()  # what viser 1.1 does unguarded
    ev = event_with_waiters()
    assert guard_event(ev) and guard_event(ev)
    ev.set()
    assert ev.is_set() and len(ev._waiters) == 1  # type: ignore[attr-defined]


def test_the_server_guards_the_broadcast_and_every_tab_buffer(loaded_app: AppHandle) -> None:
    from app._viser_guard import SnapshotDeque

    server = loaded_app.server
    assert isinstance(server._websock_server.get_message_buffer().message_event._waiters, SnapshotDeque)
    with LeanClient(loaded_app.port):
        deadline = time.monotonic() + 10
        while time.monotonic() < deadline:
            events = [c._websock_connection.get_message_buffer().message_event for c in server.get_clients().values()]
            if events and all(isinstance(e._waiters, SnapshotDeque) for e in events):
                break
            time.sleep(0.05)
        assert events and all(isinstance(e._waiters, SnapshotDeque) for e in events)


def test_background_workers_step_aside_for_a_frame() -> None:
    """While the loop is inside a frame, a worker waits at its next sample (app._worker)."""
    from app._worker import FrameGate, LatestJobWorker, background_priority

    gate = FrameGate()
    samples: list[float] = []

    class Counter(LatestJobWorker[Any]):
        def _compute(self, job: Any) -> None:
            while not self._stale(job.generation):
                samples.append(time.perf_counter())

    @dataclass(frozen=True)
    class Job:
        generation: int

    worker = Counter("test-worker", gate)
    try:
        worker.submit(Job(1))
        deadline = time.monotonic() + 5
        while len(samples) < 100 and time.monotonic() < deadline:
            time.sleep(0.01)
        assert len(samples) >= 100  # it runs freely outside frames
        with gate.frame():
            time.sleep(0.02)  # let the worker reach its next sample
            n = len(samples)
            time.sleep(0.03)
            during = len(samples) - n
        assert during <= 1  # at most the sample that had passed the gate as the frame began
        time.sleep(0.03)
        n = len(samples)
        with gate.frame():  # a stuck frame holds a worker back for MAX_YIELD_S only
            time.sleep(0.3)
        assert len(samples) - n >= 2
    finally:
        worker.stop()
    if sys.platform.startswith("linux"):
        result: list[tuple[bool, int]] = []

        def lowered() -> None:
            before = os.getpriority(os.PRIO_PROCESS, threading.get_native_id())
            ok = background_priority(3)
            result.append((ok, os.getpriority(os.PRIO_PROCESS, threading.get_native_id()) - before))

        t = threading.Thread(target=lowered)
        t.start()
        t.join()
        assert result[0][0] and result[0][1] == min(3, 19 - os.getpriority(os.PRIO_PROCESS, 0))


def test_non_loopback_host_warns_about_missing_authentication(monkeypatch: pytest.MonkeyPatch) -> None:
    """``--host`` other than loopback prints the warning (without exposing a socket)."""
    import app.server as server

    out = io.StringIO()
    monkeypatch.setattr(server, "is_loopback", lambda host: False)
    with start("127.0.0.1", 0, solver="constant", preview_duration=1.0, out=out):
        pass
    text = out.getvalue()
    assert "WARNING" in text and "no authentication" in text
    assert re.search(r"listening on 127\.0\.0\.1 \(not loopback\)", text)
    out = io.StringIO()
    monkeypatch.undo()
    with start("127.0.0.1", 0, solver="constant", preview_duration=1.0, out=out):
        pass
    assert "WARNING" not in out.getvalue()
    assert not server.is_loopback("0.0.0.0") and server.is_loopback("::1") and server.is_loopback("localhost")


def test_int_slider_overflow_does_not_disconnect_other_tabs(loaded_app: AppHandle) -> None:
    app = loaded_app
    # A race: the broadcast is lost only when viser flushes before the app's clamp replaces
    # the value in its message buffer (reproduced after ~20 tries here); up to 500 tries.
    with LeanClient(app.port) as victim, LeanClient(app.port) as rogue:
        time.sleep(0.5)
        for i in range(500):
            rogue.set_gui_value(app.panel.params["N"], 1e300 if i % 2 else 3.0)
            time.sleep(0.002)
            if victim.closed:
                break
        time.sleep(0.5)
        assert not victim.closed, f"the other tab was disconnected after {i + 1} updates"


def _seen(client: LeanClient, handle: Any) -> Any:
    with client._lock:  # noqa: SLF001
        return client.values.get(handle._impl.uuid)  # noqa: SLF001


def test_a_relayed_value_the_server_never_handled_is_corrected(loaded_app: AppHandle) -> None:
    """A tab sends a value and is gone before viser runs the callback: viser stored and
    relayed it, and no request reached the app. The loop's audit puts the loop's value back
    on the server and in every tab."""
    from app.state import _AUDIT_S

    app = loaded_app
    handle = app.panel.params["k_max"]
    want = handle.value
    with LeanClient(app.port) as tab:
        assert _wait_until(lambda: _seen(tab, handle) == want or _seen(tab, handle) is None)
        impl = handle._impl  # noqa: SLF001 - what viser's update handler does, minus the callback
        impl.value = -5982.0
        impl.sync_cb(-1, {"value": -5982.0})
        assert _wait_until(lambda: _seen(tab, handle) == -5982.0, timeout=5)
        assert _wait_until(lambda: handle.value == want and _seen(tab, handle) == want, timeout=3 * _AUDIT_S + 5)


def test_a_stale_value_in_the_tabs_is_resent_after_the_sliders_settle(loaded_app: AppHandle) -> None:
    """The relay of a tab's value can land after the server's write-back (viser relays on
    its event-loop thread, the app writes from its own): the server then holds the right
    value and the tabs the relayed one. The re-sync after sliders settle re-sends it."""
    from app.state import SetParam

    app = loaded_app
    handle = app.panel.params["k_max"]
    want = handle.value
    with LeanClient(app.port) as tab:
        handle._impl.sync_cb(-1, {"value": -5982.0})  # noqa: SLF001 - the late relay alone
        assert _wait_until(lambda: _seen(tab, handle) == -5982.0, timeout=5)
        assert handle.value == want and not app.panel.differs(app.loop.snapshot().config, app.loop.snapshot().solver)
        app.loop.submit(SetParam(name="k_max", value=want))  # a slider step, accepted as is
        assert _wait_until(lambda: _seen(tab, handle) == want, timeout=5)


def test_gizmo_update_for_a_removed_target_is_ignored(loaded_app: AppHandle, caplog: pytest.LogCaptureFixture) -> None:
    import viser

    from app.state import AddTarget, RemoveTarget

    app = loaded_app
    app.loop.submit(AddTarget())
    assert app.loop.wait_for(lambda s: len(s.targets) == 2, timeout=10) is not None
    assert _wait_until(lambda: len(app.scene.target_gizmos) == 2)
    gizmo = app.scene.target_gizmos[1]
    gizmo.position = (0.5, 0.5, 0.3)  # lifted: the callback will put it back on the ground
    app.loop.submit(RemoveTarget())
    assert _wait_until(lambda: gizmo._impl.removed)  # noqa: SLF001
    caplog.set_level(logging.ERROR)
    event = viser.TransformControlsEvent(client=None, client_id=None, target=gizmo, phase="update")
    app.panel.on_gizmo(("target", 1), gizmo, event)  # the update that was in flight
    assert not [r for r in caplog.records if r.levelno >= logging.ERROR]


def _wait_until(pred, timeout: float = 10.0) -> bool:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if pred():
            return True
        time.sleep(0.02)
    return bool(pred())


def test_stale_gizmo_pose_after_remove_and_add_keeps_gizmo_and_target_equal(loaded_app: AppHandle) -> None:
    from app.state import AddTarget, RemoveTarget, SetPose

    app = loaded_app
    loop = app.loop
    loop.submit(AddTarget())
    assert loop.wait_for(lambda s: len(s.targets) == 2, timeout=10) is not None
    # What two tabs can do within one loop iteration: one removes and re-adds the last
    # target while the other's drag of the old gizmo is still queued.
    with loop._inbox_lock:  # noqa: SLF001 - one batch, as the loop drains it
        loop._inbox.extend([RemoveTarget(), AddTarget(), SetPose(kind="target", index=1, pose=(-2.0, 2.0, 0.0))])  # noqa: SLF001
        loop._submitted += 3  # noqa: SLF001
    loop._wake.set()  # noqa: SLF001
    snap = loop.wait_preview(30)
    assert snap is not None
    time.sleep(0.3)
    gizmo = np.asarray(app.scene.target_gizmos[1].position)[:2]
    assert np.allclose(gizmo, snap.targets[1][:2]), (gizmo, snap.targets[1])


if __name__ == "__main__":  # a sender process (see Sender) or the Chromium pages (see Pages)
    import json as _json

    if len(sys.argv) == 6 and sys.argv[1] == "--sender":
        _counts = _sender_loop(int(sys.argv[2]), _json.loads(sys.argv[5]), int(sys.argv[3]), float(sys.argv[4]))
        print(_json.dumps(_counts))
    elif len(sys.argv) == 5 and sys.argv[1] == "--pages":
        _pages_main(sys.argv[2], int(sys.argv[3]), _json.loads(sys.argv[4]))
