"""Closed-loop acceptance: the shared ring and sequence benchmarks, modes, noise, and why the
paper's literal sign convention is wrong."""
from __future__ import annotations

import math

import numpy as np
import pytest

from polarmpc_core import MPCConfig, PolarMPC, compute_metrics, load_scenarios, simulate, solve_gains
from polarmpc_core.kinematics import rk4_step
from polarmpc_core.polar import polar_error_paper

DURATION = 30.0


def _run_ring(cfg: MPCConfig, **kw):
    ctrl = PolarMPC(cfg)
    out = []
    for i, case in enumerate(load_scenarios("ring64")):
        seed = None if "noise_pos" not in kw else 100 + i
        tr = simulate(ctrl, case.start, case.targets, duration=DURATION, seed=seed, **kw)
        out.append((case.name, compute_metrics(tr), tr))
    return out


def _inside(tr):
    tx, ty, tth = tr.targets[-1]
    rho = np.hypot(tr.poses[:, 0] - tx, tr.poses[:, 1] - ty)
    dth = np.abs(np.arctan2(np.sin(tr.poses[:, 2] - tth), np.cos(tr.poses[:, 2] - tth)))
    return (rho < 0.01) & (dth < 0.02)


def _check(results, ratio_median=1.40, ratio_max=1.60, held=1.0):
    bad = [name for name, m, _ in results if not m.converged]
    assert not bad, f"not converged: {bad}"
    for name, m, tr in results:
        inside = _inside(tr)
        first = int(np.argmax(inside))
        # "Stay converged": once inside, the robot is inside (at least) a share `held` of
        # the remaining time, and the first entry is well before the end of the run.
        assert tr.t[first] < DURATION - 10.0, name
        assert inside[first:].mean() >= held, (name, inside[first:].mean())
        assert np.all(np.abs(tr.inputs[:, 0]) <= 0.5) and np.all(np.abs(tr.inputs[:, 1]) <= 5.0)
        assert m.fallbacks == 0, name
    ratios = np.array([m.ratio for _, m, _ in results])
    assert np.median(ratios) <= ratio_median
    assert np.max(ratios) <= ratio_max
    return ratios


@pytest.mark.slow
@pytest.mark.parametrize("mode", ["continuous", "zoh"])
def test_ring64_converges_at_the_defaults(mode):
    _check(_run_ring(MPCConfig(mode=mode)))


@pytest.mark.slow
def test_ring64_holds_the_pose_under_measurement_noise():
    results = _run_ring(MPCConfig(), noise_pos=0.002, noise_theta=0.005)
    # Noise can stop the approach up to ~9 mm away; a later correction may then leave the
    # region for a few samples (ring_38 with this seed does).
    _check(results, ratio_median=1.6, ratio_max=10.0, held=0.95)


@pytest.mark.slow
def test_sequence3_converges():
    case = load_scenarios("sequence3")[0]
    tr = simulate(PolarMPC(), case.start, case.targets, duration=DURATION)
    m = compute_metrics(tr)
    assert m.converged and m.lower_bound == pytest.approx(9.26, abs=0.01)
    assert m.ratio < 1.4
    assert list(np.unique(tr.target_index)) == [0, 1, 2]


def test_papers_literal_sign_convention_diverges():
    """With robot-minus-target (paper eq. 5) the forward law drives the robot away."""
    cfg = MPCConfig()
    target = (0.0, 0.0, 0.0)
    for start in [(1.5, 0.0, 0.0), (0.0, 1.5, math.pi / 2), (-1.5, 0.0, math.pi), (0.0, -1.5, 0.0)]:
        p, res = start, None
        for _ in range(100):  # 10 s
            e = polar_error_paper(p, target)
            res = solve_gains(e.x, cfg, warm_start=res)
            kr, ka, kb = res.gains
            v = float(np.clip(e.case * kr * e.rho, -cfg.v_max, cfg.v_max))
            w = float(np.clip(ka * e.alpha + kb * e.beta, -cfg.w_max, cfg.w_max))
            for _ in range(cfg.substeps):
                p, _ = rk4_step(p, cfg.T / cfg.substeps, lambda _q: (v, w))
        assert math.hypot(p[0], p[1]) > 3.0, start  # moved away from the target
