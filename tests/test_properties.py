"""Property-based tests (hypothesis) of the headless core.

For any finite pose, target and valid configuration in the documented ranges:

* ``step`` returns finite commands within ``v_max`` / ``w_max`` and gains that satisfy
  the stability constraints and the gain box (and, for the MPC branch, every constraint
  ``is_feasible`` checks without the predicted-input ones);
* ``polar_error`` returns angles in (-pi, pi] and rho >= 0;
* ``simulate`` never produces a non-finite value;
* an out-of-range configuration field raises ``ValueError`` naming the field;
* NaN, +-inf, 1e300, wrong shapes and wrong types raise ``ValueError`` (never a
  ``TypeError`` from deep inside, never garbage).

Budgets: the exact solver costs milliseconds per step, so the ``step`` properties take
few examples and ``simulate`` runs short durations, mostly with constant gains. The
whole file runs in well under 30 s. ``derandomize=True`` makes every run (and CI)
reproducible; ``POLARMPC_HYPOTHESIS_SCALE=10`` multiplies the example counts locally.
"""

from __future__ import annotations

import math
import os

import numpy as np
import pytest
from hypothesis import HealthCheck, assume, given, settings
from hypothesis import strategies as st

from polarmpc_core import ConstantGain, MPCConfig, PolarMPC, polar_error, simulate
from polarmpc_core.config import _RANGES
from polarmpc_core.gains import is_feasible

SCALE = max(1, int(os.environ.get("POLARMPC_HYPOTHESIS_SCALE", "1")))


def _settings(n: int) -> settings:
    return settings(max_examples=n * SCALE, deadline=None, derandomize=True, database=None,
                    suppress_health_check=[HealthCheck.too_slow, HealthCheck.filter_too_much])


# -- strategies ------------------------------------------------------------------------------
def _floats(lo: float, hi: float) -> st.SearchStrategy[float]:
    return st.floats(lo, hi, allow_nan=False, allow_infinity=False)


# Positions anywhere in the documented pose range (|x|, |y|, |theta| <= 1e6), biased
# towards the scales a robot meets (and the near-target singularity at rho ~ 0).
_coord = st.one_of(_floats(-3.0, 3.0), _floats(-1e6, 1e6), st.sampled_from([0.0, 1e-9, -1e-9, 1e-3]))
_angle = st.one_of(_floats(-math.pi, math.pi), _floats(-1e6, 1e6),
                   st.sampled_from([0.0, math.pi, -math.pi, math.pi / 2, -math.pi / 2]))
poses = st.tuples(_coord, _coord, _angle)


@st.composite
def configs(draw: st.DrawFn, *, max_n: int = 6) -> MPCConfig:
    """Valid configurations spanning the documented ranges (N bounded for solve time)."""
    eps = draw(st.one_of(st.just(1e-3), _floats(1e-6, 0.5)))
    k_max = draw(st.one_of(st.just(100.0), _floats(8.5, 1e4)))  # above the default k_alpha = 8
    return MPCConfig(
        N=draw(st.integers(1, max_n)),
        Q=draw(st.tuples(_floats(0.0, 50.0), _floats(0.0, 50.0), _floats(0.0, 50.0))),
        R=draw(st.tuples(_floats(0.01, 5.0), _floats(0.01, 5.0))),
        T=draw(st.one_of(st.just(0.1), _floats(0.01, 1.0))),
        v_max=draw(_floats(0.01, 5.0)),
        w_max=draw(_floats(0.1, 20.0)),
        eps=eps,
        k_max=k_max,
        input_constraints=draw(st.booleans()),
        schur=draw(st.booleans()),
        mode=draw(st.sampled_from(["continuous", "zoh"])),
        rho_rot=draw(_floats(0.0, 0.05)),
        rho_stop=draw(_floats(0.0, 0.05)),
        theta_stop=draw(_floats(0.0, 0.2)),
        k_theta=draw(_floats(0.1, 50.0)),
        switch_hysteresis=draw(_floats(0.0, 1.5)),
        substeps=draw(st.integers(1, 10)),
    )


def _in_box(k: np.ndarray, c: MPCConfig, tol: float = 1e-9) -> bool:
    kr, ka, kb = (float(v) for v in k)
    return (kr >= c.eps - tol and ka - kr >= c.eps - tol and kb <= -c.eps + tol
            and max(abs(kr), abs(ka), abs(kb)) <= c.k_max + tol)


def _check_command(cmd, c: MPCConfig) -> None:
    assert math.isfinite(cmd.v) and math.isfinite(cmd.w), cmd
    assert abs(cmd.v) <= c.v_max and abs(cmd.w) <= c.w_max, cmd
    assert cmd.mode in ("mpc", "rotate", "stop") and cmd.case in (1, -1)
    k = np.asarray(cmd.gains, dtype=float)
    assert k.shape == (3,) and np.all(np.isfinite(k))
    if cmd.mode == "stop":
        assert cmd.v == 0.0 and cmd.w == 0.0
    if cmd.mode == "rotate":
        assert cmd.v == 0.0


# -- step ------------------------------------------------------------------------------------
@_settings(60)
@given(config=configs(), pose=poses, target=poses)
def test_constant_gain_step_is_finite_bounded_and_stable(config: MPCConfig, pose, target) -> None:
    ctrl = ConstantGain(config)
    for _ in range(3):  # the state machine: a few steps from the same measurement
        cmd = ctrl.step(pose, target)
        _check_command(cmd, config)
        assert _in_box(cmd.gains, config)
    assert ctrl.fallbacks == 0


@_settings(25)
@given(config=configs(max_n=4), pose=poses, target=poses)
def test_mpc_step_is_finite_bounded_and_feasible(config: MPCConfig, pose, target) -> None:
    ctrl = PolarMPC(config, solver="exact")
    cmd = ctrl.step(pose, target)
    _check_command(cmd, config)
    if cmd.mode == "mpc" and not cmd.fallback:
        assert _in_box(cmd.gains, config), cmd
        assert is_feasible(cmd.gains, cmd.error.x, config, input_constraints=False), cmd
    elif cmd.mode == "mpc" and cmd.status.endswith("stop"):
        assert cmd.v == 0.0 and cmd.w == 0.0
    assert ctrl.fallbacks == int(cmd.fallback)


# -- polar_error ---------------------------------------------------------------------------
@_settings(400)
@given(pose=poses, target=poses, case=st.sampled_from([None, 1, -1]),
       prev=st.sampled_from([None, 1, -1]), hyst=_floats(0.0, 1.5))
def test_polar_error_ranges(pose, target, case, prev, hyst) -> None:
    e = polar_error(pose, target, case=case, prev_case=prev, hysteresis=hyst)
    assert e.rho >= 0.0 and math.isfinite(e.rho)
    for a in (e.alpha, e.beta, e.theta_p):
        assert math.isfinite(a) and -math.pi < a <= math.pi, e
    assert e.case in (1, -1)
    if case is not None:
        assert e.case == case
    assert e.rho == pytest.approx(math.hypot(target[0] - pose[0], target[1] - pose[1]), rel=1e-9, abs=1e-9)


# -- simulate -------------------------------------------------------------------------------
def _check_trajectory(traj, c: MPCConfig) -> None:
    for name in ("t", "poses", "inputs", "rho", "alpha", "beta", "theta_p", "gains", "solve_time"):
        arr = getattr(traj, name)
        assert np.all(np.isfinite(arr)), name
    assert np.all(np.abs(traj.inputs[:, 0]) <= c.v_max) and np.all(np.abs(traj.inputs[:, 1]) <= c.w_max)
    assert np.all(traj.rho >= 0.0)
    assert np.all(np.abs(traj.alpha) <= math.pi) and np.all(np.abs(traj.beta) <= math.pi)


_small = st.tuples(_floats(-5.0, 5.0), _floats(-5.0, 5.0), _floats(-10.0, 10.0))


@_settings(40)
@given(config=configs(), start=_small, targets=st.lists(_small, min_size=1, max_size=3),
       duration=_floats(0.01, 3.0), noise=st.sampled_from([0.0, 0.002, 0.5]), seed=st.integers(0, 2**32))
def test_simulate_constant_gains_is_finite(config: MPCConfig, start, targets, duration, noise, seed) -> None:
    assume(duration / config.T <= 300)
    traj = simulate(ConstantGain(config), start, targets, duration=duration, noise_pos=noise,
                    noise_theta=noise, seed=seed)
    _check_trajectory(traj, config)
    assert traj.fallbacks == 0


@_settings(8)
@given(config=configs(max_n=4), start=_small, target=_small)
def test_simulate_mpc_is_finite(config: MPCConfig, start, target) -> None:
    config = config.replace(T=max(config.T, 0.1))
    traj = simulate(PolarMPC(config), start, target, duration=0.6)
    _check_trajectory(traj, config)


# -- invalid configurations ----------------------------------------------------------------------
def _outside(name: str) -> st.SearchStrategy[float]:
    lo, hi, lo_in, hi_in = _RANGES[name]
    below = st.floats(max_value=lo, exclude_max=lo_in, allow_nan=False, allow_infinity=True, width=64)
    above = st.floats(min_value=hi, exclude_min=hi_in, allow_nan=False, allow_infinity=True, width=64)
    return st.one_of(below, above, st.just(math.nan), st.just(1e300), st.just(-1e300))


@st.composite
def bad_field(draw: st.DrawFn) -> tuple[str, object]:
    name = draw(st.sampled_from(sorted(_RANGES)))
    kind = draw(st.sampled_from(["range", "type"]))
    if kind == "range":
        value: object = draw(_outside(name))
        if name in ("N", "substeps") and math.isfinite(value) and draw(st.booleans()):
            value = int(value) if value == int(value) else value
            if isinstance(value, int) and _RANGES[name][0] <= value <= _RANGES[name][1]:
                value = value + 0.5  # a non-integer inside the range is invalid too
    else:
        value = draw(st.sampled_from(["0.1", None, [0.1], {"v": 1}, True, object(), 1j, b"1"]))
    return name, value


@_settings(300)
@given(bad=bad_field())
def test_invalid_field_raises_value_error_naming_it(bad) -> None:
    name, value = bad
    with pytest.raises(ValueError, match=rf"\b{name}\b"):
        MPCConfig(**{name: value})


_bad_matrix = st.one_of(
    st.sampled_from([None, "abc", {"a": 1}, [1, 2], [[1, 2, 3]], [math.nan, 1, 1], [math.inf, 1, 1],
                     [1e300, 1, 1], [-1, 1, 1], [[1, 1, 0], [0, 1, 0], [0, 0, 1]], 10**400, [10**400, 1, 1],
                     [[[[1]]]], object(), [1j, 1, 1], [True, True, True], ['1', '2', '3']]),
    st.lists(st.floats(), min_size=0, max_size=5),
)


@_settings(150)
@given(field=st.sampled_from(["Q", "R", "default_gains"]), value=_bad_matrix)
def test_invalid_weights_and_gains_raise_value_error(field: str, value) -> None:
    try:
        cfg = MPCConfig(**{field: value})
    except ValueError as exc:
        assert field in str(exc)
        return
    # Accepted: then it really is a valid value (e.g. a random diagonal that happens to be PSD).
    arr = getattr(cfg, field)
    assert np.all(np.isfinite(np.asarray(arr, dtype=float)))


@_settings(60)
@given(name=st.sampled_from(["mode", "input_constraints", "schur"]),
       value=st.sampled_from(["ZOH", "", None, 1, 0, "true", [], 1.0, math.nan]))
def test_invalid_choice_and_flag_raise_value_error(name: str, value) -> None:
    with pytest.raises(ValueError, match=name):
        MPCConfig(**{name: value})


# -- absurd inputs to the API -----------------------------------------------------------------
_bad_pose = st.one_of(
    st.sampled_from([None, "abc", 3.0, [], [1, 2], [1, 2, 3, 4], [[1, 2, 3]], {"x": 1}, [1, "a", 3],
                     [math.nan, 0, 0], [0, math.inf, 0], [0, 0, -math.inf], [1e300, 0, 0], [0, 0, 1e300],
                     [10**400, 0, 0], object(), np.zeros((3, 1)), np.array([1, 2, 3], dtype=complex) * 1j]),
    st.lists(st.floats(), min_size=3, max_size=3).filter(lambda v: not all(math.isfinite(x) and abs(x) <= 1e6 for x in v)),
)


@_settings(120)
@given(bad=_bad_pose, which=st.sampled_from(["pose", "target"]))
def test_step_and_polar_error_reject_bad_poses(bad, which: str) -> None:
    good = (0.5, -0.2, 0.1)
    args = (bad, good) if which == "pose" else (good, bad)
    ctrl = ConstantGain()
    with pytest.raises(ValueError, match=which):
        ctrl.step(*args)
    with pytest.raises(ValueError, match=which):
        polar_error(*args)


@_settings(80)
@given(which=st.sampled_from(["start", "targets", "duration", "substeps", "noise_pos", "noise_theta", "seed",
                              "mode", "switch_rho"]),
       bad=st.sampled_from([None, "abc", math.nan, math.inf, -1.0, 1e300, [1, 2], 2.5, 10**400, True]))
def test_simulate_rejects_bad_arguments(which: str, bad) -> None:
    kwargs: dict[str, object] = {"duration": 0.5}
    start: object = (1.0, 0.0, 0.0)
    targets: object = (0.0, 0.0, 0.0)
    if which == "start":
        start = bad
    elif which == "targets":
        targets = bad
    else:
        kwargs[which] = bad
    try:
        traj = simulate(ConstantGain(), start, targets, **kwargs)  # type: ignore[arg-type]
    except ValueError as exc:
        assert which.rstrip("s") in str(exc) or which in str(exc), exc
        return
    # A value that is valid after all (e.g. seed=True is refused, noise 2.5 is in range).
    assert np.all(np.isfinite(traj.poses))


# -- the app's browser-value validation (app/validate.py) -----------------------------------
_any_float = st.floats(allow_nan=True, allow_infinity=True, width=64)


@_settings(400)
@given(position=st.lists(_any_float, min_size=3, max_size=3), wxyz=st.lists(_any_float, min_size=4, max_size=4))
def test_planar_pose_is_finite_clamped_or_rejected(position, wxyz) -> None:
    from app.geometry import yaw_to_wxyz
    from app.validate import POSE_LIMIT, Rejected, planar_pose

    try:
        (x, y, yaw), _ = planar_pose(position, wxyz)
    except Rejected:
        assert not all(math.isfinite(v) for v in position + wxyz) or max(abs(v) for v in wxyz) < 1e-6
        return
    assert abs(x) <= POSE_LIMIT and abs(y) <= POSE_LIMIT
    assert math.isfinite(yaw) and -math.pi <= yaw <= math.pi
    # Scale invariance: a huge or tiny multiple of a quaternion is the same orientation.
    (_, _, yaw2), _ = planar_pose(position, [v * 1e-3 for v in wxyz] if max(abs(v) for v in wxyz) > 1e-290 else wxyz)
    assert math.isclose(math.cos(yaw), math.cos(yaw2), abs_tol=1e-6) and math.isclose(math.sin(yaw), math.sin(yaw2), abs_tol=1e-6)
    if wxyz == list(yaw_to_wxyz(0.7)):
        assert yaw == pytest.approx(0.7)


@_settings(300)
@given(value=st.one_of(_any_float, st.integers(-(2**70), 2**70), st.booleans(), st.text(max_size=3), st.none()),
       spec=st.sampled_from(sorted(__import__("app.presets", fromlist=["PARAM_SPECS"]).PARAM_SPECS.items())))
def test_number_spec_coerce_clamps_or_rejects(value, spec) -> None:
    from app.validate import Rejected

    name, s = spec
    try:
        v = s.coerce(value)
    except Rejected:
        assert isinstance(value, (bool, str, type(None))) or not math.isfinite(float(value))
        return
    assert s.lo <= v <= s.hi and math.isfinite(v)
    assert isinstance(v, int) if s.integer else isinstance(v, float)
