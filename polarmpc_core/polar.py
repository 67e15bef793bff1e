"""The polar error model (paper eq. 5-12, 21) with the sign fixed (SPEC §3).

The paper writes the position error as robot minus target, which makes ``rho' = +v cos
alpha`` and drives the robot away. polarmpc uses target minus robot. The paper's literal
convention is kept as :func:`polar_error_paper` only to document (and test) why.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Literal

import numpy as np

from .kinematics import as_pose, wrap_angle

__all__ = ["PolarError", "polar_error", "polar_error_paper", "FORWARD", "BACKWARD"]

FORWARD: Literal[1] = 1
BACKWARD: Literal[-1] = -1
_HALF_PI = 0.5 * math.pi


@dataclass(frozen=True)
class PolarError:
    """Polar error of a robot pose with respect to a target pose.

    Attributes
    ----------
    rho : float
        Distance robot-target in metres, >= 0.
    alpha : float
        Angle from the driving direction to the line towards the target, in (-pi, pi].
        In the backward case it is measured from the robot's rear (eq. 21).
    beta : float
        ``wrap(-theta' - alpha)``, in (-pi, pi].
    theta_p : float
        Heading error ``theta' = wrap(theta - theta_r)``, in (-pi, pi].
    case : int
        +1 for case A (forward), -1 for case B (backward).
    """

    rho: float
    alpha: float
    beta: float
    theta_p: float
    case: int

    @property
    def x(self) -> np.ndarray:
        """The MPC state ``[rho, alpha, beta]``, shape (3,)."""
        return np.array([self.rho, self.alpha, self.beta])


def _polar(px: float, py: float, th: float, tx: float, ty: float, tth: float,
           case: int | None, prev_case: int | None, hysteresis: float) -> tuple[float, float, float, float, int]:
    c, s = math.cos(tth), math.sin(tth)
    dx, dy = tx - px, ty - py
    dxp = c * dx + s * dy
    dyp = -s * dx + c * dy
    theta_p = wrap_angle(th - tth)
    rho = math.hypot(dxp, dyp)
    alpha_a = wrap_angle(math.atan2(dyp, dxp) - theta_p)
    if case is None:
        limit = _HALF_PI
        if prev_case is not None and hysteresis > 0.0:
            # Stay in the previous case until |alpha_A| leaves the band on its far side.
            limit = _HALF_PI + hysteresis if prev_case == FORWARD else _HALF_PI - hysteresis
        case = FORWARD if abs(alpha_a) <= limit else BACKWARD
    alpha = alpha_a if case == FORWARD else wrap_angle(alpha_a + math.pi)
    beta = wrap_angle(-theta_p - alpha)
    return rho, alpha, beta, theta_p, case


def polar_error(
    pose: object,
    target: object,
    *,
    case: int | None = None,
    prev_case: int | None = None,
    hysteresis: float = 0.0,
) -> PolarError:
    """Polar error ``(rho, alpha, beta, theta', case)`` of ``pose`` towards ``target``.

    Parameters
    ----------
    pose, target : array_like, shape (3,)
        Robot and target poses ``(x, y, theta)``.
    case : {1, -1}, optional
        Force case A (+1) or B (-1) instead of choosing it from ``|alpha_A| <= pi/2``.
    prev_case : {1, -1}, optional
        Previous case, used with ``hysteresis``.
    hysteresis : float
        Half-width of the band on ``|alpha_A| = pi/2`` in which ``prev_case`` is kept.

    Returns
    -------
    PolarError

    Raises
    ------
    ValueError
        If ``pose`` or ``target`` is not three finite numbers (|value| <= 1e6), or
        ``case``, ``prev_case`` or ``hysteresis`` is invalid.
    """
    px, py, th = as_pose(pose, "pose")
    tx, ty, tth = as_pose(target, "target")
    for name, value in (("case", case), ("prev_case", prev_case)):
        if value is not None and (isinstance(value, bool) or value not in (FORWARD, BACKWARD)):
            raise ValueError(f"{name} must be 1 (forward), -1 (backward) or None, got {value!r}")
    if isinstance(hysteresis, bool) or not isinstance(hysteresis, (int, float, np.integer, np.floating)) \
            or not 0.0 <= float(hysteresis) <= 1.5:
        raise ValueError(f"hysteresis must be a number in [0, 1.5], got {hysteresis!r}")
    return PolarError(*_polar(px, py, th, tx, ty, tth, case, prev_case, float(hysteresis)))


def polar_error_paper(pose: object, target: object) -> PolarError:
    """The paper's literal eq. (5)-(8): robot minus target. **Wrong**; see the module doc."""
    px, py, th = as_pose(pose, "pose")
    tx, ty, tth = as_pose(target, "target")
    # Robot minus target is target minus robot mirrored through the robot: pass a
    # "target" reflected about the robot position to the correct routine.
    return PolarError(*_polar(px, py, th, 2 * px - tx, 2 * py - ty, tth, None, None, 0.0))
