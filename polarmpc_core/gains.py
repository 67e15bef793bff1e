"""The per-step gain problem of the paper (eq. 24-34, SPEC §5) and its exact solvers.

Decision variable ``K = (k_rho, k_alpha, k_beta)``; state ``x = (rho, alpha, beta)``.
The prediction model is the forward-Euler discretisation ``x_{j+1} = A_d(K) x_j`` of the
linearised closed loop (16) and the cost is

    J(K) = sum_{j=1..N} x_j' Q x_j + u_{j-1}' R u_{j-1},   u_j = Phi(K) x_j.

``J`` is a non-convex polynomial of degree 2N in K and its minimiser usually lies on the
constraint boundary, so the exact solver combines a search over the whole feasible set
with a local constrained polish of the best candidates (see :func:`solve_exact`). Two
implementations of that search exist:

* the **fast** one (default when numba is installed): the grid, the exact minima on the
  face ``k_alpha = k_max`` along lines ``k_rho = const`` (where the long, very narrow
  valley ``k_alpha -> inf, k_beta ~ -c k_alpha`` ends; found from the roots of a
  polynomial) and a small primal active-set Newton method with exact second
  derivatives, all compiled with numba (:func:`solve_exact_fast`, 0.1-0.3 ms per solve);
* the **grid** one, pure NumPy/SciPy: a coarser grid polished with SLSQP
  (:func:`solve_exact_grid`, 5-10 ms per solve). It is the fallback without numba and a
  reference for tests and benchmarks (``solver="grid"``).
"""

from __future__ import annotations

import math
import os
import time
import warnings
from dataclasses import dataclass, field
from typing import Literal, Sequence

import numpy as np
from scipy.optimize import minimize

from .config import MPCConfig

try:  # the compiled fast path is optional: without numba the grid method is used
    if os.environ.get("POLARMPC_NO_NUMBA", "") not in ("", "0"):
        raise ImportError("disabled by POLARMPC_NO_NUMBA")
    from numba import njit as _numba_njit

    def _njit(f):
        return _numba_njit(cache=True, nogil=True, error_model="numpy")(f)

    HAVE_NUMBA = True
except Exception:  # noqa: BLE001 - ImportError, or a broken numba/llvmlite install
    def _njit(f):
        return f

    HAVE_NUMBA = False

__all__ = [
    "GainResult",
    "Solver",
    "SOLVERS",
    "predict",
    "cost",
    "residuals",
    "residual_jacobian",
    "constraint_values",
    "constraint_names",
    "is_feasible",
    "kr_upper_bound",
    "solve_gains",
    "solve_exact",
    "solve_exact_fast",
    "solve_exact_grid",
    "solve_reference",
    "HAVE_NUMBA",
]

Solver = Literal["exact", "grid", "qp", "reference"]
SOLVERS: tuple[str, ...] = ("exact", "grid", "qp", "reference")
Status = Literal["optimal", "grid", "relaxed", "zero_state", "max_iter", "infeasible", "failed"]

FEAS_TOL = 1e-9


@dataclass(frozen=True)
class GainResult:
    """Result of one gain optimisation.

    Attributes
    ----------
    gains : numpy.ndarray, shape (3,)
        ``(k_rho, k_alpha, k_beta)``.
    cost : float
        ``J(gains)`` at the state it was solved for.
    status : str
        ``"optimal"`` (converged), ``"grid"`` (the polish failed, best sampled point
        returned), ``"relaxed"`` (the predicted-input constraints admit no gain, e.g.
        ``rho > v_max / eps``; solved without them), ``"zero_state"`` (x = 0: nothing to
        optimise, previous gains kept), ``"max_iter"`` (iteration budget reached, gains
        feasible), ``"infeasible"`` or ``"failed"`` (gains must not be used).
    iterations : int
        Local-solver iterations (for the QP variant: convex solves).
    solve_time : float
        Wall time in seconds.
    x : numpy.ndarray, shape (3,)
        The state the problem was solved for.
    info : dict
        Solver-specific figures (e.g. time spent inside the convex solver; for the exact
        solvers ``"backend"``: ``"numba"`` or ``"grid"``).
    """

    gains: np.ndarray
    cost: float
    status: str
    iterations: int = 0
    solve_time: float = 0.0
    x: np.ndarray = field(default_factory=lambda: np.zeros(3))
    info: dict = field(default_factory=dict)

    @property
    def ok(self) -> bool:
        """True when the gains may be applied."""
        return self.status not in ("infeasible", "failed")


# --------------------------------------------------------------------------------------
# Model, cost, residuals
# --------------------------------------------------------------------------------------
def _check_x(x: object) -> np.ndarray:
    arr = np.asarray(x, dtype=float)
    if arr.shape != (3,):
        raise ValueError(f"x must be [rho, alpha, beta] with shape (3,), got shape {arr.shape}")
    if not np.all(np.isfinite(arr)):
        raise ValueError(f"x must be finite, got {arr.tolist()}")
    if arr[0] < 0:
        raise ValueError(f"x[0] = rho must be >= 0, got {arr[0]!r}")
    return arr


def _check_k(k: object) -> np.ndarray:
    arr = np.asarray(k, dtype=float)
    if arr.shape != (3,):
        raise ValueError(f"gains must be (k_rho, k_alpha, k_beta) with shape (3,), got {arr.shape}")
    return arr


def _A(k: np.ndarray, T: float) -> np.ndarray:
    kr, ka, kb = k
    return np.array(
        [[1.0 - kr * T, 0.0, 0.0], [0.0, 1.0 - T * (ka - kr), -kb * T], [0.0, -T * kr, 1.0]]
    )


# dA/dk_i, i = rho, alpha, beta (divided by T)
_DA = np.array(
    [
        [[-1.0, 0, 0], [0, 1.0, 0], [0, -1.0, 0]],
        [[0, 0, 0], [0, -1.0, 0], [0, 0, 0]],
        [[0, 0, 0], [0, 0, -1.0], [0, 0, 0]],
    ]
)
_DPHI = np.array(
    [
        [[1.0, 0, 0], [0, 0, 0]],
        [[0, 0, 0], [0, 1.0, 0]],
        [[0, 0, 0], [0, 0, 1.0]],
    ]
)


def _phi(k: np.ndarray) -> np.ndarray:
    return np.array([[k[0], 0.0, 0.0], [0.0, k[1], k[2]]])


def predict(gains: object, x: object, config: MPCConfig) -> tuple[np.ndarray, np.ndarray]:
    """Predicted states and inputs of the linear model.

    Returns
    -------
    X : numpy.ndarray, shape (N + 1, 3)
        ``x_0 = x, x_1, ..., x_N``.
    U : numpy.ndarray, shape (N, 2)
        ``u_0, ..., u_{N-1}`` with ``u_j = Phi(K) x_j`` (the sign s of v omitted).
    """
    k, x0 = _check_k(gains), _check_x(x)
    A, P = _A(k, config.T), _phi(k)
    X = np.empty((config.N + 1, 3))
    X[0] = x0
    for j in range(config.N):
        X[j + 1] = A @ X[j]
    return X, X[:-1] @ P.T


def _sqrt_psd(M: np.ndarray) -> np.ndarray:
    lam, V = np.linalg.eigh(M)
    return (V * np.sqrt(np.clip(lam, 0.0, None))) @ V.T


_SQRT_CACHE: dict[int, tuple[np.ndarray, np.ndarray]] = {}


def _sqrt_weights(config: MPCConfig) -> tuple[np.ndarray, np.ndarray]:
    key = hash((config.Q.tobytes(), config.R.tobytes()))
    hit = _SQRT_CACHE.get(key)
    if hit is None:
        hit = (_sqrt_psd(config.Q), _sqrt_psd(config.R))
        if len(_SQRT_CACHE) > 256:
            _SQRT_CACHE.clear()
        _SQRT_CACHE[key] = hit
    return hit


def residuals(gains: object, x: object, config: MPCConfig) -> np.ndarray:
    """Residual vector ``r(K) = [Q^½ x_1 ... Q^½ x_N ; R^½ u_0 ... R^½ u_{N-1}]``, shape (5N,).

    ``J(K) = r(K)' r(K)``.
    """
    X, U = predict(gains, x, config)
    sq, sr = _sqrt_weights(config)
    return np.concatenate([(X[1:] @ sq).ravel(), (U @ sr).ravel()])


def cost(gains: object, x: object, config: MPCConfig) -> float:
    """The MPC cost ``J(K)`` of eq. (26) at state ``x``."""
    X, U = predict(gains, x, config)
    Xs = X[1:]
    return float(np.einsum("ij,jk,ik->", Xs, config.Q, Xs) + np.einsum("ij,jk,ik->", U, config.R, U))


def _rollout_sens(k: np.ndarray, x0: np.ndarray, config: MPCConfig):
    """States, inputs and their exact sensitivities d/dK (forward mode)."""
    N, T = config.N, config.T
    A, P = _A(k, T), _phi(k)
    dA = _DA * T
    X = np.empty((N + 1, 3))
    S = np.zeros((N + 1, 3, 3))  # S[j][:, i] = d x_j / d k_i
    X[0] = x0
    for j in range(N):
        X[j + 1] = A @ X[j]
        S[j + 1] = A @ S[j] + np.einsum("iab,b->ai", dA, X[j])
    U = X[:-1] @ P.T
    dU = np.einsum("ab,jbi->jai", P, S[:-1]) + np.einsum("iab,jb->jai", _DPHI, X[:-1])
    return X, S, U, dU


def residual_jacobian(gains: object, x: object, config: MPCConfig) -> tuple[np.ndarray, np.ndarray]:
    """Residuals and their exact Jacobian.

    Returns
    -------
    r : numpy.ndarray, shape (5N,)
    Jr : numpy.ndarray, shape (5N, 3)
        ``d r / d (k_rho, k_alpha, k_beta)``.
    """
    k, x0 = _check_k(gains), _check_x(x)
    X, S, U, dU = _rollout_sens(k, x0, config)
    sq, sr = _sqrt_weights(config)
    r = np.concatenate([(X[1:] @ sq).ravel(), (U @ sr).ravel()])
    Jx = np.einsum("ab,jbi->jai", sq, S[1:]).reshape(-1, 3)
    Ju = np.einsum("ab,jbi->jai", sr, dU).reshape(-1, 3)
    return r, np.vstack([Jx, Ju])


# --------------------------------------------------------------------------------------
# Constraints (SPEC §5), all written as g(K) >= 0
# --------------------------------------------------------------------------------------
def constraint_names(config: MPCConfig, *, input_constraints: bool | None = None) -> list[str]:
    """Names of the entries of :func:`constraint_values`, in order."""
    names = ["k_rho >= eps", "k_beta <= -eps", "k_alpha - k_rho >= eps"]
    names += [f"|{n}| <= k_max ({s})" for n in ("k_rho", "k_alpha", "k_beta") for s in ("+", "-")]
    if config.mode == "zoh":
        names.append("k_rho T <= 1")
    if config.schur:
        names += ["jury 1", "jury 2", "jury 3"]
    use_inputs = config.input_constraints if input_constraints is None else input_constraints
    if use_inputs:
        for j in range(config.N):
            names += [f"|v_{j}| <= v_max (+)", f"|v_{j}| <= v_max (-)"]
            names += [f"|w_{j}| <= w_max (+)", f"|w_{j}| <= w_max (-)"]
    return names


def constraint_values(
    gains: object, x: object, config: MPCConfig, *, input_constraints: bool | None = None
) -> np.ndarray:
    """All constraints of SPEC §5 as a vector ``g(K)``; feasible means ``g >= 0``.

    Parameters
    ----------
    gains : array_like, shape (3,)
    x : array_like, shape (3,)
    config : MPCConfig
    input_constraints : bool, optional
        Override ``config.input_constraints``.
    """
    k = _check_k(gains)
    kr, ka, kb = (float(v) for v in k)
    eps, km, T = config.eps, config.k_max, config.T
    g = [kr - eps, -kb - eps, ka - kr - eps]
    for v in (kr, ka, kb):
        g += [km - v, km + v]
    if config.mode == "zoh":
        g.append(1.0 - kr * T)
    if config.schur:
        m = eps * T
        g += [2.0 - kr * T - m, T * (ka - kr) + T * T * kr * kb - m, 4.0 - 2 * T * (ka - kr) - T * T * kr * kb - m]
    use_inputs = config.input_constraints if input_constraints is None else input_constraints
    if use_inputs:
        _, U = predict(k, x, config)
        for j in range(config.N):
            g += [config.v_max - U[j, 0], config.v_max + U[j, 0]]
            g += [config.w_max - U[j, 1], config.w_max + U[j, 1]]
    return np.array(g)


def is_feasible(
    gains: object, x: object, config: MPCConfig, *, tol: float = 1e-7, input_constraints: bool | None = None
) -> bool:
    """True when ``gains`` are finite and satisfy every constraint within ``tol``.

    ``tol`` is relative to the size of each bound (1 for the gain constraints).
    """
    k = np.asarray(gains, dtype=float)
    if k.shape != (3,) or not np.all(np.isfinite(k)):
        return False
    g = constraint_values(k, x, config, input_constraints=input_constraints)
    return bool(np.all(g >= -tol * max(1.0, config.k_max * 1e-2)))


def kr_upper_bound(x: np.ndarray, config: MPCConfig, *, input_constraints: bool) -> float:
    """Largest feasible ``k_rho`` from the constraints that involve ``k_rho`` alone.

    The predicted speed ``|v_j| = k_rho rho |1 - k_rho T|^j`` is increasing in ``k_rho``
    (for ``k_rho T <= 2`` it is at most ``v_0``; above, the j = N-1 term grows), so the
    speed constraints are exactly an upper bound on ``k_rho``; so are ZOH's and Jury's
    first condition. ``k_alpha <= k_max`` with ``k_alpha - k_rho >= eps`` adds
    ``k_rho <= k_max - eps``.
    """
    T = config.T
    hi = config.k_max - config.eps
    if config.mode == "zoh":
        hi = min(hi, 1.0 / T)
    if config.schur:
        hi = min(hi, (2.0 - config.eps * T) / T)
    rho = float(x[0])
    if input_constraints and rho > 0.0:
        v_bound = config.v_max / rho
        if v_bound <= 2.0 / T or config.N == 1:
            hi = min(hi, v_bound)
        elif hi > 2.0 / T:
            g = lambda k: k * rho * (k * T - 1.0) ** (config.N - 1) - config.v_max  # noqa: E731
            lo_k, hi_k = 2.0 / T, min(hi, v_bound)
            if g(hi_k) > 0.0:
                for _ in range(60):
                    mid = 0.5 * (lo_k + hi_k)
                    lo_k, hi_k = (mid, hi_k) if g(mid) <= 0.0 else (lo_k, mid)
                hi = lo_k
    return hi


# --------------------------------------------------------------------------------------
# Vectorised evaluation over many gains
# --------------------------------------------------------------------------------------
def _batch(K: np.ndarray, x: np.ndarray, config: MPCConfig, input_constraints: bool):
    """Cost and omega-feasibility of many gains at once. K has shape (M, 3)."""
    T, Q, R = config.T, config.Q, config.R
    kr, ka, kb = K[:, 0], K[:, 1], K[:, 2]
    a11 = 1.0 - kr * T
    a22 = 1.0 - T * (ka - kr)
    a23 = -kb * T
    a32 = -T * kr
    r = np.full(kr.shape, x[0])
    al = np.full(kr.shape, x[1])
    be = np.full(kr.shape, x[2])
    J = np.zeros(kr.shape)
    ok = np.ones(kr.shape, dtype=bool)
    wmax = config.w_max * (1.0 + 1e-12)
    for _ in range(config.N):
        uv = kr * r
        uw = ka * al + kb * be
        J += R[0, 0] * uv * uv + 2.0 * R[0, 1] * uv * uw + R[1, 1] * uw * uw
        if input_constraints:
            ok &= np.abs(uw) <= wmax
        r, al, be = a11 * r, a22 * al + a23 * be, a32 * al + be
        J += Q[0, 0] * r * r + Q[1, 1] * al * al + Q[2, 2] * be * be
        J += 2.0 * (Q[0, 1] * r * al + Q[0, 2] * r * be + Q[1, 2] * al * be)
    return J, ok


# --------------------------------------------------------------------------------------
# Solvers
# --------------------------------------------------------------------------------------
_GRID_SIZE = (10, 18, 18)


def _grid(kr_hi: float, config: MPCConfig, sizes: Sequence[int]) -> tuple[np.ndarray, np.ndarray]:
    """Log-spaced grid in (k_rho, k_alpha - k_rho, -k_beta) over the gain box.

    Returns
    -------
    K : numpy.ndarray, shape (n1, n2, n3, 3)
        Gains at the grid points.
    keep : numpy.ndarray of bool, shape (n1, n2, n3)
        Points that satisfy the linear constraints not built into the grid.
    """
    eps, km = config.eps, config.k_max
    n1, n2, n3 = sizes
    kr = np.geomspace(eps, kr_hi, n1) if kr_hi > eps * (1 + 1e-9) else np.array([eps])
    # d runs up to k_max - k_rho for each k_rho so that the face k_alpha = k_max, where
    # the valley kα → ∞, kβ ≈ -c·kα ends, is sampled.
    t = np.linspace(0.0, 1.0, n2)
    d_hi = np.maximum(km - kr, eps)
    D = eps * (d_hi[:, None] / eps) ** t[None, :]
    m = np.geomspace(eps, km, n3)
    KR = np.broadcast_to(kr[:, None, None], (kr.size, n2, n3))
    D = np.broadcast_to(D[:, :, None], KR.shape)
    M = np.broadcast_to(m[None, None, :], KR.shape)
    K = np.stack([KR, KR + D, -M], axis=-1)
    keep = K[..., 1] <= km * (1 + 1e-12)
    if config.schur:
        T, mm = config.T, eps * config.T
        kr_, ka_, kb_ = K[..., 0], K[..., 1], K[..., 2]
        keep &= T * (ka_ - kr_) + T * T * kr_ * kb_ >= mm
        keep &= 4.0 - 2 * T * (ka_ - kr_) - T * T * kr_ * kb_ >= mm
    return K, keep


def _grid_minima(J: np.ndarray, limit: int) -> np.ndarray:
    """Flat indices of the ``limit`` best discrete local minima of a 3-D array (inf = infeasible)."""
    P = np.pad(J, 1, constant_values=np.inf)
    c = P[1:-1, 1:-1, 1:-1]
    is_min = np.isfinite(c)
    for ax in range(3):
        for sh in (-1, 1):
            sl = [slice(1, -1)] * 3
            sl[ax] = slice(1 + sh, P.shape[ax] - 1 + sh)
            is_min &= c <= P[tuple(sl)]
    idx = np.flatnonzero(is_min)
    if idx.size == 0:
        idx = np.array([int(np.argmin(J))])
    return idx[np.argsort(J.ravel()[idx])[:limit]]


class _Problem:
    """Normalised objective and constraints for the local polish (scipy SLSQP)."""

    def __init__(self, x: np.ndarray, config: MPCConfig, input_constraints: bool, kr_hi: float):
        self.x, self.config, self.inputs = x, config, input_constraints
        q = float(x @ config.Q @ x)
        self.scale = 1.0 / (q if q > 1e-300 else max(float(x @ x), 1e-300))
        eps, km = config.eps, config.k_max
        self.bounds = [(eps, kr_hi), (-km + 0.0, km), (-km, -eps)]
        cons: list[dict] = [
            {"type": "ineq", "fun": lambda k: np.array([k[1] - k[0] - eps]), "jac": lambda k: np.array([[-1.0, 1.0, 0.0]])}
        ]
        if config.schur:
            T, mm = config.T, eps * config.T
            cons.append(
                {
                    "type": "ineq",
                    "fun": lambda k: np.array(
                        [
                            T * (k[1] - k[0]) + T * T * k[0] * k[2] - mm,
                            4.0 - 2 * T * (k[1] - k[0]) - T * T * k[0] * k[2] - mm,
                        ]
                    ),
                    "jac": lambda k: np.array(
                        [
                            [-T + T * T * k[2], T, T * T * k[0]],
                            [2 * T - T * T * k[2], -2 * T, -T * T * k[0]],
                        ]
                    ),
                }
            )
        if input_constraints:
            cons.append({"type": "ineq", "fun": self._w_fun, "jac": self._w_jac})
        self.constraints = cons
        self._cache_k: np.ndarray | None = None

    def _eval(self, k: np.ndarray):
        if self._cache_k is None or not np.array_equal(k, self._cache_k):
            X, S, U, dU = _rollout_sens(k, self.x, self.config)
            self._cache = (X, S, U, dU)
            self._cache_k = k.copy()
        return self._cache

    def fun(self, k: np.ndarray) -> tuple[float, np.ndarray]:
        X, S, U, dU = self._eval(k)
        Q, R = self.config.Q, self.config.R
        Xs, Ss = X[1:], S[1:]
        J = np.einsum("ij,jk,ik->", Xs, Q, Xs) + np.einsum("ij,jk,ik->", U, R, U)
        g = 2.0 * (np.einsum("ja,ab,jbi->i", Xs, Q, Ss) + np.einsum("ja,ab,jbi->i", U, R, dU))
        return float(J) * self.scale, g * self.scale

    def _w_fun(self, k: np.ndarray) -> np.ndarray:
        _, _, U, _ = self._eval(k)
        w = U[:, 1] / self.config.w_max
        return np.concatenate([1.0 - w, 1.0 + w])

    def _w_jac(self, k: np.ndarray) -> np.ndarray:
        _, _, _, dU = self._eval(k)
        dw = dU[:, 1, :] / self.config.w_max
        return np.vstack([-dw, dw])

    def polish(self, k0: np.ndarray, maxiter: int = 100) -> tuple[np.ndarray, int, bool]:
        res = minimize(
            self.fun,
            k0,
            jac=True,
            method="SLSQP",
            bounds=self.bounds,
            constraints=self.constraints,
            options={"maxiter": maxiter, "ftol": 1e-12},
        )
        k = np.asarray(res.x, dtype=float)
        return k, int(res.nit), bool(res.success)


def _project_box(k: np.ndarray, config: MPCConfig, kr_hi: float) -> np.ndarray:
    """Clip tiny bound violations left by the local solver."""
    eps, km = config.eps, config.k_max
    kr = min(max(k[0], eps), kr_hi)
    ka = min(max(k[1], kr + eps), km)
    kb = min(max(k[2], -km), -eps)
    return np.array([kr, ka, kb])


def _start(x: np.ndarray, config: MPCConfig):
    """Common setup: input-constraint feasibility, k_rho upper bound."""
    inputs = config.input_constraints
    kr_hi = kr_upper_bound(x, config, input_constraints=inputs)
    if inputs and kr_hi < config.eps:
        return False, kr_upper_bound(x, config, input_constraints=False), True
    return inputs, kr_hi, False


def _zero_result(x: np.ndarray, config: MPCConfig, warm: np.ndarray | None, t0: float) -> GainResult:
    k = warm if warm is not None else np.array(config.default_gains)
    return GainResult(k.copy(), 0.0, "zero_state", 0, time.perf_counter() - t0, x.copy())


def _warm_gains(warm_start: object) -> np.ndarray | None:
    if warm_start is None:
        return None
    k = warm_start.gains if isinstance(warm_start, GainResult) else warm_start
    k = np.asarray(k, dtype=float)
    if k.shape != (3,):
        raise ValueError(f"warm_start must be a GainResult or 3 gains, got shape {k.shape}")
    return k if np.all(np.isfinite(k)) else None


def solve_exact_grid(
    x: object,
    config: MPCConfig,
    warm_start: object = None,
    *,
    grid: Sequence[int] = _GRID_SIZE,
    n_polish: int = 5,
) -> GainResult:
    """Globally optimal gains over the feasible set of SPEC §5, pure NumPy/SciPy.

    The reference implementation of the exact solver (``solver="grid"``) and its fallback
    when numba is not installed; :func:`solve_exact_fast` does the same kind of search
    compiled, with a finer grid, exact minima on the face ``k_alpha = k_max`` and a Newton
    polish. The feasible set is searched on a log-spaced grid in ``(k_rho, k_alpha - k_rho,
    -k_beta)`` that spans the whole gain box (vectorised; the speed constraints are an
    exact bound on ``k_rho``, see :func:`kr_upper_bound`), and the best discrete local
    minima of the grid plus the warm start are polished with SLSQP using the exact
    gradient. The best feasible polished point wins; if every polish fails the best grid
    point is returned (status ``"grid"``).

    Parameters
    ----------
    x : array_like, shape (3,)
        ``[rho, alpha, beta]`` with ``rho >= 0``.
    config : MPCConfig
    warm_start : GainResult or array_like, shape (3,), optional
        The previous step's result or gains: polished as an extra candidate.
    grid : sequence of 3 int
        Grid points per axis.
    n_polish : int
        Number of grid minima to polish.

    Returns
    -------
    GainResult
    """
    t0 = time.perf_counter()
    x = _check_x(x)
    warm = _warm_gains(warm_start)
    if not np.any(x):
        return _zero_result(x, config, warm, t0)
    inputs, kr_hi, relaxed = _start(x, config)
    K3, keep = _grid(kr_hi, config, grid)
    K = K3.reshape(-1, 3)
    J, ok = _batch(K, x, config, inputs)
    J = np.where(ok & keep.ravel(), J, np.inf)
    if not np.isfinite(J).any():
        # Only the omega bounds can empty the grid; the smallest gains satisfy them unless
        # the angles are huge or w_max tiny. Drop them rather than emit nothing.
        inputs, relaxed = False, True
        J, _ = _batch(K, x, config, False)
        J = np.where(keep.ravel(), J, np.inf)
    order = _grid_minima(J.reshape(keep.shape), max(1, n_polish))
    candidates = [K[i] for i in order]
    if warm is not None and is_feasible(warm, x, config, input_constraints=inputs):
        candidates.append(warm)
    prob = _Problem(x, config, inputs, kr_hi)
    best_k, best_J = K[order[0]].copy(), float(J[order[0]])
    status, iters = "grid", 0
    for k0 in candidates:
        k, nit, _ = prob.polish(np.array(k0, dtype=float))
        iters += nit
        k = _project_box(k, config, kr_hi)
        if not is_feasible(k, x, config, input_constraints=inputs, tol=1e-9):
            continue
        Jk = cost(k, x, config)
        if Jk <= best_J:
            best_k, best_J, status = k, Jk, "optimal"
    if relaxed:
        status = "relaxed"
    return GainResult(best_k, best_J, status, iters, time.perf_counter() - t0, x.copy(), {"backend": "grid"})


# --------------------------------------------------------------------------------------
# Fast exact solver: compiled kernels (numba), variables z = (k_rho, d = k_alpha - k_rho, m = -k_beta)
#
# In z the stability margins and the gain box are simple bounds except k_alpha <= k_max
# (k_rho + d <= k_max); |omega_0| <= omega_max is linear, |omega_j| <= omega_max (j >= 1)
# and Jury's conditions are the only nonlinear constraints. Constraint ids used by the
# local solver: 0 k_rho >= eps, 1 k_rho <= k_rho_max, 2 d >= eps, 3 m >= eps, 4 m <= k_max,
# 5 k_rho + d <= k_max, 6/7 omega_0 (with input constraints), then omega_j (+, -) for
# j = 1..N-1, then Jury 2 and 3 (with schur). All are written c(z) >= 0, the omega ones
# divided by omega_max.
#
# Parameter vector p = (T, eps, k_max, omega_max, k_rho_max, q00, q01, q02, q11, q12, q22,
#                      r00, r01, r11, inputs, schur, N).
# --------------------------------------------------------------------------------------
@_njit
def _k_eval(z0, z1, z2, x, p, g, H, u, du, d2u):
    """J, gradient, Hessian in z = (k_rho, d, m) and u_j with derivatives (recursion)."""
    T = p[0]
    N = int(p[16])
    q00, q01, q02, q11, q12, q22 = p[5], p[6], p[7], p[8], p[9], p[10]
    r00, r01, r11 = p[11], p[12], p[13]
    kr, d, m = z0, z1, z2
    s = np.empty(3)
    s[0], s[1], s[2] = x[0], x[1], x[2]
    S = np.zeros((3, 3))
    S2 = np.zeros((3, 3, 3))
    Sn = np.empty((3, 3))
    S2n = np.empty((3, 3, 3))
    Qm = np.empty((3, 3))
    Qm[0, 0], Qm[0, 1], Qm[0, 2] = q00, q01, q02
    Qm[1, 0], Qm[1, 1], Qm[1, 2] = q01, q11, q12
    Qm[2, 0], Qm[2, 1], Qm[2, 2] = q02, q12, q22
    J = 0.0
    for a in range(3):
        g[a] = 0.0
        for b in range(3):
            H[a, b] = 0.0
    c1 = 1.0 - T * kr
    a22 = 1.0 - T * d
    a23 = T * m
    a32 = -T * kr
    uv = np.empty(2)
    duv = np.empty((2, 3))
    d2uv = np.empty((2, 3, 3))
    for j in range(N):
        r, al, be = s[0], s[1], s[2]
        # inputs at step j
        uv[0] = kr * r
        uv[1] = (kr + d) * al - m * be
        for v in range(3):
            duv[0, v] = kr * S[0, v]
            duv[1, v] = (kr + d) * S[1, v] - m * S[2, v]
        duv[0, 0] += r
        duv[1, 0] += al
        duv[1, 1] += al
        duv[1, 2] -= be
        for v in range(3):
            for w_ in range(3):
                t0 = kr * S2[0, v, w_]
                t1 = (kr + d) * S2[1, v, w_] - m * S2[2, v, w_]
                if w_ == 0:
                    t0 += S[0, v]
                    t1 += S[1, v]
                if v == 0:
                    t0 += S[0, w_]
                    t1 += S[1, w_]
                if w_ == 1:
                    t1 += S[1, v]
                if v == 1:
                    t1 += S[1, w_]
                if w_ == 2:
                    t1 -= S[2, v]
                if v == 2:
                    t1 -= S[2, w_]
                d2uv[0, v, w_] = t0
                d2uv[1, v, w_] = t1
        u[j] = uv[1]
        for v in range(3):
            du[j, v] = duv[1, v]
            for w_ in range(3):
                d2u[j, v, w_] = d2uv[1, v, w_]
        # input cost
        R00, R01, R11 = r00, r01, r11
        J += R00 * uv[0] * uv[0] + 2.0 * R01 * uv[0] * uv[1] + R11 * uv[1] * uv[1]
        for v in range(3):
            g[v] += 2.0 * (R00 * uv[0] * duv[0, v] + R01 * (uv[0] * duv[1, v] + uv[1] * duv[0, v]) + R11 * uv[1] * duv[1, v])
            for w_ in range(v, 3):
                hv = R00 * (duv[0, v] * duv[0, w_] + uv[0] * d2uv[0, v, w_])
                hv += R01 * (duv[0, v] * duv[1, w_] + duv[1, v] * duv[0, w_] + uv[0] * d2uv[1, v, w_] + uv[1] * d2uv[0, v, w_])
                hv += R11 * (duv[1, v] * duv[1, w_] + uv[1] * d2uv[1, v, w_])
                H[v, w_] += 2.0 * hv
        # state update
        nr = c1 * r
        na = a22 * al + a23 * be
        nb = a32 * al + be
        for v in range(3):
            Sn[0, v] = c1 * S[0, v]
            Sn[1, v] = a22 * S[1, v] + a23 * S[2, v]
            Sn[2, v] = a32 * S[1, v] + S[2, v]
        Sn[0, 0] -= T * r
        Sn[1, 1] -= T * al
        Sn[1, 2] += T * be
        Sn[2, 0] -= T * al
        for v in range(3):
            for w_ in range(3):
                t0 = c1 * S2[0, v, w_]
                t1 = a22 * S2[1, v, w_] + a23 * S2[2, v, w_]
                t2 = a32 * S2[1, v, w_] + S2[2, v, w_]
                if w_ == 0:
                    t0 -= T * S[0, v]
                    t2 -= T * S[1, v]
                if v == 0:
                    t0 -= T * S[0, w_]
                    t2 -= T * S[1, w_]
                if w_ == 1:
                    t1 -= T * S[1, v]
                if v == 1:
                    t1 -= T * S[1, w_]
                if w_ == 2:
                    t1 += T * S[2, v]
                if v == 2:
                    t1 += T * S[2, w_]
                S2n[0, v, w_] = t0
                S2n[1, v, w_] = t1
                S2n[2, v, w_] = t2
        s[0], s[1], s[2] = nr, na, nb
        for a in range(3):
            for v in range(3):
                S[a, v] = Sn[a, v]
                for w_ in range(3):
                    S2[a, v, w_] = S2n[a, v, w_]
        # state cost
        for a in range(3):
            for b in range(3):
                qab = Qm[a, b]
                if qab == 0.0:
                    continue
                J += qab * s[a] * s[b]
                for v in range(3):
                    g[v] += 2.0 * qab * s[a] * S[b, v]
                    for w_ in range(v, 3):
                        H[v, w_] += 2.0 * qab * (S[a, v] * S[b, w_] + s[a] * S2[b, v, w_])
    H[1, 0] = H[0, 1]
    H[2, 0] = H[0, 2]
    H[2, 1] = H[1, 2]
    return J


@_njit
def _k_cost(z0, z1, z2, x, p):
    """J and max |u_j| (scalar recursion)."""
    T = p[0]
    N = int(p[16])
    kr, ka, kb = z0, z0 + z1, -z2
    r, a, b = x[0], x[1], x[2]
    c1 = 1.0 - kr * T
    a22 = 1.0 - T * z1
    a23 = T * z2
    a32 = -T * kr
    J = 0.0
    wm = 0.0
    for _ in range(N):
        v = kr * r
        w = ka * a + kb * b
        J += p[11] * v * v + 2.0 * p[12] * v * w + p[13] * w * w
        if abs(w) > wm:
            wm = abs(w)
        r, a, b = c1 * r, a22 * a + a23 * b, a32 * a + b
        J += p[5] * r * r + p[8] * a * a + p[10] * b * b + 2.0 * (p[6] * r * a + p[7] * r * b + p[9] * a * b)
    return J, wm


@_njit
def _k_grid(x, p, kr, Dd, m, out):
    """Cost on the grid (kr_i, d_ij, m_l); inf where a constraint not built in is violated.

    The innermost loops run over m so that they vectorise."""
    T, km, w = p[0], p[2], p[3]
    N = int(p[16])
    inputs = p[14] > 0.5
    schur = p[15] > 0.5
    eps = p[1]
    wl = w * (1.0 + 1e-12)
    q00, q01, q02, q11, q12, q22 = p[5], p[6], p[7], p[8], p[9], p[10]
    r00, r01, r11 = p[11], p[12], p[13]
    n1, n2 = Dd.shape
    n3 = m.shape[0]
    a = np.empty(n3)
    b = np.empty(n3)
    J = np.empty(n3)
    bad = np.empty(n3)
    rs = np.empty(N + 1)
    for i in range(n1):
        k0 = kr[i]
        c1 = 1.0 - k0 * T
        a32 = -T * k0
        rs[0] = x[0]
        for j in range(N):
            rs[j + 1] = c1 * rs[j]
        for jj in range(n2):
            dd = Dd[i, jj]
            if k0 + dd > km * (1.0 + 1e-12):
                for l in range(n3):
                    out[i, jj, l] = np.inf
                continue
            a22 = 1.0 - T * dd
            ka = k0 + dd
            for l in range(n3):
                a[l] = x[1]
                b[l] = x[2]
                J[l] = 0.0
                bad[l] = 0.0
            for j in range(N):
                r = rs[j]
                v = k0 * r
                rn = rs[j + 1]
                cj = r00 * v * v + q00 * rn * rn
                for l in range(n3):
                    al = a[l]
                    be = b[l]
                    ww = ka * al - m[l] * be
                    bad[l] = max(bad[l], abs(ww))
                    an = a22 * al + T * m[l] * be
                    bn = a32 * al + be
                    J[l] += cj + 2.0 * r01 * v * ww + r11 * ww * ww + q11 * an * an + q22 * bn * bn + 2.0 * (
                        q01 * rn * an + q02 * rn * bn + q12 * an * bn)
                    a[l] = an
                    b[l] = bn
            for l in range(n3):
                ok = (not inputs) or bad[l] <= wl
                if schur:
                    mm = m[l]
                    if T * dd - T * T * k0 * mm < eps * T or 4.0 - 2.0 * T * dd + T * T * k0 * mm < eps * T:
                        ok = False
                out[i, jj, l] = J[l] if ok else np.inf


@_njit
def _k_minima(J, limit):
    """Flat indices of the best discrete local minima (6-neighbourhood), best first."""
    n1, n2, n3 = J.shape
    cand = np.empty(n1 * n2 * n3, dtype=np.int64)
    vals = np.empty(n1 * n2 * n3)
    nc = 0
    best = -1
    bestv = np.inf
    for i in range(n1):
        for j in range(n2):
            for l in range(n3):
                v = J[i, j, l]
                if not v < np.inf:
                    continue
                if v < bestv:
                    bestv, best = v, (i * n2 + j) * n3 + l
                if i > 0 and J[i - 1, j, l] < v:
                    continue
                if i < n1 - 1 and J[i + 1, j, l] < v:
                    continue
                if j > 0 and J[i, j - 1, l] < v:
                    continue
                if j < n2 - 1 and J[i, j + 1, l] < v:
                    continue
                if l > 0 and J[i, j, l - 1] < v:
                    continue
                if l < n3 - 1 and J[i, j, l + 1] < v:
                    continue
                cand[nc] = (i * n2 + j) * n3 + l
                vals[nc] = v
                nc += 1
    if nc == 0:
        out = np.empty(1 if best >= 0 else 0, dtype=np.int64)
        if best >= 0:
            out[0] = best
        return out
    order = np.argsort(vals[:nc])
    k = min(limit, nc)
    out = np.empty(k, dtype=np.int64)
    for q in range(k):
        out[q] = cand[order[q]]
    return out


@_njit
def _cons(z, u, x, p, A, bl, c):
    """All constraint values (linear first, then omega_j (j >= 1, +/-), then Schur)."""
    nl = A.shape[0]
    for i in range(nl):
        c[i] = A[i, 0] * z[0] + A[i, 1] * z[1] + A[i, 2] * z[2] + bl[i]
    k = nl
    N = int(p[16])
    if p[14] > 0.5:
        iw = 1.0 / p[3]
        for j in range(1, N):
            c[k] = 1.0 - u[j] * iw
            c[k + 1] = 1.0 + u[j] * iw
            k += 2
    if p[15] > 0.5:
        T = p[0]
        mm = p[1] * T
        c[k] = T * z[1] - T * T * z[0] * z[2] - mm
        c[k + 1] = 4.0 - 2.0 * T * z[1] + T * T * z[0] * z[2] - mm


@_njit
def _cgrad(i, z, du, p, A, out):
    nl = A.shape[0]
    if i < nl:
        out[0], out[1], out[2] = A[i, 0], A[i, 1], A[i, 2]
        return
    N = int(p[16])
    nw = 2 * (N - 1) if p[14] > 0.5 else 0
    q = i - nl
    T = p[0]
    if q < nw:
        j = 1 + q // 2
        sg = 1.0 if q % 2 == 0 else -1.0
        cf = -sg / p[3]
        out[0], out[1], out[2] = cf * du[j, 0], cf * du[j, 1], cf * du[j, 2]
    elif q == nw:
        out[0], out[1], out[2] = -T * T * z[2], T, -T * T * z[0]
    else:
        out[0], out[1], out[2] = T * T * z[2], -2.0 * T, T * T * z[0]


@_njit
def _chess_add(i, lam, d2u, p, nl, HL):
    """HL -= lam * Hessian of constraint i (nonlinear only)."""
    N = int(p[16])
    nw = 2 * (N - 1) if p[14] > 0.5 else 0
    q = i - nl
    if q < nw:
        j = 1 + q // 2
        sg = 1.0 if q % 2 == 0 else -1.0
        cf = -sg / p[3]
        for a in range(3):
            for b in range(3):
                HL[a, b] -= lam * cf * d2u[j, a, b]
    else:
        T2 = p[0] * p[0] * (-1.0 if q == nw else 1.0)
        HL[0, 2] -= lam * T2
        HL[2, 0] -= lam * T2


@_njit
def _cval_at(i, z, x, p, nl):
    N = int(p[16])
    nw = 2 * (N - 1) if p[14] > 0.5 else 0
    q = i - nl
    T = p[0]
    if q >= nw:
        mm = p[1] * T
        if q == nw:
            return T * z[1] - T * T * z[0] * z[2] - mm
        return 4.0 - 2.0 * T * z[1] + T * T * z[0] * z[2] - mm
    j = 1 + q // 2
    sg = 1.0 if q % 2 == 0 else -1.0
    kr, ka, kb = z[0], z[0] + z[1], -z[2]
    a, b = x[1], x[2]
    a22, a23, a32 = 1.0 - T * z[1], T * z[2], -T * kr
    for _ in range(j):
        a, b = a22 * a + a23 * b, a32 * a + b
    return 1.0 - sg * (ka * a + kb * b) / p[3]


@_njit
def _gs(A, k, Y, L, Z):
    """Gram-Schmidt on the first k rows of A -> orthonormal Y (rank rows), lower-tri L, kept
    flags, complement basis Z. Returns (rank, nz, keptmask as int bits)."""
    rank = 0
    kept = 0
    for i in range(k):
        v0, v1, v2 = A[i, 0], A[i, 1], A[i, 2]
        na = math.sqrt(v0 * v0 + v1 * v1 + v2 * v2)
        for q in range(rank):
            cc = v0 * Y[q, 0] + v1 * Y[q, 1] + v2 * Y[q, 2]
            L[rank, q] = cc
            v0 -= cc * Y[q, 0]
            v1 -= cc * Y[q, 1]
            v2 -= cc * Y[q, 2]
        nr = math.sqrt(v0 * v0 + v1 * v1 + v2 * v2)
        if nr <= 1e-10 * max(na, 1e-300):
            continue
        Y[rank, 0], Y[rank, 1], Y[rank, 2] = v0 / nr, v1 / nr, v2 / nr
        L[rank, rank] = nr
        for q in range(rank + 1, 3):
            L[rank, q] = 0.0
        kept |= 1 << i
        rank += 1
    nz = 0
    for e in range(3):
        if rank + nz == 3:
            break
        v = np.zeros(3)
        v[e] = 1.0
        for q in range(rank):
            cc = v[0] * Y[q, 0] + v[1] * Y[q, 1] + v[2] * Y[q, 2]
            v[0] -= cc * Y[q, 0]
            v[1] -= cc * Y[q, 1]
            v[2] -= cc * Y[q, 2]
        for q in range(nz):
            cc = v[0] * Z[q, 0] + v[1] * Z[q, 1] + v[2] * Z[q, 2]
            v[0] -= cc * Z[q, 0]
            v[1] -= cc * Z[q, 1]
            v[2] -= cc * Z[q, 2]
        nr = math.sqrt(v[0] * v[0] + v[1] * v[1] + v[2] * v[2])
        if nr > 0.5:
            Z[nz, 0], Z[nz, 1], Z[nz, 2] = v[0] / nr, v[1] / nr, v[2] / nr
            nz += 1
    return rank, nz, kept


@_njit
def _modnewton(Hz, gz, n, pz):
    """pz = -|Hz|^{-1} gz (eigenvalues made positive). Returns True if Hz was PD."""
    if n == 0:
        return True
    if n == 1:
        h = Hz[0, 0]
        pz[0] = -gz[0] / h if h > 0.0 else -gz[0] / max(abs(h), 1e-300)
        return h > 0.0
    if n == 2:
        a, b, c = Hz[0, 0], Hz[0, 1], Hz[1, 1]
        det = a * c - b * b
        if a > 0.0 and det > 1e-14 * (a * c + b * b):
            pz[0] = -(c * gz[0] - b * gz[1]) / det
            pz[1] = -(a * gz[1] - b * gz[0]) / det
            return True
        # closed-form eigen-decomposition of the symmetric 2x2 matrix
        tr = 0.5 * (a + c)
        rad = math.sqrt(0.25 * (a - c) * (a - c) + b * b)
        l1, l2 = tr - rad, tr + rad
        if abs(b) > 1e-300:
            v1x, v1y = b, l1 - a
        elif a <= c:
            v1x, v1y = 1.0, 0.0
        else:
            v1x, v1y = 0.0, 1.0
        nv = math.sqrt(v1x * v1x + v1y * v1y)
        v1x, v1y = v1x / nv, v1y / nv
        v2x, v2y = -v1y, v1x
        top = max(abs(l1), abs(l2), 1e-300)
        m1 = max(abs(l1), 1e-8 * top)
        m2 = max(abs(l2), 1e-8 * top)
        t1 = (v1x * gz[0] + v1y * gz[1]) / m1
        t2 = (v2x * gz[0] + v2y * gz[1]) / m2
        pz[0] = -(v1x * t1 + v2x * t2)
        pz[1] = -(v1y * t1 + v2y * t2)
        return False
    # n == 3: Cholesky when positive definite, else an eigen-decomposition
    a00 = Hz[0, 0]
    if a00 > 0.0:
        l00 = math.sqrt(a00)
        l10 = Hz[1, 0] / l00
        l20 = Hz[2, 0] / l00
        s11 = Hz[1, 1] - l10 * l10
        if s11 > 1e-14 * abs(Hz[1, 1]) and s11 > 0.0:
            l11 = math.sqrt(s11)
            l21 = (Hz[2, 1] - l20 * l10) / l11
            s22 = Hz[2, 2] - l20 * l20 - l21 * l21
            if s22 > 1e-14 * abs(Hz[2, 2]) and s22 > 0.0:
                l22 = math.sqrt(s22)
                y0 = -gz[0] / l00
                y1 = (-gz[1] - l10 * y0) / l11
                y2 = (-gz[2] - l20 * y0 - l21 * y1) / l22
                pz[2] = y2 / l22
                pz[1] = (y1 - l21 * pz[2]) / l11
                pz[0] = (y0 - l10 * pz[1] - l20 * pz[2]) / l00
                return True
    M = Hz[:n, :n].copy()
    lam, V = np.linalg.eigh(M)
    top = max(np.max(np.abs(lam)), 1e-300)
    for a in range(n):
        pz[a] = 0.0
    for q in range(n):
        lq = max(abs(lam[q]), 1e-8 * top)
        t = 0.0
        for a in range(n):
            t += V[a, q] * gz[a]
        for a in range(n):
            pz[a] -= V[a, q] * t / lq
    return False


@_njit
def _k_solve(z0, hint, x, p, A, bl, maxit, found, nfound):
    """Primal active-set Newton from z0 (hint: constraint ids to move onto first).

    Stops early, returning J = inf, when an iterate comes within 1e-4 (relative) of one of
    the ``nfound`` local minima already found (rows of ``found``): it is the same basin.
    Returns (z, J, W (padded with -1), ok, iterations)."""
    T, eps, km = p[0], p[1], p[2]
    kr_hi = p[4]
    N = int(p[16])
    nl = A.shape[0]
    nw = 2 * (N - 1) if p[14] > 0.5 else 0
    nc = nl + nw + (2 if p[15] > 0.5 else 0)
    q = p[5] * x[0] * x[0] + p[8] * x[1] * x[1] + p[10] * x[2] * x[2] + 2.0 * (p[6] * x[0] * x[1] + p[7] * x[0] * x[2] + p[9] * x[1] * x[2])
    xx = x[0] * x[0] + x[1] * x[1] + x[2] * x[2]
    sc = 1.0 / (q if q > 1e-300 else max(xx, 1e-300))
    g = np.empty(3)
    H = np.empty((3, 3))
    u = np.empty(N)
    du = np.empty((N, 3))
    d2u = np.empty((N, 3, 3))
    gt = np.empty(3)
    Ht = np.empty((3, 3))
    ut = np.empty(N)
    dut = np.empty((N, 3))
    d2ut = np.empty((N, 3, 3))
    c = np.empty(nc)
    ct = np.empty(nc)
    z = np.empty(3)
    zt = np.empty(3)
    Wout = -np.ones(3, dtype=np.int64)
    z[0], z[1], z[2] = z0[0], z0[1], z0[2]
    # move onto the hinted bounds when that stays feasible
    if hint.shape[0] > 0:
        zt[0], zt[1], zt[2] = z[0], z[1], z[2]
        has5 = False
        for h in hint:
            if h == 0:
                zt[0] = eps
            elif h == 1:
                zt[0] = kr_hi
            elif h == 2:
                zt[1] = eps
            elif h == 3:
                zt[2] = eps
            elif h == 4:
                zt[2] = km
            elif h == 5:
                has5 = True
        if has5:
            zt[1] = km - zt[0]
        zt[1] = min(max(zt[1], eps), km - zt[0])
        f = _k_eval(zt[0], zt[1], zt[2], x, p, g, H, u, du, d2u) * sc
        _cons(zt, u, x, p, A, bl, c)
        if np.min(c) >= -1e-10:
            z[0], z[1], z[2] = zt[0], zt[1], zt[2]
        else:
            f = _k_eval(z[0], z[1], z[2], x, p, g, H, u, du, d2u) * sc
            _cons(z, u, x, p, A, bl, c)
    else:
        f = _k_eval(z[0], z[1], z[2], x, p, g, H, u, du, d2u) * sc
        _cons(z, u, x, p, A, bl, c)
    if np.min(c) < -1e-7:
        return z, np.inf, Wout, False, 0
    for a in range(3):
        g[a] *= sc
        for b in range(3):
            H[a, b] *= sc
    W = np.empty(8, dtype=np.int64)
    nW = 0
    for i in range(nc):
        if c[i] <= 1e-10 and nW < 8:
            W[nW] = i
            nW += 1
    drops = np.zeros(nc, dtype=np.int64)
    Aw = np.empty((8, 3))
    Y = np.zeros((3, 3))
    L = np.zeros((3, 3))
    Z = np.zeros((3, 3))
    lam = np.zeros(3)
    HL = np.empty((3, 3))
    Hz = np.empty((3, 3))
    gz = np.empty(3)
    pz = np.empty(3)
    p_ = np.empty(3)
    tmp = np.empty(3)
    for it in range(maxit):
        # nonlinear constraints well inside are not active
        k = 0
        for q_ in range(nW):
            i = W[q_]
            if i < nl or c[i] <= 1e-6:
                W[k] = i
                k += 1
        nW = k
        for q_ in range(nW):
            _cgrad(W[q_], z, du, p, A, tmp)
            Aw[q_, 0], Aw[q_, 1], Aw[q_, 2] = tmp[0], tmp[1], tmp[2]
        rank, nz, kept = _gs(Aw, nW, Y, L, Z)
        if rank < nW:
            k = 0
            for q_ in range(nW):
                if kept & (1 << q_):
                    W[k] = W[q_]
                    Aw[k, 0], Aw[k, 1], Aw[k, 2] = Aw[q_, 0], Aw[q_, 1], Aw[q_, 2]
                    k += 1
            nW = k
        kk = nW
        # multipliers: Y g = L^T lam
        for r in range(kk - 1, -1, -1):
            s_ = Y[r, 0] * g[0] + Y[r, 1] * g[1] + Y[r, 2] * g[2]
            for q_ in range(r + 1, kk):
                s_ -= L[q_, r] * lam[q_]
            lam[r] = s_ / L[r, r]
        gn = max(abs(g[0]), abs(g[1]), abs(g[2]), 1e-300)
        if kk > 0 and it > 0:
            worst, wq = 0.0, -1
            for q_ in range(kk):
                an = math.sqrt(Aw[q_, 0] ** 2 + Aw[q_, 1] ** 2 + Aw[q_, 2] ** 2)
                v = lam[q_] * an / gn
                if v < worst:
                    worst, wq = v, q_
            if worst < -1e-3 and drops[W[wq]] < 3:
                drops[W[wq]] += 1
                for q_ in range(wq, nW - 1):
                    W[q_] = W[q_ + 1]
                nW -= 1
                continue
        for a in range(3):
            for b in range(3):
                HL[a, b] = H[a, b]
        for q_ in range(kk):
            if W[q_] >= nl and lam[q_] > 0.0:
                _chess_add(W[q_], lam[q_], d2u, p, nl, HL)
        # range-space step: L yv = -c_W, p = Y^T yv
        py0 = py1 = py2 = 0.0
        cwmax = 0.0
        for r in range(kk):
            s_ = -c[W[r]]
            if abs(c[W[r]]) > cwmax:
                cwmax = abs(c[W[r]])
            for q_ in range(r):
                s_ -= L[r, q_] * tmp[q_]
            tmp[r] = s_ / L[r, r]
        for r in range(kk):
            py0 += tmp[r] * Y[r, 0]
            py1 += tmp[r] * Y[r, 1]
            py2 += tmp[r] * Y[r, 2]
        gy0 = g[0] + HL[0, 0] * py0 + HL[0, 1] * py1 + HL[0, 2] * py2
        gy1 = g[1] + HL[1, 0] * py0 + HL[1, 1] * py1 + HL[1, 2] * py2
        gy2 = g[2] + HL[2, 0] * py0 + HL[2, 1] * py1 + HL[2, 2] * py2
        for a in range(nz):
            gz[a] = Z[a, 0] * gy0 + Z[a, 1] * gy1 + Z[a, 2] * gy2
            for b in range(nz):
                s_ = 0.0
                for e1 in range(3):
                    for e2 in range(3):
                        s_ += Z[a, e1] * HL[e1, e2] * Z[b, e2]
                Hz[a, b] = s_
        pd = _modnewton(Hz, gz, nz, pz)
        p_[0], p_[1], p_[2] = py0, py1, py2
        for a in range(nz):
            p_[0] += pz[a] * Z[a, 0]
            p_[1] += pz[a] * Z[a, 1]
            p_[2] += pz[a] * Z[a, 2]
        gp = g[0] * p_[0] + g[1] * p_[1] + g[2] * p_[2]
        pHp = 0.0
        for a in range(3):
            for b in range(3):
                pHp += p_[a] * HL[a, b] * p_[b]
        pred = -(gp + 0.5 * pHp)
        small = max(abs(p_[0]) / (1.0 + abs(z[0])), abs(p_[1]) / (1.0 + abs(z[1])), abs(p_[2]) / (1.0 + abs(z[2]))) <= 1e-13
        if small or (pd and abs(pred) <= 1e-13 * (1.0 + abs(f)) and cwmax <= 1e-10):
            if kk > 0:
                worst, wq = 0.0, -1
                for q_ in range(kk):
                    an = math.sqrt(Aw[q_, 0] ** 2 + Aw[q_, 1] ** 2 + Aw[q_, 2] ** 2)
                    v = lam[q_] * an / gn
                    if v < worst:
                        worst, wq = v, q_
                if worst < -1e-8:
                    for q_ in range(wq, nW - 1):
                        W[q_] = W[q_ + 1]
                    nW -= 1
                    continue
            for q_ in range(min(nW, 3)):
                Wout[q_] = W[q_]
            return z, f / sc, Wout, True, it
        # ratio test (linear constraints)
        amax, block = 1.0, -1
        pn = abs(p_[0]) + abs(p_[1]) + abs(p_[2])
        for i in range(nl):
            inW = False
            for q_ in range(nW):
                if W[q_] == i:
                    inW = True
            if inW:
                continue
            ap = A[i, 0] * p_[0] + A[i, 1] * p_[1] + A[i, 2] * p_[2]
            if ap < -1e-15 * (abs(A[i, 0]) + abs(A[i, 1]) + abs(A[i, 2])) * pn:
                t = max(c[i], 0.0) / -ap
                if t < amax:
                    amax, block = t, i
        if amax <= 0.0 and block >= 0:
            if nW >= 3:
                for q_ in range(min(nW, 3)):
                    Wout[q_] = W[q_]
                return z, f / sc, Wout, False, it
            Aw[nW, 0], Aw[nW, 1], Aw[nW, 2] = A[block, 0], A[block, 1], A[block, 2]
            r2, nz2, kept2 = _gs(Aw, nW + 1, Y, L, Z)
            if r2 <= nW:
                for q_ in range(min(nW, 3)):
                    Wout[q_] = W[q_]
                return z, f / sc, Wout, False, it
            W[nW] = block
            nW += 1
            continue
        alpha = amax
        accepted = False
        ft = np.inf
        for ls in range(40):
            zt[0], zt[1], zt[2] = z[0] + alpha * p_[0], z[1] + alpha * p_[1], z[2] + alpha * p_[2]
            if alpha == amax and block >= 0:
                if block == 0:
                    zt[0] = eps
                elif block == 1:
                    zt[0] = kr_hi
                elif block == 2:
                    zt[1] = eps
                elif block == 3:
                    zt[2] = eps
                elif block == 4:
                    zt[2] = km
            ft = _k_eval(zt[0], zt[1], zt[2], x, p, gt, Ht, ut, dut, d2ut) * sc
            _cons(zt, ut, x, p, A, bl, ct)
            nb = -1
            cmin = 0.0
            for i in range(nl, nc):
                inW = False
                for q_ in range(nW):
                    if W[q_] == i:
                        inW = True
                if not inW and ct[i] < -1e-10 and ct[i] < cmin:
                    cmin, nb = ct[i], i
            if nb >= 0:
                lo, hi_, clo, chi = 0.0, alpha, c[nb], ct[nb]
                side = 0
                for _b in range(60):
                    mid = (lo * chi - hi_ * clo) / (chi - clo)
                    if not (lo < mid < hi_):
                        mid = 0.5 * (lo + hi_)
                    tmp[0], tmp[1], tmp[2] = z[0] + mid * p_[0], z[1] + mid * p_[1], z[2] + mid * p_[2]
                    cm = _cval_at(nb, tmp, x, p, nl)
                    if cm >= 0.0:
                        lo, clo = mid, cm
                        if side == 1:
                            chi *= 0.5
                        side = 1
                        if cm <= 1e-11:
                            break
                    else:
                        hi_, chi = mid, cm
                        if side == -1:
                            clo *= 0.5
                        side = -1
                    if hi_ - lo <= 1e-15 * hi_:
                        break
                alpha = lo
                amax, block = lo, nb
                if lo <= 0.0:
                    break
                continue
            if ft <= f + 1e-4 * alpha * min(gp, 0.0) + 1e-15 * abs(f) or (gp > 0.0 and ls == 0 and kk > 0):
                accepted = True
                break
            alpha *= 0.5
            block = -1
            amax = -1.0
            if alpha * max(abs(p_[0]), abs(p_[1]), abs(p_[2])) < 1e-15:
                break
        if not accepted:
            if block >= 0 and alpha <= 0.0 and nW < 8:
                dup = False
                for q_ in range(nW):
                    if W[q_] == block:
                        dup = True
                if not dup:
                    W[nW] = block
                    nW += 1
                    continue
            for q_ in range(min(nW, 3)):
                Wout[q_] = W[q_]
            return z, f / sc, Wout, it > 0, it
        z[0], z[1], z[2] = zt[0], zt[1], zt[2]
        f = ft
        for a in range(3):
            g[a] = gt[a] * sc
            for b in range(3):
                H[a, b] = Ht[a, b] * sc
        for j in range(N):
            u[j] = ut[j]
            for a in range(3):
                du[j, a] = dut[j, a]
                for b in range(3):
                    d2u[j, a, b] = d2ut[j, a, b]
        for i in range(nc):
            c[i] = ct[i]
        for q_ in range(nfound):
            if (abs(z[0] - found[q_, 0]) <= 1e-4 * (1e-3 + abs(found[q_, 0]))
                    and abs(z[1] - found[q_, 1]) <= 1e-4 * (1e-3 + abs(found[q_, 1]))
                    and abs(z[2] - found[q_, 2]) <= 1e-4 * (1e-3 + abs(found[q_, 2]))):
                return z, np.inf, Wout, False, it + 1
        if block >= 0 and alpha == amax and nW < 8:
            dup = False
            for q_ in range(nW):
                if W[q_] == block:
                    dup = True
            if not dup:
                W[nW] = block
                nW += 1
    for q_ in range(min(nW, 3)):
        Wout[q_] = W[q_]
    return z, f / sc, Wout, False, maxit


@_njit
def _k_edge(x, p, kr, d):
    """Local minima over m of J on the edge (k_rho = kr, d fixed), from the roots of dJ/dm.

    J restricted to the edge is a polynomial of degree 2N in m; its coefficients are
    built exactly by the recursion on polynomials in m."""
    T = p[0]
    N = int(p[16])
    eps, km, w = p[1], p[2], p[3]
    nd = 2 * N + 2
    al = np.zeros(nd)
    be = np.zeros(nd)
    al[0], be[0] = x[1], x[2]
    r = x[0]
    a22 = 1.0 - T * d
    a32 = -T * kr
    ka = kr + d
    Jc = np.zeros(nd)
    U = np.zeros((N, nd))
    u = np.zeros(nd)
    nal = np.zeros(nd)
    nbe = np.zeros(nd)
    for j in range(N):
        v = kr * r
        for i in range(nd):
            u[i] = ka * al[i] - (be[i - 1] if i > 0 else 0.0)
            U[j, i] = u[i]
        Jc[0] += p[11] * v * v
        for i in range(nd):
            Jc[i] += 2.0 * p[12] * v * u[i]
        for i in range(nd):
            if u[i] != 0.0:
                for k in range(nd - i):
                    Jc[i + k] += p[13] * u[i] * u[k]
        for i in range(nd):
            nal[i] = a22 * al[i] + (T * be[i - 1] if i > 0 else 0.0)
            nbe[i] = a32 * al[i] + be[i]
        r = (1.0 - T * kr) * r
        for i in range(nd):
            al[i], be[i] = nal[i], nbe[i]
        Jc[0] += p[5] * r * r
        for i in range(nd):
            Jc[i] += 2.0 * r * (p[6] * al[i] + p[7] * be[i])
        for i in range(nd):
            for k in range(nd - i):
                Jc[i + k] += p[8] * al[i] * al[k] + p[10] * be[i] * be[k] + 2.0 * p[9] * al[i] * be[k]
    # derivative coefficients (low -> high), trimmed
    dJ = np.zeros(nd - 1)
    top = -1
    for i in range(1, nd):
        dJ[i - 1] = i * Jc[i]
        if dJ[i - 1] != 0.0:
            top = i - 1
    out = np.empty(0)
    if top < 1:
        return out
    c = np.empty(top + 1)
    for i in range(top + 1):
        c[i] = dJ[top - i]
    rts = np.roots(c.astype(np.complex128))
    res = np.empty(rts.shape[0])
    nr = 0
    wl = w * (1.0 + 1e-12)
    for q in range(rts.shape[0]):
        rr = rts[q].real
        if abs(rts[q].imag) > 1e-9 * max(1.0, abs(rr)) or not (eps < rr < km):
            continue
        d2 = 0.0
        pw = 1.0
        for i in range(1, top + 1):
            d2 += i * dJ[i] * pw
            pw *= rr
        if d2 <= 0.0:
            continue
        if p[14] > 0.5:
            ok = True
            for j in range(N):
                val = 0.0
                pw = 1.0
                for i in range(nd):
                    val += U[j, i] * pw
                    pw *= rr
                if abs(val) > wl:
                    ok = False
                    break
            if not ok:
                continue
        res[nr] = rr
        nr += 1
    return res[:nr]


@_njit
def _k_feasible_cost(z, x, p):
    """Project z into the gain box and return (J, feasible) with the exact recursion."""
    eps, km, hi = p[1], p[2], p[4]
    z[0] = min(max(z[0], eps), hi)
    z[2] = min(max(z[2], eps), km)
    z[1] = min(max(z[1], eps), km - z[0])
    J, wm = _k_cost(z[0], z[1], z[2], x, p)
    tol = 1e-9 * max(1.0, km * 1e-2)
    ok = True
    if p[14] > 0.5 and wm > p[3] + tol:
        ok = False
    if p[15] > 0.5:
        T = p[0]
        mm = eps * T
        if T * z[1] - T * T * z[0] * z[2] - mm < -tol or 4.0 - 2.0 * T * z[1] + T * T * z[0] * z[2] - mm < -tol:
            ok = False
    return J, ok


@_njit
def _k_global(x, p, A, bl, n1, n2, n3, npol, nedge, wz, maxit):
    """Grid search, edge roots and local polish; see :func:`solve_exact`.

    Returns (z (3,), J, status (0 grid, 1 polished, -1 empty grid), iterations, candidates)."""
    eps, km, hi = p[1], p[2], p[4]
    if hi > eps * (1.0 + 1e-9) and n1 > 1:
        kr = np.empty(n1)
        lr = math.log(hi / eps)
        for i in range(n1):
            kr[i] = eps * math.exp(lr * i / (n1 - 1))
        kr[n1 - 1] = hi
    else:
        kr = np.full(1, eps)
    m1 = kr.shape[0]
    Dd = np.empty((m1, n2))
    for i in range(m1):
        dh = max(km - kr[i], eps)
        ld = math.log(dh / eps)
        for j in range(n2):
            Dd[i, j] = eps * math.exp(ld * j / (n2 - 1)) if n2 > 1 else eps
        Dd[i, n2 - 1] = dh
    m = np.empty(n3)
    lm = math.log(km / eps)
    for l in range(n3):
        m[l] = eps * math.exp(lm * l / (n3 - 1)) if n3 > 1 else eps
    m[n3 - 1] = km
    Jg = np.empty((m1, n2, n3))
    _k_grid(x, p, kr, Dd, m, Jg)
    idx = _k_minima(Jg, npol)
    best = np.empty(3)
    if idx.shape[0] == 0:
        return best, np.inf, -1, 0, 0
    i0 = idx[0] // (n2 * n3)
    j0 = (idx[0] // n3) % n2
    l0 = idx[0] % n3
    best[0], best[1], best[2] = kr[i0], Dd[i0, j0], m[l0]
    bestJ = Jg[i0, j0, l0]
    status = 0
    iters = 0
    ncand = 0
    nohint = np.empty(0, dtype=np.int64)
    hint_hi = np.array([1, 5], dtype=np.int64)
    hint_face = np.array([5], dtype=np.int64)
    # Exact minima over m on the lines (k_rho = kr_i, k_alpha = k_max) of the face
    # k_alpha = k_max, where the narrow valley k_alpha -> inf, k_beta ~ -c k_alpha ends;
    # the best few (by cost) become candidates.
    ne = 0
    ekr = np.empty(64)
    em = np.empty(64)
    eJ = np.empty(64)
    for i in range(m1 + 1):
        kri = hi if i == m1 else kr[i]
        if i < m1 and kri >= hi:
            continue
        if km - kri <= eps:
            continue
        roots = _k_edge(x, p, kri, km - kri)
        for q in range(roots.shape[0]):
            if ne < 64:
                Jq, wq = _k_cost(kri, km - kri, roots[q], x, p)
                ekr[ne], em[ne], eJ[ne] = kri, roots[q], Jq
                ne += 1
    order = np.argsort(eJ[:ne])
    nbest = min(ne, nedge)
    has_warm = wz[0] == wz[0]
    nstart = idx.shape[0] + nbest + (1 if has_warm else 0)
    z0 = np.empty(3)
    found = np.empty((nstart, 3))
    nfound = 0
    for q in range(nstart):
        hint = nohint
        if has_warm and q == 0:
            z0[0], z0[1], z0[2] = wz[0], wz[1], wz[2]
        else:
            qq = q - (1 if has_warm else 0)
            if qq < idx.shape[0]:
                ii = idx[qq] // (n2 * n3)
                jj = (idx[qq] // n3) % n2
                ll = idx[qq] % n3
                z0[0], z0[1], z0[2] = kr[ii], Dd[ii, jj], m[ll]
            else:
                e = order[qq - idx.shape[0]]
                z0[0], z0[1], z0[2] = ekr[e], km - ekr[e], em[e]
                hint = hint_hi if ekr[e] == hi else hint_face
        z, J, W, ok, it = _k_solve(z0, hint, x, p, A, bl, maxit, found, nfound)
        iters += it
        ncand += 1
        if not J < np.inf:
            continue
        if ok and nfound < found.shape[0]:
            found[nfound, 0], found[nfound, 1], found[nfound, 2] = z[0], z[1], z[2]
            nfound += 1
        Jk, feas = _k_feasible_cost(z, x, p)
        if feas and (Jk <= bestJ or (status == 0 and Jk <= bestJ + 1e-13 * abs(bestJ))):
            best[0], best[1], best[2] = z[0], z[1], z[2]
            bestJ = Jk
            status = 1
    return best, bestJ, status, iters, ncand


_FAST_GRID = (12, 24, 24)
_FAST_N_POLISH = 8
_FAST_N_EDGE = 3
_FAST_MAXIT = 30
_fast_ready = False
_fast_failed = False


def _fast_params(x: np.ndarray, config: MPCConfig, inputs: bool, kr_hi: float):
    Q, R = config.Q, config.R
    p = np.array(
        [config.T, config.eps, config.k_max, config.w_max, kr_hi, Q[0, 0], Q[0, 1], Q[0, 2], Q[1, 1], Q[1, 2],
         Q[2, 2], R[0, 0], R[0, 1], R[1, 1], 1.0 if inputs else 0.0, 1.0 if config.schur else 0.0, float(config.N)]
    )
    eps, km = config.eps, config.k_max
    rows = [[1.0, 0.0, 0.0], [-1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0], [0.0, 0.0, -1.0], [-1.0, -1.0, 0.0]]
    b = [-eps, kr_hi, -eps, -eps, km, km]
    if inputs:
        al, be = float(x[1]) / config.w_max, float(x[2]) / config.w_max
        rows += [[-al, -al, be], [al, al, -be]]
        b += [1.0, 1.0]
    return p, np.array(rows), np.array(b)


def _fast_warmup() -> bool:
    """Compile (or load from numba's cache) the kernels once, silencing compiler warnings.

    Returns False (and the grid method is used from then on) if compilation fails."""
    global _fast_ready, _fast_failed
    if _fast_ready or _fast_failed:
        return _fast_ready
    cfg = MPCConfig()
    x = np.array([1.0, 0.3, -0.4])
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            for inputs in (True, False):
                p, A, b = _fast_params(x, cfg, inputs, 0.5)
                _k_global(x, p, A, b, 4, 5, 5, 2, 2, np.array([0.5, 2.0, 0.5]), 5)
                _k_global(x, p, A, b, 4, 5, 5, 2, 2, np.full(3, np.nan), 5)
    except Exception:  # noqa: BLE001 - a numba/llvmlite problem must not break the solver
        _fast_failed = True
        return False
    _fast_ready = True
    return True


def solve_exact_fast(
    x: object,
    config: MPCConfig,
    warm_start: object = None,
    *,
    grid: Sequence[int] = _FAST_GRID,
    n_polish: int = _FAST_N_POLISH,
    n_edge: int = _FAST_N_EDGE,
    maxit: int = _FAST_MAXIT,
) -> GainResult:
    """Globally optimal gains, compiled search (requires numba; see :func:`solve_exact`).

    Parameters
    ----------
    x : array_like, shape (3,)
    config : MPCConfig
    warm_start : GainResult or array_like, shape (3,), optional
        Polished as an extra candidate (after projection into the gain box).
    grid : sequence of 3 int
        Grid points in (k_rho, k_alpha - k_rho, -k_beta), log-spaced as in
        :func:`solve_exact_grid`.
    n_polish : int
        Number of discrete grid minima polished.
    n_edge : int
        Number of minima on the face ``k_alpha = k_max`` (the best by cost, found exactly
        along the lines ``k_rho = const`` of the grid) polished.
    maxit : int
        Iteration budget of each local solve.
    """
    t0 = time.perf_counter()
    if not (_fast_ready or _fast_warmup()):
        raise RuntimeError("solve_exact_fast needs a working numba; use solve_exact_grid")
    x = _check_x(x)
    warm = _warm_gains(warm_start)
    if not (x[0] != 0.0 or x[1] != 0.0 or x[2] != 0.0):
        return _zero_result(x, config, warm, t0)
    inputs, kr_hi, relaxed = _start(x, config)
    eps, km = config.eps, config.k_max
    if warm is not None:
        kr = min(max(float(warm[0]), eps), kr_hi)
        wz = np.array([kr, min(max(float(warm[1]) - kr, eps), km - kr), min(max(-float(warm[2]), eps), km)])
    else:
        wz = np.full(3, np.nan)
    n1, n2, n3 = (int(v) for v in grid)
    p, A, b = _fast_params(x, config, inputs, kr_hi)
    z, J, st, iters, ncand = _k_global(x, p, A, b, n1, n2, n3, max(1, int(n_polish)), int(n_edge), wz, int(maxit))
    if st < 0 and inputs:
        # Only the omega bounds can empty the grid (huge angles or a tiny omega_max):
        # drop them rather than emit nothing, as solve_exact_grid does.
        inputs, relaxed = False, True
        p, A, b = _fast_params(x, config, False, kr_hi)
        z, J, st, iters, ncand = _k_global(x, p, A, b, n1, n2, n3, max(1, int(n_polish)), int(n_edge), wz, int(maxit))
    if st < 0 or not math.isfinite(J):
        return solve_exact_grid(x, config, warm_start)
    k = np.array([z[0], min(z[0] + z[1], km), -z[2]])
    status = "relaxed" if relaxed else ("optimal" if st == 1 else "grid")
    info = {"backend": "numba", "candidates": int(ncand)}
    return GainResult(k, float(J), status, int(iters), time.perf_counter() - t0, x.copy(), info)


def solve_exact(
    x: object,
    config: MPCConfig,
    warm_start: object = None,
    **kwargs,
) -> GainResult:
    """Globally optimal gains over the feasible set of SPEC §5.

    The feasible set is searched on a log-spaced grid in ``(k_rho, k_alpha - k_rho,
    -k_beta)`` that spans the whole gain box (the speed constraints are an exact bound on
    ``k_rho``, see :func:`kr_upper_bound`) and the best discrete local minima of the grid
    plus the warm start are polished locally; the best feasible result wins (status
    ``"optimal"``; ``"grid"`` if every polish failed and the best grid point is returned).

    With numba installed this is :func:`solve_exact_fast`: compiled, a finer grid, a
    primal active-set Newton method with exact second derivatives as the polish, and as
    extra candidates the exact minima of ``J`` along the lines ``k_rho = const`` of the
    face ``k_alpha = k_max`` (roots of a polynomial in ``k_beta``): there the long valley
    ``k_alpha -> inf, k_beta ~ -c k_alpha`` ends, and it is far too narrow across (about
    1e-3 in ``k_beta``) for any grid. About 0.1-0.3 ms per solve. Otherwise
    :func:`solve_exact_grid` (SLSQP polish, about 5-10 ms), which misses that valley on
    about a quarter of the closed-loop states of ``ring64`` (by up to 4e-4 relative).

    Parameters
    ----------
    x : array_like, shape (3,)
        ``[rho, alpha, beta]`` with ``rho >= 0``.
    config : MPCConfig
    warm_start : GainResult or array_like, shape (3,), optional
        The previous step's result or gains: polished as an extra candidate.
    **kwargs
        ``grid`` (3 int) and ``n_polish`` (int), passed to the implementation
        (:func:`solve_exact_fast` also takes ``n_edge`` and ``maxit``).

    Returns
    -------
    GainResult
    """
    if HAVE_NUMBA and (_fast_ready or _fast_warmup()):
        return solve_exact_fast(x, config, warm_start, **kwargs)
    return solve_exact_grid(x, config, warm_start, **kwargs)


_REF_STARTS = np.array(
    [[0.5, 2.0, -0.5], [0.01, 1.0, -0.1], [1.0, 10.0, -5.0], [0.1, 0.5, -2.0], [2.0, 30.0, -20.0]]
)


def solve_reference(x: object, config: MPCConfig, warm_start: object = None) -> GainResult:
    """Straightforward reference: SLSQP from a few fixed starts and the warm start.

    Local only; kept to cross-check the exact solver in tests and benchmarks.
    """
    t0 = time.perf_counter()
    x = _check_x(x)
    warm = _warm_gains(warm_start)
    if not np.any(x):
        return _zero_result(x, config, warm, t0)
    inputs, kr_hi, relaxed = _start(x, config)
    prob = _Problem(x, config, inputs, kr_hi)
    starts = [_project_box(s, config, kr_hi) for s in _REF_STARTS]
    if warm is not None:
        starts.insert(0, _project_box(warm, config, kr_hi))
    best_k, best_J, iters = None, math.inf, 0
    for s in starts:
        k, nit, _ = prob.polish(s)
        iters += nit
        k = _project_box(k, config, kr_hi)
        if is_feasible(k, x, config, input_constraints=inputs, tol=1e-9):
            Jk = cost(k, x, config)
            if Jk < best_J:
                best_k, best_J = k, Jk
    if best_k is None:
        return GainResult(np.array(config.default_gains), math.nan, "failed", iters, time.perf_counter() - t0, x.copy())
    return GainResult(best_k, best_J, "relaxed" if relaxed else "optimal", iters, time.perf_counter() - t0, x.copy())


def solve_gains(x: object, config: MPCConfig, warm_start: object = None, *, solver: str = "exact", **kwargs) -> GainResult:
    """Solve the gain problem of SPEC §5 at state ``x = [rho, alpha, beta]``.

    Parameters
    ----------
    x : array_like, shape (3,)
        Current polar error, ``rho >= 0``.
    config : MPCConfig
    warm_start : GainResult or array_like, shape (3,), optional
        Previous result (or gains) to start from.
    solver : {"exact", "grid", "qp", "reference"}
        ``"exact"``: global optimum (:func:`solve_exact`, compiled when numba is
        installed); ``"grid"``: the same search in pure NumPy/SciPy
        (:func:`solve_exact_grid`, slower; a reference); ``"qp"``: the convexified
        CVXPY/Clarabel variant (:mod:`polarmpc_core.qp`); ``"reference"``: plain multi-start
        SLSQP (:func:`solve_reference`).
    **kwargs
        Passed to the chosen solver.

    Returns
    -------
    GainResult
    """
    if solver == "exact":
        return solve_exact(x, config, warm_start, **kwargs)
    if solver == "grid":
        return solve_exact_grid(x, config, warm_start, **kwargs)
    if solver == "qp":
        from .qp import solve_qp

        return solve_qp(x, config, warm_start, **kwargs)
    if solver == "reference":
        return solve_reference(x, config, warm_start)
    raise ValueError(f"solver must be one of {', '.join(SOLVERS)}, got {solver!r}")
