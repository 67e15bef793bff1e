"""The per-step gain problem of the paper (eq. 24-34, SPEC §5) and its exact solver.

Decision variable ``K = (k_rho, k_alpha, k_beta)``; state ``x = (rho, alpha, beta)``.
The prediction model is the forward-Euler discretisation ``x_{j+1} = A_d(K) x_j`` of the
linearised closed loop (16) and the cost is

    J(K) = sum_{j=1..N} x_j' Q x_j + u_{j-1}' R u_{j-1},   u_j = Phi(K) x_j.

``J`` is a non-convex polynomial of degree 2N in K and its minimiser usually lies on the
constraint boundary, so the exact solver combines a vectorised search over the whole
feasible set with a local constrained polish of the best candidates (see
:func:`solve_exact`).
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass, field
from typing import Literal, Sequence

import numpy as np
from scipy.optimize import minimize

from .config import MPCConfig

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
    "solve_reference",
]

Solver = Literal["exact", "qp", "reference"]
SOLVERS: tuple[str, ...] = ("exact", "qp", "reference")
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
        Solver-specific figures (e.g. time spent inside the convex solver).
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


def solve_exact(
    x: object,
    config: MPCConfig,
    warm_start: object = None,
    *,
    grid: Sequence[int] = _GRID_SIZE,
    n_polish: int = 5,
) -> GainResult:
    """Globally optimal gains over the feasible set of SPEC §5.

    The feasible set is searched on a log-spaced grid in ``(k_rho, k_alpha - k_rho,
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
    return GainResult(best_k, best_J, status, iters, time.perf_counter() - t0, x.copy())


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
    solver : {"exact", "qp", "reference"}
        ``"exact"``: global optimum (:func:`solve_exact`); ``"qp"``: the convexified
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
    if solver == "qp":
        from .qp import solve_qp

        return solve_qp(x, config, warm_start, **kwargs)
    if solver == "reference":
        return solve_reference(x, config, warm_start)
    raise ValueError(f"solver must be one of {', '.join(SOLVERS)}, got {solver!r}")
