"""Closed-loop simulation (SPEC §8): :class:`Trajectory` and :func:`simulate`."""

from __future__ import annotations

import csv
import io
import json
import math
from dataclasses import dataclass, field
from typing import Any, Literal, Sequence

import numpy as np

from .config import MODES
from .controllers import Command, Controller
from .kinematics import as_pose, rk4_step, wrap_angle
from .polar import _polar

__all__ = ["Trajectory", "simulate", "advance_interval", "CSV_COLUMNS"]

CSV_COLUMNS = (
    "t", "x", "y", "theta", "v", "w", "rho", "alpha", "beta", "theta_p",
    "k_rho", "k_alpha", "k_beta", "case", "mode", "target", "solve_ms", "status",
)

_MAX_STEPS = 2_000_000


@dataclass
class Trajectory:
    """A simulated run, one row per control step plus the final sample.

    All arrays have ``n = len(t)`` rows; row k is the state at ``t[k] = k T`` and the
    command computed there (the last row's command is the one that would be applied next).

    Attributes
    ----------
    t : numpy.ndarray, shape (n,)
        Time in seconds.
    poses : numpy.ndarray, shape (n, 3)
        True robot pose ``(x, y, theta)``; theta is continuous (not wrapped).
    inputs : numpy.ndarray, shape (n, 2)
        Commanded ``(v, omega)`` at the sample instant.
    rho, alpha, beta, theta_p : numpy.ndarray, shape (n,)
        Polar error of the true pose towards the active target.
    gains : numpy.ndarray, shape (n, 3)
        ``(k_rho, k_alpha, k_beta)`` held over each interval.
    case : numpy.ndarray of int, shape (n,)
        +1 forward, -1 backward.
    mode : numpy.ndarray of str, shape (n,)
        ``"mpc"``, ``"rotate"`` or ``"stop"``.
    target_index : numpy.ndarray of int, shape (n,)
        Index of the active target.
    solve_time : numpy.ndarray, shape (n,)
        Seconds in the gain solver per step (0 when none ran).
    status : numpy.ndarray of str, shape (n,)
        ``Command.status`` per step.
    fallback : numpy.ndarray of bool, shape (n,)
    targets : numpy.ndarray, shape (m, 3)
    start : numpy.ndarray, shape (3,)
    T : float
        Sampling time.
    controller : str
        Controller name.
    config : dict
        ``MPCConfig.to_dict()`` of the controller.
    mode_sim : {"continuous", "zoh"}
        How the input was applied.
    """

    t: np.ndarray
    poses: np.ndarray
    inputs: np.ndarray
    rho: np.ndarray
    alpha: np.ndarray
    beta: np.ndarray
    theta_p: np.ndarray
    gains: np.ndarray
    case: np.ndarray
    mode: np.ndarray
    target_index: np.ndarray
    solve_time: np.ndarray
    status: np.ndarray
    fallback: np.ndarray
    targets: np.ndarray
    start: np.ndarray
    T: float
    controller: str
    config: dict = field(default_factory=dict)
    mode_sim: str = "continuous"

    @property
    def fallbacks(self) -> int:
        """Number of control steps that used the safe fallback."""
        return int(np.count_nonzero(self.fallback))

    def __len__(self) -> int:
        return int(self.t.shape[0])

    def rows(self) -> list[list[Any]]:
        """Table rows in the order of :data:`CSV_COLUMNS`."""
        out = []
        for k in range(len(self)):
            out.append([
                float(self.t[k]), *map(float, self.poses[k]), *map(float, self.inputs[k]),
                float(self.rho[k]), float(self.alpha[k]), float(self.beta[k]), float(self.theta_p[k]),
                *map(float, self.gains[k]), int(self.case[k]), str(self.mode[k]),
                int(self.target_index[k]), 1e3 * float(self.solve_time[k]), str(self.status[k]),
            ])
        return out

    def to_csv(self, path: str | None = None) -> str:
        """Write the trajectory as CSV (header :data:`CSV_COLUMNS`); returns the text."""
        buf = io.StringIO()
        w = csv.writer(buf, lineterminator="\n")
        w.writerow(CSV_COLUMNS)
        for row in self.rows():
            w.writerow([f"{v:.9g}" if isinstance(v, float) else v for v in row])
        text = buf.getvalue()
        if path is not None:
            with open(path, "w", encoding="utf-8", newline="") as fh:
                fh.write(text)
        return text

    def to_dict(self) -> dict[str, Any]:
        """JSON-ready dictionary (column lists plus metadata)."""
        cols = {name: [row[i] for row in self.rows()] for i, name in enumerate(CSV_COLUMNS)}
        return {
            "controller": self.controller,
            "mode": self.mode_sim,
            "T": self.T,
            "start": self.start.tolist(),
            "targets": self.targets.tolist(),
            "config": self.config,
            "fallbacks": self.fallbacks,
            "columns": cols,
        }

    def to_json(self, path: str | None = None) -> str:
        """Write :meth:`to_dict` as JSON; returns the text."""
        text = json.dumps(self.to_dict())
        if path is not None:
            with open(path, "w", encoding="utf-8") as fh:
                fh.write(text)
        return text


def _check_targets(targets: object) -> list[tuple[float, float, float]]:
    arr = np.asarray(targets, dtype=object)
    if arr.ndim == 1 and arr.shape[0] == 3 and not isinstance(arr[0], (list, tuple, np.ndarray)):
        return [as_pose(targets, "target")]
    try:
        items = list(targets)  # type: ignore[arg-type]
    except TypeError:
        raise ValueError(f"targets must be a pose or a list of poses, got {targets!r}") from None
    if not items:
        raise ValueError("targets must hold at least one pose")
    return [as_pose(t, f"targets[{i}]") for i, t in enumerate(items)]


def _check_nonneg(name: str, value: float, hi: float) -> float:
    if isinstance(value, (bool, str, bytes)):
        raise ValueError(f"{name} must be a number in [0, {hi:g}], got {value!r}")
    try:
        v = float(value)  # type: ignore[arg-type]
    except OverflowError:
        raise ValueError(f"{name} must be in [0, {hi:g}], got an integer beyond float range") from None
    except (TypeError, ValueError):
        raise ValueError(f"{name} must be a number in [0, {hi:g}], got {value!r}") from None
    if not (math.isfinite(v) and 0.0 <= v <= hi):
        raise ValueError(f"{name} must be in [0, {hi:g}], got {value!r}")
    return v


def _check_int(name: str, value: object, lo: int, hi: int) -> int:
    if isinstance(value, bool) or not isinstance(value, (int, np.integer)) or not lo <= int(value) <= hi:
        raise ValueError(f"{name} must be an integer in [{lo}, {hi}], got {value!r}")
    return int(value)


def simulate(
    controller: Controller,
    start: object,
    targets: object,
    *,
    duration: float = 30.0,
    mode: Literal["continuous", "zoh"] | None = None,
    substeps: int | None = None,
    noise_pos: float = 0.0,
    noise_theta: float = 0.0,
    seed: int | None = None,
    switch_rho: float | None = None,
    switch_theta: float | None = None,
    reset: bool = True,
) -> Trajectory:
    """Simulate the closed loop of ``controller`` on the unicycle (SPEC §8).

    Parameters
    ----------
    controller : Controller
        :class:`~polarmpc_core.PolarMPC`, :class:`~polarmpc_core.ConstantGain` or alike.
    start : array_like, shape (3,)
        Initial pose ``(x, y, theta)``.
    targets : array_like, shape (3,) or (m, 3)
        One target pose or a sequence visited in order (paper Fig. 12).
    duration : float
        Simulated time in seconds, in (0, 1e5]; rounded to whole samples.
    mode : {"continuous", "zoh"}, optional
        ``"continuous"``: feedback evaluated at every RK4 stage with the held gains and
        the case latched per substep; ``"zoh"``: input held over each sample. Defaults to
        ``controller.config.mode``.
    substeps : int, optional
        RK4 substeps per sample, default ``config.substeps``.
    noise_pos, noise_theta : float
        Standard deviation of Gaussian noise on the measured position (m, in [0, 10]) and
        heading (rad, in [0, 3.2]); the true pose is integrated without noise.
    seed : int, optional
        Seed of the noise generator.
    switch_rho, switch_theta : float, optional
        Switch to the next target when the measured ``rho`` and ``|theta'|`` are below
        these; defaults from the configuration.
    reset : bool
        Call ``controller.reset()`` first.

    Returns
    -------
    Trajectory
    """
    cfg = controller.config
    mode = cfg.mode if mode is None else mode
    if mode not in MODES:
        raise ValueError(f"mode must be one of {', '.join(MODES)}, got {mode!r}")
    p = as_pose(start, "start")
    tg = _check_targets(targets)
    dur = _check_nonneg("duration", duration, 1e5)
    n = max(1, int(round(dur / cfg.T)))
    if n > _MAX_STEPS:
        raise ValueError(f"duration / T must be at most {_MAX_STEPS} samples, got {n}")
    sub = cfg.substeps if substeps is None else _check_int("substeps", substeps, 1, 1000)
    s_pos = _check_nonneg("noise_pos", noise_pos, 10.0)
    s_th = _check_nonneg("noise_theta", noise_theta, 3.2)
    sw_rho = cfg.switch_rho if switch_rho is None else _check_nonneg("switch_rho", switch_rho, 100.0)
    sw_th = cfg.switch_theta if switch_theta is None else _check_nonneg("switch_theta", switch_theta, math.pi)
    if seed is not None:
        _check_int("seed", seed, 0, 2**64 - 1)
    rng = np.random.default_rng(seed)
    noisy = s_pos > 0.0 or s_th > 0.0
    if reset:
        controller.reset()

    T, h = cfg.T, cfg.T / sub
    rows: list[tuple] = []
    poses = np.empty((n + 1, 3))
    ti = 0
    for k in range(n + 1):
        poses[k] = p
        off = (rng.normal(0.0, s_pos), rng.normal(0.0, s_pos), rng.normal(0.0, s_th)) if noisy else (0.0, 0.0, 0.0)
        meas = (p[0] + off[0], p[1] + off[1], p[2] + off[2])
        if ti < len(tg) - 1:
            rho_m, _, _, thp_m, _ = _polar(*meas, *tg[ti], None, None, 0.0)
            if rho_m < sw_rho and abs(thp_m) < sw_th:
                ti += 1
        target = tg[ti]
        cmd = controller.step(meas, target)
        rho, al, be, thp, _ = _polar(*p, *target, cmd.case, None, 0.0)
        rows.append((cmd.v, cmd.w, rho, al, be, thp, cmd.gains, cmd.case, cmd.mode, ti,
                     cmd.solve_time, cmd.status, cmd.fallback))
        if k == n:
            break
        p = advance_interval(controller, p, target, cmd, off, mode, sub, h)

    inputs = np.array([[r[0], r[1]] for r in rows])
    return Trajectory(
        t=np.arange(n + 1) * T,
        poses=poses,
        inputs=inputs,
        rho=np.array([r[2] for r in rows]),
        alpha=np.array([r[3] for r in rows]),
        beta=np.array([r[4] for r in rows]),
        theta_p=np.array([r[5] for r in rows]),
        gains=np.array([np.asarray(r[6], dtype=float) for r in rows]),
        case=np.array([r[7] for r in rows], dtype=int),
        mode=np.array([r[8] for r in rows]),
        target_index=np.array([r[9] for r in rows], dtype=int),
        solve_time=np.array([r[10] for r in rows]),
        status=np.array([r[11] for r in rows]),
        fallback=np.array([r[12] for r in rows], dtype=bool),
        targets=np.array(tg),
        start=np.array(as_pose(start, "start")),
        T=T,
        controller=getattr(controller, "name", type(controller).__name__),
        config=cfg.to_dict(),
        mode_sim=mode,
    )


def advance_interval(
    controller: Controller,
    p: tuple[float, float, float],
    target: tuple[float, float, float],
    cmd: Command,
    off: Sequence[float],
    mode: str,
    sub: int,
    h: float,
) -> tuple[float, float, float]:
    """Integrate one sampling interval of ``cmd`` with RK4 substeps (as :func:`simulate` does).

    Parameters
    ----------
    controller : Controller
        Evaluates the feedback at the RK4 stages in continuous mode.
    p, target : tuple of float
        True pose at the start of the interval and the active target.
    cmd : Command
        The command computed at the start of the interval.
    off : sequence of 3 float
        Measurement-noise offset held over the interval (zeros for none).
    mode : {"continuous", "zoh"}
    sub : int
        Substeps; ``h`` is their length (``T / sub``).

    Returns
    -------
    tuple of float
        The true pose at the end of the interval.
    """
    if cmd.mode == "stop" or (mode == "zoh" and cmd.v == 0.0 and cmd.w == 0.0):
        return p  # zero input: the pose is exactly unchanged
    if mode == "zoh":
        u = (cmd.v, cmd.w)
        held = lambda _q: u  # noqa: E731
        for _ in range(sub):
            p, _ = rk4_step(p, h, held)
        return p
    hyst = controller.config.switch_hysteresis
    ox, oy, ot = off
    case = cmd.case
    for _ in range(sub):
        # The case is latched per substep from the measured pose at its start.
        case = _polar(p[0] + ox, p[1] + oy, p[2] + ot, *target, None, case, hyst)[4]
        fb = lambda q, c=case: controller.feedback((q[0] + ox, q[1] + oy, q[2] + ot), target, cmd, c)  # noqa: E731
        p, _ = rk4_step(p, h, fb)
    return p


def heading_error(pose: Sequence[float], target: Sequence[float]) -> float:
    """``wrap(theta - theta_r)``."""
    return wrap_angle(pose[2] - target[2])


# Former private name, kept for callers inside the package.
_advance = advance_interval
