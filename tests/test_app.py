"""Tests of the browser app, headless and in-process (no browser).

Client input is simulated the way viser receives it: :class:`app._testing.FakeClient`
connects over the websocket and sends the same msgpack messages as the web client (GUI
value updates, button clicks, transform-control updates). viser only runs GUI callbacks
for a registered client, and runs them on server-side ``handle.value = ...`` too
(synchronously, without a client): the app ignores its own such writes (a thread-local
guard) and validates any other, so both paths are exercised below.
"""

from __future__ import annotations

import io
import json
import logging
import math
import os
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path
from typing import Iterator

import numpy as np
import pytest

from polarmpc_core import MPCConfig, make_controller, polar_error, simulate

from app import server as app_server
from app._testing import FakeClient
from app.geometry import lerp_pose, polar_to_pose, wxyz_to_yaw, yaw_to_wxyz
from app.plots import LiveBuffer, PlotSeries, decimate
from app.presets import PARAM_SPECS, PRESET_DIR, check_representable, load_config_file, load_preset, load_presets
from app.server import AppHandle, find_free_port, is_loopback, main, start
from app.sim import Stepper, TrajectoryLog, predict_poses, records_to_trajectory
from app.state import (
    DEFAULT_START,
    DEFAULT_TARGETS,
    PreviewJob,
    PreviewResult,
    PreviewWorker,
    RemoveTarget,
    ResetRun,
    SetConfig,
    SetPose,
    SetSpeed,
    Snapshot,
)
from app.validate import NumberSpec, Rejected, choice, planar_pose

REPO = Path(__file__).resolve().parent.parent


# -- fixtures ---------------------------------------------------------------------------------
# The shared app starts with constant gains so that most previews take milliseconds; the
# tests about the MPC itself switch to the exact solver first.
_FIXTURE_SOLVER = "constant"


@pytest.fixture(scope="module")
def app() -> Iterator[AppHandle]:
    handle = start("127.0.0.1", 0, preview_duration=12.0, solver=_FIXTURE_SOLVER, out=io.StringIO())
    assert handle.loop.wait_preview(30) is not None
    yield handle
    handle.stop()


@pytest.fixture
def client(app: AppHandle) -> Iterator[FakeClient]:
    with FakeClient(app.port) as c:
        assert _wait(lambda: len(app.server.get_clients()) >= 1)
        yield c


@pytest.fixture(autouse=True)
def _restore(request: pytest.FixtureRequest) -> Iterator[None]:
    """Put the shared app back to its defaults after each test that used it."""
    yield
    if "app" not in request.fixturenames:
        return
    handle: AppHandle = request.getfixturevalue("app")
    loop = handle.loop
    snap = loop.snapshot()
    assert snap is not None
    for _ in range(len(snap.targets) - 1):
        loop.submit(RemoveTarget())
    loop.submit(SetConfig(config=MPCConfig(), solver=_FIXTURE_SOLVER))
    loop.submit(SetPose(kind="start", index=0, pose=DEFAULT_START))
    loop.submit(SetPose(kind="target", index=0, pose=DEFAULT_TARGETS[0]))
    loop.submit(SetSpeed(speed=1.0))
    loop.submit(ResetRun())
    handle.scene.place_gizmo(("start", 0), DEFAULT_START)
    handle.scene.place_gizmo(("target", 0), DEFAULT_TARGETS[0])
    handle.panel.remember_poses(DEFAULT_START, DEFAULT_TARGETS)
    assert loop.wait_preview(30) is not None


@pytest.fixture
def app_errors(caplog: pytest.LogCaptureFixture) -> Iterator[list[logging.LogRecord]]:
    """Errors the app logged (an exception escaping a callback or the loop is logged here)."""
    caplog.set_level(logging.WARNING)
    records: list[logging.LogRecord] = []
    yield records
    records.extend(r for r in caplog.records if r.name.startswith("app") and r.levelno >= logging.ERROR)
    assert not records, [r.getMessage() for r in records]


def _wait(pred, timeout: float = 10.0) -> bool:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if pred():
            return True
        time.sleep(0.02)
    return bool(pred())


def _settled(app: AppHandle, timeout: float = 30.0) -> Snapshot:
    # The callback runs in viser's thread pool shortly after the message arrives.
    time.sleep(0.15)
    snap = app.loop.wait_preview(timeout)
    assert snap is not None, "the preview did not complete"
    return snap


def _notifications(client: FakeClient, since: int = 0) -> list[str]:
    out = []
    for r in client.received()[since:]:
        if r.type == "NotificationShowMessage":
            props = r.message.get("props", {})
            out.append(f"{props.get('title')}: {props.get('body')}")
    return out


def _listen_address(port: int) -> str | None:
    """Local address of the listening TCP socket on ``port`` (Linux /proc), or None."""
    for path in ("/proc/net/tcp", "/proc/net/tcp6"):
        try:
            lines = Path(path).read_text().splitlines()[1:]
        except OSError:
            continue
        for line in lines:
            fields = line.split()
            local, state = fields[1], fields[3]
            addr, p = local.split(":")
            if int(p, 16) == port and state == "0A":  # 0A = LISTEN
                if len(addr) == 8:
                    return socket.inet_ntoa(bytes.fromhex(addr)[::-1])
                return "ipv6:" + addr
    return None


# -- server lifecycle -------------------------------------------------------------------------
def test_server_binds_loopback_by_default_and_stops() -> None:
    out = io.StringIO()
    handle = start(port=0, preview_duration=2.0, out=out)
    try:
        assert handle.host == "127.0.0.1"
        assert handle.url == f"http://127.0.0.1:{handle.port}"
        with socket.create_connection(("127.0.0.1", handle.port), timeout=2):
            pass
        if Path("/proc/net/tcp").exists():
            assert _listen_address(handle.port) == "127.0.0.1"
        assert "WARNING" not in out.getvalue()
    finally:
        handle.stop()
    assert _wait(lambda: socket.socket().connect_ex(("127.0.0.1", handle.port)) != 0, 5)
    handle.stop()  # idempotent


def test_cli_defaults_and_non_loopback_warning(monkeypatch: pytest.MonkeyPatch) -> None:
    args = app_server._parser().parse_args([])
    assert (args.host, args.port, args.config) == ("127.0.0.1", 8080, None)
    assert is_loopback("127.0.0.1") and is_loopback("localhost")
    assert not is_loopback("0.0.0.0")
    with pytest.raises(ValueError, match="cannot resolve"):
        is_loopback("a..b")  # fails in the IDNA codec, before any DNS query
    # The warning path without really exposing a socket: pretend 127.0.0.1 is not loopback.
    monkeypatch.setattr(app_server, "is_loopback", lambda host: False)
    out = io.StringIO()
    with start(port=0, preview_duration=2.0, out=out):
        pass
    assert "no authentication" in out.getvalue()


def test_busy_port_uses_the_next_free_one() -> None:
    with socket.socket() as busy:
        busy.bind(("127.0.0.1", 0))
        busy.listen()
        port = busy.getsockname()[1]
        assert find_free_port("127.0.0.1", port) != port
        out = io.StringIO()
        with start(port=port, preview_duration=2.0, out=out) as handle:
            assert handle.port != port
            assert f"port {port} is busy; using port {handle.port} instead" in out.getvalue()


def test_main_rejects_bad_arguments_and_files(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    bad_json = tmp_path / "bad.json"
    bad_json.write_text("{not json")
    nan = tmp_path / "nan.json"
    nan.write_text('{"T": NaN}')
    bad_field = tmp_path / "field.json"
    bad_field.write_text(json.dumps({"config": {"N": 0}}))
    wide = tmp_path / "wide.json"
    wide.write_text(json.dumps({"N": 50}))
    for argv in (["--config", str(bad_json)], ["--config", str(tmp_path / "missing.json")],
                 ["--config", str(nan)], ["--config", str(bad_field)], ["--config", str(wide)],
                 ["--port", "70000"], ["--port", "abc"]):
        assert main(argv) == 2, argv
        err = capsys.readouterr().err.strip()
        assert err and ("error" in err), argv
        if "--config" in argv:
            assert len(err.splitlines()) == 1, err
    assert main(["--help"]) == 0
    assert "--host" in capsys.readouterr().out


def test_python_m_app_prints_url_and_exits_cleanly_on_ctrl_c() -> None:
    env = dict(os.environ, PYTHONUNBUFFERED="1")
    proc = subprocess.Popen([sys.executable, "-m", "app", "--port", "0"], cwd=REPO, env=env,
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        assert proc.stdout is not None
        line = proc.stdout.readline()
        assert "polarmpc app running at http://127.0.0.1:" in line, line + (proc.stderr.read() if proc.poll() else "")
        proc.send_signal(signal.SIGINT)
        out, err = proc.communicate(timeout=20)
    finally:
        if proc.poll() is None:
            proc.kill()
    assert proc.returncode == 0, err
    assert "Traceback" not in err


# -- GUI and scene ----------------------------------------------------------------------------
def test_gui_handles_exist_with_the_right_ranges(app: AppHandle) -> None:
    p = app.panel
    assert set(p.params) == {"Q0", "Q1", "Q2", "R0", "R1", "N", "T", "v_max", "w_max", "eps", "k_max"}
    for key, handle in p.params.items():
        spec = PARAM_SPECS[key]
        assert (handle.min, handle.max, handle.step) == (spec.lo, spec.hi, spec.step), key
    assert (p.params["N"].min, p.params["N"].max, p.params["N"].step) == (1, 20, 1)
    # Integer-valued but float-typed: viser casts a client value to the handle type before any
    # callback, and an int of 1e300 would break the broadcast to every other tab.
    assert float(p.params["N"].value).is_integer() and p.params["N"].value == 4
    assert p.params["Q1"].value == 7.0 and p.params["R0"].value == 0.1 and p.params["T"].value == 0.1
    assert tuple(p.solver.options) == ("exact", "qp", "constant")
    assert tuple(p.mode.options) == ("continuous", "zoh")
    assert {"Paper §5", "Siegwart constant gains"} <= set(p.preset.options)
    assert p.preset.value == "Siegwart constant gains"  # the fixture starts with constant gains
    assert (p.speed.min, p.speed.max) == (0.25, 10.0)
    assert p.play.label == "Play" and p.remove_target.disabled
    s = app.scene
    assert s.robot.name == "/robot" and s.start_gizmo.name == "/start" and s.target_gizmos[0].name == "/target"
    for g in (s.start_gizmo, s.target_gizmos[0]):
        assert tuple(g.active_axes) == (True, True, False)
    names = set(app.server.scene._handle_from_node_name)  # noqa: SLF001 - the scene tree
    assert {"/robot/chassis", "/robot/wheel_left", "/robot/wheel_right", "/robot/heading", "/grid"} <= names
    assert {"/preview", "/ghosts"} <= names


def test_slider_update_changes_config_and_preview(app: AppHandle, client: FakeClient, app_errors) -> None:
    client.set_gui_value(app.panel.solver, "exact")
    before = _settled(app)
    assert before.solver == "exact"
    client.set_gui_value(app.panel.params["Q1"], 25.0)
    client.set_gui_value(app.panel.params["N"], 8)
    snap = _settled(app)
    assert snap.config.Q[1, 1] == 25.0 and snap.config.N == 8
    assert snap.preview_generation > before.preview_generation
    assert not np.array_equal(snap.preview_poses, before.preview_poses)
    assert app.panel.preset.value == "custom"
    # Server-side assignment (e.g. from a script) is validated and applied as well.
    app.panel.params["Q2"].value = 3.0
    snap = _settled(app)
    assert snap.config.Q[2, 2] == 3.0


def test_gizmo_update_changes_target_and_preview(app: AppHandle, client: FakeClient, app_errors) -> None:
    before = _settled(app)
    client.move_gizmo("/target", (0.5, 0.8, 0.0), yaw_to_wxyz(1.0))
    snap = _settled(app)
    assert snap.targets[0] == pytest.approx((0.5, 0.8, 1.0))
    assert snap.preview_generation > before.preview_generation
    end = snap.preview_poses[-1]
    assert math.hypot(end[0] - 0.5, end[1] - 0.8) < 0.01
    assert snap.preview_metrics is not None and snap.preview_metrics.converged
    # Before playing, moving the start gizmo moves the robot too.
    client.move_gizmo("/start", (-1.0, 0.5, 0.0), yaw_to_wxyz(-0.5))
    snap = _settled(app)
    assert snap.start == pytest.approx((-1.0, 0.5, -0.5)) and snap.pose == pytest.approx((-1.0, 0.5, -0.5))
    assert snap.preview_poses[0] == pytest.approx((-1.0, 0.5, -0.5))


def test_hostile_slider_and_dropdown_values_are_rejected_or_clamped(
    app: AppHandle, client: FakeClient, app_errors
) -> None:
    p = app.panel
    base = _settled(app).config
    mark = client.mark()
    for bad in (float("nan"), float("inf"), float("-inf")):
        client.set_gui_value(p.params["Q0"], bad)
        snap = _settled(app)
        assert snap.config == base
        assert _wait(lambda: p.params["Q0"].value == 1.0)
    assert any("Value ignored" in n for n in _notifications(client, mark))
    client.set_gui_value(p.params["Q0"], 1e300)
    assert _settled(app).config.Q[0, 0] == 50.0 and p.params["Q0"].value == 50.0
    client.set_gui_value(p.params["R1"], -3.0)
    assert _settled(app).config.R[1, 1] == 0.01 and p.params["R1"].value == 0.01
    client.set_gui_value(p.params["N"], 2**63 - 1)  # the largest msgpack int
    assert _settled(app).config.N == 20 and p.params["N"].value == 20
    client.set_gui_value(p.params["N"], 0)
    assert _settled(app).config.N == 1
    client.set_gui_value(p.params["T"], 1e9)
    assert _settled(app).config.T == 0.5
    for handle, bad, good in ((p.solver, "rm -rf", _FIXTURE_SOLVER), (p.mode, "bogus", "continuous"),
                              (p.preset, "nope", "custom"), (p.ghosts, "x", "rollout")):
        client.set_gui_value(handle, bad)
        time.sleep(0.1)
        assert _wait(lambda: handle.value == good), (handle.label, handle.value)
    client.set_gui_value(p.speed, float("nan"))
    assert _wait(lambda: p.speed.value == 1.0)
    client.set_gui_value(p.speed, 1e9)
    assert _wait(lambda: app.loop.snapshot().speed == 10.0)
    snap = _settled(app)
    assert snap.solver == _FIXTURE_SOLVER and snap.config.mode == "continuous"
    # A value viser cannot even cast (a string for a float slider) fails inside viser,
    # before the app sees it; the connection and the app keep working.
    client.set_gui_value(p.params["Q1"], "abc")
    client.set_gui_value(p.params["Q1"], 2.0)
    assert _settled(app).config.Q[1, 1] == 2.0
    # Hostile values assigned server-side are validated like a client's.
    p.params["Q1"].value = float("nan")
    assert _wait(lambda: p.params["Q1"].value == 2.0)
    assert _settled(app).config.Q[1, 1] == 2.0


def test_hostile_gizmo_poses_are_rejected_or_clamped(app: AppHandle, client: FakeClient, app_errors) -> None:
    target0 = _settled(app).targets[0]
    g = app.scene.target_gizmos[0]
    for pos, q in (((math.nan, 0.0, 0.0), (1.0, 0.0, 0.0, 0.0)), ((0.0, 0.0, 0.0), (0.0, 0.0, 0.0, 0.0)),
                   ((1.0, math.inf, 0.0), (1.0, 0.0, 0.0, 0.0)), ((0.0, 0.0, 0.0), (math.nan, 0.0, 0.0, 1.0))):
        mark = client.mark()
        client.move_gizmo("/target", pos, q)
        snap = _settled(app)
        assert snap.targets[0] == target0
        assert _wait(lambda: np.allclose(g.position, (target0[0], target0[1], 0.0)))
        assert any("Pose ignored" in n for n in _notifications(client, mark))
    # Out of the workspace, lifted and tilted: clamped onto the ground plane.
    tilt = np.array([0.9, 0.3, 0.2, 0.25])
    client.move_gizmo("/target", (100.0, -100.0, 0.7), tilt)
    snap = _settled(app)
    assert snap.targets[0][:2] == (10.0, -10.0)
    assert snap.targets[0][2] == pytest.approx(wxyz_to_yaw(tilt))
    assert _wait(lambda: abs(float(g.position[2])) < 1e-12 and abs(float(g.wxyz[1])) < 1e-12)


@pytest.mark.filterwarnings("ignore:.*does not match annotation:UserWarning")
def test_malformed_gizmo_message_keeps_the_server_alive(app: AppHandle, client: FakeClient, app_errors) -> None:
    target0 = _settled(app).targets[0]
    with FakeClient(app.port) as rogue:
        time.sleep(0.2)
        rogue.send({"type": "TransformControlsUpdateMessage", "name": "/target", "wxyz": "abc",
                    "position": [1], "owner": ""})
        time.sleep(0.3)
    assert _settled(app).targets[0] == target0
    client.move_gizmo("/target", (0.3, 0.2, 0.0), yaw_to_wxyz(0.0))
    assert _settled(app).targets[0] == pytest.approx((0.3, 0.2, 0.0))
    assert np.shape(app.scene.target_gizmos[0].position) == (3,)


def test_invalid_combination_notifies_and_keeps_last_valid(app: AppHandle, client: FakeClient, app_errors) -> None:
    base = _settled(app)
    mark = client.mark()
    client.set_gui_value(app.panel.params["k_max"], 5.0)  # below the default gain k_alpha = 8
    snap = _settled(app)
    assert snap.config == base.config and snap.config.k_max == 100.0
    assert _wait(lambda: app.panel.params["k_max"].value == 100.0)
    assert _wait(lambda: any("Invalid setting" in n and "default_gains" in n for n in _notifications(client, mark)))


def test_presets_and_reset_to_defaults(app: AppHandle, client: FakeClient, app_errors) -> None:
    client.set_gui_value(app.panel.preset, "Paper §5, digital (ZOH)")
    snap = _settled(app)
    assert snap.solver == "exact" and app.panel.solver.value == "exact"
    assert snap.config.mode == "zoh" and app.panel.mode.value == "zoh"
    client.set_gui_value(app.panel.preset, "Siegwart constant gains")
    snap = _settled(app)
    assert snap.solver == "constant" and app.panel.solver.value == "constant"
    assert snap.config.mode == "continuous" and snap.gains == (3.0, 8.0, -1.5)
    client.set_gui_value(app.panel.params["v_max"], 1.0)
    assert _settled(app).config.v_max == 1.0
    assert app.panel.preset.value == "custom"
    client.click(app.panel.defaults)  # back to what the app started with
    snap = _settled(app)
    assert snap.config == MPCConfig() and snap.solver == _FIXTURE_SOLVER
    assert app.panel.params["v_max"].value == 0.5


def test_two_tabs_see_the_same_state(app: AppHandle, client: FakeClient) -> None:
    with FakeClient(app.port) as other:
        time.sleep(0.3)
        mark = other.mark()
        uuid = app.panel.params["Q2"]._impl.uuid  # noqa: SLF001
        client.set_gui_value(app.panel.params["Q2"], 12.5)
        got = other.wait_for(lambda m: m.get("type") == "GuiUpdateMessage" and m.get("uuid") == uuid
                             and m.get("updates", {}).get("value") == 12.5, since=mark, timeout=10)
        assert got is not None
        # The other tab also receives the new preview path.
        assert other.wait_for(lambda m: m.get("type") == "LineSegmentsMessage" and m.get("name") == "/preview",
                              since=mark, timeout=30) is not None


# -- running ------------------------------------------------------------------------------
def test_played_run_reaches_the_target(app: AppHandle, client: FakeClient, app_errors) -> None:
    client.set_gui_value(app.panel.solver, "exact")
    preview = _settled(app).preview_metrics
    assert preview is not None and preview.converged
    client.set_gui_value(app.panel.speed, 4.0)
    client.click(app.panel.play)
    assert _wait(lambda: app.loop.snapshot().playing)
    assert _wait(lambda: app.panel.play.label == "Pause")
    snap = app.loop.wait_for(lambda s: s.converged, timeout=30)
    assert snap is not None, app.loop.snapshot()
    # The live run is the preview's closed loop: same convergence time.
    assert snap.t_conv == pytest.approx(preview.t_conv, abs=1e-9)
    assert snap.ratio == pytest.approx(preview.ratio)
    tg = DEFAULT_TARGETS[0]
    assert math.hypot(snap.pose[0] - tg[0], snap.pose[1] - tg[1]) < 0.01
    assert snap.loop_hz >= 10.0, snap.loop_hz  # 30 Hz nominal (benchmarks/bench_preview.py); a loaded core gets less
    client.click(app.panel.play)
    assert _wait(lambda: not app.loop.snapshot().playing)
    assert _wait(lambda: app.panel.play.label == "Play")


def test_step_and_reset(app: AppHandle, client: FakeClient, app_errors) -> None:
    k0 = _settled(app).k
    for _ in range(3):
        client.click(app.panel.step)
    assert _wait(lambda: app.loop.snapshot().k == k0 + 3)
    snap = app.loop.snapshot()
    assert not snap.playing and snap.t == pytest.approx(0.3)
    assert snap.pose != DEFAULT_START
    client.click(app.panel.reset)
    assert _wait(lambda: app.loop.snapshot().k == 0)
    assert app.loop.snapshot().pose == DEFAULT_START


def test_multi_target_sequence(app: AppHandle, client: FakeClient, app_errors) -> None:
    client.click(app.panel.add_target)
    client.click(app.panel.add_target)
    snap = _settled(app)
    assert len(snap.targets) == 3
    assert [g.name for g in app.scene.target_gizmos] == ["/target", "/target_2", "/target_3"]
    assert not app.panel.remove_target.disabled
    end = snap.preview_poses[-1]
    assert math.hypot(end[0] - snap.targets[-1][0], end[1] - snap.targets[-1][1]) < 0.05
    client.move_gizmo("/target_3", (1.5, -0.5, 0.0), yaw_to_wxyz(0.0))
    snap = _settled(app)
    assert snap.targets[2] == pytest.approx((1.5, -0.5, 0.0))
    client.set_gui_value(app.panel.speed, 10.0)
    client.click(app.panel.play)
    snap = app.loop.wait_for(lambda s: s.converged, timeout=40)
    assert snap is not None and snap.target_index == 2
    client.click(app.panel.play)
    client.click(app.panel.remove_target)
    snap = _settled(app)
    assert len(snap.targets) == 2 and len(app.scene.target_gizmos) == 2


def test_qp_solver_selection_never_crashes(app: AppHandle, client: FakeClient, app_errors) -> None:
    import importlib.util

    mark = client.mark()
    client.set_gui_value(app.panel.solver, "qp")
    snap = _settled(app, timeout=60)
    assert snap.solver == "qp"
    if importlib.util.find_spec("polarmpc_core.qp") is None:
        # Until qp.py exists every solve raises inside the controller: counted fallbacks.
        assert snap.status.startswith("fallback") and snap.fallbacks >= 1
        assert snap.preview_fallbacks >= 1
        assert _wait(lambda: any("falling back" in n for n in _notifications(client, mark)))
    client.click(app.panel.step)
    assert _wait(lambda: app.loop.snapshot().k == 1)


def test_failing_solver_falls_back_visibly(
    app: AppHandle, client: FakeClient, app_errors, monkeypatch: pytest.MonkeyPatch
) -> None:
    import polarmpc_core.controllers as controllers

    def broken(*args, **kwargs):
        raise RuntimeError("injected solver failure")

    # What selecting "qp" did before polarmpc_core.qp existed: every solve raises.
    monkeypatch.setattr(controllers, "solve_gains", broken)
    mark = client.mark()
    client.set_gui_value(app.panel.solver, "exact")
    snap = _settled(app)
    assert snap.solver == "exact"
    assert snap.status.startswith("fallback: solver raised RuntimeError") and snap.fallbacks >= 1
    assert snap.preview_fallbacks >= 1 and snap.preview_metrics is not None
    assert _wait(lambda: any("falling back" in n for n in _notifications(client, mark)))
    client.click(app.panel.step)
    assert _wait(lambda: app.loop.snapshot().k == 1 and app.loop.snapshot().fallbacks >= 2)
    assert "fallbacks** " in app.panel.status.content


def test_ghost_modes_and_zoh(app: AppHandle, client: FakeClient, app_errors) -> None:
    client.set_gui_value(app.panel.ghosts, "model")
    client.set_gui_value(app.panel.mode, "zoh")
    snap = _settled(app)
    assert snap.ghosts == "model" and snap.config.mode == "zoh"
    assert snap.preview_metrics is not None and snap.preview_metrics.converged


# -- pure parts -------------------------------------------------------------------------------
@pytest.mark.parametrize(
    ("solver", "mode", "targets"),
    [("exact", "continuous", [(0.0, 0.0, math.pi / 2)]),
     ("constant", "zoh", [(0.0, 0.0, math.pi / 2), (1.0, 1.0, 0.0), (2.0, 0.0, -math.pi / 2)])],
)
def test_stepper_reproduces_simulate_exactly(solver: str, mode: str, targets) -> None:
    cfg = MPCConfig(mode=mode)
    traj = simulate(make_controller(solver, cfg), DEFAULT_START, targets, duration=8.0 if solver == "exact" else 14.0)
    ctrl = make_controller(solver, cfg)
    stepper = Stepper(ctrl, DEFAULT_START, targets)
    recs = [stepper.step() for _ in range(len(traj))]
    mine = records_to_trajectory(recs, DEFAULT_START, targets, ctrl)
    for name in ("t", "poses", "inputs", "rho", "alpha", "beta", "theta_p", "gains", "case", "mode",
                 "target_index", "status", "fallback", "targets", "start"):
        assert np.array_equal(getattr(mine, name), getattr(traj, name)), name


def test_trajectory_log_equals_the_records_and_stops_at_its_cap() -> None:
    cfg = MPCConfig()
    ctrl = make_controller("exact", cfg)
    stepper = Stepper(ctrl, DEFAULT_START, DEFAULT_TARGETS)
    recs = [stepper.step() for _ in range(300)]
    log = TrajectoryLog(max_rows=250, block=64)
    assert all(log.append(r) for r in recs[:250])
    assert not log.truncated and not log.append(recs[250]) and log.truncated and len(log) == 250
    mine, ref = log.to_trajectory(DEFAULT_START, DEFAULT_TARGETS, ctrl), records_to_trajectory(recs[:250], DEFAULT_START, DEFAULT_TARGETS, ctrl)
    assert set(mine.mode) >= {"mpc"}
    for name in ("t", "poses", "inputs", "rho", "alpha", "beta", "theta_p", "gains", "case", "mode",
                 "target_index", "solve_time", "status", "fallback", "targets", "start"):
        assert np.array_equal(getattr(mine, name), getattr(ref, name)), name
    log.clear()
    assert len(log) == 0 and not log.truncated and len(log.to_trajectory(DEFAULT_START, DEFAULT_TARGETS, ctrl).t) == 0


def test_trajectory_log_keeps_a_bounded_label_table() -> None:
    import dataclasses

    ctrl = make_controller("constant", MPCConfig())
    rec = Stepper(ctrl, DEFAULT_START, DEFAULT_TARGETS).step()
    log = TrajectoryLog(max_rows=1000)
    for i in range(500):  # fallback reasons with varying text
        log.append(dataclasses.replace(rec, cmd=dataclasses.replace(rec.cmd, status=f"fallback: timeout after {i} ms")))
    statuses = log.to_trajectory(DEFAULT_START, DEFAULT_TARGETS, ctrl).status
    assert len(log._labels) <= 65  # noqa: SLF001
    assert statuses[0] == "fallback: timeout after 0 ms" and statuses[-1] == "fallback" and len(statuses) == 500


def test_horizon_prediction_kinds() -> None:
    ctrl = make_controller("exact", MPCConfig())
    stepper = Stepper(ctrl, DEFAULT_START, DEFAULT_TARGETS)
    recs = [stepper.step() for _ in range(5)]
    roll = predict_poses(ctrl, recs[0], "rollout")
    model = predict_poses(ctrl, recs[0], "model")
    assert roll.shape == model.shape == (5, 3)
    assert np.allclose(roll[0], DEFAULT_START) and np.allclose(model[0], DEFAULT_START)
    # The rollout with the first command's gains matches the next sample exactly, and
    # stays close to the closed loop (which re-optimises every sample).
    assert np.allclose(roll[1], recs[1].pose, atol=1e-12)
    assert np.max(np.abs(roll[:, :2] - np.array([r.pose for r in recs])[:, :2])) < 0.02


def test_polar_to_pose_inverts_polar_error() -> None:
    rng = np.random.default_rng(0)
    for _ in range(200):
        pose = rng.uniform(-3, 3, 3)
        target = rng.uniform(-3, 3, 3)
        e = polar_error(pose, target)
        back = polar_to_pose(e.rho, e.alpha, e.beta, e.case, target)
        assert back[:2] == pytest.approx(tuple(pose[:2]), abs=1e-9)
        assert math.cos(back[2] - pose[2]) == pytest.approx(1.0)


def test_geometry_helpers() -> None:
    for yaw in (-3.0, -1.0, 0.0, 0.5, 3.1):
        assert wxyz_to_yaw(yaw_to_wxyz(yaw)) == pytest.approx(yaw)
    assert lerp_pose((0, 0, 3.0), (1, 2, -3.0), 0.5)[:2] == (0.5, 1.0)
    assert abs(lerp_pose((0, 0, 3.0), (1, 2, -3.0), 0.5)[2]) > 3.0  # the short way round +-pi


def test_validation_helpers() -> None:
    spec = NumberSpec(0.0, 10.0, 0.1)
    assert spec.coerce(5) == 5.0 and spec.coerce(-1) == 0.0 and spec.coerce(1e300) == 10.0
    assert NumberSpec(1, 20, 1, integer=True).coerce(3.6) == 4
    for bad in (math.nan, math.inf, "3", None, True, [1.0]):
        with pytest.raises(Rejected):
            spec.coerce(bad)
    assert NumberSpec(1, 20, 1, integer=True).coerce(10**400) == 20
    assert NumberSpec(1, 20, 1, integer=True).coerce(-(10**400)) == 1
    assert choice("a", ("a", "b")) == "a"
    with pytest.raises(Rejected):
        choice(5, ("a", "5"))
    pose, changed = planar_pose((1.0, 2.0, 0.0), yaw_to_wxyz(0.3))
    assert pose == pytest.approx((1.0, 2.0, 0.3)) and not changed
    for pos, q in (([1], [1, 0, 0, 0]), ("abc", [1, 0, 0, 0]), ([0, 0, 0], "x"), ([0, 0, 0], [0, 0, 0, 0])):
        with pytest.raises(Rejected):
            planar_pose(pos, q)


def test_preset_files() -> None:
    names = {p.name: p for p in load_presets()}
    assert {"Paper §5", "Siegwart constant gains"} <= set(names)
    assert names["Paper §5"].config == MPCConfig() and names["Paper §5"].solver == "exact"
    assert names["Siegwart constant gains"].solver == "constant"
    assert (PRESET_DIR / "paper.json").exists() and (PRESET_DIR / "siegwart.json").exists()
    for p in names.values():
        check_representable(p.config)
        data = json.loads(Path(p.path).read_text(encoding="utf-8"))
        assert set(data) <= {"name", "description", "solver", "config"}
        assert MPCConfig.from_dict(data["config"]) == p.config


def test_config_files(tmp_path: Path) -> None:
    bare = tmp_path / "bare.json"
    bare.write_text(json.dumps({"N": 6, "Q": [2, 7, 7]}))
    cfg, solver = load_config_file(bare)
    assert cfg.N == 6 and cfg.Q[0, 0] == 2 and solver is None
    cfg, solver = load_config_file(PRESET_DIR / "siegwart.json")
    assert solver == "constant"
    bad = tmp_path / "bad.json"
    for text, msg in (('{"config": {"N": 4}, "extra": 1}', "unknown key"), ('{"solver": "x", "config": {}}', "solver"),
                      ('{"Q": [[1, 0.5, 0], [0.5, 7, 0], [0, 0, 7]]}', "diagonal"), ("[]", "object"),
                      ('{"config": {"k_max": 5}}', "default_gains")):
        bad.write_text(text)
        with pytest.raises(ValueError, match=msg):
            load_config_file(bad)
    assert load_preset(PRESET_DIR / "paper.json").name == "Paper §5"
    # A broken preset directory falls back to the built-in presets.
    broken = tmp_path / "presets"
    broken.mkdir()
    (broken / "broken.json").write_text("{")
    assert {p.name for p in load_presets(broken)} == {"Paper §5", "Siegwart constant gains"}


def test_preview_worker_latest_request_wins() -> None:
    got: list[PreviewResult] = []
    worker = PreviewWorker(got.append)
    try:
        cfg = MPCConfig()
        for g in range(1, 6):
            worker.submit(PreviewJob(g, "exact", cfg, DEFAULT_START, DEFAULT_TARGETS, 10.0, time.perf_counter()))
        assert _wait(lambda: any(r.complete for r in got), 30)
        time.sleep(0.1)
        complete = [r for r in got if r.complete]
        assert [r.generation for r in complete] == [5]
        traj = complete[0].trajectory
        assert traj is not None and complete[0].metrics is not None
        assert complete[0].metrics.converged
        # The preview is simulate()'s trajectory, including the shortcut once at rest.
        ref = simulate(make_controller("exact", cfg), DEFAULT_START, DEFAULT_TARGETS, duration=10.0)
        for name in ("t", "poses", "inputs", "rho", "alpha", "beta", "gains", "case", "mode", "status"):
            assert np.array_equal(getattr(traj, name), getattr(ref, name)), name
    finally:
        worker.stop()


def test_plot_buffers_are_bounded() -> None:
    ctrl = make_controller("constant", MPCConfig())
    stepper = Stepper(ctrl, DEFAULT_START, DEFAULT_TARGETS)
    buf = LiveBuffer(maxlen=50)
    recs = [stepper.step() for _ in range(120)]
    for i, r in enumerate(recs):
        buf.append(r)
        if i == 29:  # not yet full
            part = buf.series()
            assert np.array_equal(part.t, [q.t for q in recs[:30]])
    s = buf.series()
    assert len(buf) == 50 and s.t.shape == (50,) and s.source == "live"
    assert s.t[-1] == pytest.approx(11.9)
    last = recs[-50:]  # the newest 50, oldest first
    assert np.array_equal(s.t, [r.t for r in last]) and np.array_equal(s.rho, [r.rho for r in last])
    assert np.array_equal(s.k_beta, [r.cmd.gains[2] for r in last]) and np.array_equal(s.w, [r.cmd.w for r in last])
    buf.clear()
    assert len(buf) == 0 and buf.series().source == "empty"
    d = decimate(s, 10)
    assert d.t.shape[0] <= 11 and d.t[-1] == s.t[-1]
    assert PlotSeries.empty().t.shape == (2,)


def test_the_trail_keeps_a_bounded_scene_and_message_buffer() -> None:
    """A long run rolls the trail over many chunks: the scene and the messages viser keeps
    for late-joining tabs (including removal tombstones) stay bounded."""
    import contextlib
    import io

    import viser

    from app.scene import _Trail

    with contextlib.redirect_stdout(io.StringIO()):
        server = viser.ViserServer(host="127.0.0.1", port=0, verbose=False)
    try:
        trail = _Trail(server.scene, chunk=5, max_chunks=3)
        trail.reset((0.0, 0.0, 0.0))
        buf = server._websock_server._broadcast_buffer  # noqa: SLF001
        counts = []
        for i in range(400):  # 80 chunks
            trail.append((0.01 * i, 0.0, 0.0))
            trail.render()
            counts.append(sum(1 for m in buf.message_from_id.values() if getattr(m, "name", "").startswith("/trail/")))
        nodes = [n for n in server.scene._handle_from_node_name if n.startswith("/trail/")]  # noqa: SLF001
        assert len(nodes) <= 3 + 1
        assert max(counts[200:]) <= max(counts[:100]) and max(counts) <= 4 * (3 + 2)
    finally:
        server.stop()
