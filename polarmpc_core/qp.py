"""The convexified QP variant of the gain problem (SPEC §5.1): SCP / Gauss-Newton with CVXPY.

Each iteration linearises the residual vector ``r(K)`` of :func:`~polarmpc_core.gains.residuals`
at the current gains ``K0`` with its exact Jacobian and solves the convex QP

    minimise    || r(K0) + J_r(K0) dK ||^2
    subject to  eps <= k_rho <= k_rho_hi,  -k_max <= k_alpha <= k_max,  -k_max <= k_beta <= -eps,
                k_alpha - k_rho >= eps                                 (on K = K0 + dK),
                | omega_j(K0) + d omega_j/dK dK | <= omega_max,  j = 0..N-1,
                Jury conditions 2 and 3 linearised at K0               (only if config.schur),
                -tau <= dK <= tau                                      (trust region).

``k_rho_hi`` is :func:`~polarmpc_core.gains.kr_upper_bound`: the speed bounds
``|k_rho rho_j| <= v_max`` are exactly an upper bound on ``k_rho``, and so are ZOH's
``k_rho T <= 1`` and Jury's first condition, so those constraints are exact, not linearised.
The ``j = 0`` omega bound is linear in K, so its linearisation is exact too; the others and
the Jury conditions are linearised at ``K0``. A step is accepted only when the true cost
decreases and the true constraints hold (:func:`~polarmpc_core.gains.is_feasible`): a
line search of one or two cost evaluations along the QP step is tried first
(:func:`_line_search`), then the trust region shrinks. The accepted gains are therefore always feasible. The trust
region is relative, ``|dK_i| <= radius * max(|k_i|, 1)``, since the gains span 1e-3..1e2.

The QP is built **once per horizon N** (its only shape) with CVXPY Parameters and is DPP;
Q, R, T, the limits and the state only change parameter values. Two back ends solve it:

``"clarabel"`` (default)
    The CVXPY problem is canonicalised once with ``get_problem_data(cp.CLARABEL)``; its
    affine map from parameter values to Clarabel's ``(q, A, b)`` is read back from CVXPY's
    ``apply_parameters`` (about 25 probes whatever N, :func:`_read_affine_map`; verified
    at a random point), and every solve only evaluates that sparse map and calls
    ``DefaultSolver.update`` + ``solve`` on a persistent Clarabel solver. The CVXPY
    formulation stays the single source of truth. This removes CVXPY's per-call overhead
    (parameter validation, ``apply_parameters``, solution unpacking: ~1.5 ms of the ~1.7 ms
    a ``problem.solve`` takes here) and leaves ~0.2 ms per convex solve.
``"cvxpy"``
    ``problem.solve(solver=cp.CLARABEL, warm_start=True)``: the straightforward path,
    kept for cross-checks and for the benchmark's before/after figures.

Starting points. With a warm start (the previous control step's result) SCP first runs from
it, clipped to the linear constraints; when its ``k_rho`` sat on the previous state's
speed bound, ``k_rho`` is moved onto the new bound (the bound moves with rho every step).
Then the exact solver's vectorised feasible-set grid (:func:`~polarmpc_core.gains._grid`,
about as costly as one convex solve) is evaluated, and SCP runs from its best point too if
that point is already below where the warm run converged: it then lies in another, lower
basin (J is non-convex and its optimum jumps basin between control steps). Without a warm
start (the first step of a run) SCP runs from the ``COLD_STARTS`` lowest local minima of the
grid and keeps the best: the grid always holds a feasible point when any gain is feasible
(it contains the smallest gains), and a single run from its best point lands in a worse
basin on ~1 % of random states. Real-time iteration makes one run from the lowest-cost
start.
"""

from __future__ import annotations

import math
import threading
import time
import warnings
from collections import OrderedDict
from dataclasses import dataclass, field
from typing import Callable, Literal, Sequence

import clarabel
import cvxpy as cp
import numpy as np
import scipy.sparse as sp
from cvxpy.reductions.solvers.conic_solvers.clarabel_conif import CLARABEL as _CvxClarabel
from cvxpy.reductions.solvers.conic_solvers.clarabel_conif import dims_to_solver_cones
from cvxpy.reductions.solvers.conic_solvers.conic_solver import ConicSolver

from .config import MPCConfig
from .gains import (
    GainResult,
    _batch,
    _check_x,
    _grid,
    _grid_minima,
    _project_box,
    _rollout_sens,
    _sqrt_weights,
    _start,
    _warm_gains,
    cost,
    is_feasible,
    kr_upper_bound,
)

__all__ = ["Backend", "BACKENDS", "ConvexStep", "QPModel", "get_model", "clear_models", "qp_values", "solve_qp"]

Backend = Literal["clarabel", "cvxpy"]
BACKENDS: tuple[str, ...] = ("clarabel", "cvxpy")

#: Grid of the starting-point search, points per axis (k_rho, k_alpha - k_rho, -k_beta).
START_GRID: tuple[int, int, int] = (8, 14, 14)
#: Without a warm start, SCP runs from this many of the grid's lowest local minima.
COLD_STARTS = 3
#: Trust region |dK_i| <= radius * max(|k_i|, 1): initial radius, limits, update factors.
TAU_INIT = 0.5
TAU_MAX = 4.0
TAU_MIN = 1e-7
TAU_SHRINK = 0.25
TAU_GROW = 2.0
#: An accepted interior full step ends the run when it lowered J by less than
#: LOOSE_TOL * tol (relative) and J agreed with the model within MODEL_AGREEMENT.
LOOSE_TOL = 100.0
MODEL_AGREEMENT = 0.25
#: Longest line-search trial, in multiples of the QP step.
LINE_SEARCH_MAX = 16.0
#: Built models kept (one per horizon N).
MODEL_CACHE_SIZE = 8

# Statuses of a convex solve whose primal values are usable as a candidate step (the step
# is then verified on the true problem, so an inaccurate solution is safe to try).
_USABLE = (cp.OPTIMAL, cp.OPTIMAL_INACCURATE)
_PARAM_NAMES = ("r0", "Jr", "k0", "lo", "hi", "d_lo", "tau", "w0", "dW", "gj", "Gj")


# --------------------------------------------------------------------------------------
# The convex subproblem
# --------------------------------------------------------------------------------------
@dataclass(frozen=True)
class ConvexStep:
    """Outcome of one convex solve.

    Attributes
    ----------
    dk : numpy.ndarray, shape (3,), or None
        The step ``dK``; None when the solve gave no usable (finite, optimal) solution.
    status : str
        CVXPY status name (``"optimal"``, ``"optimal_inaccurate"``, ``"infeasible"``,
        ``"solver_error"``, ...), or ``"exception: <type>"``.
    solver_time : float
        Seconds inside Clarabel (see :meth:`QPModel.solve` for how each back end measures).
    total_time : float
        Wall seconds of the whole call (parameter update, canonicalisation, solve, unpack).
    """

    dk: np.ndarray | None
    status: str
    solver_time: float = 0.0
    total_time: float = 0.0


def _read_affine_map(
    vectors: Callable[[np.ndarray], np.ndarray], offset: np.ndarray, sizes: Sequence[int],
    rng: np.random.Generator,
) -> sp.csr_array:
    """Sparse ``M`` with ``vectors(p) = M p + offset`` for the affine map ``vectors``.

    One probe per entry of ``p`` would cost ``len(p)`` canonicalisations (2421 at N = 100).
    Instead each parameter block is probed twice with random weights ``w, w'``: an output
    that depends on a single entry ``i`` of the block changes by ``c w_i`` and ``c w'_i``,
    so the ratio identifies ``i`` and gives ``c``. Blocks with an output that mixes several
    of their entries (no ratio matches) are probed entry by entry.
    """
    n = int(sum(sizes))
    rows: list[np.ndarray] = []
    cols: list[np.ndarray] = []
    vals: list[np.ndarray] = []
    start = 0
    for size in sizes:
        w1, w2 = rng.uniform(1.0, 2.0, size), rng.uniform(1.0, 2.0, size)
        p1, p2 = np.zeros(n), np.zeros(n)
        p1[start:start + size], p2[start:start + size] = w1, w2
        o1, o2 = vectors(p1) - offset, vectors(p2) - offset
        hit = np.flatnonzero((o1 != 0.0) | (o2 != 0.0))
        ratio = w2 / w1
        order = np.argsort(ratio)
        distinct = size == 1 or bool(np.min(np.diff(ratio[order])) > 1e-9)
        matched = False
        if distinct and np.all(o1[hit] != 0.0):
            r = o2[hit] / o1[hit]
            pos = np.clip(np.searchsorted(ratio[order], r), 0, size - 1)
            lo, hi = order[np.maximum(pos - 1, 0)], order[pos]
            best = np.where(np.abs(ratio[hi] - r) <= np.abs(ratio[lo] - r), hi, lo)
            if np.all(np.abs(ratio[best] - r) <= 1e-12 * np.abs(r)):
                rows.append(hit)
                cols.append(start + best)
                vals.append(o1[hit] / w1[best])
                matched = True
        if not matched:
            for i in range(start, start + size):
                e = np.zeros(n)
                e[i] = 1.0
                col = vectors(e) - offset
                nz = np.flatnonzero(col)
                rows.append(nz)
                cols.append(np.full(nz.size, i))
                vals.append(col[nz])
        start += size
    return sp.csr_array(
        (np.concatenate(vals), (np.concatenate(rows), np.concatenate(cols))), shape=(offset.size, n)
    )


class _DirectClarabel:
    """Clarabel on CVXPY's canonical form of a DPP problem, updated in place per solve.

    ``get_problem_data`` gives the canonical program; its map from the parameter vector
    ``p`` (the problem's parameters in ``params`` order, each flattened in C order) to
    ``(q, A.data, b)`` is affine, and is read back from CVXPY's own ``apply_parameters``
    (with ``keep_zeros`` so that the sparsity pattern is fixed; see :func:`_read_affine_map`)
    and verified against it at a random point.
    """

    def __init__(self, problem: cp.Problem, params: Sequence[cp.Parameter], var: cp.Variable) -> None:
        data, _, _ = problem.get_problem_data(cp.CLARABEL)
        prog = data[cp.settings.PARAM_PROB]
        self.params = list(params)
        self.sizes = [int(p.size) for p in self.params]
        self.n_param = int(sum(self.sizes))

        def canon(pvec: np.ndarray):
            values, off = {}, 0
            for prm, n in zip(self.params, self.sizes):
                values[prm.id] = pvec[off:off + n].reshape(prm.shape)
                off += n
            P, q, _, A, b = prog.apply_parameters(values, keep_zeros=True, quad_obj=True)
            return sp.csc_array(P), np.asarray(q, dtype=float), sp.csc_array(A), np.asarray(b, dtype=float)

        P0, q0, A0, b0 = canon(np.zeros(self.n_param))
        A0.sort_indices()
        self.P = sp.csc_array(sp.triu(P0, format="csc"))
        self.A_indices, self.A_indptr, self.A_shape = A0.indices.copy(), A0.indptr.copy(), A0.shape
        nq, na = q0.size, A0.nnz
        self.split = (nq, nq + na)

        def vectors(pvec: np.ndarray) -> np.ndarray:
            P, q, A, b = canon(pvec)
            A.sort_indices()
            if (A.nnz != na or not np.array_equal(A.indices, self.A_indices)
                    or not np.array_equal(A.indptr, self.A_indptr)):
                raise RuntimeError("CVXPY's canonical A changed its sparsity pattern between parameter values")
            if (P - P0).count_nonzero():
                raise RuntimeError("the QP's objective matrix must not depend on parameters")
            return np.concatenate([q, A.data, b])

        self.offset = vectors(np.zeros(self.n_param))
        rng = np.random.default_rng(0)
        self.M = _read_affine_map(vectors, self.offset, self.sizes, rng)
        # Verify the map against CVXPY at a random parameter point.
        p = rng.normal(size=self.n_param)
        if not np.allclose(self._vectors(p), vectors(p), rtol=1e-10, atol=1e-12):
            raise RuntimeError("the affine parameter map does not reproduce CVXPY's canonicalisation")
        self.cones = dims_to_solver_cones(data[ConicSolver.DIMS])
        col = prog.var_id_to_col[var.id]
        self.var_slice = slice(col, col + int(var.size))
        self.settings = clarabel.DefaultSettings()
        self.settings.verbose = False
        self.settings.presolve_enable = False  # presolve forbids in-place data updates
        self.settings.input_sparse_dropzeros = False
        self.solver: clarabel.DefaultSolver | None = None

    def _vectors(self, p: np.ndarray) -> np.ndarray:
        return self.M @ p + self.offset

    def solve(self, p: np.ndarray) -> tuple[np.ndarray | None, str, float]:
        """Solve at parameter vector ``p``.

        Returns ``(x_var or None, cvxpy status, seconds)``; the seconds are the wall time of
        Clarabel's ``update`` + ``solve`` (plus construction when it happens). Clarabel's own
        ``solve_time`` is not used: on a persistent solver (clarabel 0.11) it accumulates the
        setup time of every ``update`` since construction and grows without bound.
        """
        v = self._vectors(p)
        i, j = self.split
        q, a, b = v[:i], -v[i:j], v[j:]  # CVXPY's  A x + b  in K  is Clarabel's  -A x + s = b
        t0 = time.perf_counter()
        if self.solver is not None:
            try:
                self.solver.update(q=q, A=a, b=b)
            except Exception:  # noqa: BLE001 - an update refused for any reason: rebuild
                self.solver = None
        if self.solver is None:
            A = sp.csc_matrix((a, self.A_indices, self.A_indptr), shape=self.A_shape)
            self.solver = clarabel.DefaultSolver(sp.csc_matrix(self.P), q, A, b, self.cones, self.settings)
        try:
            sol = self.solver.solve()
        except BaseException:
            self.solver = None  # never reuse a solver whose solve did not return
            raise
        elapsed = time.perf_counter() - t0
        status = _CvxClarabel.STATUS_MAP.get(str(sol.status), cp.SOLVER_ERROR)
        x = np.asarray(sol.x, dtype=float)[self.var_slice] if status in _USABLE else None
        return x, status, elapsed


class QPModel:
    """The convex subproblem for horizon ``N``, built once with CVXPY Parameters (DPP).

    Parameters
    ----------
    N : int
        Prediction horizon, the only thing that changes the problem's shape.

    Attributes
    ----------
    N : int
    problem : cvxpy.Problem
    dk : cvxpy.Variable, shape (3,)
    params : dict of str to cvxpy.Parameter
    lock : threading.Lock
        Held by :func:`solve_qp` while it uses the model (parameter values, solver state).

    Notes
    -----
    The CVXPY parameters, scaled so that typical values are O(1):

    ``r0`` (5N,), ``Jr`` (5N, 3)
        Residuals and Jacobian at ``K0``, divided by ``sqrt(x'Qx)``.
    ``k0`` (3,), ``lo`` (3,), ``hi`` (3,), ``d_lo`` scalar
        Linearisation point, gain box and ``k_alpha - k_rho >= d_lo`` (``= eps``).
    ``tau`` (3,)
        Trust region ``-tau <= dK <= tau``.
    ``w0`` (N,), ``dW`` (N, 3)
        Predicted omega and its Jacobian divided by ``omega_max`` (zero when not constrained).
    ``gj`` (2,), ``Gj`` (2, 3)
        Jury conditions 2 and 3 and their gradients divided by T (``1`` and ``0`` when off).
    """

    def __init__(self, N: int) -> None:
        if isinstance(N, bool) or not isinstance(N, (int, np.integer)) or N < 1:
            raise ValueError(f"N must be a positive integer, got {N!r}")
        self.N = N = int(N)
        n = 5 * N
        P = {
            "r0": cp.Parameter(n, name="r0"),
            "Jr": cp.Parameter((n, 3), name="Jr"),
            "k0": cp.Parameter(3, name="k0"),
            "lo": cp.Parameter(3, name="lo"),
            "hi": cp.Parameter(3, name="hi"),
            "d_lo": cp.Parameter(name="d_lo"),
            "tau": cp.Parameter(3, name="tau"),
            "w0": cp.Parameter(N, name="w0"),
            "dW": cp.Parameter((N, 3), name="dW"),
            "gj": cp.Parameter(2, name="gj"),
            "Gj": cp.Parameter((2, 3), name="Gj"),
        }
        dk = cp.Variable(3, name="dK")
        k = P["k0"] + dk
        w = P["w0"] + P["dW"] @ dk
        constraints = [
            k >= P["lo"],
            k <= P["hi"],
            k[1] - k[0] >= P["d_lo"],
            w <= 1.0,
            w >= -1.0,
            P["gj"] + P["Gj"] @ dk >= 0.0,
            # Written as two linear inequalities: cp.abs would add auxiliary variables.
            dk <= P["tau"],
            -dk <= P["tau"],
        ]
        self.problem = cp.Problem(cp.Minimize(cp.sum_squares(P["r0"] + P["Jr"] @ dk)), constraints)
        if not self.problem.is_dpp():
            raise RuntimeError("the QP subproblem must be DPP")
        self.params = P
        self.dk = dk
        self.lock = threading.Lock()
        self._direct: _DirectClarabel | None = None

    def _check_values(self, values: dict[str, np.ndarray]) -> list[np.ndarray]:
        out = []
        for name in _PARAM_NAMES:
            v = np.asarray(values[name], dtype=float)
            if v.shape != self.params[name].shape:
                raise ValueError(f"QP parameter {name} must have shape {self.params[name].shape}, got {v.shape}")
            out.append(v)
        return out

    def solve(self, values: dict[str, np.ndarray], backend: str = "clarabel") -> ConvexStep:
        """Solve the QP at the given parameter values.

        Never raises for a solver failure: non-finite values, a non-optimal status, missing
        or non-finite primal values and exceptions give ``ConvexStep(dk=None, ...)``.

        Parameters
        ----------
        values : dict of str to numpy.ndarray
            One array per parameter (see the class docstring), of the parameter's shape.
        backend : {"clarabel", "cvxpy"}

        Notes
        -----
        ``ConvexStep.solver_time`` is the wall time of Clarabel's ``update`` + ``solve``
        (``"clarabel"``) or CVXPY's wall time of its solver call (``"cvxpy"``). Clarabel's
        own ``solve_time`` (CVXPY's ``solver_stats.solve_time``) is not used: on a solver
        updated in place it keeps adding the setup time of every update (clarabel 0.11).
        """
        t0 = time.perf_counter()
        if backend not in BACKENDS:
            raise ValueError(f"backend must be one of {', '.join(BACKENDS)}, got {backend!r}")
        arrays = self._check_values(values)
        flat = np.concatenate([a.ravel() for a in arrays])
        if not np.isfinite(flat).all():
            return ConvexStep(None, "nonfinite_parameters", 0.0, time.perf_counter() - t0)
        if backend == "clarabel" and self._direct is None:
            # Outside the try: a canonicalisation that does not verify is a bug, not a failure.
            self._direct = _DirectClarabel(self.problem, [self.params[n] for n in _PARAM_NAMES], self.dk)
        try:
            if backend == "clarabel":
                x, status, st = self._direct.solve(flat)  # type: ignore[union-attr]
            else:
                x, status, st = self._solve_cvxpy(arrays)
        except Exception as exc:  # noqa: BLE001 - any solver failure becomes a status
            return ConvexStep(None, f"exception: {type(exc).__name__}", 0.0, time.perf_counter() - t0)
        if x is not None and not (x.shape == (3,) and np.all(np.isfinite(x))):
            x, status = None, f"{status}_nonfinite"
        return ConvexStep(x, status, st, time.perf_counter() - t0)

    def _solve_cvxpy(self, arrays: list[np.ndarray]) -> tuple[np.ndarray | None, str, float]:
        for name, v in zip(_PARAM_NAMES, arrays):
            self.params[name].value = v if v.shape else float(v)
        with warnings.catch_warnings():
            # CVXPY warns "Solution may be inaccurate" for optimal_inaccurate; that status
            # is returned and the step is verified on the true problem before it is used.
            # (catch_warnings is process-wide: another thread's warning of this exact text
            # would be hidden meanwhile; the default back end never gets here.)
            warnings.filterwarnings("ignore", message="Solution may be inaccurate", category=UserWarning)
            self.problem.solve(solver=cp.CLARABEL, warm_start=True, presolve_enable=False)
        status = str(self.problem.status)
        # CVXPY's wall time of the solver call (Clarabel's update/construction + solve).
        # solver_stats.solve_time is Clarabel's own figure, which on a solver updated in
        # place (CVXPY's warm_start path) keeps adding the setup time of every update.
        st = float(getattr(self.problem, "_solve_time", None) or self.problem.solver_stats.solve_time or 0.0)
        x = self.dk.value
        if status not in _USABLE or x is None:
            return None, status, st
        return np.array(x, dtype=float), status, st


_MODELS: OrderedDict[int, QPModel] = OrderedDict()
_MODELS_LOCK = threading.Lock()


def get_model(N: int) -> tuple[QPModel, bool]:
    """The cached convex subproblem for horizon ``N``; builds it on first use.

    Returns
    -------
    model : QPModel
    built : bool
        True when this call built it.
    """
    with _MODELS_LOCK:
        model = _MODELS.get(N)
        if model is not None:
            _MODELS.move_to_end(N)
            return model, False
        model = QPModel(N)
        _MODELS[N] = model
        while len(_MODELS) > MODEL_CACHE_SIZE:
            _MODELS.popitem(last=False)
        return model, True


def clear_models() -> None:
    """Forget every built model (the next solve rebuilds)."""
    with _MODELS_LOCK:
        _MODELS.clear()


# --------------------------------------------------------------------------------------
# Linearisation and the pieces of one SCP iteration (pure functions)
# --------------------------------------------------------------------------------------
def _cost_scale(x: np.ndarray, config: MPCConfig) -> float:
    """``1 / x'Qx``: J is homogeneous of degree 2 in x, so J * scale depends on x's direction."""
    q = float(x @ config.Q @ x)
    return 1.0 / (q if q > 1e-300 else max(float(x @ x), 1e-300))


def qp_values(
    k: np.ndarray,
    x: np.ndarray,
    config: MPCConfig,
    tau: np.ndarray,
    kr_hi: float,
    inputs: bool,
) -> dict[str, np.ndarray]:
    """Parameter values of the convex subproblem linearised at gains ``k``.

    Parameters
    ----------
    k : numpy.ndarray, shape (3,)
        Linearisation point ``K0``.
    x : numpy.ndarray, shape (3,)
        State ``[rho, alpha, beta]``.
    config : MPCConfig
    tau : numpy.ndarray, shape (3,)
        Trust region.
    kr_hi : float
        Upper bound on ``k_rho`` (:func:`~polarmpc_core.gains.kr_upper_bound`).
    inputs : bool
        Constrain the predicted omega (the speed bounds are in ``kr_hi``).

    Returns
    -------
    dict of str to numpy.ndarray
        See :class:`QPModel`.
    """
    k, x, tau = np.asarray(k, dtype=float), np.asarray(x, dtype=float), np.asarray(tau, dtype=float)
    if k.shape != (3,) or x.shape != (3,) or tau.shape != (3,):
        raise ValueError(f"k, x and tau must have shape (3,), got {k.shape}, {x.shape}, {tau.shape}")
    N, T, eps, km = config.N, config.T, config.eps, config.k_max
    X, S, U, dU = _rollout_sens(k, x, config)
    sq, sr = _sqrt_weights(config)
    s = math.sqrt(_cost_scale(x, config))
    r0 = np.concatenate([(X[1:] @ sq).ravel(), (U @ sr).ravel()]) * s
    Jr = np.vstack([
        np.einsum("ab,jbi->jai", sq, S[1:]).reshape(-1, 3),
        np.einsum("ab,jbi->jai", sr, dU).reshape(-1, 3),
    ]) * s
    if inputs:
        w0, dW = U[:, 1] / config.w_max, dU[:, 1, :] / config.w_max
    else:
        w0, dW = np.zeros(N), np.zeros((N, 3))
    if config.schur:
        kr, ka, kb = k
        gj = np.array([(ka - kr) + T * kr * kb - eps, (4.0 - eps * T) / T - 2.0 * (ka - kr) - T * kr * kb])
        Gj = np.array([[-1.0 + T * kb, 1.0, T * kr], [2.0 - T * kb, -2.0, -T * kr]])
    else:
        gj, Gj = np.ones(2), np.zeros((2, 3))
    return {
        "r0": r0,
        "Jr": Jr,
        "k0": k.copy(),
        "lo": np.array([eps, -km, -km]),
        "hi": np.array([kr_hi, km, -eps]),
        "d_lo": np.array(eps),
        "tau": tau.copy(),
        "w0": w0,
        "dW": dW,
        "gj": gj,
        "Gj": Gj,
    }


def _tr_scale(k: np.ndarray) -> np.ndarray:
    """Per-gain unit of the trust region: the gains span 1e-3..1e2, so the region is relative."""
    return np.maximum(np.abs(k), 1.0)


def _initial_radius(warm_start: object) -> float:
    """Trust-region radius to start from: the previous step's final one, if larger.

    The previous run often ends by shrinking the region onto its last short step, while the
    next state needs a step of the size the gains move per control step."""
    info = getattr(warm_start, "info", None)
    prev = info.get("radius") if isinstance(info, dict) else None
    if isinstance(prev, float) and math.isfinite(prev) and prev > 0.0:
        return min(max(prev, TAU_INIT), TAU_MAX)
    return TAU_INIT


@dataclass(frozen=True)
class _Start:
    k: np.ndarray
    J: float
    source: str


def _warm_candidates(warm_start: object, config: MPCConfig, kr_hi: float) -> list[tuple[np.ndarray, str]]:
    """The warm start clipped to the linear constraints, and, when its ``k_rho`` sat on the
    previous state's upper bound (the speed limit is usually active), the same gains with
    ``k_rho`` moved onto the new bound: the bound moves with rho every step."""
    warm = _warm_gains(warm_start)
    if warm is None:
        return []
    out = [(_project_box(warm, config, kr_hi), "warm")]
    x_prev = getattr(warm_start, "x", None)
    if isinstance(warm_start, GainResult) and x_prev is not None and np.shape(x_prev) == (3,) and x_prev[0] > 0:
        hi_prev = kr_upper_bound(np.asarray(x_prev, dtype=float), config, input_constraints=config.input_constraints)
        if warm[0] >= hi_prev * (1.0 - 1e-6) and abs(kr_hi - hi_prev) > 1e-12 * hi_prev:
            shifted = warm.copy()
            shifted[0] = kr_hi
            out.append((_project_box(shifted, config, kr_hi), "warm_shifted"))
    return out


def _warm_start_point(
    x: np.ndarray, config: MPCConfig, warm_start: object, kr_hi: float, inputs: bool
) -> _Start | None:
    """Lowest-cost feasible warm-start candidate, or None."""
    best: _Start | None = None
    for k, source in _warm_candidates(warm_start, config, kr_hi):
        if is_feasible(k, x, config, input_constraints=inputs):
            J = cost(k, x, config)
            if best is None or J < best.J:
                best = _Start(k, J, source)
    return best


def _grid_points(
    x: np.ndarray, config: MPCConfig, kr_hi: float, inputs: bool, grid: Sequence[int], count: int
) -> list[_Start]:
    """Up to ``count`` lowest discrete local minima of the feasible-set grid, best first."""
    if not grid:
        return []
    K3, keep = _grid(kr_hi, config, grid)
    K = K3.reshape(-1, 3)
    J, ok = _batch(K, x, config, inputs)
    J = np.where(ok & keep.ravel(), J, np.inf)
    out = []
    for i in _grid_minima(J.reshape(keep.shape), count):
        if not np.isfinite(J[i]):
            continue
        k = _project_box(K[i], config, kr_hi)
        if is_feasible(k, x, config, input_constraints=inputs):
            out.append(_Start(k, cost(k, x, config), "grid"))
    return out


def _line_search(
    k: np.ndarray, dk: np.ndarray, J: float, slope: float, x: np.ndarray, config: MPCConfig,
    kr_hi: float, inputs: bool,
) -> tuple[np.ndarray, float, float] | None:
    """Best feasible point along the QP step that lowers the true J: ``(k, J, t)`` or None.

    Tries the full step, then the minimiser of the quadratic through ``J(0)``, the slope
    ``J'(0)`` (exact: ``2 r'J_r dK``) and ``J(1)``. Gauss-Newton ignores the residuals'
    curvature: it overshoots across J's narrow curved valleys and undershoots along its
    flat ones (the valley towards ``k_alpha = k_max``, SPEC §5); there one extra cost
    evaluation (shorter, or up to ``LINE_SEARCH_MAX`` times longer) replaces several convex
    solves. Halves the step when the full one is infeasible. Points are clipped to the
    linear constraints (solver round-off, and the box for the longer trial); every trial is
    checked with :func:`~polarmpc_core.gains.is_feasible`.
    """

    def trial(t: float) -> tuple[np.ndarray, float, float] | None:
        cand = _project_box(k + t * dk, config, kr_hi)
        if not is_feasible(cand, x, config, input_constraints=inputs):
            return None
        return cand, cost(cand, x, config), t

    tried = [trial(1.0)]
    if slope < 0.0:
        full = tried[0]
        if full is not None:
            curv = full[1] - J - slope
            t_star = -slope / (2.0 * curv) if curv > 0.0 else LINE_SEARCH_MAX
        else:
            t_star = 0.5
        if 0.05 <= t_star <= 0.9 or (full is not None and full[1] < J and t_star >= 1.5):
            # Shorter, or (J flatter than the model: the valleys along k_alpha -> k_max) longer.
            tried.append(trial(min(t_star, LINE_SEARCH_MAX)))
        if all(r is None or r[1] >= J for r in tried):
            tried.append(trial(0.25 * min(t_star, 1.0)))
    ok = [r for r in tried if r is not None and r[1] < J]
    return min(ok, key=lambda r: r[1]) if ok else None


# --------------------------------------------------------------------------------------
# The solver
# --------------------------------------------------------------------------------------
@dataclass
class _Run:
    """State of one SCP run; the trust region is ``radius * max(|k_i|, 1)``."""

    k: np.ndarray
    J: float
    radius: float
    solves: int = 0
    accepted: int = 0
    converged: bool = False
    stop: str = "max_iter"
    failures: list[str] = field(default_factory=list)
    solver_time: float = 0.0
    convex_time: float = 0.0

    @property
    def tau(self) -> np.ndarray:
        return self.radius * _tr_scale(self.k)


def _scp(
    run: _Run, model: QPModel, x: np.ndarray, config: MPCConfig, kr_hi: float, inputs: bool,
    budget: int, fixed: bool, tol: float, backend: str,
) -> _Run:
    """Trust-region SCP from ``run.k``: up to ``budget`` convex solves (exactly, if ``fixed``)."""
    scale = _cost_scale(x, config)
    while run.solves < budget:
        tau = run.tau
        values = qp_values(run.k, x, config, tau, kr_hi, inputs)
        step = model.solve(values, backend)
        run.solves += 1
        run.solver_time += step.solver_time
        run.convex_time += step.total_time
        if step.dk is None:
            run.failures.append(step.status)
            run.radius *= TAU_SHRINK
            continue
        dk = step.dk
        r0, Jdk = values["r0"], values["Jr"] @ dk
        m0 = float(r0 @ r0)
        pred = -float(2.0 * r0 @ Jdk + Jdk @ Jdk)  # m(0) - m(dK), scaled units
        if pred <= tol * m0:
            run.converged, run.stop = True, "converged"
            if not fixed:
                break
            continue
        used = float(np.max(np.abs(dk) / tau))  # share of the trust region used
        moved = _line_search(run.k, dk, run.J, 2.0 * float(r0 @ Jdk) / scale, x, config, kr_hi, inputs)
        if moved is None:
            run.radius *= TAU_SHRINK * used
        else:
            k_new, J_new, t = moved
            run.accepted += 1
            actual = (run.J - J_new) * scale
            pred_t = -float(2.0 * t * r0 @ Jdk + t * t * Jdk @ Jdk)
            ratio = actual / pred_t if pred_t > 0.0 else 0.0
            on_edge = used >= 0.99
            if t > 1.01:
                # J is flatter than the model: let the next region hold the longer step.
                run.radius = min(max(run.radius, t * used * run.radius) * TAU_GROW, TAU_MAX)
            elif t >= 0.99 and ratio > 0.75 and on_edge:
                run.radius = min(run.radius * TAU_GROW, TAU_MAX)
            elif t < 0.99:
                run.radius *= used * max(t, TAU_SHRINK)
            elif ratio < 0.25:
                run.radius *= 0.5
            run.k, run.J = k_new, J_new
            small = actual <= tol * m0 and pred <= 10.0 * tol * m0
            # The model's minimiser reached inside the region and confirmed by the true J:
            # one more solve would only confirm it.
            confirmed = t == 1.0 and abs(ratio - 1.0) <= MODEL_AGREEMENT and actual <= LOOSE_TOL * tol * m0
            if not on_edge and (small or confirmed):
                run.converged, run.stop = True, "converged"
                if not fixed:
                    break
        if run.radius <= TAU_MIN:
            # No step of useful size lowers J: stationary to the linear model's accuracy.
            run.converged, run.stop = True, "trust_region"
            if not fixed:
                break
            run.radius = TAU_MIN
    return run


def _check_options(max_iter: object, iterations: object, tol: object, backend: object) -> None:
    def count(v: object, lo: int) -> bool:
        return isinstance(v, (int, np.integer)) and not isinstance(v, bool) and lo <= int(v) <= 1000

    if not count(max_iter, 1):
        raise ValueError(f"max_iter must be an integer in [1, 1000], got {max_iter!r}")
    if iterations is not None and not count(iterations, 1):
        raise ValueError(f"iterations must be None or an integer in [1, 1000], got {iterations!r}")
    if isinstance(tol, bool) or not isinstance(tol, (int, float)) or not (0.0 < float(tol) < 1.0):
        raise ValueError(f"tol must be a number in (0, 1), got {tol!r}")
    if backend not in BACKENDS:
        raise ValueError(f"backend must be one of {', '.join(BACKENDS)}, got {backend!r}")


def solve_qp(
    x: object,
    config: MPCConfig,
    warm_start: object = None,
    *,
    max_iter: int = 20,
    iterations: int | None = None,
    tol: float = 1e-6,
    backend: Backend = "clarabel",
    grid: Sequence[int] = START_GRID,
) -> GainResult:
    """Gains by sequential convex programming on the residuals (SPEC §5.1).

    Parameters
    ----------
    x : array_like, shape (3,)
        ``[rho, alpha, beta]`` with ``rho >= 0``.
    config : MPCConfig
    warm_start : GainResult or array_like, shape (3,), optional
        The previous control step's result (its gains, state and final trust region are
        reused) or gains. Without one SCP starts from the lowest local minima of the
        feasible-set grid (see the module docstring).
    max_iter : int
        Most convex solves per call when iterating to convergence (SCP), over all starts,
        in [1, 1000].
    iterations : int, optional
        Real-time iteration: exactly this many convex solves, whatever the convergence.
    tol : float
        Convergence: the QP predicts a relative decrease of J below ``tol``, or an accepted
        interior step achieves one (with the model predicting less than ``10 tol``).
    backend : {"clarabel", "cvxpy"}
        ``"clarabel"``: Clarabel on CVXPY's cached canonical data, updated in place;
        ``"cvxpy"``: ``problem.solve(solver=cp.CLARABEL, warm_start=True)``.
    grid : sequence of 3 int
        Points per axis of the starting-point grid; empty to use the warm start only
        (then a warm start infeasible at ``x`` leaves no start: status ``"failed"``).

    Returns
    -------
    GainResult
        ``status``: ``"optimal"`` (converged), ``"max_iter"`` (budget spent, gains
        feasible), ``"relaxed"`` (solved without the predicted-input constraints, which admit
        no gain), ``"zero_state"`` (x = 0, previous gains kept), ``"infeasible"`` /
        ``"failed"`` (no convex solve succeeded, or no feasible start; gains finite but not
        to be used). ``iterations`` is the number of convex solves. ``info`` holds
        ``solver_time`` (seconds inside Clarabel: the wall time of its ``update`` +
        ``solve`` for the ``"clarabel"`` back end, CVXPY's wall time of its solver call for
        ``"cvxpy"``; not ``problem.solver_stats.solve_time``, which Clarabel 0.11 inflates on
        a solver updated in place), ``convex_time`` (seconds in the convex solves including the
        CVXPY/Python overhead), ``total_time``, ``tau`` and ``radius`` (final trust region),
        ``start`` (where the returned run started: ``"warm"``, ``"warm_shifted"`` or
        ``"grid"``), ``starts`` (every run's start), ``accepted`` steps,
        ``solver_failures`` (statuses of failed convex solves), ``converged``, ``stop``
        (``"converged"``, ``"trust_region"``, ``"max_iter"``), ``backend`` and
        ``model_built`` (this call built the convex problem).

    Raises
    ------
    ValueError
        For a malformed state, configuration or option.
    """
    t0 = time.perf_counter()
    x = _check_x(x)
    if not isinstance(config, MPCConfig):
        raise ValueError(f"config must be an MPCConfig, got {type(config).__name__}")
    _check_options(max_iter, iterations, tol, backend)
    grid = tuple(int(g) for g in grid)
    if grid and (len(grid) != 3 or min(grid) < 1):
        raise ValueError(f"grid must be empty or three positive integers, got {grid!r}")
    info: dict = {"backend": backend, "solver_time": 0.0, "convex_time": 0.0, "model_built": False,
                  "tau": None, "radius": None, "start": None, "accepted": 0, "solver_failures": [], "converged": False}
    if not np.any(x):
        warm = _warm_gains(warm_start)
        k = warm if warm is not None else np.array(config.default_gains)
        info.update(total_time=time.perf_counter() - t0, converged=True, stop="zero_state")
        return GainResult(k.copy(), 0.0, "zero_state", 0, info["total_time"], x.copy(), info)

    inputs, kr_hi, relaxed = _start(x, config)
    warm_pt = _warm_start_point(x, config, warm_start, kr_hi, inputs)
    n_grid = 1 if warm_pt is not None else COLD_STARTS
    grid_pts = _grid_points(x, config, kr_hi, inputs, grid, n_grid)
    if warm_pt is None and not grid_pts and inputs:
        # Only the omega bounds can exclude every point (huge angles, tiny w_max): drop
        # them, as the exact solver does, rather than return nothing.
        inputs, relaxed = False, True
        warm_pt = _warm_start_point(x, config, warm_start, kr_hi, inputs)
        n_grid = 1 if warm_pt is not None else COLD_STARTS
        grid_pts = _grid_points(x, config, kr_hi, inputs, grid, n_grid)
    if warm_pt is None and not grid_pts:
        k = np.array(config.default_gains)
        info.update(total_time=time.perf_counter() - t0, stop="no_start", error="no feasible starting point")
        return GainResult(k, cost(k, x, config), "failed", 0, info["total_time"], x.copy(), info)

    model, info["model_built"] = get_model(config.N)
    fixed = iterations is not None
    budget = int(iterations) if fixed else int(max_iter)
    starts = ([warm_pt] if warm_pt is not None else []) + grid_pts
    if fixed:
        # Real-time iteration: one run of exactly `iterations` solves from the best start.
        starts = [min(starts, key=lambda p: p.J)]
    runs: list[tuple[_Start, _Run]] = []
    with model.lock:
        for start in starts:
            used = sum(r.solves for _, r in runs)
            if used >= budget:
                break
            if warm_pt is not None and runs and start.J >= runs[0][1].J:
                # After the warm start, the grid's best point is tried only when it is
                # already below where the warm start converged: then it lies in another,
                # lower basin.
                break
            run = _Run(start.k, start.J, _initial_radius(warm_start if start.source != "grid" else None))
            runs.append((start, _scp(run, model, x, config, kr_hi, inputs, budget - used, fixed, tol, backend)))
    start, run = min(runs, key=lambda sr: sr[1].J)
    failures = [f for _, r in runs for f in r.failures]
    solves = sum(r.solves for _, r in runs)
    info.update(
        solver_time=sum(r.solver_time for _, r in runs),
        convex_time=sum(r.convex_time for _, r in runs),
        tau=run.tau.tolist(),
        radius=run.radius,
        start=start.source,
        starts=[s.source for s, _ in runs],
        accepted=sum(r.accepted for _, r in runs),
        solver_failures=failures,
        converged=run.converged,
        stop=run.stop,
    )
    if solves and len(failures) == solves:
        status = "infeasible" if all(f == cp.INFEASIBLE for f in failures) else "failed"
        info["error"] = f"no convex solve succeeded: {', '.join(sorted(set(failures)))}"
    elif relaxed:
        status = "relaxed"
    else:
        status = "optimal" if run.converged else "max_iter"
    info["total_time"] = time.perf_counter() - t0
    return GainResult(run.k, run.J, status, solves, info["total_time"], x.copy(), info)
