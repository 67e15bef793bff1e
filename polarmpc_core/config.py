"""Controller configuration: :class:`MPCConfig`.

The defaults are the paper's §5 values (SPEC §6) plus the sampling time, constraint
margins and near-target rules that SPEC §5 and §7 add.
"""

from __future__ import annotations

import dataclasses
import json
import math
import weakref
from dataclasses import dataclass, field
from typing import Any, Literal, Mapping

import numpy as np

__all__ = ["MPCConfig", "Mode", "DEFAULT_GAINS"]

Mode = Literal["continuous", "zoh"]
MODES: tuple[str, ...] = ("continuous", "zoh")

#: Siegwart/Astolfi constant gains (k_rho, k_alpha, k_beta): the baseline and the fallback.
DEFAULT_GAINS: tuple[float, float, float] = (3.0, 8.0, -1.5)

# Allowed ranges, (low, high, low_inclusive, high_inclusive). Upper bounds exist so that a
# value from a browser or a file can never overflow the arithmetic (1e300 is "finite").
_RANGES: dict[str, tuple[float, float, bool, bool]] = {
    "N": (1, 100, True, True),
    "T": (0.0, 10.0, False, True),
    "v_max": (0.0, 100.0, False, True),
    "w_max": (0.0, 1000.0, False, True),
    "eps": (0.0, 1.0, False, False),
    "k_max": (0.0, 1e6, False, True),
    "rho_rot": (0.0, 1.0, True, True),
    "rho_stop": (0.0, 1.0, True, True),
    "theta_stop": (0.0, math.pi, True, True),
    "k_theta": (0.0, 1000.0, False, True),
    "switch_hysteresis": (0.0, 1.5, True, True),
    "substeps": (1, 1000, True, True),
    "switch_rho": (0.0, 100.0, False, True),
    "switch_theta": (0.0, math.pi, False, True),
}
_WEIGHT_MAX = 1e6
_INT_FIELDS = ("N", "substeps")
_BOOL_FIELDS = ("input_constraints", "schur")


def _short(value: Any, limit: int = 120) -> str:
    """``repr(value)`` cut to ``limit`` characters (a hostile file can hold megabytes)."""
    try:
        text = repr(value)
    except Exception:  # noqa: BLE001 - e.g. RecursionError on a self-referencing list
        text = f"<{type(value).__name__}>"
    return text if len(text) <= limit else text[: limit - 3] + "..."


def _real_array(value: Any) -> np.ndarray:
    """``value`` as a float array; complex, string, bool and object values raise TypeError."""
    raw = np.array(value)
    if raw.dtype.kind not in "iuf":
        raise TypeError(f"not real numbers: dtype {raw.dtype}")
    return raw.astype(float)


def _range_text(name: str) -> str:
    lo, hi, lo_in, hi_in = _RANGES[name]
    return f"{'[' if lo_in else '('}{lo:g}, {hi:g}{']' if hi_in else ')'}"


def _check_number(name: str, value: Any) -> float:
    if isinstance(value, bool) or not isinstance(value, (int, float, np.integer, np.floating)):
        raise ValueError(f"{name} must be a number in {_range_text(name)}, got {_short(value)}")
    try:
        value = float(value)
    except OverflowError:  # an integer beyond float range (JSON allows any number of digits)
        raise ValueError(f"{name} must be in {_range_text(name)}, got an integer beyond float range") from None
    lo, hi, lo_in, hi_in = _RANGES[name]
    ok = math.isfinite(value) and (value >= lo if lo_in else value > lo)
    ok = ok and (value <= hi if hi_in else value < hi)
    if not ok:
        raise ValueError(f"{name} must be in {_range_text(name)}, got {_short(value)}")
    return value


def _check_int(name: str, value: Any) -> int:
    if isinstance(value, (float, np.floating)) and math.isfinite(value) and value == int(value):
        value = int(value)
    if isinstance(value, bool) or not isinstance(value, (int, np.integer)):
        raise ValueError(f"{name} must be an integer in {_range_text(name)}, got {_short(value)}")
    _check_number(name, value)
    return int(value)


#: Weight matrices this module validated and froze, by (id, size, definite): ``replace()`` of
#: another field hands them back unchanged, and re-checking them (an eigendecomposition) was
#: most of the cost of a slider step in the app.
_CHECKED: weakref.WeakValueDictionary[tuple[int, int, bool], np.ndarray] = weakref.WeakValueDictionary()


def _as_weight(name: str, value: Any, n: int, definite: bool) -> np.ndarray:
    if isinstance(value, np.ndarray) and not value.flags.writeable and _CHECKED.get((id(value), n, definite)) is value:
        return value
    kind = "positive definite" if definite else "positive semidefinite"
    what = f"{name} must be a symmetric {kind} {n}x{n} matrix or a length-{n} diagonal"
    try:
        arr = _real_array(value)
    except (TypeError, ValueError, OverflowError, RecursionError):
        raise ValueError(f"{what}, got {_short(value)}") from None
    if arr.shape == (n,):
        arr = np.diag(arr)
    if arr.shape != (n, n):
        raise ValueError(f"{what}, got shape {arr.shape}")
    if not np.all(np.isfinite(arr)):
        raise ValueError(f"{what} with finite entries, got {_short(arr.tolist())}")
    if np.max(np.abs(arr)) > _WEIGHT_MAX:
        raise ValueError(f"{what} with entries in [-{_WEIGHT_MAX:g}, {_WEIGHT_MAX:g}]")
    if not np.allclose(arr, arr.T, rtol=0.0, atol=1e-12 * max(1.0, np.max(np.abs(arr)))):
        raise ValueError(f"{what}; it is not symmetric: {_short(arr.tolist())}")
    arr = 0.5 * (arr + arr.T)
    lam = np.linalg.eigvalsh(arr)
    scale = max(1.0, float(np.max(np.abs(lam))))
    if definite and lam.min() <= 1e-12 * scale:
        raise ValueError(f"{what}; its smallest eigenvalue is {lam.min():g}")
    if not definite and lam.min() < -1e-12 * scale:
        raise ValueError(f"{what}; its smallest eigenvalue is {lam.min():g}")
    arr.setflags(write=False)
    _CHECKED[(id(arr), n, definite)] = arr
    return arr


@dataclass(frozen=True, eq=False)
class MPCConfig:
    """Configuration of the polar-frame MPC and of the near-target rules.

    Parameters
    ----------
    N : int
        Prediction horizon in samples, integer in [1, 100]. Paper: 4.
    Q : array_like, shape (3,) or (3, 3)
        State weight on ``[rho, alpha, beta]``, symmetric positive semidefinite.
        A length-3 value is a diagonal. Paper: ``diag(1, 7, 7)``.
    R : array_like, shape (2,) or (2, 2)
        Input weight on ``[v, omega]``, symmetric positive definite. Paper: ``diag(0.1, 0.1)``.
    T : float
        Sampling time in seconds, in (0, 10]. The paper gives none; SPEC §6 chooses 0.1.
    v_max : float
        Linear speed limit in m/s, in (0, 100]. Paper: 0.5.
    w_max : float
        Angular speed limit in rad/s, in (0, 1000]. Paper: 5.
    eps : float
        Stability margin of the gain constraints, in (0, 1): ``k_rho >= eps``,
        ``k_beta <= -eps``, ``k_alpha - k_rho >= eps``.
    k_max : float
        Gain box ``|k_i| <= k_max``, in (0, 1e6] and greater than ``eps``.
    input_constraints : bool
        Constrain the predicted inputs ``|v_j| <= v_max``, ``|omega_j| <= w_max``,
        j = 0..N-1. The applied input is saturated either way.
    schur : bool
        Also require discrete-time (Schur) stability of ``A_d`` (Jury conditions).
    mode : {"continuous", "zoh"}
        ``"continuous"``: gains held over T, feedback evaluated continuously (paper eq. 35).
        ``"zoh"``: the input is computed at kT and held; adds ``k_rho * T <= 1``.
    rho_rot : float
        Below this distance (m) the robot rotates in place, in [0, 1].
    rho_stop, theta_stop : float
        The robot stops once ``rho < rho_stop`` and ``|theta'| < theta_stop`` (m, rad);
        it re-engages when an error exceeds twice its threshold.
    k_theta : float
        Rotate-in-place gain, ``omega = sat(-k_theta * theta')``, in (0, 1000]. In ZOH mode
        the effective gain is capped at ``1 / T`` so that the sampled rotation cannot overshoot.
    switch_hysteresis : float
        Half-width (rad) of the hysteresis band on ``|alpha| = pi/2`` between forward and
        backward motion, in [0, 1.5]. 0 reproduces the paper.
    substeps : int
        RK4 substeps per sample in simulation, in [1, 1000].
    switch_rho, switch_theta : float
        Multi-target sequences switch to the next target when ``rho < switch_rho`` and
        ``|theta'| < switch_theta`` (m, rad).
    default_gains : tuple of float
        ``(k_rho, k_alpha, k_beta)`` used by :class:`~polarmpc_core.ConstantGain` and as the
        fallback when an optimisation fails. Must satisfy the stability constraints and box.
    """

    N: int = 4
    Q: Any = (1.0, 7.0, 7.0)
    R: Any = (0.1, 0.1)
    T: float = 0.1
    v_max: float = 0.5
    w_max: float = 5.0
    eps: float = 1e-3
    k_max: float = 100.0
    input_constraints: bool = True
    schur: bool = False
    mode: Mode = "continuous"
    rho_rot: float = 0.005
    rho_stop: float = 0.005
    theta_stop: float = 0.01
    k_theta: float = 8.0
    switch_hysteresis: float = 0.0
    substeps: int = 10
    switch_rho: float = 0.05
    switch_theta: float = 0.1
    default_gains: Any = field(default=DEFAULT_GAINS)

    def __post_init__(self) -> None:
        put = lambda k, v: object.__setattr__(self, k, v)  # noqa: E731 - frozen dataclass
        for name in _RANGES:
            value = getattr(self, name)
            put(name, _check_int(name, value) if name in _INT_FIELDS else _check_number(name, value))
        for name in _BOOL_FIELDS:
            value = getattr(self, name)
            if not isinstance(value, (bool, np.bool_)):
                raise ValueError(f"{name} must be true or false, got {_short(value)}")
            put(name, bool(value))
        if self.mode not in MODES:
            raise ValueError(f"mode must be one of {', '.join(MODES)}, got {_short(self.mode)}")
        if self.k_max <= self.eps:
            raise ValueError(f"k_max must be greater than eps = {self.eps:g}, got {self.k_max:g}")
        put("Q", _as_weight("Q", self.Q, 3, definite=False))
        put("R", _as_weight("R", self.R, 2, definite=True))
        put("default_gains", self._check_default_gains(self.default_gains))

    def _check_default_gains(self, value: Any) -> tuple[float, float, float]:
        msg = (
            "default_gains must be three finite numbers (k_rho, k_alpha, k_beta) with "
            f"eps <= k_rho, k_alpha - k_rho >= eps, k_beta <= -eps and |k| <= k_max = {self.k_max:g}"
        )
        try:
            k = _real_array(value)
        except (TypeError, ValueError, OverflowError, RecursionError):
            raise ValueError(f"{msg}, got {_short(value)}") from None
        if k.shape != (3,) or not np.all(np.isfinite(k)):
            raise ValueError(f"{msg}, got {_short(value)}")
        kr, ka, kb = (float(v) for v in k)
        tol = 1e-12
        if (
            kr < self.eps - tol
            or ka - kr < self.eps - tol
            or kb > -self.eps + tol
            or np.max(np.abs(k)) > self.k_max + tol
        ):
            raise ValueError(f"{msg}, got {_short(k.tolist())}")
        return (kr, ka, kb)

    # -- derived quantities -------------------------------------------------------------
    @property
    def effective_k_theta(self) -> float:
        """Rotate-in-place gain actually used (capped at 1/T in ZOH mode)."""
        return min(self.k_theta, 1.0 / self.T) if self.mode == "zoh" else self.k_theta

    def replace(self, **changes: Any) -> MPCConfig:
        """Return a copy with ``changes`` applied (validated like the constructor)."""
        return dataclasses.replace(self, **changes)

    # -- serialisation --------------------------------------------------------------------
    def to_dict(self) -> dict[str, Any]:
        """Plain-JSON dictionary; weights are written as diagonals when they are diagonal."""
        out: dict[str, Any] = {}
        for f in dataclasses.fields(self):
            value = getattr(self, f.name)
            if isinstance(value, np.ndarray):
                diag = np.diag(value)
                value = diag.tolist() if np.array_equal(np.diag(diag), value) else value.tolist()
            elif isinstance(value, tuple):
                value = list(value)
            out[f.name] = value
        return out

    @classmethod
    def from_dict(cls, data: Mapping[str, Any]) -> MPCConfig:
        """Build a configuration from a dictionary such as :meth:`to_dict` returns.

        Missing keys take their defaults; an unknown key raises a ``ValueError`` naming it.
        """
        if not isinstance(data, Mapping):
            raise ValueError(f"config must be a JSON object, got {type(data).__name__}")
        names = {f.name for f in dataclasses.fields(cls)}
        unknown = sorted(str(k) for k in data if k not in names)
        if unknown:
            raise ValueError(
                f"config has unknown field(s) {', '.join(unknown)}; allowed: {', '.join(sorted(names))}"
            )
        return cls(**dict(data))

    def to_json(self, **kwargs: Any) -> str:
        """JSON text of :meth:`to_dict`."""
        return json.dumps(self.to_dict(), **kwargs)

    @classmethod
    def from_json(cls, text: str) -> MPCConfig:
        """Parse JSON text (a config object) into a configuration."""
        try:
            data = json.loads(text, parse_constant=_reject_constant)
        except json.JSONDecodeError as exc:
            raise ValueError(f"config is not valid JSON: {exc}") from None
        except RecursionError:
            raise ValueError("config is nested too deeply") from None
        return cls.from_dict(data)

    def __eq__(self, other: object) -> bool:
        if not isinstance(other, MPCConfig):
            return NotImplemented
        return self.to_dict() == other.to_dict()

    def __hash__(self) -> int:
        return hash(json.dumps(self.to_dict(), sort_keys=True))


def _reject_constant(name: str) -> float:
    raise ValueError(f"config contains {name}, which is not a finite number")
