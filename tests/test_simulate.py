"""Simulation: shapes, modes, noise, multi-target switching, exports, argument checks."""
from __future__ import annotations

import csv
import io
import json
import math

import numpy as np
import pytest

from polarmpc_core import ConstantGain, MPCConfig, PolarMPC, compute_metrics, lower_bound, simulate
from polarmpc_core.simulate import CSV_COLUMNS


def test_trajectory_arrays_have_consistent_shapes():
    tr = simulate(ConstantGain(), (1, 0.5, 0), (0, 0, 0), duration=3.0)
    n = len(tr)
    assert n == 31
    assert tr.poses.shape == (n, 3) and tr.inputs.shape == (n, 2) and tr.gains.shape == (n, 3)
    for arr in (tr.t, tr.rho, tr.alpha, tr.beta, tr.theta_p, tr.case, tr.mode, tr.target_index, tr.solve_time, tr.status):
        assert arr.shape == (n,)
    assert np.all(np.isfinite(tr.poses)) and np.all(np.isfinite(tr.inputs))
    np.testing.assert_allclose(np.diff(tr.t), 0.1)


@pytest.mark.parametrize("mode", ["continuous", "zoh"])
def test_constant_gain_converges_in_both_modes(mode):
    tr = simulate(ConstantGain(MPCConfig(mode=mode)), (1.2, -0.4, 1.0), (0, 0, 0), duration=20.0)
    m = compute_metrics(tr)
    assert m.converged and m.final_rho < 0.01 and m.final_heading_error < 0.02
    assert tr.mode_sim == mode


def test_zoh_differs_from_continuous():
    a = simulate(ConstantGain(), (1, 0.5, 0), (0, 0, 0), duration=2.0, mode="continuous")
    b = simulate(ConstantGain(), (1, 0.5, 0), (0, 0, 0), duration=2.0, mode="zoh")
    assert not np.allclose(a.poses, b.poses)


def test_zoh_input_is_held_exactly():
    """Under ZOH each interval is the exact unicycle arc of the held input."""
    cfg = MPCConfig(mode="zoh", substeps=50)
    tr = simulate(ConstantGain(cfg), (1, 0.5, 0.3), (0, 0, 0), duration=1.0)
    for k in range(5):
        (x, y, th), (v, w) = tr.poses[k], tr.inputs[k]
        T = cfg.T
        if abs(w) > 1e-9:
            xe = x + v / w * (math.sin(th + w * T) - math.sin(th))
            ye = y - v / w * (math.cos(th + w * T) - math.cos(th))
        else:
            xe, ye = x + v * T * math.cos(th), y + v * T * math.sin(th)
        assert tr.poses[k + 1, 0] == pytest.approx(xe, abs=1e-9)
        assert tr.poses[k + 1, 1] == pytest.approx(ye, abs=1e-9)


def test_commands_respect_limits_everywhere():
    cfg = MPCConfig(v_max=0.3, w_max=1.0)
    tr = simulate(PolarMPC(cfg), (-1.0, 0.7, 2.0), (0.3, 0, -1.0), duration=4.0)
    assert np.all(np.abs(tr.inputs[:, 0]) <= 0.3) and np.all(np.abs(tr.inputs[:, 1]) <= 1.0)
    assert np.all(np.isfinite(tr.gains))


def test_noise_is_seeded_and_only_affects_measurement():
    kw = dict(duration=3.0, noise_pos=0.01, noise_theta=0.02)
    a = simulate(ConstantGain(), (1, 0, 0), (0, 0, 0), seed=4, **kw)
    b = simulate(ConstantGain(), (1, 0, 0), (0, 0, 0), seed=4, **kw)
    c = simulate(ConstantGain(), (1, 0, 0), (0, 0, 0), seed=5, **kw)
    np.testing.assert_array_equal(a.poses, b.poses)
    assert not np.allclose(a.poses, c.poses)
    assert np.all(np.isfinite(a.poses))


def test_multi_target_switching_visits_targets_in_order():
    targets = [(0, 0, math.pi / 2), (1, 1, 0), (2, 0, -math.pi / 2)]
    tr = simulate(ConstantGain(), (-1.5, -1, 0), targets, duration=30.0)
    idx = tr.target_index
    assert idx[0] == 0 and idx[-1] == 2
    assert np.all(np.diff(idx) >= 0)
    k1 = int(np.argmax(idx == 1))
    # The switch happens inside the configured neighbourhood of the first target.
    p = tr.poses[k1 - 1]
    assert math.hypot(p[0], p[1]) < 0.06
    assert compute_metrics(tr).converged


def test_lower_bound_of_the_sequence():
    lb = lower_bound((-1.5, -1, 0), [(0, 0, math.pi / 2), (1, 1, 0), (2, 0, -math.pi / 2)], 0.5, 5.0)
    assert lb == pytest.approx(9.262, abs=1e-3)
    assert lower_bound((0, 0, 0), [(0, 0, math.pi)], 0.5, 5.0) == pytest.approx(math.pi / 5)


def test_pure_rotation_on_the_spot():
    tr = simulate(PolarMPC(), (0.5, -0.2, 0.0), (0.5, -0.2, 3.0), duration=5.0)
    m = compute_metrics(tr)
    assert m.converged and m.path_length == 0.0
    assert m.t_conv < 2.5 * m.lower_bound


def test_exports():
    tr = simulate(ConstantGain(), (1, 0.5, 0), (0, 0, 0), duration=1.0)
    rows = list(csv.reader(io.StringIO(tr.to_csv())))
    assert tuple(rows[0]) == CSV_COLUMNS and len(rows) == len(tr) + 1
    doc = json.loads(tr.to_json())
    assert set(doc["columns"]) == set(CSV_COLUMNS) and len(doc["columns"]["t"]) == len(tr)
    assert doc["config"]["N"] == 4


@pytest.mark.parametrize(
    "kw, field",
    [
        (dict(duration=-1.0), "duration"),
        (dict(duration=math.nan), "duration"),
        (dict(noise_pos=-0.1), "noise_pos"),
        (dict(noise_theta=math.inf), "noise_theta"),
        (dict(mode="fast"), "mode"),
        (dict(substeps=0), "substeps"),
    ],
)
def test_bad_arguments_raise(kw, field):
    with pytest.raises(ValueError, match=field):
        simulate(ConstantGain(), (1, 0, 0), (0, 0, 0), **kw)


@pytest.mark.parametrize("start, targets, field", [((1, 0), (0, 0, 0), "start"), ((1, 0, 0), [], "targets"), ((1, 0, 0), [(0, 0, math.nan)], "targets")])
def test_bad_poses_raise(start, targets, field):
    with pytest.raises(ValueError, match=field):
        simulate(ConstantGain(), start, targets)
