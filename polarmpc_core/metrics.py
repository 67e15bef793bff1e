"""Per-run metrics (SPEC §9): convergence, kinematic lower bound, path, reversals, timing."""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass
from typing import Any, Sequence

import numpy as np

from .kinematics import wrap_angle
from .simulate import Trajectory

__all__ = ["RunMetrics", "compute_metrics", "lower_bound", "CONV_RHO", "CONV_THETA"]

#: Convergence region of SPEC §9: rho < 1 cm and |theta - theta_r| < 0.02 rad.
CONV_RHO = 0.01
CONV_THETA = 0.02
#: Speeds below this (m/s) do not count for direction reversals.
REVERSAL_DEADBAND = 1e-3


@dataclass(frozen=True)
class RunMetrics:
    """Metrics of one run; times in seconds unless the name says ms.

    Attributes
    ----------
    converged : bool
        Inside the convergence region of the final target at the end of the run.
    t_conv : float or None
        Start of the final stretch inside the region (None when not converged).
    lower_bound : float
        Sum over legs of ``max(rho_0 / v_max, |dtheta_0| / w_max)``.
    ratio : float or None
        ``t_conv / lower_bound``.
    final_rho, final_heading_error : float
        Errors at the end of the run (m, rad).
    path_length : float
        Distance travelled (m).
    max_abs_v, max_abs_w : float
        Largest commanded speeds.
    reversals : int
        Sign changes of v, ignoring ``|v| < 1 mm/s``.
    solve_ms_median, solve_ms_p95 : float
        Gain-solver time per optimising step (0 when none ran).
    fallbacks : int
        Steps that used the safe fallback.
    """

    converged: bool
    t_conv: float | None
    lower_bound: float
    ratio: float | None
    final_rho: float
    final_heading_error: float
    path_length: float
    max_abs_v: float
    max_abs_w: float
    reversals: int
    solve_ms_median: float
    solve_ms_p95: float
    fallbacks: int

    def to_dict(self) -> dict[str, Any]:
        """Plain dictionary (JSON-ready)."""
        return asdict(self)


def lower_bound(start: Sequence[float], targets: Sequence[Sequence[float]], v_max: float, w_max: float) -> float:
    """Kinematic lower bound on the time to visit ``targets`` in order from ``start``.

    Each leg starts at the previous target pose: ``max(rho_0 / v_max, |dtheta_0| / w_max)``.
    """
    total, prev = 0.0, start
    for tg in targets:
        rho0 = math.hypot(tg[0] - prev[0], tg[1] - prev[1])
        dth = abs(wrap_angle(tg[2] - prev[2]))
        total += max(rho0 / v_max, dth / w_max)
        prev = tg
    return total


def _reversals(v: np.ndarray) -> int:
    s = np.sign(v[np.abs(v) >= REVERSAL_DEADBAND])
    return int(np.count_nonzero(s[1:] != s[:-1])) if s.size > 1 else 0


def compute_metrics(traj: Trajectory, v_max: float | None = None, w_max: float | None = None) -> RunMetrics:
    """Metrics of a simulated run (SPEC §9).

    Parameters
    ----------
    traj : Trajectory
    v_max, w_max : float, optional
        Limits for the lower bound; default from ``traj.config``.
    """
    v_max = float(traj.config.get("v_max", 0.5)) if v_max is None else v_max
    w_max = float(traj.config.get("w_max", 5.0)) if w_max is None else w_max
    last = len(traj.targets) - 1
    final = traj.targets[last]
    dx = traj.poses[:, 0] - final[0]
    dy = traj.poses[:, 1] - final[1]
    rho = np.hypot(dx, dy)
    dth = np.abs(np.arctan2(np.sin(traj.poses[:, 2] - final[2]), np.cos(traj.poses[:, 2] - final[2])))
    inside = (rho < CONV_RHO) & (dth < CONV_THETA) & (traj.target_index == last)
    converged = bool(inside[-1])
    t_conv = None
    if converged:
        outside = np.flatnonzero(~inside)
        first = 0 if outside.size == 0 else int(outside[-1]) + 1
        t_conv = float(traj.t[first])
    lb = lower_bound(traj.start, traj.targets, v_max, w_max)
    steps = np.diff(traj.poses[:, :2], axis=0)
    solve_ms = 1e3 * traj.solve_time[traj.solve_time > 0.0]
    return RunMetrics(
        converged=converged,
        t_conv=t_conv,
        lower_bound=lb,
        ratio=(t_conv / lb if (t_conv is not None and lb > 0) else None),
        final_rho=float(rho[-1]),
        final_heading_error=float(dth[-1]),
        path_length=float(np.sum(np.hypot(steps[:, 0], steps[:, 1]))),
        max_abs_v=float(np.max(np.abs(traj.inputs[:, 0]))),
        max_abs_w=float(np.max(np.abs(traj.inputs[:, 1]))),
        reversals=_reversals(traj.inputs[:, 0]),
        solve_ms_median=float(np.median(solve_ms)) if solve_ms.size else 0.0,
        solve_ms_p95=float(np.percentile(solve_ms, 95)) if solve_ms.size else 0.0,
        fallbacks=traj.fallbacks,
    )
