"""Planar pose helpers for the scene: yaw <-> quaternion, interpolation, polar -> pose.

Pure functions (numpy and math only), so they are tested without a server.
"""

from __future__ import annotations

import math
from typing import Sequence

import numpy as np

from polarmpc_core import wrap_angle

__all__ = [
    "Pose",
    "yaw_to_wxyz",
    "wxyz_to_yaw",
    "lerp_pose",
    "polar_to_pose",
    "path_points",
    "path_segments",
]

Pose = tuple[float, float, float]


def yaw_to_wxyz(yaw: float) -> tuple[float, float, float, float]:
    """Quaternion ``(w, x, y, z)`` of a rotation by ``yaw`` about +z."""
    h = 0.5 * yaw
    return (math.cos(h), 0.0, 0.0, math.sin(h))


def wxyz_to_yaw(wxyz: Sequence[float]) -> float:
    """Heading of the rotated x axis projected onto the ground plane, in (-pi, pi].

    For a pure yaw quaternion this is the yaw; a tilted one (which a planar gizmo never
    sends, but a client could) is projected. The quaternion need not be normalised.
    """
    w, x, y, z = (float(v) for v in wxyz)
    n2 = w * w + x * x + y * y + z * z
    # Rotated x axis = first column of R(q) (scaled by |q|^2 when q is not normalised).
    cx = n2 - 2.0 * (y * y + z * z)
    cy = 2.0 * (x * y + w * z)
    return wrap_angle(math.atan2(cy, cx))


def lerp_pose(a: Sequence[float], b: Sequence[float], s: float) -> Pose:
    """Pose a fraction ``s`` in [0, 1] of the way from ``a`` to ``b`` (heading by its short way)."""
    s = min(1.0, max(0.0, s))
    dth = wrap_angle(float(b[2]) - float(a[2]))
    return (
        float(a[0]) + s * (float(b[0]) - float(a[0])),
        float(a[1]) + s * (float(b[1]) - float(a[1])),
        float(a[2]) + s * dth,
    )


def polar_to_pose(rho: float, alpha: float, beta: float, case: int, target: Sequence[float]) -> Pose:
    """The robot pose whose polar error towards ``target`` is ``(rho, alpha, beta)`` in ``case``.

    Inverse of SPEC §3 (target minus robot): ``theta' = wrap(-beta - alpha)``; the
    direction of ``d' = R(theta_r) (p_target - p_robot)`` is ``alpha_A + theta'`` with
    ``alpha_A = alpha`` in case A and ``alpha - pi`` in case B; then
    ``p_robot = p_target - R(theta_r)^T d'``.
    """
    tx, ty, tth = (float(v) for v in target)
    theta_p = wrap_angle(-beta - alpha)
    alpha_a = alpha if case >= 0 else alpha - math.pi
    phi = alpha_a + theta_p
    dxp, dyp = rho * math.cos(phi), rho * math.sin(phi)
    c, s = math.cos(tth), math.sin(tth)
    # R^T = [[c, -s], [s, c]] maps the target frame back to the world frame.
    dx, dy = c * dxp - s * dyp, s * dxp + c * dyp
    return (tx - dx, ty - dy, tth + theta_p)


def path_points(poses: np.ndarray, z: float = 0.0) -> np.ndarray:
    """``(n, 3)`` float32 points ``(x, y, z)`` of ``(n, >=2)`` poses."""
    poses = np.asarray(poses, dtype=float).reshape(-1, 3)
    out = np.empty((poses.shape[0], 3), dtype=np.float32)
    out[:, 0] = poses[:, 0]
    out[:, 1] = poses[:, 1]
    out[:, 2] = z
    return out


def path_segments(poses: np.ndarray, z: float = 0.0) -> np.ndarray:
    """``(n - 1, 2, 3)`` float32 line segments joining consecutive poses.

    Fewer than two poses give one degenerate segment (viser needs at least one).
    """
    pts = path_points(poses, z)
    if pts.shape[0] < 2:
        pts = np.repeat(pts[:1] if pts.shape[0] else np.zeros((1, 3), np.float32), 2, axis=0)
    return np.stack([pts[:-1], pts[1:]], axis=1)
