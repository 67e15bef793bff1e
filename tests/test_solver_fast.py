"""The compiled exact solver against the grid method, along closed-loop trajectories."""
from __future__ import annotations

import numpy as np
import pytest

from conftest import random_states
from polarmpc_core import MPCConfig, PolarMPC, load_scenarios, simulate
from polarmpc_core import gains
from polarmpc_core.gains import constraint_values, is_feasible, solve_gains

needs_numba = pytest.mark.skipif(not gains.HAVE_NUMBA, reason="numba not installed: exact = grid method")


def _closed_loop_states(cfg: MPCConfig, every: int, duration: float = 8.0) -> list[np.ndarray]:
    """States of the gain solves of every ``every``-th ring64 case (driven by the exact solver)."""
    trajs: list[list[np.ndarray]] = []

    def solve_fn(x, config, warm):
        trajs[-1].append(np.array(x, dtype=float))
        return solve_gains(x, config, warm)

    ctrl = PolarMPC(cfg, solve_fn=solve_fn)
    for case in list(load_scenarios("ring64"))[::every]:
        trajs.append([])
        simulate(ctrl, case.start, case.targets, duration=duration)
    return [np.array(t) for t in trajs if t]


@needs_numba
@pytest.mark.parametrize("mode", ["continuous", "zoh"])
def test_fast_solver_matches_grid_method_along_closed_loop(mode):
    cfg = MPCConfig(mode=mode)
    trajs = _closed_loop_states(cfg, every=8 if mode == "continuous" else 11)
    steps = good = 0
    for traj in trajs:
        fast = grid = None
        for x in traj:
            fast = solve_gains(x, cfg, warm_start=fast)
            grid = solve_gains(x, cfg, warm_start=grid, solver="grid")
            assert fast.status in ("optimal", "grid", "relaxed")
            assert fast.info.get("backend") == "numba"
            assert is_feasible(fast.gains, x, cfg, input_constraints=fast.status != "relaxed")
            assert np.all(constraint_values(fast.gains, x, cfg, input_constraints=fast.status != "relaxed") >= -1e-7)
            assert fast.cost == pytest.approx(gains.cost(fast.gains, x, cfg), rel=1e-9, abs=1e-14)
            steps += 1
            good += fast.cost <= grid.cost * (1 + 1e-6) + 1e-15
    assert steps >= 150
    assert good >= 0.99 * steps, f"{steps - good} of {steps} steps worse than the grid method"


@needs_numba
def test_fast_solver_is_never_worse_than_its_own_cold_solve_when_warm():
    """A warm start only adds a candidate: the warm result is at most the cold one."""
    cfg = MPCConfig()
    prev = None
    for x in random_states(40, seed=41):
        cold = solve_gains(x, cfg)
        warm = solve_gains(x, cfg, warm_start=prev)
        assert warm.cost <= cold.cost * (1 + 1e-9) + 1e-15
        prev = warm


@needs_numba
@pytest.mark.parametrize(
    "cfg",
    [MPCConfig(schur=True), MPCConfig(N=1), MPCConfig(N=12, T=0.02), MPCConfig(Q=[[2, 0.3, 0], [0.3, 1, 0.1], [0, 0.1, 4]], R=[[1, 0.2], [0.2, 0.5]]),
     MPCConfig(Q=[0, 1, 1], R=[1, 5], w_max=0.5, v_max=0.1)],
    ids=["schur", "N1", "N12", "cross-weights", "tight"],
)
def test_fast_solver_close_to_grid_method_on_other_configurations(cfg):
    xs = random_states(25, seed=43)
    worse = 0
    for x in xs:
        f = solve_gains(x, cfg)
        g = solve_gains(x, cfg, solver="grid")
        assert is_feasible(f.gains, x, cfg, input_constraints=f.status != "relaxed")
        worse += f.cost > g.cost * (1 + 1e-6) + 1e-15
    assert worse <= 1


def test_grid_solver_is_selectable_and_reports_its_backend(config):
    x = np.array([0.8, 0.2, -0.9])
    res = solve_gains(x, config, solver="grid")
    assert res.info.get("backend") == "grid" and res.status == "optimal"
    assert "grid" in gains.SOLVERS
    ctrl = PolarMPC(config, solver="grid")
    assert ctrl.name == "mpc-grid"


def test_without_numba_exact_is_the_grid_method(tmp_path):
    """POLARMPC_NO_NUMBA=1 (or numba missing) selects the pure NumPy/SciPy path."""
    import os
    import subprocess
    import sys

    code = ("import numpy as np\nfrom polarmpc_core import MPCConfig, solve_gains\nfrom polarmpc_core import gains\n"
            "r = solve_gains(np.array([0.8, 0.2, -0.9]), MPCConfig())\n"
            "print(gains.HAVE_NUMBA, r.info.get('backend'), r.status)\n")
    env = dict(os.environ, POLARMPC_NO_NUMBA="1")
    out = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True, timeout=120, check=True)
    assert out.stdout.split() == ["False", "grid", "optimal"]
