"""Cartesian nonlinear MPC baseline (SPEC §8): CasADi + IPOPT, multiple shooting.

A textbook point-stabilisation NMPC on the same unicycle, limits and target convention as
the polar MPC, for the benchmarks. It needs CasADi (the ``bench`` extra); the rest of
polarmpc never imports this module, and CasADi is imported only when an :class:`NMPC` is
constructed (without it the constructor raises :class:`CasadiUnavailable`, an
``ImportError`` with an installation hint).

Problem, solved every sample T (``config.T``) in the frame of the target (x along the
target heading, origin at the target, heading error ``theta - theta_r``), so the NLP does not
depend on the target::

    minimise   sum_{k=1..N} w_k [ q_xy (x_k^2 + y_k^2) + 2 q_theta (1 - cos theta_k) ]
               + sum_{k=0..N-1} r_v v_k^2 + r_w omega_k^2            (w_k = 1, w_N = terminal)
    subject to x_0 = measured pose,  x_{k+1} = F(x_k, u_k)           (multiple shooting)
               |v_k| <= v_max, |omega_k| <= w_max

``F`` is the *exact* discretisation of the unicycle under an input held over T
(``dx = v T sinc(omega T / 2) cos(theta + omega T / 2)`` and alike), so the prediction
model is the plant the simulator integrates. The heading error enters through
``1 - cos``: smooth, periodic, no wrapping inside the NLP. The NLP is built once per
(horizon, T, weights, options) and cached per process; the measured pose enters through
the bounds of the fixed first shooting node (IPOPT's ``make_parameter`` treatment), the
limits through the input bounds.

Warm start: the previous solution shifted by one sample (its heading winding adjusted to
the new measurement). A cold start (first step, new target) rolls out the constant-gain
polar law (``config.default_gains``) over the horizon; starting from zero inputs instead
can leave IPOPT on the saddle of a start that faces the target sideways (measured: a run
that never moves).

Failure (IPOPT reports anything but success, raises, or returns non-finite inputs): the
next input of the last successful plan is applied, else the robot stops; each such step
increments :attr:`NMPC.fallbacks` and its ``Command.status`` starts with ``"fallback"``.

The NMPC is a *sampled* controller: :meth:`NMPC.feedback` returns the held input, so in
the simulator's ``continuous`` mode its input is held over T exactly as in ``zoh`` mode.

No near-target rule (SPEC §7) is added: it is not needed for convergence. Measured with
the default weights on the ring benchmark, the closed loop settles with a residual lateral
offset of about 5 mm (inside the 1 cm convergence region of SPEC §9; a quadratic cost
trades a small lateral error against the manoeuvre that would remove it) and then holds
still; reaching it involves a few direction reversals in most runs.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass
from typing import Any, Callable, Mapping

import numpy as np

from .config import MPCConfig
from .controllers import Command
from .kinematics import as_pose, wrap_angle
from .polar import PolarError, _polar

__all__ = ["NMPC", "CasadiUnavailable", "casadi_available", "DEFAULT_WEIGHTS"]

#: Default weights: position, heading (on 2(1 - cos)), speed, turn rate, terminal factor.
DEFAULT_WEIGHTS: dict[str, float] = {"q_xy": 20.0, "q_theta": 1.0, "r_v": 0.01, "r_w": 0.01, "terminal": 50.0}
_SUCCESS = ("Solve_Succeeded", "Solved_To_Acceptable_Level")
_TWO_PI = 2.0 * math.pi
_INSTALL_HINT = "the NMPC baseline needs CasADi (>= 3.6): pip install 'polarmpc[bench]'"


class CasadiUnavailable(ImportError):
    """CasADi is not installed (or fails to import); the message says how to install it."""


def casadi_available() -> bool:
    """True when CasADi can be imported."""
    try:
        _casadi()
    except CasadiUnavailable:
        return False
    return True


def _casadi() -> Any:
    try:
        import casadi
    except Exception as exc:  # noqa: BLE001 - a broken install must give the same clear error
        raise CasadiUnavailable(f"{_INSTALL_HINT} ({type(exc).__name__}: {exc})") from None
    return casadi


# -- the NLP, built once per configuration and cached ------------------------------------
@dataclass(frozen=True)
class _NLP:
    solver: Any  # casadi.Function (nlpsol)
    horizon: int
    n_x: int  # entries of the state block, 3 (N + 1)
    build_time: float


_CACHE: dict[tuple, _NLP] = {}


def _sinc_half(ca: Any, z: Any) -> Any:
    """``sin(z) / z``, smooth at 0 (series below |z| = 1e-3, error < 1e-14)."""
    z2 = z * z
    return ca.if_else(z2 < 1e-6, 1.0 - z2 / 6.0, ca.sin(z) / z)


def _build(horizon: int, T: float, weights: tuple[float, ...], options: tuple[tuple[str, Any], ...]) -> _NLP:
    key = (horizon, T, weights, options)
    nlp = _CACHE.get(key)
    if nlp is not None:
        return nlp
    ca = _casadi()
    t0 = time.perf_counter()
    q_xy, q_th, r_v, r_w, term = weights
    X = ca.SX.sym("X", 3, horizon + 1)
    U = ca.SX.sym("U", 2, horizon)
    J = 0
    defects = []
    for k in range(horizon):
        x, u = X[:, k], U[:, k]
        z = 0.5 * T * u[1]
        s = T * u[0] * _sinc_half(ca, z)
        nxt = ca.vertcat(x[0] + s * ca.cos(x[2] + z), x[1] + s * ca.sin(x[2] + z), x[2] + T * u[1])
        defects.append(X[:, k + 1] - nxt)
        xk = X[:, k + 1]
        wk = term if k == horizon - 1 else 1.0
        J += wk * (q_xy * (xk[0] ** 2 + xk[1] ** 2) + 2.0 * q_th * (1.0 - ca.cos(xk[2])))
        J += r_v * u[0] ** 2 + r_w * u[1] ** 2
    w = ca.vertcat(ca.vec(X), ca.vec(U))
    opts: dict[str, Any] = {
        "expand": True,
        "print_time": False,
        "error_on_fail": False,
        "ipopt.print_level": 0,
        "ipopt.sb": "yes",
        "ipopt.max_iter": 100,
    }
    opts.update({k if k.startswith(("ipopt.", "expand", "print_time", "error_on_fail")) else f"ipopt.{k}": v
                 for k, v in options})
    solver = ca.nlpsol("nmpc", "ipopt", {"x": w, "f": J, "g": ca.vertcat(*defects)}, opts)
    nlp = _NLP(solver, horizon, 3 * (horizon + 1), time.perf_counter() - t0)
    _CACHE[key] = nlp
    return nlp


def _advance_exact(x: float, y: float, th: float, v: float, w: float, T: float) -> tuple[float, float, float]:
    """The unicycle over T under a held input, exactly (same formula as the NLP)."""
    z = 0.5 * T * w
    s = T * v * ((1.0 - z * z / 6.0) if z * z < 1e-6 else math.sin(z) / z)
    return x + s * math.cos(th + z), y + s * math.sin(th + z), th + T * w


def _sat(u: float, limit: float) -> float:
    return limit if u > limit else (-limit if u < -limit else u)


# A solve: (initial guess, lbx, ubx) -> (solution, IPOPT status, success, iterations).
SolveCall = Callable[[np.ndarray, np.ndarray, np.ndarray], tuple[np.ndarray, str, bool, int]]


class NMPC:
    """Cartesian nonlinear MPC (CasADi + IPOPT) with the Controller interface.

    Parameters
    ----------
    config : MPCConfig, optional
        Uses ``T``, ``v_max``, ``w_max`` and ``default_gains`` (cold-start guess); the polar
        MPC's own N, Q, R and near-target rules do not apply.
    horizon : int
        Shooting intervals N, in [1, 200] (default 20: 2 s at T = 0.1).
    q_xy, q_theta, r_v, r_w : float
        Weights on the squared position error, on ``2 (1 - cos)`` of the heading error and
        on the squared inputs (non-negative; r_v, r_w > 0). Defaults :data:`DEFAULT_WEIGHTS`.
    terminal : float
        Factor (>= 1) on the state cost of the last node.
    ipopt_options : mapping, optional
        Extra IPOPT options, e.g. ``{"max_iter": 50, "tol": 1e-8}`` (``ipopt.`` prefix
        optional); IPOPT output is always silenced.

    Raises
    ------
    CasadiUnavailable
        If CasADi cannot be imported.
    ValueError
        For an invalid horizon, weight or configuration.
    """

    #: The command is a sampled input, held over T (see :meth:`feedback`).
    holds_input = True

    def __init__(
        self,
        config: MPCConfig | None = None,
        horizon: int = 20,
        *,
        q_xy: float = DEFAULT_WEIGHTS["q_xy"],
        q_theta: float = DEFAULT_WEIGHTS["q_theta"],
        r_v: float = DEFAULT_WEIGHTS["r_v"],
        r_w: float = DEFAULT_WEIGHTS["r_w"],
        terminal: float = DEFAULT_WEIGHTS["terminal"],
        ipopt_options: Mapping[str, Any] | None = None,
    ) -> None:
        _casadi()  # a clear error without CasADi, even when an equal NLP is cached
        if config is None:
            config = MPCConfig()
        if not isinstance(config, MPCConfig):
            raise ValueError(f"config must be an MPCConfig, got {type(config).__name__}")
        if isinstance(horizon, bool) or not isinstance(horizon, (int, np.integer)) or not 1 <= horizon <= 200:
            raise ValueError(f"horizon must be an integer in [1, 200], got {horizon!r}")
        weights = []
        for name, value, positive in (("q_xy", q_xy, False), ("q_theta", q_theta, False), ("r_v", r_v, True),
                                      ("r_w", r_w, True), ("terminal", terminal, False)):
            ok = not isinstance(value, bool) and isinstance(value, (int, float, np.integer, np.floating))
            v = float(value) if ok else math.nan
            lo_ok = v > 0.0 if positive else (v >= 1.0 if name == "terminal" else v >= 0.0)
            if not (math.isfinite(v) and lo_ok and v <= 1e6):
                rng = "(0, 1e6]" if positive else ("[1, 1e6]" if name == "terminal" else "[0, 1e6]")
                raise ValueError(f"{name} must be a number in {rng}, got {value!r}")
            weights.append(v)
        opts = tuple(sorted((str(k), v) for k, v in dict(ipopt_options or {}).items()))
        self.config = config
        self.horizon = int(horizon)
        self.weights = dict(zip(DEFAULT_WEIGHTS, weights))
        self.name = "nmpc"
        self._nlp = _build(self.horizon, config.T, tuple(weights), opts)
        n_w = self._nlp.n_x + 2 * self.horizon
        self._lbx = np.full(n_w, -np.inf)
        self._ubx = np.full(n_w, np.inf)
        nx = self._nlp.n_x
        self._lbx[nx::2], self._ubx[nx::2] = -config.v_max, config.v_max
        self._lbx[nx + 1::2], self._ubx[nx + 1::2] = -config.w_max, config.w_max
        self.reset()

    @property
    def build_time(self) -> float:
        """Seconds it took to build (and compile) the NLP; shared by equal configurations."""
        return self._nlp.build_time

    def reset(self) -> None:
        """Forget the previous plan and the fallback count."""
        self._plan: np.ndarray | None = None  # last successful solution vector
        self._age = 0  # samples since the plan was computed
        self._target: tuple[float, float, float] | None = None
        self.fallbacks = 0

    # -- the NLP call (an instance attribute so that tests can inject failures) --------------
    def _call(self, guess: np.ndarray, lbx: np.ndarray, ubx: np.ndarray) -> tuple[np.ndarray, str, bool, int]:
        solver = self._nlp.solver
        sol = solver(x0=guess, lbx=lbx, ubx=ubx, lbg=0.0, ubg=0.0)
        stats = solver.stats()
        status = str(stats.get("return_status", "unknown"))
        ok = bool(stats.get("success", False)) or status in _SUCCESS
        return np.asarray(sol["x"], dtype=float).ravel(), status, ok, int(stats.get("iter_count", 0))

    def _local(self, p: tuple[float, float, float], t: tuple[float, float, float]) -> tuple[float, float, float]:
        c, s = math.cos(t[2]), math.sin(t[2])
        dx, dy = p[0] - t[0], p[1] - t[1]
        return c * dx + s * dy, -s * dx + c * dy, wrap_angle(p[2] - t[2])

    def _cold_guess(self, e: tuple[float, float, float]) -> np.ndarray:
        """Roll out the constant-gain polar law (with saturation) over the horizon."""
        c = self.config
        kr, ka, kb = c.default_gains
        N, T = self.horizon, c.T
        X = np.empty((N + 1, 3))
        U = np.empty((N, 2))
        x, y, th = e
        X[0] = e
        for k in range(N):
            rho, al, be, _, case = _polar(x, y, th, 0.0, 0.0, 0.0, None, None, 0.0)
            v = _sat(case * kr * rho, c.v_max)
            w = _sat(ka * al + kb * be, c.w_max)
            x, y, th = _advance_exact(x, y, th, v, w, T)
            X[k + 1] = (x, y, th)
            U[k] = (v, w)
        return np.concatenate([X.ravel(), U.ravel()])

    def _shifted(self, e: tuple[float, float, float], shift: int) -> np.ndarray:
        assert self._plan is not None
        nx, N = self._nlp.n_x, self.horizon
        X = self._plan[:nx].reshape(N + 1, 3)
        U = self._plan[nx:].reshape(N, 2)
        shift = min(shift, N)
        Xw = np.vstack([X[shift:], np.repeat(X[-1:], shift, axis=0)])
        Uw = np.vstack([U[shift:], np.repeat(U[-1:], shift, axis=0)])
        # Same heading winding as the measurement (its heading error is wrapped).
        Xw[:, 2] += _TWO_PI * round((e[2] - Xw[0, 2]) / _TWO_PI)
        Xw[0] = e
        return np.concatenate([Xw.ravel(), Uw.ravel()])

    # -- the Controller interface --------------------------------------------------------------
    def step(self, pose: object, target: object) -> Command:
        """Solve the NLP at the measured ``pose`` and return its first input, saturated.

        Raises
        ------
        ValueError
            If ``pose`` or ``target`` is not three finite numbers.
        """
        p = as_pose(pose, "pose")
        t = as_pose(target, "target")
        c = self.config
        err = PolarError(*_polar(*p, *t, None, None, 0.0))
        e = self._local(p, t)
        if t != self._target:
            self._plan, self._target = None, t
        guess = self._cold_guess(e) if self._plan is None else self._shifted(e, self._age)
        lbx, ubx = self._lbx.copy(), self._ubx.copy()
        lbx[:3] = ubx[:3] = e
        reason, status, iters = "", "", 0
        t0 = time.perf_counter()
        try:
            sol, status, ok, iters = self._call(guess, lbx, ubx)
            nx = self._nlp.n_x
            if not ok:
                reason = f"IPOPT status {status}"
            elif sol.shape != guess.shape or not np.all(np.isfinite(sol[nx:nx + 2])):
                reason = "IPOPT returned a non-finite input"
        except Exception as exc:  # noqa: BLE001 - any solver failure must fall back
            reason = f"IPOPT raised {type(exc).__name__}"
        elapsed = time.perf_counter() - t0
        if reason:
            return self._fallback(err, reason, elapsed, iters)
        self._plan, self._age = sol, 1
        nx = self._nlp.n_x
        return self._command(float(sol[nx]), float(sol[nx + 1]), err, status, elapsed, iters, False)

    def _fallback(self, err: PolarError, reason: str, elapsed: float, iters: int) -> Command:
        self.fallbacks += 1
        if self._plan is not None and self._age < self.horizon:
            j = self._nlp.n_x + 2 * self._age
            self._age += 1
            return self._command(float(self._plan[j]), float(self._plan[j + 1]), err,
                                 f"fallback: {reason}; previous plan", elapsed, iters, True)
        self._plan = None
        return Command(0.0, 0.0, np.zeros(3), 1, "mpc", f"fallback: {reason}; stop", elapsed, iters, True, err)

    def _command(self, v: float, w: float, err: PolarError, status: str, elapsed: float, iters: int,
                 fb: bool) -> Command:
        c = self.config
        if not (math.isfinite(v) and math.isfinite(w)):  # cannot happen after the checks; be safe
            return Command(0.0, 0.0, np.zeros(3), 1, "mpc", "fallback: non-finite input; stop", elapsed, iters, True, err)
        v, w = _sat(v, c.v_max), _sat(w, c.w_max)
        return Command(v, w, np.zeros(3), -1 if v < 0.0 else 1, "mpc", status, elapsed, iters, fb, err)

    def feedback(
        self, pose: tuple[float, float, float], target: tuple[float, float, float], cmd: Command, case: int
    ) -> tuple[float, float]:
        """The held input of ``cmd`` (the NMPC is a sampled controller)."""
        return cmd.v, cmd.w
