"""Controllers: the paper's polar MPC and the constant-gain baseline, with SPEC §7's rules.

Both share one interface: :meth:`reset` and :meth:`step` ``(pose, target) -> Command``.
:meth:`feedback` re-evaluates the same law at another pose with the gains and mode of a
command, which the simulator uses for continuous-time feedback (paper eq. 35).

Near-target rules (SPEC §7), a small state machine:

* ``"mpc"``: drive with ``v = s k_rho rho``, ``omega = k_alpha alpha + k_beta beta``.
  Goes to ``"stop"`` when ``rho < rho_stop`` and ``|theta'| < theta_stop``, else to
  ``"rotate"`` when ``rho < rho_rot``.
* ``"rotate"``: ``v = 0``, ``omega = sat(-k_theta theta')``. Goes to ``"stop"`` when
  ``|theta'| < theta_stop``; back to ``"mpc"`` when ``rho > 2 rho_rot``.
* ``"stop"``: ``v = omega = 0``. Re-engages only when ``rho > 2 rho_stop`` or
  ``|theta'| > 2 theta_stop``.

While the robot stands still (``"rotate"`` and ``"stop"``), its position cannot change, so
the measured positions of the last :data:`HOLD_WINDOW` samples are averaged (and, in
``"stop"``, the headings too) before the rules are applied. Without this, 2 mm of
measurement noise pushes the measured ``rho`` over ``2 rho_rot`` every few seconds and the
MPC re-engages on a bearing that is pure noise (measured: heading excursions of 0.5 rad
and runs that end outside the convergence region).

Safe fallback (SPEC §7): when the gain solver raises, reports failure, returns something
that is not a :class:`GainResult` with three real gains, returns non-finite gains or gains
that break the stability constraints or the gain box, or (with ``solve_timeout``) returns
after its time budget, the step
uses the previous step's gains, else ``config.default_gains``, else stops; every such
step increments :attr:`fallbacks` and its ``Command.status`` starts with ``"fallback"``.
Whatever happens, the returned ``v`` and ``omega`` are finite and within the limits.
"""

from __future__ import annotations

import abc
import math
import time
from collections import deque
from dataclasses import dataclass, field
from typing import Callable, Literal, Protocol

import numpy as np

from .config import MPCConfig
from .gains import GainResult, is_feasible, solve_gains
from .kinematics import as_pose
from .polar import FORWARD, PolarError, _polar

__all__ = ["Command", "Controller", "PolarMPC", "ConstantGain", "NearTargetMode", "make_controller"]

NearTargetMode = Literal["mpc", "rotate", "stop"]
#: Samples averaged while the robot stands still (see the module docstring).
HOLD_WINDOW = 16
SolveFn = Callable[[np.ndarray, MPCConfig, object], GainResult]


@dataclass(frozen=True)
class Command:
    """One control step's output.

    Attributes
    ----------
    v, w : float
        Saturated linear (m/s) and angular (rad/s) velocity.
    gains : numpy.ndarray, shape (3,)
        ``(k_rho, k_alpha, k_beta)`` held until the next step.
    case : int
        +1 forward (case A), -1 backward (case B).
    mode : {"mpc", "rotate", "stop"}
        Which branch of the near-target rules produced the command.
    status : str
        Solver status (``"optimal"``, ``"relaxed"``, ...), ``"constant"``, ``"rotate"``,
        ``"stopped"``, or ``"fallback: <reason>"``.
    solve_time : float
        Seconds spent in the gain solver (0 when none ran).
    iterations : int
        Solver iterations of this step.
    fallback : bool
        True when this step used the safe fallback.
    error : PolarError
        The polar error the command was computed from.
    """

    v: float
    w: float
    gains: np.ndarray
    case: int
    mode: NearTargetMode
    status: str
    solve_time: float = 0.0
    iterations: int = 0
    fallback: bool = False
    error: PolarError | None = field(default=None, repr=False)


class Controller(Protocol):
    """What the simulator, the evaluator and the app need from a controller."""

    config: MPCConfig
    name: str
    fallbacks: int

    def reset(self) -> None: ...

    def step(self, pose: object, target: object) -> Command: ...

    def feedback(
        self, pose: tuple[float, float, float], target: tuple[float, float, float], cmd: Command, case: int
    ) -> tuple[float, float]: ...


def _sat(u: float, limit: float) -> float:
    return limit if u > limit else (-limit if u < -limit else u)


class _PolarController(abc.ABC):
    """Shared near-target state machine, saturation and fallback."""

    name = "polar"

    def __init__(self, config: MPCConfig | None = None) -> None:
        if config is None:
            config = MPCConfig()
        if not isinstance(config, MPCConfig):
            raise ValueError(f"config must be an MPCConfig, got {type(config).__name__}")
        self.config = config
        self.reset()

    def reset(self) -> None:
        """Forget the previous gains, case, near-target mode and fallback count."""
        self._mode: NearTargetMode = "mpc"
        self._case: int | None = None
        self._gains: np.ndarray | None = None
        self._last: GainResult | None = None
        self._hold_xy: deque[tuple[float, float]] | None = None
        self._hold_th: deque[tuple[float, float]] | None = None
        self.fallbacks = 0

    def _estimate(self, p: tuple[float, float, float]) -> tuple[float, float, float]:
        """The pose the rules see: ``p``, or a window mean while the robot stands still."""
        if self._hold_xy is None:
            return p
        self._hold_xy.append((p[0], p[1]))
        n = len(self._hold_xy)
        x = sum(q[0] for q in self._hold_xy) / n
        y = sum(q[1] for q in self._hold_xy) / n
        th = p[2]
        if self._hold_th is not None:
            self._hold_th.append((math.cos(p[2]), math.sin(p[2])))
            c = sum(q[0] for q in self._hold_th)
            s = sum(q[1] for q in self._hold_th)
            # Keep the measurement's winding so that heading stays continuous.
            th = p[2] + math.atan2(math.sin(math.atan2(s, c) - p[2]), math.cos(math.atan2(s, c) - p[2]))
        return (x, y, th)

    def _update_hold(self, p: tuple[float, float, float], prev_mode: NearTargetMode) -> None:
        if self._mode == "mpc":
            self._hold_xy = self._hold_th = None
            return
        if self._hold_xy is None:
            self._hold_xy = deque([(p[0], p[1])], maxlen=HOLD_WINDOW)
        if self._mode == "stop":
            if prev_mode != "stop" or self._hold_th is None:
                self._hold_th = deque([(math.cos(p[2]), math.sin(p[2]))], maxlen=HOLD_WINDOW)
        else:
            self._hold_th = None

    # -- the law ----------------------------------------------------------------------------
    def _next_mode(self, rho: float, theta_p: float) -> NearTargetMode:
        c = self.config
        mode, th = self._mode, abs(theta_p)
        if mode == "stop":
            if rho <= 2.0 * c.rho_stop and th <= 2.0 * c.theta_stop:
                return "stop"
            mode = "rotate" if rho <= 2.0 * c.rho_rot else "mpc"
        if mode == "rotate":
            if rho > 2.0 * c.rho_rot:
                mode = "mpc"
            else:
                return "stop" if th < c.theta_stop else "rotate"
        if rho < c.rho_stop and th < c.theta_stop:
            return "stop"
        return "rotate" if rho < c.rho_rot else "mpc"

    def feedback(
        self, pose: tuple[float, float, float], target: tuple[float, float, float], cmd: Command, case: int
    ) -> tuple[float, float]:
        """The law of ``cmd`` (its gains and mode) evaluated at another pose, saturated.

        Parameters
        ----------
        pose, target : tuple of float
            ``(x, y, theta)``.
        cmd : Command
            The command of the current sampling interval.
        case : int
            Latched forward/backward case (+1/-1).
        """
        c = self.config
        if cmd.mode == "stop":
            return 0.0, 0.0
        rho, alpha, beta, theta_p, s = _polar(*pose, *target, case, None, 0.0)
        if cmd.mode == "rotate":
            return 0.0, _sat(-c.effective_k_theta * theta_p, c.w_max)
        kr, ka, kb = cmd.gains
        return _sat(s * kr * rho, c.v_max), _sat(ka * alpha + kb * beta, c.w_max)

    def step(self, pose: object, target: object) -> Command:
        """Compute the command for the measured ``pose`` towards ``target``.

        Raises
        ------
        ValueError
            If ``pose`` or ``target`` is not three finite numbers.
        """
        p = as_pose(pose, "pose")
        t = as_pose(target, "target")
        c = self.config
        est = self._estimate(p)
        e = PolarError(*_polar(*est, *t, None, self._case, c.switch_hysteresis))
        self._case = e.case
        prev_mode, self._mode = self._mode, self._next_mode(e.rho, e.theta_p)
        self._update_hold(p, prev_mode)
        if self._mode == "mpc" and est is not p:
            e = PolarError(*_polar(*p, *t, None, self._case, c.switch_hysteresis))
        gains = self._gains if self._gains is not None else np.array(c.default_gains)
        if self._mode == "stop":
            return Command(0.0, 0.0, gains, e.case, "stop", "stopped", error=e)
        if self._mode == "rotate":
            w = _sat(-c.effective_k_theta * e.theta_p, c.w_max)
            return Command(0.0, w, gains, e.case, "rotate", "rotate", error=e)
        return self._drive(e)

    @abc.abstractmethod
    def _drive(self, e: PolarError) -> Command:
        """The command of the ``"mpc"`` branch."""


class PolarMPC(_PolarController):
    """The paper's method: gains re-optimised every sample (eq. 26-27), SPEC §7 rules.

    Parameters
    ----------
    config : MPCConfig, optional
        Defaults to the paper's values.
    solver : {"exact", "qp", "reference"}
        Gain solver (see :func:`~polarmpc_core.solve_gains`).
    solve_fn : callable, optional
        ``solve_fn(x, config, warm_start) -> GainResult`` replacing the built-in solver
        (used for failure injection).
    solve_timeout : float, optional
        Time budget of one gain solve in seconds, in (0, 3600]. A solve that takes longer
        is treated as a failure: its gains are discarded and the step falls back (previous
        gains, else default gains, else stop) and is counted. The budget is checked after
        the solve returns; a running solve is not interrupted. None (default): no budget.
    **solver_options
        Passed to the solver.
    """

    def __init__(
        self,
        config: MPCConfig | None = None,
        solver: str = "exact",
        *,
        solve_fn: SolveFn | None = None,
        solve_timeout: float | None = None,
        **solver_options: object,
    ) -> None:
        from .gains import SOLVERS

        if not isinstance(solver, str) or solver not in SOLVERS:
            raise ValueError(f"solver must be one of {', '.join(SOLVERS)}, got {solver!r}")
        if solve_timeout is not None:
            ok = not isinstance(solve_timeout, bool) and isinstance(solve_timeout, (int, float, np.integer, np.floating))
            if not (ok and math.isfinite(solve_timeout) and 0.0 < solve_timeout <= 3600.0):
                raise ValueError(f"solve_timeout must be None or a number of seconds in (0, 3600], got {solve_timeout!r}")
            solve_timeout = float(solve_timeout)
        self.solve_timeout: float | None = solve_timeout
        self.solver = solver
        self.name = f"mpc-{solver}" if solve_fn is None else "mpc-custom"
        self._solve_fn = solve_fn
        self._solver_options = solver_options
        super().__init__(config)

    def _solve(self, x: np.ndarray) -> GainResult:
        if self._solve_fn is not None:
            return self._solve_fn(x, self.config, self._last)
        return solve_gains(x, self.config, self._last, solver=self.solver, **self._solver_options)

    def _drive(self, e: PolarError) -> Command:
        c = self.config
        x = np.array([e.rho, e.alpha, e.beta])
        t0 = time.perf_counter()
        reason = ""
        try:
            res = self._solve(x)
        except Exception as exc:  # noqa: BLE001 - any solver failure must fall back
            res, reason = None, f"solver raised {type(exc).__name__}"
        elapsed = time.perf_counter() - t0
        if not reason:  # (a solver returning None is a failure too, not an AssertionError)
            reason = self._check_result(res, x, elapsed)
        if reason or not isinstance(res, GainResult):
            return self._fallback(e, x, reason, elapsed)
        self._last, self._gains = res, np.array(res.gains, dtype=float)
        iters = res.iterations if isinstance(res.iterations, int) else 0
        return self._command(e, self._gains, str(res.status), elapsed, iters, False)

    def _check_result(self, res: object, x: np.ndarray, elapsed: float) -> str:
        """Why ``res`` must not be used ("" when it may)."""
        if not isinstance(res, GainResult):
            return "solver returned no GainResult"
        if self.solve_timeout is not None and elapsed > self.solve_timeout:
            return f"solver took {1e3 * elapsed:.0f} ms, over its {1e3 * self.solve_timeout:g} ms budget"
        try:
            if not res.ok:
                return f"solver status {res.status}"
            k = np.asarray(res.gains)
            if k.dtype.kind not in "iuf" or not is_feasible(k.astype(float), x, self.config, input_constraints=False):
                return "solver returned non-finite or infeasible gains"
        except Exception as exc:  # noqa: BLE001 - a malformed result is a failure, not a crash
            return f"solver returned a malformed result ({type(exc).__name__})"
        return ""

    def _fallback(self, e: PolarError, x: np.ndarray, reason: str, elapsed: float) -> Command:
        self.fallbacks += 1
        c = self.config
        for k in (self._gains, np.array(c.default_gains)):
            if k is not None and is_feasible(k, x, c, input_constraints=False):
                return self._command(e, k, f"fallback: {reason}", elapsed, 0, True)
        return Command(0.0, 0.0, np.array(c.default_gains), e.case, "mpc", f"fallback: {reason}; stop",
                       elapsed, 0, True, e)

    def _command(self, e: PolarError, k: np.ndarray, status: str, elapsed: float, iters: int, fb: bool) -> Command:
        c = self.config
        v = e.case * k[0] * e.rho
        w = k[1] * e.alpha + k[2] * e.beta
        if not (math.isfinite(v) and math.isfinite(w)):
            self.fallbacks += 0 if fb else 1
            return Command(0.0, 0.0, k, e.case, "mpc", "fallback: non-finite command; stop", elapsed, iters, True, e)
        return Command(_sat(v, c.v_max), _sat(w, c.w_max), k, e.case, "mpc", status, elapsed, iters, fb, e)


class ConstantGain(PolarMPC):
    """Siegwart/Astolfi baseline: fixed gains (default ``config.default_gains``), same rules.

    Parameters
    ----------
    config : MPCConfig, optional
    gains : array_like, shape (3,), optional
        ``(k_rho, k_alpha, k_beta)``; must satisfy the stability constraints and the box.
    """

    def __init__(self, config: MPCConfig | None = None, gains: object = None) -> None:
        if config is None:
            config = MPCConfig()
        if not isinstance(config, MPCConfig):
            raise ValueError(f"config must be an MPCConfig, got {type(config).__name__}")
        if gains is not None:
            config = config.replace(default_gains=gains)  # validated (and named) by MPCConfig
        super().__init__(config, solve_fn=self._constant)
        self.name = "constant"

    def _constant(self, x: np.ndarray, config: MPCConfig, warm: object) -> GainResult:
        return GainResult(np.array(config.default_gains), math.nan, "constant", 0, 0.0, x)

    def _drive(self, e: PolarError) -> Command:
        k = np.array(self.config.default_gains)
        self._gains = k
        return self._command(e, k, "constant", 0.0, 0, False)


CONTROLLERS: tuple[str, ...] = ("exact", "qp", "reference", "constant")


def make_controller(name: str, config: MPCConfig | None = None) -> _PolarController:
    """Build a controller by name: ``"exact"``, ``"qp"``, ``"reference"`` or ``"constant"``."""
    if name == "constant":
        return ConstantGain(config)
    if name in ("exact", "qp", "reference"):
        return PolarMPC(config, solver=name)
    raise ValueError(f"solver must be one of {', '.join(CONTROLLERS)}, got {name!r}")
