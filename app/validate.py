"""Server-side validation of values that come from a browser.

A client can send anything: viser casts a slider update to the slider's Python type, so a
float slider can receive NaN, inf or 1e300 and an int slider any integer; a dropdown any
string; a gizmo any position and quaternion (even of the wrong length). Everything here
either returns a value the app can use or raises :class:`Rejected` with a one-line reason.
Pure functions, no viser.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any, Sequence

import numpy as np

from .geometry import Pose, wxyz_to_yaw

__all__ = ["Rejected", "NumberSpec", "choice", "planar_pose", "POSE_LIMIT"]

#: Gizmos are clamped to |x|, |y| <= POSE_LIMIT metres.
POSE_LIMIT = 10.0


class Rejected(ValueError):
    """A browser value that cannot be used (not a number, not finite, unknown option)."""


@dataclass(frozen=True)
class NumberSpec:
    """Allowed range of one numeric control.

    Attributes:
        lo: Smallest accepted value.
        hi: Largest accepted value.
        step: Step of the control (for display; floats are not snapped).
        integer: Round to the nearest integer.
    """

    lo: float
    hi: float
    step: float
    integer: bool = False

    def coerce(self, value: Any) -> float | int:
        """Clamp ``value`` into ``[lo, hi]`` (rounded for integers).

        Raises:
            Rejected: If ``value`` is not a real number or not finite.
        """
        if isinstance(value, bool) or not isinstance(value, (int, float, np.integer, np.floating)):
            raise Rejected(f"expected a number in [{self.lo:g}, {self.hi:g}], got {value!r}")
        try:
            v = float(value)
        except OverflowError:  # an int beyond float range: out of range, so clamp it
            return self.coerce(self.hi if value > 0 else self.lo)
        if not math.isfinite(v):
            raise Rejected(f"expected a finite number in [{self.lo:g}, {self.hi:g}], got {value!r}")
        v = min(self.hi, max(self.lo, v))
        if self.integer:
            return int(round(v))
        return v

    def contains(self, value: float) -> bool:
        """True when ``value`` is inside the range (with a relative tolerance of 1e-12)."""
        tol = 1e-12 * max(1.0, abs(self.lo), abs(self.hi))
        return self.lo - tol <= value <= self.hi + tol


def choice(value: Any, options: Sequence[str]) -> str:
    """``value`` if it is one of ``options``.

    Raises:
        Rejected: Otherwise.
    """
    if isinstance(value, str) and value in options:
        return value
    raise Rejected(f"expected one of {', '.join(options)}, got {value!r}")


def planar_pose(position: Any, wxyz: Any, limit: float = POSE_LIMIT) -> tuple[Pose, bool]:
    """Ground-plane pose ``(x, y, yaw)`` of a gizmo update.

    Args:
        position: The gizmo position (3 numbers).
        wxyz: The gizmo orientation quaternion (4 numbers, any non-zero norm).
        limit: Clamp ``|x|`` and ``|y|`` to this.

    Returns:
        The pose and whether it differs from what was sent (clamped, z != 0 or tilted),
        in which case the caller writes the canonical pose back to the gizmo.

    Raises:
        Rejected: Wrong shapes, non-finite numbers or a zero quaternion.
    """
    try:
        # Copies: viser hands out the gizmo's live arrays, which other threads write in place.
        p = np.array(position, dtype=float).reshape(-1)
        q = np.array(wxyz, dtype=float).reshape(-1)
    except (TypeError, ValueError):
        raise Rejected(f"gizmo pose must be numbers, got {position!r}, {wxyz!r}") from None
    if p.shape != (3,) or q.shape != (4,):
        raise Rejected(f"gizmo pose must be 3 + 4 numbers, got shapes {p.shape} and {q.shape}")
    if not (np.all(np.isfinite(p)) and np.all(np.isfinite(q))):
        raise Rejected("gizmo pose must be finite")
    # Scale by the largest component first: the norm of (1e300, ...) overflows to inf and
    # q / inf would silently become the zero quaternion.
    big = float(np.max(np.abs(q)))
    u = q / big if big > 0.0 else q
    n = float(np.linalg.norm(u))
    if not (n * big >= 1e-9):  # also catches big == 0 (n == 0)
        raise Rejected("gizmo orientation is a zero quaternion")
    q = u / n
    x = min(limit, max(-limit, float(p[0])))
    y = min(limit, max(-limit, float(p[1])))
    yaw = wxyz_to_yaw(q)
    tilt = abs(float(q[1])) + abs(float(q[2]))
    changed = x != float(p[0]) or y != float(p[1]) or abs(float(p[2])) > 1e-9 or tilt > 1e-9
    return (x, y, yaw), changed
