"""The Cartesian NMPC baseline (CasADi + IPOPT): convergence, bounds, fallback, CLI."""

from __future__ import annotations

import math
import sys

import numpy as np
import pytest

from polarmpc_core import MPCConfig, compute_metrics, simulate
from polarmpc_core.cli import main
from polarmpc_core.controllers import Command
from polarmpc_core.evaluate import build_controller


@pytest.fixture
def nmpc_cls():
    pytest.importorskip("casadi")
    from polarmpc_core.nmpc import NMPC

    return NMPC


def _check_commands(traj, cfg: MPCConfig) -> None:
    assert np.all(np.isfinite(traj.inputs)) and np.all(np.isfinite(traj.gains))
    assert np.all(np.abs(traj.inputs[:, 0]) <= cfg.v_max) and np.all(np.abs(traj.inputs[:, 1]) <= cfg.w_max)


@pytest.mark.parametrize("start", [(0.0, -1.5, math.pi), (1.06066, 1.06066, math.pi / 2)])
def test_converges_from_ring_starts(nmpc_cls, start) -> None:
    # (0, -1.5, pi) faces the target sideways: from a zero-input initial guess IPOPT stays on
    # the saddle and the robot never moves; the cold-start rollout of the polar law avoids it.
    cfg = MPCConfig()
    ctrl = nmpc_cls(cfg)
    traj = simulate(ctrl, start, (0.0, 0.0, 0.0), duration=9.0)
    m = compute_metrics(traj)
    assert m.converged, (m.final_rho, m.final_heading_error)
    assert m.lower_bound <= m.t_conv < 2.0 * m.lower_bound
    assert m.fallbacks == 0 and ctrl.fallbacks == 0
    assert set(traj.status) <= {"Solve_Succeeded", "Solved_To_Acceptable_Level"}
    assert np.all(traj.solve_time > 0.0) and set(traj.mode) == {"mpc"}
    _check_commands(traj, cfg)
    # case is the sign of v (+1 when v = 0)
    assert np.all(traj.case == np.where(traj.inputs[:, 0] < 0.0, -1, 1))


def test_target_frame_and_limits(nmpc_cls) -> None:
    # A rotated, offset target and tighter limits: the NLP is posed in the target's frame.
    cfg = MPCConfig(v_max=0.3, w_max=2.0)
    target = (1.0, -2.0, 2.5)
    traj = simulate(nmpc_cls(cfg), (1.8, -2.3, 2.5), target, duration=8.0)
    m = compute_metrics(traj)
    assert m.converged and m.max_abs_v <= 0.3 + 1e-12 and m.max_abs_w <= 2.0 + 1e-12
    _check_commands(traj, cfg)


def test_feedback_holds_the_input_and_nlp_is_built_once(nmpc_cls) -> None:
    a, b = nmpc_cls(), nmpc_cls()
    assert a._nlp is b._nlp  # cached per configuration
    assert nmpc_cls(horizon=10)._nlp is not a._nlp
    cmd = a.step((0.5, 0.2, 0.1), (0.0, 0.0, 0.0))
    assert isinstance(cmd, Command) and cmd.mode == "mpc" and not cmd.fallback
    assert a.feedback((9.0, 9.0, 1.0), (0.0, 0.0, 0.0), cmd, -cmd.case) == (cmd.v, cmd.w)
    assert cmd.gains.shape == (3,) and np.all(cmd.gains == 0.0)
    assert a.holds_input


def test_injected_failures_fall_back_and_count(nmpc_cls) -> None:
    ctrl = nmpc_cls()
    real = ctrl._call
    script = iter(["fail", "ok", "fail", "raise", "nan", "ok"])
    plans = []

    def flaky(guess, lbx, ubx):
        what = next(script)
        if what == "raise":
            raise RuntimeError("injected")
        sol, status, ok, it = real(guess, lbx, ubx)
        if what == "fail":
            return sol, "Maximum_Iterations_Exceeded", False, it
        if what == "nan":
            return np.full_like(sol, np.nan), status, True, it
        plans.append(sol.copy())
        return sol, status, ok, it

    ctrl._call = flaky
    pose, target = (1.0, 0.4, 0.3), (0.0, 0.0, 0.0)
    nx = 3 * (ctrl.horizon + 1)
    c = ctrl.step(pose, target)  # first step fails: no plan yet -> stop
    assert (c.v, c.w) == (0.0, 0.0) and c.fallback and c.status.startswith("fallback") and c.status.endswith("stop")
    assert ctrl.fallbacks == 1
    c = ctrl.step(pose, target)  # success
    assert not c.fallback and c.v == pytest.approx(plans[0][nx]) and ctrl.fallbacks == 1
    for j, count in ((1, 2), (2, 3), (3, 4)):  # fail, raise, non-finite: the plan's next inputs
        c = ctrl.step(pose, target)
        assert c.fallback and "previous plan" in c.status and ctrl.fallbacks == count
        assert (c.v, c.w) == pytest.approx((plans[0][nx + 2 * j], plans[0][nx + 2 * j + 1]))
    c = ctrl.step(pose, target)
    assert not c.fallback and ctrl.fallbacks == 4
    ctrl.reset()
    assert ctrl.fallbacks == 0


def test_real_ipopt_failure_stops_safely(nmpc_cls) -> None:
    # One IPOPT iteration never solves the problem: every step falls back, and with no plan
    # ever found the robot stands still.
    ctrl = nmpc_cls(ipopt_options={"max_iter": 1})
    traj = simulate(ctrl, (1.0, 0.5, 0.0), (0.0, 0.0, 0.0), duration=0.5)
    assert ctrl.fallbacks == len(traj) and traj.fallbacks == len(traj)
    assert np.all(traj.inputs == 0.0) and np.all(traj.poses == traj.poses[0])


def test_invalid_arguments(nmpc_cls) -> None:
    with pytest.raises(ValueError, match="horizon"):
        nmpc_cls(horizon=0)
    with pytest.raises(ValueError, match="r_v"):
        nmpc_cls(r_v=0.0)
    with pytest.raises(ValueError, match="terminal"):
        nmpc_cls(terminal=0.5)
    with pytest.raises(ValueError, match="pose"):
        nmpc_cls().step((math.nan, 0.0, 0.0), (0.0, 0.0, 0.0))


def test_without_casadi_clear_error_and_cli_exit_2(monkeypatch, capsys) -> None:
    from polarmpc_core.nmpc import NMPC, CasadiUnavailable, casadi_available

    monkeypatch.setitem(sys.modules, "casadi", None)  # makes `import casadi` fail
    assert not casadi_available()
    with pytest.raises(CasadiUnavailable, match=r"pip install 'polarmpc\[bench\]'"):
        NMPC()
    with pytest.raises(ValueError, match="nmpc"):
        build_controller("nmpc")
    for argv in (["simulate", "--start", "1", "0", "0", "--target", "0", "0", "0", "--solver", "nmpc"],
                 ["evaluate", "rotations", "--solver", "nmpc"]):
        assert main(argv) == 2
        out, err = capsys.readouterr()
        assert out == "" and err.count("\n") == 1 and err.startswith("polarmpc: error: solver 'nmpc' is unavailable")


def test_cli_simulate_nmpc(nmpc_cls, capsys) -> None:
    code = main(["simulate", "--start", "0.6", "0.2", "0", "--target", "0", "0", "0", "--solver", "nmpc",
                 "--duration", "5", "--json"])
    out, err = capsys.readouterr()
    assert code == 0 and err == ""
    import json

    doc = json.loads(out)
    assert doc["solver"] == "nmpc" and doc["metrics"]["converged"]
