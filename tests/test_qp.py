"""The convexified QP variant (SPEC §5.1): DPP, feasibility, cost against the exact solver,
real-time iteration, model reuse, failure handling and the closed loop."""
from __future__ import annotations

import math

import cvxpy as cp
import numpy as np
import pytest

from conftest import random_states
from polarmpc_core import MPCConfig, PolarMPC, compute_metrics, load_scenarios, simulate, solve_gains
from polarmpc_core import qp
from polarmpc_core.gains import GainResult, cost, is_feasible, predict, residual_jacobian, solve_exact
from polarmpc_core.qp import QPModel, get_model, qp_values, solve_qp

DURATION = 30.0


def _previous_state(x: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    """A state one control step earlier: rho moves by up to v_max T, the angles by ~0.1 rad."""
    xp = x + np.array([0.05, 0.1, 0.1]) * rng.normal(size=3)
    xp[0] = abs(xp[0])
    return xp


def _values(config: MPCConfig, x: np.ndarray, k: np.ndarray, radius: float = 0.5) -> dict:
    return qp_values(k, x, config, radius * np.maximum(np.abs(k), 1.0), 10.0, config.input_constraints)


# -- the convex subproblem ------------------------------------------------------------------
@pytest.mark.parametrize("N", [1, 4, 7])
def test_subproblem_is_dpp_and_uses_sum_squares(N):
    model = QPModel(N)
    assert model.problem.is_dpp()
    assert model.problem.is_dcp()
    assert set(model.params) == set(qp._PARAM_NAMES)
    # sum_squares(r0 + Jr dK) canonicalises to quad_over_lin(., 1), not quad_form(x - p, Q).
    assert type(model.problem.objective.args[0]).__name__ == "quad_over_lin"
    assert model.params["r0"].shape == (5 * N,) and model.params["dW"].shape == (N, 3)


def test_qp_values_are_the_exact_residuals_and_omega_linearisation(config):
    rng = np.random.default_rng(1)
    for x in random_states(10, seed=3):
        k = np.array([rng.uniform(0.01, 3.0), 0.0, -rng.uniform(0.01, 5.0)])
        k[1] = k[0] + rng.uniform(0.01, 10.0)
        v = _values(config, x, k)
        s = math.sqrt(float(x @ config.Q @ x))
        r, Jr = residual_jacobian(k, x, config)
        np.testing.assert_allclose(v["r0"] * s, r, rtol=1e-12, atol=1e-12)
        np.testing.assert_allclose(v["Jr"] * s, Jr, rtol=1e-12, atol=1e-12)
        _, U = predict(k, x, config)
        np.testing.assert_allclose(v["w0"] * config.w_max, U[:, 1], rtol=1e-12, atol=1e-12)
        # d omega / dK by central differences.
        for i in range(3):
            h = np.zeros(3)
            h[i] = 1e-6
            dw = (predict(k + h, x, config)[1][:, 1] - predict(k - h, x, config)[1][:, 1]) / 2e-6
            np.testing.assert_allclose(v["dW"][:, i] * config.w_max, dw, rtol=1e-5, atol=1e-6)


def test_direct_clarabel_backend_solves_the_same_problem_as_cvxpy(config):
    """The cached canonical data path and problem.solve agree (CVXPY is the source of truth)."""
    model, _ = get_model(config.N)
    rng = np.random.default_rng(2)
    for x in random_states(12, seed=4):
        k = np.array([rng.uniform(0.01, 1.0), 0.0, -rng.uniform(0.01, 5.0)])
        k[1] = k[0] + rng.uniform(0.01, 10.0)
        v = _values(config, x, k, radius=rng.uniform(0.05, 2.0))
        v["w0"] = np.clip(v["w0"], -0.9, 0.9)  # keep dK = 0 feasible
        a, b = model.solve(v, "clarabel"), model.solve(v, "cvxpy")
        assert a.status == b.status == "optimal"
        m = [float(np.sum((v["r0"] + v["Jr"] @ s.dk) ** 2)) for s in (a, b)]
        assert m[0] == pytest.approx(m[1], rel=1e-6, abs=1e-9)
        for s in (a, b):  # the trust region and the box hold
            assert np.all(np.abs(s.dk) <= v["tau"] * (1 + 1e-6) + 1e-9)
            assert np.all(k + s.dk <= v["hi"] + 1e-7) and np.all(k + s.dk >= v["lo"] - 1e-7)
        assert 0.0 < a.solver_time <= a.total_time


def test_affine_map_reader_separates_single_entries_and_probes_mixed_blocks():
    rng = np.random.default_rng(3)
    M = np.zeros((7, 5))
    M[0, 0], M[1, 1], M[2, 2] = 2.0, -1.0, 0.5  # block 0..2: one entry per output
    M[3, 3], M[3, 4], M[4, 4] = 1.0, -1.0, 3.0  # block 3..4: output 3 mixes both entries
    c = rng.normal(size=7)
    calls = {"n": 0}

    def vectors(p):
        calls["n"] += 1
        return M @ p + c

    got = qp._read_affine_map(vectors, c, [3, 2], rng)
    np.testing.assert_allclose(got.toarray(), M, rtol=1e-12, atol=1e-14)
    assert calls["n"] == 2 + 2 + 2  # two probes per block, unit probes for the mixed one


def test_changing_weights_or_T_reuses_the_problem_and_changing_N_rebuilds():
    qp.clear_models()
    x = np.array([1.0, 0.4, -0.7])
    first = solve_qp(x, MPCConfig())
    assert first.info["model_built"]
    model = get_model(4)[0]
    for cfg in (MPCConfig(Q=(2.0, 5.0, 9.0)), MPCConfig(R=(0.3, 0.05)), MPCConfig(T=0.05),
                MPCConfig(v_max=1.0, w_max=2.0, mode="zoh", schur=True)):
        res = solve_qp(x, cfg)
        assert not res.info["model_built"] and res.ok
    assert get_model(4)[0] is model
    res = solve_qp(x, MPCConfig(N=6))
    assert res.info["model_built"] and res.ok
    assert get_model(6)[0] is not model and get_model(4)[0] is model
    assert not solve_qp(x, MPCConfig(N=6)).info["model_built"]


# -- solutions --------------------------------------------------------------------------
@pytest.mark.parametrize("n", [60, pytest.param(300, marks=pytest.mark.slow)])
def test_cost_matches_the_exact_solver_on_random_states(config, n):
    """Without a warm start SCP starts from the best point of the feasible-set grid; with
    one (the QP's own solution one control step earlier, as in closed loop) from it."""
    rng = np.random.default_rng(5)
    gaps = {"cold": [], "warm": []}
    for x in random_states(n, seed=11):
        ex = solve_exact(x, config)
        warm = solve_qp(_previous_state(x, rng), config)
        for key, ws in (("cold", None), ("warm", warm)):
            res = solve_qp(x, config, ws)
            assert res.status in ("optimal", "max_iter") and res.ok, (x, res)
            assert is_feasible(res.gains, x, config), (x, res.gains)
            assert res.cost == pytest.approx(cost(res.gains, x, config), rel=1e-12)
            gaps[key].append((res.cost - ex.cost) / ex.cost)
    for key, g in gaps.items():
        g = np.array(g)
        assert np.mean(g <= 1e-3) >= 0.95, (key, np.mean(g <= 1e-3))
        assert g.min() >= -1e-6, key  # never below the global optimum (beyond tolerances)


@pytest.mark.parametrize(
    "cfg",
    [MPCConfig(mode="zoh"), MPCConfig(schur=True), MPCConfig(input_constraints=False), MPCConfig(N=1),
     MPCConfig(N=8, T=0.05), MPCConfig(w_max=0.5)],
    ids=["zoh", "schur", "no-inputs", "N1", "N8", "w_max=0.5"],
)
def test_gains_always_satisfy_the_constraints(cfg):
    gaps = []
    prev = None
    for x in random_states(30, seed=12):
        for ws in (None, prev, np.array(cfg.default_gains)):
            res = solve_qp(x, cfg, ws)
            assert res.ok and np.all(np.isfinite(res.gains))
            assert is_feasible(res.gains, x, cfg), (x, res)
        prev = res
        ex = solve_exact(x, cfg)
        gaps.append((res.cost - ex.cost) / ex.cost)
    assert np.mean(np.array(gaps) <= 1e-3) >= 0.85


def test_far_states_relax_the_input_constraints_like_the_exact_solver(config):
    x = np.array([800.0, 0.3, -0.2])  # rho > v_max / eps: no k_rho >= eps keeps |v| <= v_max
    res, ex = solve_qp(x, config), solve_exact(x, config)
    assert res.status == ex.status == "relaxed" and res.ok
    assert is_feasible(res.gains, x, config, input_constraints=False)
    assert res.cost <= ex.cost * (1 + 1e-3)


def test_zero_state_keeps_the_warm_start(config):
    res = solve_qp(np.zeros(3), config, np.array([1.0, 4.0, -2.0]))
    assert res.status == "zero_state" and res.iterations == 0
    np.testing.assert_array_equal(res.gains, [1.0, 4.0, -2.0])
    assert solve_qp(np.zeros(3), config).gains.tolist() == list(config.default_gains)


class _CountSolves:
    def __init__(self, monkeypatch):
        self.n = 0
        orig = QPModel.solve

        def counting(model, values, backend="clarabel"):
            self.n += 1
            return orig(model, values, backend)

        monkeypatch.setattr(QPModel, "solve", counting)


@pytest.mark.parametrize("k", [1, 2, 5])
def test_real_time_iteration_does_exactly_k_convex_solves(config, monkeypatch, k):
    counter = _CountSolves(monkeypatch)
    prev = None
    for x in random_states(8, seed=13):
        before = counter.n
        res = solve_qp(x, config, prev, iterations=k)
        assert res.iterations == k == counter.n - before
        assert res.status in ("optimal", "max_iter") and is_feasible(res.gains, x, config)
        prev = res


def test_scp_reports_its_convex_solves_and_timing(config, monkeypatch):
    counter = _CountSolves(monkeypatch)
    x = np.array([1.2, 0.5, -1.0])
    res = solve_qp(x, config)
    assert res.iterations == counter.n >= 1 and res.status == "optimal"
    info = res.info
    assert 0.0 < info["solver_time"] < info["convex_time"] <= info["total_time"] == res.solve_time
    assert len(info["tau"]) == 3 and info["radius"] > 0 and info["start"] == "grid"
    capped = solve_qp(x, config, max_iter=1)
    assert capped.iterations == 1 and capped.status in ("optimal", "max_iter")
    assert capped.cost >= res.cost * (1 - 1e-9)


def test_warm_start_from_the_previous_step_saves_convex_solves(config):
    x = np.array([1.2, 0.5, -1.0])
    first = solve_qp(x, config)
    again = solve_qp(x, config, first)
    assert again.info["start"].startswith("warm") and again.iterations <= 2
    assert again.cost <= first.cost * (1 + 1e-12)


def test_cvxpy_backend_gives_the_same_gains(config):
    for x in random_states(5, seed=14):
        a, b = solve_qp(x, config), solve_qp(x, config, backend="cvxpy")
        assert b.ok and b.info["backend"] == "cvxpy"
        assert b.cost == pytest.approx(a.cost, rel=1e-6)


def test_bad_arguments_raise(config):
    x = np.array([1.0, 0.0, 0.0])
    for kw in ({"max_iter": 0}, {"max_iter": 2.5}, {"iterations": 0}, {"iterations": True},
               {"tol": 0.0}, {"tol": float("nan")}, {"backend": "osqp"}, {"grid": (3, 3)}):
        with pytest.raises(ValueError):
            solve_qp(x, config, **kw)
    for bad in ([1.0, 0.0], [np.nan, 0.0, 0.0], [-1.0, 0.0, 0.0]):
        with pytest.raises(ValueError):
            solve_qp(bad, config)
    with pytest.raises(ValueError):
        solve_qp(x, {"N": 4})
    with pytest.raises(ValueError):
        solve_qp(x, config, warm_start=[1.0, 2.0])


# -- failures ---------------------------------------------------------------------------------
def _infeasible_values(monkeypatch):
    """Inject an empty gain box (lo > hi): Clarabel then certifies primal infeasibility."""
    orig = qp.qp_values

    def broken(*args, **kwargs):
        v = orig(*args, **kwargs)
        v["lo"] = v["hi"] + 1.0
        return v

    monkeypatch.setattr(qp, "qp_values", broken)


@pytest.mark.parametrize("backend", ["clarabel", "cvxpy"])
def test_infeasible_convex_problems_give_status_infeasible_not_nan(config, monkeypatch, backend):
    _infeasible_values(monkeypatch)
    res = solve_qp(np.array([1.0, 0.3, -0.5]), config, backend=backend)
    assert res.status == "infeasible" and not res.ok
    assert np.all(np.isfinite(res.gains)) and res.iterations == 20  # max_iter, all failed
    assert set(res.info["solver_failures"]) == {"infeasible"} and "error" in res.info


@pytest.mark.parametrize(
    "outcome",
    [RuntimeError("clarabel crashed"), (np.array([np.nan, 0.0, 0.0]), "optimal", 0.0),
     (None, "solver_error", 0.0), (None, "optimal_inaccurate", 0.0)],
    ids=["raises", "nan", "solver_error", "no-values"],
)
def test_solver_errors_never_produce_nan(config, monkeypatch, outcome):
    def fake(self, p):
        if isinstance(outcome, Exception):
            raise outcome
        return outcome

    model, _ = get_model(config.N)
    model.solve(_values(config, np.array([1.0, 0.1, 0.2]), np.array(config.default_gains)))  # build first
    monkeypatch.setattr(qp._DirectClarabel, "solve", fake)
    res = solve_qp(np.array([1.0, 0.3, -0.5]), config, iterations=3)
    assert res.status == "failed" and not res.ok and np.all(np.isfinite(res.gains))
    assert len(res.info["solver_failures"]) == 3


def test_cvxpy_backend_handles_clarabel_iteration_limits_without_warnings(config, monkeypatch):
    """CVXPY warns "Solution may be inaccurate" on user_limit; with warnings as errors this
    test fails unless the back end handles that status itself."""
    orig = cp.Problem.solve

    def limited(self, *args, **kwargs):
        return orig(self, *args, **{**kwargs, "max_iter": 2})

    monkeypatch.setattr(cp.Problem, "solve", limited)
    res = solve_qp(np.array([1.0, 0.3, -0.5]), config, backend="cvxpy", iterations=2)
    assert res.status == "failed" and set(res.info["solver_failures"]) == {"user_limit"}
    assert np.all(np.isfinite(res.gains))


def test_an_occasional_failed_solve_is_survived(config, monkeypatch):
    orig = qp._DirectClarabel.solve
    calls = {"n": 0}

    def flaky(self, p):
        calls["n"] += 1
        return (None, "solver_error", 0.0) if calls["n"] % 2 == 1 else orig(self, p)

    get_model(config.N)[0].solve(_values(config, np.array([1.0, 0.1, 0.2]), np.array(config.default_gains)))
    monkeypatch.setattr(qp._DirectClarabel, "solve", flaky)
    x = np.array([1.0, 0.3, -0.5])
    res = solve_qp(x, config)
    assert res.ok and is_feasible(res.gains, x, config) and "solver_error" in res.info["solver_failures"]
    assert res.cost <= solve_exact(x, config).cost * (1 + 1e-3)


def test_forced_failure_falls_back_in_the_controller(config, monkeypatch):
    _infeasible_values(monkeypatch)
    ctrl = PolarMPC(config, solver="qp")
    cmds = [ctrl.step((x0, 0.3, 0.2), (0.0, 0.0, 0.0)) for x0 in (-1.5, -1.45, -1.4)]
    assert ctrl.fallbacks == 3
    for c in cmds:
        assert c.fallback and c.status.startswith("fallback: solver status infeasible")
        assert math.isfinite(c.v) and math.isfinite(c.w)
        assert abs(c.v) <= config.v_max and abs(c.w) <= config.w_max
        np.testing.assert_array_equal(c.gains, config.default_gains)
    # Once the solver works again the controller uses it.
    monkeypatch.undo()
    c = ctrl.step((-1.35, 0.3, 0.2), (0.0, 0.0, 0.0))
    assert not c.fallback and c.status == "optimal" and ctrl.fallbacks == 3


def test_solver_exception_falls_back_in_the_controller(config, monkeypatch):
    def boom(*args, **kwargs):
        raise cp.SolverError("injected")

    ctrl = PolarMPC(config, solver="qp")
    ok = ctrl.step((-1.5, 0.3, 0.2), (0.0, 0.0, 0.0))
    monkeypatch.setattr(qp, "solve_qp", boom)
    c = ctrl.step((-1.45, 0.3, 0.2), (0.0, 0.0, 0.0))
    assert c.fallback and ctrl.fallbacks == 1 and "SolverError" in c.status
    np.testing.assert_array_equal(c.gains, ok.gains)  # the previous step's gains
    assert abs(c.v) <= config.v_max and abs(c.w) <= config.w_max


# -- the solver behind the shared interfaces -------------------------------------------------
def test_selectable_through_solve_gains_and_the_controller(config):
    x = np.array([0.8, -0.4, 0.9])
    res = solve_gains(x, config, solver="qp", iterations=2)
    assert isinstance(res, GainResult) and res.iterations == 2
    ctrl = PolarMPC(config, solver="qp")
    c = ctrl.step((1.0, -0.5, 0.3), (0.0, 0.0, 0.0))
    assert c.status == "optimal" and c.iterations >= 1 and not c.fallback and ctrl.name == "mpc-qp"


@pytest.mark.slow
@pytest.mark.parametrize("mode", ["continuous", "zoh"])
def test_ring64_closed_loop_with_the_qp_solver(mode):
    cfg = MPCConfig(mode=mode)
    ctrl = PolarMPC(cfg, solver="qp")
    metrics = [compute_metrics(simulate(ctrl, c.start, c.targets, duration=DURATION)) for c in load_scenarios("ring64")]
    assert sum(m.converged for m in metrics) == 64
    assert sum(m.fallbacks for m in metrics) == 0
    ratios = np.array([m.ratio for m in metrics])
    assert np.median(ratios) <= 1.40 and np.max(ratios) <= 1.60
    assert max(m.max_abs_v for m in metrics) <= cfg.v_max and max(m.max_abs_w for m in metrics) <= cfg.w_max


@pytest.mark.slow
def test_sequence3_closed_loop_with_the_qp_solver(config):
    case = load_scenarios("sequence3")[0]
    tr = simulate(PolarMPC(config, solver="qp"), case.start, case.targets, duration=DURATION)
    m = compute_metrics(tr)
    assert m.converged and m.fallbacks == 0 and m.ratio < 1.4
    assert list(np.unique(tr.target_index)) == [0, 1, 2]
