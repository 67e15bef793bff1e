"""Controllers: limits, degenerate inputs, near-target rules, fallback."""
from __future__ import annotations

import math

import numpy as np
import pytest

from polarmpc_core import ConstantGain, GainResult, MPCConfig, PolarMPC, make_controller

DEGENERATE = [
    ((0, 0, 0), (0, 0, 0)),  # rho = 0, no heading error
    ((0, 0, 0), (0, 0, 2.0)),  # rho = 0, pure rotation
    ((0, 0, 0), (0, 1, 0)),  # exactly lateral, alpha = +pi/2
    ((0, 0, 0), (0, -1, 0)),  # alpha = -pi/2
    ((0, 0, 0), (-1, 0, 0)),  # exactly behind
    ((0, 0, math.pi), (1, 0, 0)),  # facing away
    ((1e-12, 0, 0), (0, 0, math.pi)),
    ((5e5, -5e5, 3.0), (0, 0, 0)),  # very far
]


@pytest.mark.parametrize("name", ["exact", "reference", "constant"])
@pytest.mark.parametrize("pose, target", DEGENERATE)
def test_step_is_finite_and_within_limits_on_degenerate_input(name, pose, target):
    cfg = MPCConfig()
    c = make_controller(name, cfg)
    for _ in range(3):
        cmd = c.step(pose, target)
        assert math.isfinite(cmd.v) and math.isfinite(cmd.w)
        assert abs(cmd.v) <= cfg.v_max and abs(cmd.w) <= cfg.w_max
        assert np.all(np.isfinite(cmd.gains))
        assert cmd.case in (1, -1)


@pytest.mark.parametrize("bad", [(np.nan, 0, 0), (0, np.inf, 0), (0, 0, -np.inf), (1, 2), "abc", None, (1e300, 0, 0)])
def test_non_finite_or_malformed_pose_raises(bad):
    c = PolarMPC()
    with pytest.raises(ValueError, match="pose"):
        c.step(bad, (0, 0, 0))
    with pytest.raises(ValueError, match="target"):
        c.step((0, 0, 0), bad)


def test_backward_case_drives_backward():
    cmd = PolarMPC().step((0, 0, 0), (-1, 0, 0))
    assert cmd.case == -1 and cmd.v < 0


def test_near_target_rules():
    cfg = MPCConfig()
    c = PolarMPC(cfg)
    assert c.step((0.002, 0, 0.5), (0, 0, 0)).mode == "rotate"
    cmd = c.step((0.002, 0, 0.5), (0, 0, 0))
    assert cmd.v == 0 and cmd.w == pytest.approx(-cfg.k_theta * 0.5)
    assert c.step((0.002, 0, 1.5), (0, 0, 0)).w == pytest.approx(-cfg.w_max)  # saturated
    assert c.step((0.002, 0, 0.001), (0, 0, 0)).mode == "stop"
    # Hysteresis: an error below twice the threshold does not re-engage.
    for _ in range(20):
        assert c.step((0.002, 0, 0.015), (0, 0, 0)).mode == "stop"
    # A clear heading error re-engages the rotation, a large distance the MPC.
    c2 = PolarMPC(cfg)
    c2.step((0.001, 0, 0.0), (0, 0, 0))
    assert c2.step((0.001, 0, 0.5), (0, 0, 0)).mode == "rotate"
    assert c2.step((0.5, 0, 0.5), (0, 0, 0)).mode == "mpc"


def test_rotate_gain_capped_in_zoh():
    cfg = MPCConfig(mode="zoh", k_theta=50.0)
    assert cfg.effective_k_theta == pytest.approx(1 / cfg.T)
    assert MPCConfig(k_theta=50.0).effective_k_theta == 50.0


def _raising(x, cfg, warm):
    raise RuntimeError("boom")


def _nan(x, cfg, warm):
    return GainResult(np.array([np.nan, 1.0, -1.0]), 0.0, "optimal")


def _unstable(x, cfg, warm):
    return GainResult(np.array([1.0, 0.5, 1.0]), 0.0, "optimal")  # breaks (17)


def _failed(x, cfg, warm):
    return GainResult(np.array([1.0, 2.0, -1.0]), math.nan, "failed")


def _garbage(x, cfg, warm):
    return "not a result"


@pytest.mark.parametrize("solve_fn", [_raising, _nan, _unstable, _failed, _garbage])
def test_solver_failures_fall_back_and_are_counted(solve_fn):
    cfg = MPCConfig()
    c = PolarMPC(cfg, solve_fn=solve_fn)
    for i in range(5):
        cmd = c.step((1.0, 0.5, 0.3), (0, 0, 0))
        assert cmd.fallback and cmd.status.startswith("fallback")
        assert math.isfinite(cmd.v) and math.isfinite(cmd.w)
        assert abs(cmd.v) <= cfg.v_max and abs(cmd.w) <= cfg.w_max
        np.testing.assert_array_equal(cmd.gains, cfg.default_gains)
        assert c.fallbacks == i + 1
    c.reset()
    assert c.fallbacks == 0


def test_fallback_prefers_previous_gains():
    calls = {"n": 0}

    def flaky(x, cfg, warm):
        calls["n"] += 1
        if calls["n"] == 1:
            return GainResult(np.array([0.4, 2.0, -0.8]), 1.0, "optimal")
        raise RuntimeError("second call fails")

    c = PolarMPC(solve_fn=flaky)
    c.step((1.0, 0.2, 0.0), (0, 0, 0))
    cmd = c.step((1.0, 0.2, 0.0), (0, 0, 0))
    assert cmd.fallback
    np.testing.assert_array_equal(cmd.gains, [0.4, 2.0, -0.8])


def test_constant_gain_uses_its_gains():
    c = ConstantGain(gains=(2.0, 6.0, -1.0))
    cmd = c.step((1.0, 0.0, 0.0), (0, 0, 0))
    np.testing.assert_array_equal(cmd.gains, [2.0, 6.0, -1.0])
    assert cmd.status == "constant" and cmd.solve_time == 0.0
    with pytest.raises(ValueError, match="default_gains"):
        ConstantGain(gains=(1.0, 0.5, -1.0))


def test_unknown_solver_and_bad_config():
    with pytest.raises(ValueError, match="solver"):
        PolarMPC(solver="nope")
    with pytest.raises(ValueError, match="solver"):
        make_controller("nope")
    with pytest.raises(ValueError, match="MPCConfig"):
        PolarMPC(config={"N": 4})  # type: ignore[arg-type]
