"""Failure injection: gain solvers that raise, return NaN, infeasible or malformed gains,
or take too long (SPEC §7: fall back previous gains -> default gains -> stop, count it,
expose the count; never emit a non-finite or out-of-limit command).

The faulty solver is injected with ``PolarMPC(config, solve_fn=...)``; for ``evaluate``,
the CLI and the app, their ``build_controller`` is monkeypatched to build such a
controller, so the real code paths downstream (Trajectory, summary, text output, status
readout) are exercised.

Timeouts: a solve is *not* interrupted (no threads, no signals in the control path).
``PolarMPC(..., solve_timeout=s)`` checks the wall time after the solve returns; a late
result is discarded and the step falls back like any other failure (README, "Guarantees").
"""

from __future__ import annotations

import io
import json
import math
import re
import time
from typing import Callable, Iterator

import numpy as np
import pytest

import polarmpc_core.cli as cli
import importlib
from polarmpc_core import ConstantGain, MPCConfig, PolarMPC, evaluate, simulate
from polarmpc_core.gains import GainResult
from polarmpc_core.scenarios import Scenario

evaluate_mod = importlib.import_module("polarmpc_core.evaluate")  # the package attribute is the function

#: Faults injected per test, printed at the end (pytest -s).
INJECTED: dict[str, int] = {}


@pytest.fixture(scope="module", autouse=True)
def _report():
    yield
    print("\nfaults injected:", ", ".join(f"{k} {v}" for k, v in sorted(INJECTED.items())),
          f"(total {sum(INJECTED.values())})")


class Fault:
    """A solver that misbehaves in one way, counting its calls."""

    def __init__(self, name: str, fn: Callable[[np.ndarray, MPCConfig, object], object]) -> None:
        self.name, self.fn, self.calls = name, fn, 0

    def __call__(self, x: np.ndarray, config: MPCConfig, warm: object) -> object:
        self.calls += 1
        INJECTED[self.name] = INJECTED.get(self.name, 0) + 1
        return self.fn(x, config, warm)

    def __repr__(self) -> str:
        return self.name


def _gr(gains, status: str = "optimal") -> GainResult:
    return GainResult(np.asarray(gains), 0.0, status)


def _raise(exc: BaseException):
    def fn(x, c, w):
        raise exc
    return fn


def _sleep(seconds: float):
    def fn(x, c, w):
        time.sleep(seconds)
        return _gr([1.0, 3.0, -1.0])
    return fn


FAULTS: dict[str, Callable] = {
    "raises RuntimeError": _raise(RuntimeError("injected")),
    "raises ZeroDivisionError": lambda x, c, w: 1 / 0,
    "raises LinAlgError": _raise(np.linalg.LinAlgError("singular")),
    "raises RecursionError": _raise(RecursionError("deep")),
    "returns NaN gains": lambda x, c, w: _gr([math.nan, math.nan, math.nan]),
    "returns one NaN gain": lambda x, c, w: _gr([1.0, 3.0, math.nan]),
    "returns inf gains": lambda x, c, w: _gr([math.inf, 3.0, -1.0]),
    "returns k_beta > 0": lambda x, c, w: _gr([1.0, 3.0, 1.0]),
    "returns k_alpha < k_rho": lambda x, c, w: _gr([3.0, 1.0, -1.0]),
    "returns k_rho < eps": lambda x, c, w: _gr([0.0, 3.0, -1.0]),
    "returns gains outside the box": lambda x, c, w: _gr([1.0, 1e9, -1.0]),
    "returns 1e300 gains": lambda x, c, w: _gr([1e300, 2e300, -1e300]),
    "returns wrong shape": lambda x, c, w: _gr([1.0, 3.0]),
    "returns strings": lambda x, c, w: _gr(["1", "3", "-1"]),
    "returns complex": lambda x, c, w: _gr([1 + 1j, 3.0, -1.0]),
    "returns None gains": lambda x, c, w: GainResult(None, 0.0, "optimal"),  # type: ignore[arg-type]
    "status infeasible": lambda x, c, w: _gr([1.0, 3.0, -1.0], "infeasible"),
    "status failed": lambda x, c, w: _gr([1.0, 3.0, -1.0], "failed"),
    "returns None": lambda x, c, w: None,
    "returns a tuple": lambda x, c, w: (1.0, 3.0, -1.0),
}
# Poses: far (saturated), moderate, backward, exactly at the target (zero state), 1e5 m away.
POSES = [((-1.5, -1.0, 0.0), (0.0, 0.0, 1.57)), ((0.4, 0.3, 0.2), (0.0, 0.0, 0.0)),
         ((1.0, 0.0, 0.0), (0.0, 0.0, 0.0)), ((0.0, 0.0, 0.5), (0.0, 0.0, 0.0)),
         ((1e5, -1e5, 3.0), (0.0, 0.0, 0.0)), ((0.3, 0.0, 3.14159), (0.0, 0.0, -3.14159))]


def _assert_safe(cmd, c: MPCConfig) -> None:
    assert math.isfinite(cmd.v) and math.isfinite(cmd.w), cmd
    assert abs(cmd.v) <= c.v_max and abs(cmd.w) <= c.w_max, cmd
    assert np.all(np.isfinite(np.asarray(cmd.gains, dtype=float)))


@pytest.mark.parametrize("name", sorted(FAULTS))
@pytest.mark.parametrize("mode", ["continuous", "zoh"])
def test_every_fault_falls_back_counted_and_bounded(name: str, mode: str) -> None:
    cfg = MPCConfig(mode=mode, T=0.1)
    fault = Fault(name, FAULTS[name])
    ctrl = PolarMPC(cfg, solve_fn=fault)
    expected = 0
    for pose, target in POSES * 2:
        cmd = ctrl.step(pose, target)
        _assert_safe(cmd, cfg)
        if cmd.mode == "mpc":
            assert cmd.fallback and cmd.status.startswith("fallback"), cmd
            # No previous good gains: the default gains, or a stop when they do not fit.
            np.testing.assert_array_equal(cmd.gains, cfg.default_gains)
            expected += 1
        assert ctrl.fallbacks == expected
    assert fault.calls == expected > 0


def test_fallback_ladder_previous_then_default_then_stop() -> None:
    good = np.array([0.8, 2.5, -0.7])
    calls = {"n": 0}

    def flaky(x, c, w):
        calls["n"] += 1
        return _gr(good) if calls["n"] == 1 else _gr([math.nan] * 3)

    cfg = MPCConfig()
    ctrl = PolarMPC(cfg, solve_fn=flaky)
    assert not ctrl.step((1.0, 0.5, 0.0), (0, 0, 0)).fallback
    cmd = ctrl.step((1.0, 0.5, 0.0), (0, 0, 0))  # 1. previous gains
    assert cmd.fallback and np.array_equal(cmd.gains, good)
    ctrl.reset()
    cmd = ctrl.step((1.0, 0.5, 0.0), (0, 0, 0))  # 2. no previous: the default gains
    assert cmd.fallback and np.array_equal(cmd.gains, cfg.default_gains) and cmd.v != 0.0
    # 3. default gains that break a constraint at this configuration (ZOH: k_rho T <= 1,
    #    3 * 0.5 > 1) and no previous gains: stop.
    zoh = MPCConfig(mode="zoh", T=0.5)
    ctrl = PolarMPC(zoh, solve_fn=Fault("status failed", FAULTS["status failed"]))
    cmd = ctrl.step((1.0, 0.5, 0.0), (0, 0, 0))
    assert cmd.fallback and cmd.status.endswith("stop") and cmd.v == 0.0 and cmd.w == 0.0
    assert ctrl.fallbacks == 1
    INJECTED["ladder"] = INJECTED.get("ladder", 0) + 4


def test_slow_solver_over_budget_falls_back() -> None:
    cfg = MPCConfig()
    slow = Fault("slow solver (30 ms, 10 ms budget)", _sleep(0.03))
    ctrl = PolarMPC(cfg, solve_fn=slow, solve_timeout=0.01)
    for _ in range(3):
        cmd = ctrl.step((1.0, 0.5, 0.0), (0, 0, 0))
        assert cmd.fallback and "budget" in cmd.status and cmd.solve_time >= 0.03
        _assert_safe(cmd, cfg)
    assert ctrl.fallbacks == 3
    # Within budget: used.
    ok = PolarMPC(cfg, solve_fn=Fault("slow solver (1 ms, 1 s budget)", _sleep(0.001)), solve_timeout=1.0)
    assert not ok.step((1.0, 0.5, 0.0), (0, 0, 0)).fallback and ok.fallbacks == 0
    # No budget (the default): a slow but valid solve is used.
    assert not PolarMPC(cfg, solve_fn=_sleep(0.02)).step((1.0, 0.5, 0.0), (0, 0, 0)).fallback
    for bad in (0, -1, math.nan, math.inf, "1", True, 1e9):
        with pytest.raises(ValueError, match="solve_timeout"):
            PolarMPC(cfg, solve_timeout=bad)


def test_intermittent_failures_are_counted_exactly() -> None:
    n = {"k": 0}

    def every_third(x, c, w):
        n["k"] += 1
        if n["k"] % 3 == 0:
            raise RuntimeError("every third solve fails")
        return _gr([1.0, 3.0, -1.0])

    traj = simulate(PolarMPC(MPCConfig(), solve_fn=Fault("every third raises", every_third)),
                    (-1.0, 0.5, 0.0), (0.0, 0.0, 0.0), duration=3.0)
    solves = int(np.count_nonzero(traj.mode == "mpc"))
    assert traj.fallbacks == solves // 3 > 0
    assert np.all(np.isfinite(traj.inputs)) and np.all(np.abs(traj.inputs[:, 0]) <= 0.5)


@pytest.mark.parametrize("name", ["raises RuntimeError", "returns NaN gains", "returns k_beta > 0",
                                  "returns strings", "status failed"])
def test_simulate_trajectory_counts_fallbacks(name: str) -> None:
    cfg = MPCConfig()
    ctrl = PolarMPC(cfg, solve_fn=Fault(name, FAULTS[name]))
    traj = simulate(ctrl, (-1.5, -1.0, 0.0), (0.0, 0.0, 1.57), duration=2.0)
    assert traj.fallbacks == ctrl.fallbacks == int(np.count_nonzero(traj.mode == "mpc")) > 0
    assert all(s.startswith("fallback") for s, m in zip(traj.status, traj.mode) if m == "mpc")
    assert np.all(np.isfinite(traj.inputs)) and np.all(np.isfinite(traj.poses))
    assert np.all(np.abs(traj.inputs[:, 0]) <= cfg.v_max) and np.all(np.abs(traj.inputs[:, 1]) <= cfg.w_max)
    assert json.loads(traj.to_json())["fallbacks"] == traj.fallbacks
    # The default gains still drive the robot towards the target.
    assert traj.rho[-1] < traj.rho[0]


def _faulty_builder(fault: Callable):
    def build(name: str, config: MPCConfig | None = None):
        if name == "nmpc":
            raise ValueError("solver 'nmpc' is unavailable here")
        return PolarMPC(config, solve_fn=fault)
    return build


def test_evaluate_summary_counts_fallbacks(monkeypatch: pytest.MonkeyPatch) -> None:
    fault = Fault("evaluate: returns NaN gains", FAULTS["returns NaN gains"])
    monkeypatch.setattr(evaluate_mod, "build_controller", _faulty_builder(fault))
    cases = [Scenario("a", (-1.0, 0.5, 0.0), ((0.0, 0.0, 0.0),)), Scenario("b", (0.5, 0.5, 1.0), ((0.0, 0.0, 0.0),))]
    ev = evaluate(cases, MPCConfig(), solver="exact", duration=1.0, workers=1)
    per_case = [c["fallbacks"] for c in ev.cases]
    assert all(n > 0 for n in per_case) and ev.summary["fallbacks"] == sum(per_case)
    assert f"fallbacks {sum(per_case)}" in ev.summary_text()
    assert ev.to_dict()["summary"]["fallbacks"] == sum(per_case)


def test_cli_summary_shows_fallbacks(monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str]) -> None:
    fault = Fault("cli: raises RuntimeError", FAULTS["raises RuntimeError"])
    monkeypatch.setattr(cli, "build_controller", _faulty_builder(fault))
    monkeypatch.setattr(evaluate_mod, "build_controller", _faulty_builder(fault))
    argv = ["simulate", "--start", "-1", "0.5", "0", "--target", "0", "0", "0", "--duration", "1"]
    assert cli.main(argv) == 0
    out = capsys.readouterr().out
    m = re.search(r"fallbacks (\d+)", out)
    assert m and int(m.group(1)) > 0, out
    assert cli.main(argv + ["--json"]) == 0
    doc = json.loads(capsys.readouterr().out)
    assert doc["metrics"]["fallbacks"] == int(m.group(1))
    assert all(math.isfinite(v) and abs(v) <= 0.5 for v in doc["trajectory"]["v"])
    assert cli.main(["evaluate", "sequence3", "--duration", "1"]) == 0
    out = capsys.readouterr().out
    m = re.search(r"fallbacks (\d+)", out)
    assert m and int(m.group(1)) > 0, out


# -- the app --------------------------------------------------------------------------------
@pytest.fixture
def faulty_app(monkeypatch: pytest.MonkeyPatch) -> Iterator[tuple[object, Fault]]:
    import app.state as state
    from app.server import start

    fault = Fault("app: returns NaN gains", FAULTS["returns NaN gains"])
    monkeypatch.setattr(state, "build_controller", lambda solver, config: (
        ConstantGain(config) if solver == "constant" else PolarMPC(config, solve_fn=fault)))
    handle = start("127.0.0.1", 0, solver="exact", preview_duration=3.0, out=io.StringIO())
    try:
        assert handle.loop.wait_preview(30) is not None
        yield handle, fault
    finally:
        handle.stop()


def _readout_fallbacks(text: str) -> int:
    m = re.search(r"\*\*fallbacks\*\* (\d+)", text)
    assert m, text
    return int(m.group(1))


def test_app_status_shows_the_fallback_count(faulty_app) -> None:
    from app._testing import FakeClient
    from app.state import SetPlaying, SetSpeed

    handle, fault = faulty_app
    loop = handle.loop
    with FakeClient(handle.port) as client:
        snap = loop.wait_preview(30)
        assert snap is not None and snap.status.startswith("fallback") and snap.preview_fallbacks > 0
        loop.submit(SetSpeed(speed=4.0))
        loop.submit(SetPlaying(playing=True))
        assert loop.wait_for(lambda s: s.k >= 10, timeout=30) is not None
        loop.submit(SetPlaying(playing=False))
        snap = loop.wait_for(lambda s: not s.playing, timeout=10)
        assert snap is not None and snap.fallbacks >= 10
        # The readout the tabs see (rendered when paused) carries the same count.
        deadline = time.monotonic() + 10
        while time.monotonic() < deadline and _readout_fallbacks(handle.panel.status.content) != loop.snapshot().fallbacks:
            time.sleep(0.05)
        assert _readout_fallbacks(handle.panel.status.content) == loop.snapshot().fallbacks >= 10
        assert "preview fallbacks" in handle.panel.status.content
        # And the browser's last status markdown shows the same count.
        uuid = handle.panel.status._impl.uuid  # noqa: SLF001
        want = loop.snapshot().fallbacks

        def last_markdown() -> str:
            texts = [str(r.message.get("updates", r.message.get("props", {})).get("_markdown", ""))
                     for r in client.received() if r.message.get("uuid") == uuid]
            return next((t for t in reversed(texts) if t), "")

        deadline = time.monotonic() + 10
        while time.monotonic() < deadline and f"**fallbacks** {want}" not in last_markdown():
            time.sleep(0.05)
        assert _readout_fallbacks(last_markdown()) == want
        # Every command the live robot received was finite and within the limits.
        s = loop._buffer.series()  # noqa: SLF001
        cfg = loop.snapshot().config
        assert np.all(np.isfinite(s.v)) and np.all(np.isfinite(s.w))
        assert np.all(np.abs(s.v) <= cfg.v_max) and np.all(np.abs(s.w) <= cfg.w_max)
    assert fault.calls > 0
