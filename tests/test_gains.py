"""The gain problem: model, cost, Jacobian, Theorem 1, constraints, global optimality."""
from __future__ import annotations

import numpy as np
import pytest

from conftest import random_states
from polarmpc_core import MPCConfig, cost, residual_jacobian, residuals, solve_gains
from polarmpc_core.gains import (
    _batch,
    _grid,
    constraint_names,
    constraint_values,
    is_feasible,
    kr_upper_bound,
    predict,
    solve_exact,
)


def _paper_cost(k, x, cfg):
    """Eq. (33) literally, with the corrected F_{N-1} = [I A ... A^{N-1}] and block-diagonal weights."""
    kr, ka, kb = k
    T, N = cfg.T, cfg.N
    A = np.array([[1 - kr * T, 0, 0], [0, 1 - T * (ka - kr), -kb * T], [0, -T * kr, 1]])
    Phi = np.array([[kr, 0, 0], [0, ka, kb]])
    F = np.vstack([np.linalg.matrix_power(A, j) for j in range(1, N + 1)])
    F1 = np.vstack([np.linalg.matrix_power(A, j) for j in range(0, N)])
    Qb = np.kron(np.eye(N), cfg.Q)
    Rb = np.kron(np.eye(N), cfg.R)
    Pb = np.kron(np.eye(N), Phi)
    return float(x @ (F.T @ Qb @ F + F1.T @ Pb.T @ Rb @ Pb @ F1) @ x)


def test_cost_matches_eq_33_and_residuals(config):
    rng = np.random.default_rng(0)
    for x in random_states(30):
        k = np.array([rng.uniform(0.01, 3), 0.0, -rng.uniform(0.01, 5)])
        k[1] = k[0] + rng.uniform(0.01, 10)
        J = cost(k, x, config)
        assert J == pytest.approx(_paper_cost(k, x, config), rel=1e-12)
        r = residuals(k, x, config)
        assert r.shape == (5 * config.N,)
        assert r @ r == pytest.approx(J, rel=1e-12)


def test_cost_is_homogeneous_of_degree_two(config):
    k = np.array([0.4, 2.0, -1.0])
    x = np.array([0.7, 0.3, -1.1])
    assert cost(k, 3.0 * x, config) == pytest.approx(9.0 * cost(k, x, config), rel=1e-12)


@pytest.mark.parametrize("cfg", [MPCConfig(), MPCConfig(N=7, Q=[[2, 0.3, 0], [0.3, 1, 0.1], [0, 0.1, 4]], R=[[1, 0.2], [0.2, 0.5]], T=0.05)])
def test_jacobian_is_exact(cfg):
    rng = np.random.default_rng(2)
    for x in random_states(20, seed=5):
        k = np.array([rng.uniform(0.01, 3), 0, -rng.uniform(0.01, 5)])
        k[1] = k[0] + rng.uniform(0.01, 10)
        r, Jr = residual_jacobian(k, x, cfg)
        h = 1e-6
        num = np.stack([(residuals(k + h * e, x, cfg) - residuals(k - h * e, x, cfg)) / (2 * h) for e in np.eye(3)], 1)
        np.testing.assert_allclose(Jr, num, atol=1e-6 * max(1, np.abs(num).max()))


def test_theorem_1_stability_iff_conditions_17():
    rng = np.random.default_rng(4)
    for _ in range(2000):
        kr, ka, kb = rng.uniform(-3, 3, 3)
        A = np.array([[-kr, 0, 0], [0, -(ka - kr), -kb], [0, -kr, 0]])
        stable = np.max(np.linalg.eigvals(A).real) < 0
        cond = kr > 0 and kb < 0 and ka - kr > 0
        # Exclude a thin band around the boundary where rounding decides.
        if min(abs(kr), abs(kb), abs(ka - kr)) > 1e-6:
            assert stable == cond


def test_characteristic_polynomial_eq_19():
    kr, ka, kb = 0.7, 2.5, -1.3
    A = np.array([[-kr, 0, 0], [0, -(ka - kr), -kb], [0, -kr, 0]])
    lam = np.linalg.eigvals(A)
    for l in lam:
        assert abs((l + kr) * (l * l + l * (ka - kr) - kr * kb)) < 1e-9


def _dense_grid_min(x, cfg, sizes=(30, 60, 60)):
    hi = kr_upper_bound(x, cfg, input_constraints=cfg.input_constraints)
    K, keep = _grid(hi, cfg, sizes)
    K = K.reshape(-1, 3)
    J, ok = _batch(K, x, cfg, cfg.input_constraints)
    J = np.where(ok & keep.ravel(), J, np.inf)
    return float(J.min())


@pytest.mark.parametrize("mode", ["continuous", "zoh"])
def test_exact_solver_is_global_against_dense_grid(mode):
    cfg = MPCConfig(mode=mode)
    xs = random_states(300, seed=11 if mode == "continuous" else 12)
    good = 0
    for x in xs:
        res = solve_gains(x, cfg)
        assert res.status in ("optimal", "grid")
        assert is_feasible(res.gains, x, cfg)
        g = _dense_grid_min(x, cfg)
        good += res.cost <= g * (1 + 1e-6) + 1e-15
    assert good >= 0.99 * len(xs)


@pytest.mark.parametrize(
    "cfg",
    [MPCConfig(), MPCConfig(mode="zoh"), MPCConfig(schur=True), MPCConfig(input_constraints=False),
     MPCConfig(N=1), MPCConfig(N=12, T=0.02), MPCConfig(Q=[0, 1, 1], R=[1, 5], w_max=0.5, v_max=0.1)],
    ids=["default", "zoh", "schur", "no-inputs", "N1", "N12", "tight"],
)
def test_every_returned_gain_satisfies_every_constraint(cfg):
    res = None
    for x in random_states(60, seed=21):
        res = solve_gains(x, cfg, warm_start=res)
        g = constraint_values(res.gains, x, cfg)
        assert len(g) == len(constraint_names(cfg))
        assert np.all(g >= -1e-7), [n for n, v in zip(constraint_names(cfg), g) if v < -1e-7]
        assert np.isfinite(res.cost) and res.cost >= 0
        # Applied commands respect the limits even before saturation.
        _, U = predict(res.gains, x, cfg)
        if cfg.input_constraints:
            assert np.all(np.abs(U[:, 0]) <= cfg.v_max + 1e-7)
            assert np.all(np.abs(U[:, 1]) <= cfg.w_max + 1e-7)


def test_speed_constraints_are_an_exact_bound_on_k_rho(config):
    x = np.array([0.003, 0.1, -0.2])  # near the target: v_max / rho > 2 / T
    hi = kr_upper_bound(x, config, input_constraints=True)
    for kr in np.linspace(config.eps, 99, 400):
        _, U = predict([kr, kr + 0.5, -0.5], x, config)
        assert (np.max(np.abs(U[:, 0])) <= config.v_max + 1e-12) == (kr <= hi + 1e-9)


def test_far_target_relaxes_input_constraints(config):
    x = np.array([1000.0, 0.2, -0.3])  # v_max / rho < eps: no k_rho satisfies |v_0| <= v_max
    res = solve_gains(x, config)
    assert res.status == "relaxed" and res.ok
    assert is_feasible(res.gains, x, config, input_constraints=False)


def test_zero_state_keeps_previous_gains(config):
    prev = np.array([0.5, 2.0, -0.7])
    res = solve_gains([0.0, 0.0, 0.0], config, warm_start=prev)
    assert res.status == "zero_state"
    np.testing.assert_array_equal(res.gains, prev)


def test_warm_start_forms_and_errors(config):
    x = np.array([1.0, 0.3, -0.4])
    a = solve_gains(x, config)
    b = solve_gains(x, config, warm_start=a)
    c = solve_gains(x, config, warm_start=a.gains)
    assert b.cost == pytest.approx(a.cost, rel=1e-9) and c.cost == pytest.approx(a.cost, rel=1e-9)
    with pytest.raises(ValueError, match="warm_start"):
        solve_gains(x, config, warm_start=[1, 2])
    with pytest.raises(ValueError, match="x must be"):
        solve_gains([1.0, np.nan, 0.0], config)
    with pytest.raises(ValueError, match="shape"):
        solve_gains([1.0, 0.0], config)
    with pytest.raises(ValueError, match="rho"):
        solve_gains([-1.0, 0.0, 0.0], config)
    with pytest.raises(ValueError, match="solver"):
        solve_gains(x, config, solver="magic")


def test_exact_beats_local_reference(config):
    """The straightforward local solver is never better than the exact one."""
    for x in random_states(40, seed=31):
        e = solve_gains(x, config)
        r = solve_gains(x, config, solver="reference")
        if r.ok:
            assert e.cost <= r.cost * (1 + 1e-6) + 1e-12
