"""Unicycle kinematics (paper eq. 1-4) and a fixed-step RK4 integrator.

Poses are ``(x, y, theta)`` in metres and radians; heading is counter-clockwise from +x.
The hot paths (simulation substeps) use the scalar functions, which avoid numpy overhead.
"""

from __future__ import annotations

import math
from typing import Callable

import numpy as np

__all__ = ["wrap_angle", "unicycle", "rk4_step", "as_pose"]

_PI = math.pi


def wrap_angle(a: float) -> float:
    """Wrap an angle to (-pi, pi] (SPEC §1)."""
    w = math.atan2(math.sin(a), math.cos(a))
    return _PI if w == -_PI else w


def as_pose(value: object, name: str = "pose") -> tuple[float, float, float]:
    """Validate a pose-like value and return it as a tuple of three finite floats.

    Raises
    ------
    ValueError
        If ``value`` is not three finite numbers, or its position exceeds 1e6 m.
    """
    try:
        raw = np.asarray(value)
        if raw.dtype.kind not in "iuf":  # complex, strings, objects: not "three real numbers"
            raise TypeError
        arr = raw.astype(float)
    except (TypeError, ValueError, OverflowError, RecursionError):
        raise ValueError(f"{name} must be three finite numbers (x, y, theta), got {value!r}") from None
    if arr.shape != (3,):
        raise ValueError(f"{name} must be three numbers (x, y, theta), got shape {arr.shape}")
    if not np.all(np.isfinite(arr)):
        raise ValueError(f"{name} must be finite, got {arr.tolist()}")
    if abs(arr[0]) > 1e6 or abs(arr[1]) > 1e6 or abs(arr[2]) > 1e6:
        raise ValueError(f"{name} must have |x|, |y|, |theta| <= 1e6, got {arr.tolist()}")
    return (float(arr[0]), float(arr[1]), float(arr[2]))


def unicycle(pose: tuple[float, float, float], v: float, w: float) -> tuple[float, float, float]:
    """Time derivative ``(x', y', theta')`` of the steering system (eq. 4)."""
    th = pose[2]
    return (v * math.cos(th), v * math.sin(th), w)


Feedback = Callable[[tuple[float, float, float]], tuple[float, float]]


def rk4_step(
    pose: tuple[float, float, float], h: float, feedback: Feedback
) -> tuple[tuple[float, float, float], tuple[float, float]]:
    """One RK4 step of length ``h`` with the input re-evaluated at every stage.

    Parameters
    ----------
    pose : tuple of float
        ``(x, y, theta)`` at the start of the step.
    h : float
        Step length in seconds.
    feedback : callable
        ``feedback(pose) -> (v, omega)``; for a held (zero-order-hold) input pass a
        function that ignores its argument.

    Returns
    -------
    new_pose : tuple of float
        Pose after the step (theta is not wrapped, so headings stay continuous).
    u0 : tuple of float
        The input evaluated at the start of the step.
    """
    x, y, th = pose
    v1, w1 = feedback(pose)
    c1, s1 = v1 * math.cos(th), v1 * math.sin(th)
    p2 = (x + 0.5 * h * c1, y + 0.5 * h * s1, th + 0.5 * h * w1)
    v2, w2 = feedback(p2)
    c2, s2 = v2 * math.cos(p2[2]), v2 * math.sin(p2[2])
    p3 = (x + 0.5 * h * c2, y + 0.5 * h * s2, th + 0.5 * h * w2)
    v3, w3 = feedback(p3)
    c3, s3 = v3 * math.cos(p3[2]), v3 * math.sin(p3[2])
    p4 = (x + h * c3, y + h * s3, th + h * w3)
    v4, w4 = feedback(p4)
    c4, s4 = v4 * math.cos(p4[2]), v4 * math.sin(p4[2])
    k = h / 6.0
    new = (
        x + k * (c1 + 2 * c2 + 2 * c3 + c4),
        y + k * (s1 + 2 * s2 + 2 * s3 + s4),
        th + k * (w1 + 2 * w2 + 2 * w3 + w4),
    )
    return new, (v1, w1)
