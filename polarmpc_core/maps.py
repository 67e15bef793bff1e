"""Convergence-region map: time to converge over a grid of start positions.

:func:`convergence_map` simulates the closed loop from every cell of a
``resolution x resolution`` grid of start positions around a target (one fixed start
heading) and returns a :class:`ConvergenceMap`: the time to converge per cell (SPEC §9:
``rho < 1 cm`` and ``|theta - theta_r| < 0.02 rad``, reached and held at the end of the run;
NaN where the run does not converge), the kinematic lower bound per cell and the axes.
Maps are saved as NPZ or JSON (chosen by the extension), and as a PNG heat map when
matplotlib is installed; :func:`map_to_rgb` turns a map into an ``uint8`` image without
matplotlib (for the app's ground-plane overlay).

How it is fast, and why it is still the same closed loop as :func:`~polarmpc_core.simulate`:

* **Lock-step, vectorised integration.** The cells of a chunk advance together: every cell's
  controller computes its command with its own ``step`` (its own solver, warm start, near-
  target state machine and fallbacks, exactly as in ``simulate``), then one numpy RK4 moves
  all cells over the sample with the same substeps, the same per-substep case latch and the
  same feedback law as ``simulate`` in ``continuous`` mode (paper eq. 35), or the held input
  in ``zoh`` mode and for sampled controllers (``holds_input``, e.g. the NMPC). Only
  floating-point rounding differs (numpy's against ``math``'s ``sin``/``atan2``); the tests
  check that the cells' times equal those of ``simulate`` + ``compute_metrics``.
* **Early stop, exact.** A cell is finished once its controller has been in the SPEC §7
  ``"stop"`` mode for ``early_stop`` seconds (default 1 s). This is exact, not an
  approximation, without noise: a ``"stop"`` command is ``v = omega = 0`` and the simulator
  leaves the pose unchanged, so the controller sees the same pose at every later sample; its
  stop rule keeps ``"stop"`` while ``rho <= 2 rho_stop`` and ``|theta'| <= 2 theta_stop``
  (entered with ``rho < rho_stop``, ``|theta'| < theta_stop``), and the pose it tests is the
  held pose itself or the mean of a window of copies of it (equal up to rounding), so it
  never leaves ``"stop"``. Every later sample is therefore the stopped pose, and whether it
  lies in the convergence region decides ``converged`` and ``t_conv`` exactly as the full run
  would. A single stop step would do; the 1 s default is margin for custom controllers.
  Controllers without a stop mode (the NMPC) run the full ``duration``.
* **Processes.** Cells are dealt round-robin into chunks run in worker processes (the
  machinery of :func:`~polarmpc_core.evaluate`); results do not depend on ``workers``.

Array orientation: ``t_conv[i, j]`` is the cell at ``(x[j], y[i])``; ``x`` and ``y`` are cell
centres, so the cells tile ``[tx - extent, tx + extent] x [ty - extent, ty + extent]``
exactly (:attr:`ConvergenceMap.bounds`).
"""

from __future__ import annotations

import json
import math
import multiprocessing
import time
from concurrent.futures import FIRST_COMPLETED, ProcessPoolExecutor, wait
from queue import Empty
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable, Sequence

import numpy as np

from .config import MODES, MPCConfig
from .controllers import _PolarController
from .evaluate import SOLVER_CHOICES, _check_workers, _progress_callback, _start_method, build_controller
from .kinematics import as_pose
from .metrics import CONV_RHO, CONV_THETA, lower_bound
from .simulate import advance_interval

__all__ = [
    "ConvergenceMap",
    "convergence_map",
    "map_to_rgb",
    "load_map",
    "MapCancelled",
    "DEFAULT_EXTENT",
    "DEFAULT_RESOLUTION",
    "DEFAULT_DURATION",
    "MAX_RESOLUTION",
]

DEFAULT_EXTENT = 1.5
DEFAULT_RESOLUTION = 100
DEFAULT_DURATION = 20.0
DEFAULT_EARLY_STOP = 1.0
MAX_RESOLUTION = 1000
_CHUNK_CELLS = 2000
_FORMAT = "polarmpc-convergence-map"
_ARRAYS = ("x", "y", "t_conv", "lower_bound", "final_pose")
_PI = math.pi
_HALF_PI = 0.5 * math.pi

# Kinds of motion over one sample.
_HELD, _LAW, _ROTATE = 0, 1, 2


class MapCancelled(Exception):
    """Raised by :func:`convergence_map` when its ``cancel`` event is set."""


# -- the result --------------------------------------------------------------------------
@dataclass
class ConvergenceMap:
    """Time to converge over a grid of start positions (see the module docstring).

    Attributes
    ----------
    x, y : numpy.ndarray, shape (R,)
        Cell centres (m), ascending.
    t_conv : numpy.ndarray, shape (R, R)
        Seconds to converge from the start ``(x[j], y[i], heading)``, at ``[i, j]``;
        NaN where the run did not converge within ``duration``.
    lower_bound : numpy.ndarray, shape (R, R)
        Kinematic lower bound ``max(rho0 / v_max, |dtheta0| / w_max)`` per cell.
    final_pose : numpy.ndarray, shape (R, R, 3)
        Pose at the end of each run (the stopped pose for a cell finished early, which is
        the pose the full run ends in).
    target : tuple of float
        ``(x, y, theta)``.
    heading : float
        Start heading of every cell (rad, world frame).
    extent : float
        Half-width of the square (m).
    solver : str
        Controller name (``"exact"``, ``"constant"``, ...).
    mode : str
        ``"continuous"`` or ``"zoh"``.
    duration : float
        Simulated seconds per cell (at most).
    early_stop : float or None
        Seconds in ``"stop"`` mode after which a cell was finished (None: never).
    config : dict
        ``MPCConfig.to_dict()``.
    elapsed : float
        Wall-clock seconds of the computation.
    steps : int
        Control steps simulated over all cells.
    solves : int
        Steps that ran an optimisation (``solve_time > 0``).
    solve_time : float
        Seconds spent in the solvers over all cells (summed over processes).
    fallbacks : int
        Steps that used the safe fallback, over all cells.
    workers : int
        Processes used.
    """

    x: np.ndarray
    y: np.ndarray
    t_conv: np.ndarray
    lower_bound: np.ndarray
    final_pose: np.ndarray
    target: tuple[float, float, float]
    heading: float
    extent: float
    solver: str
    mode: str
    duration: float
    early_stop: float | None
    config: dict = field(default_factory=dict)
    elapsed: float = 0.0
    steps: int = 0
    solves: int = 0
    solve_time: float = 0.0
    fallbacks: int = 0
    workers: int = 1

    # -- derived --------------------------------------------------------------------------
    @property
    def resolution(self) -> int:
        return int(self.x.shape[0])

    @property
    def converged(self) -> np.ndarray:
        """Boolean array, True where the run converged."""
        return np.isfinite(self.t_conv)

    @property
    def ratio(self) -> np.ndarray:
        """``t_conv / lower_bound`` (NaN where not converged or the bound is 0)."""
        with np.errstate(divide="ignore", invalid="ignore"):
            r = self.t_conv / self.lower_bound
        return np.where(self.lower_bound > 0.0, r, np.nan)

    @property
    def bounds(self) -> tuple[float, float, float, float]:
        """``(x_min, x_max, y_min, y_max)`` of the square the cells tile."""
        tx, ty = self.target[0], self.target[1]
        e = self.extent
        return (tx - e, tx + e, ty - e, ty + e)

    def summary(self) -> dict[str, Any]:
        """Counts and medians, JSON-ready (None where undefined)."""
        t = self.t_conv[self.converged]
        r = self.ratio[np.isfinite(self.ratio)]
        n = self.t_conv.size
        return {
            "cells": int(n),
            "converged": int(t.size),
            "t_conv_median": float(np.median(t)) if t.size else None,
            "t_conv_max": float(np.max(t)) if t.size else None,
            "ratio_median": float(np.median(r)) if r.size else None,
            "ratio_max": float(np.max(r)) if r.size else None,
            "elapsed": float(self.elapsed),
            "cells_per_second": float(n / self.elapsed) if self.elapsed > 0 else None,
            "steps": int(self.steps),
            "solves": int(self.solves),
            "solve_ms_mean": float(1e3 * self.solve_time / self.solves) if self.solves else None,
            "fallbacks": int(self.fallbacks),
            "workers": int(self.workers),
        }

    def summary_text(self) -> str:
        s = self.summary()
        f = lambda v, d=2: "-" if v is None else f"{v:.{d}f}"  # noqa: E731
        tgt = ", ".join(f"{c:g}" for c in self.target)
        return "\n".join([
            f"map {self.resolution}x{self.resolution}, target ({tgt}), extent {self.extent:g} m, "
            f"start heading {self.heading:g} rad; solver {self.solver}, mode {self.mode}, duration {self.duration:g} s",
            f"converged {s['converged']}/{s['cells']} cells; t_conv median {f(s['t_conv_median'])} s, "
            f"max {f(s['t_conv_max'])} s; t/LB median {f(s['ratio_median'], 3)}, max {f(s['ratio_max'], 3)}",
            f"computed in {self.elapsed:.2f} s with {self.workers} process(es): {f(s['cells_per_second'], 0)} cells/s, "
            f"{self.steps} control steps, solver {f(s['solve_ms_mean'], 3)} ms per solve; fallbacks {self.fallbacks}",
        ])

    # -- images ---------------------------------------------------------------------------
    def to_rgb(self, vmin: float | None = None, vmax: float | None = None, **kwargs: Any) -> np.ndarray:
        """:func:`map_to_rgb` of :attr:`t_conv`."""
        return map_to_rgb(self.t_conv, vmin, vmax, **kwargs)

    def save_png(self, path: str | Path, *, dpi: int = 120) -> None:
        """A heat map with a colour bar and the target (needs matplotlib).

        Raises
        ------
        ImportError
            Without matplotlib (the ``figures`` extra).
        """
        from matplotlib.backends.backend_agg import FigureCanvasAgg
        from matplotlib.figure import Figure

        fig = Figure(figsize=(6.4, 5.2))
        FigureCanvasAgg(fig)
        ax = fig.add_subplot(1, 1, 1)
        ax.set_facecolor((0.55, 0.55, 0.55))  # not converged: grey
        im = ax.imshow(np.ma.masked_invalid(self.t_conv), origin="lower", extent=self.bounds,
                       cmap="viridis", interpolation="nearest")
        cb = fig.colorbar(im, ax=ax)
        cb.set_label("time to converge [s]")
        tx, ty, tth = self.target
        L = 0.08 * self.extent
        ax.annotate("", xy=(tx + L * math.cos(tth), ty + L * math.sin(tth)), xytext=(tx, ty),
                    arrowprops={"arrowstyle": "->", "color": "red", "lw": 2})
        ax.plot([tx], [ty], "o", color="red", ms=4)
        s = self.summary()
        ax.set_title(f"{self.solver}: {s['converged']}/{s['cells']} converged, start heading {self.heading:.3g} rad "
                     "(grey: not converged)", fontsize=9)
        ax.set_xlabel("x [m]")
        ax.set_ylabel("y [m]")
        ax.set_aspect("equal")
        fig.tight_layout()
        fig.savefig(str(path), dpi=dpi)

    # -- files ----------------------------------------------------------------------------
    def meta(self) -> dict[str, Any]:
        return {
            "format": _FORMAT,
            "version": 1,
            "target": list(self.target),
            "heading": self.heading,
            "extent": self.extent,
            "resolution": self.resolution,
            "solver": self.solver,
            "mode": self.mode,
            "duration": self.duration,
            "early_stop": self.early_stop,
            "config": self.config,
            "elapsed": self.elapsed,
            "steps": self.steps,
            "solves": self.solves,
            "solve_time": self.solve_time,
            "fallbacks": self.fallbacks,
            "workers": self.workers,
            "summary": self.summary(),
        }

    def to_dict(self) -> dict[str, Any]:
        """JSON-ready: :meth:`meta` plus the arrays as nested lists (null where NaN)."""
        nan_null = lambda a: [[None if not math.isfinite(v) else v for v in row] for row in a.tolist()]  # noqa: E731
        return {**self.meta(), "x": self.x.tolist(), "y": self.y.tolist(),
                "t_conv": nan_null(self.t_conv), "lower_bound": self.lower_bound.tolist(),
                "final_pose": self.final_pose.tolist()}

    def save(self, path: str | Path) -> None:
        """Write ``.npz`` (arrays + metadata) or ``.json``, chosen by the extension.

        Raises
        ------
        ValueError
            For another extension, or when the file cannot be written.
        """
        path = Path(path)
        ext = path.suffix.lower()
        try:
            if ext == ".npz":
                with open(path, "wb") as fh:
                    np.savez_compressed(fh, x=self.x, y=self.y, t_conv=self.t_conv, lower_bound=self.lower_bound,
                                        final_pose=self.final_pose,
                                        meta=np.array(json.dumps(self.meta(), allow_nan=False)))
            elif ext == ".json":
                path.write_text(json.dumps(self.to_dict(), allow_nan=False), encoding="utf-8")
            else:
                raise ValueError(f"map file must end in .npz or .json, got {str(path)!r}")
        except OSError as exc:
            raise ValueError(f"cannot write map file {str(path)!r}: {exc.strerror or exc}") from None

    @classmethod
    def load(cls, path: str | Path) -> ConvergenceMap:
        """Read a file written by :meth:`save`."""
        return load_map(path)


def load_map(path: str | Path) -> ConvergenceMap:
    """Read a ``.npz`` or ``.json`` map written by :meth:`ConvergenceMap.save`.

    Raises
    ------
    ValueError
        If the file is missing, unreadable or not a map.
    """
    path = Path(path)
    ext = path.suffix.lower()
    where = f"map file {str(path)!r}"
    try:
        if ext == ".npz":
            with np.load(path, allow_pickle=False) as z:
                meta = json.loads(str(z["meta"]))
                arrays = {k: np.array(z[k], dtype=float) for k in _ARRAYS}
        elif ext == ".json":
            doc = json.loads(path.read_text(encoding="utf-8"))
            meta = doc
            arrays = {k: np.array([[math.nan if v is None else v for v in row] for row in doc[k]], dtype=float)
                      if k in ("t_conv", "lower_bound") else np.array(doc[k], dtype=float)
                      for k in _ARRAYS}
        else:
            raise ValueError(f"{where} must end in .npz or .json")
    except OSError as exc:
        raise ValueError(f"cannot read {where}: {exc.strerror or exc}") from None
    except (KeyError, TypeError, json.JSONDecodeError) as exc:
        raise ValueError(f"{where} is not a polarmpc convergence map ({type(exc).__name__}: {exc})") from None
    if not isinstance(meta, dict) or meta.get("format") != _FORMAT:
        raise ValueError(f"{where} is not a polarmpc convergence map")
    R = arrays["x"].shape[0]
    if (arrays["y"].shape != (R,) or arrays["t_conv"].shape != (R, R) or arrays["lower_bound"].shape != (R, R)
            or arrays["final_pose"].shape != (R, R, 3)):
        raise ValueError(f"{where}: inconsistent array shapes")
    return ConvergenceMap(
        x=arrays["x"], y=arrays["y"], t_conv=arrays["t_conv"], lower_bound=arrays["lower_bound"],
        final_pose=arrays["final_pose"],
        target=tuple(float(v) for v in meta["target"]), heading=float(meta["heading"]),  # type: ignore[arg-type]
        extent=float(meta["extent"]), solver=str(meta["solver"]), mode=str(meta["mode"]),
        duration=float(meta["duration"]),
        early_stop=None if meta.get("early_stop") is None else float(meta["early_stop"]),
        config=dict(meta.get("config") or {}), elapsed=float(meta.get("elapsed", 0.0)),
        steps=int(meta.get("steps", 0)), solves=int(meta.get("solves", 0)),
        solve_time=float(meta.get("solve_time", 0.0)), fallbacks=int(meta.get("fallbacks", 0)),
        workers=int(meta.get("workers", 1)),
    )


# -- colours -----------------------------------------------------------------------------
# matplotlib's viridis at 17 evenly spaced points (interpolated linearly in between).
_VIRIDIS = np.array([
    (68, 1, 84), (72, 24, 106), (71, 45, 123), (66, 64, 134), (59, 82, 139), (51, 99, 141), (44, 114, 142),
    (38, 130, 142), (33, 145, 140), (31, 160, 136), (40, 174, 128), (63, 188, 115), (94, 201, 98),
    (132, 212, 75), (173, 220, 48), (216, 226, 25), (253, 231, 37),
], dtype=float)


def map_to_rgb(
    values: Any,
    vmin: float | None = None,
    vmax: float | None = None,
    *,
    nan_rgb: Sequence[int] = (128, 128, 128),
    alpha: bool = False,
    nan_alpha: int = 0,
    origin: str = "upper",
) -> np.ndarray:
    """Colour a map (or any 2-D array) with viridis; NaN cells get ``nan_rgb``.

    Needs only numpy (the colour table is built in).

    Parameters
    ----------
    values : ConvergenceMap or array_like, shape (H, W)
        A map (its ``t_conv``) or values at ``[i, j]`` = ``(x[j], y[i])``.
    vmin, vmax : float, optional
        Colour range; default the finite minimum and maximum.
    nan_rgb : 3 ints
        Colour of NaN (not converged) cells.
    alpha : bool
        Return RGBA: opaque cells, NaN cells with alpha ``nan_alpha``.
    origin : {"upper", "lower"}
        ``"upper"`` (default): an image, row 0 is the *largest* y (north up), as image viewers
        and textures expect; ``"lower"``: array order, row 0 is ``y[0]``.

    Returns
    -------
    numpy.ndarray of uint8, shape (H, W, 3) or (H, W, 4)
    """
    if isinstance(values, ConvergenceMap):
        values = values.t_conv
    a = np.asarray(values, dtype=float)
    if a.ndim != 2:
        raise ValueError(f"values must be a 2-D array, got shape {a.shape}")
    if origin not in ("upper", "lower"):
        raise ValueError(f"origin must be 'upper' or 'lower', got {origin!r}")
    finite = np.isfinite(a)
    lo = float(np.min(a[finite])) if vmin is None and finite.any() else (0.0 if vmin is None else float(vmin))
    hi = float(np.max(a[finite])) if vmax is None and finite.any() else (1.0 if vmax is None else float(vmax))
    span = hi - lo if hi > lo else 1.0
    u = np.clip((np.where(finite, a, lo) - lo) / span, 0.0, 1.0) * (len(_VIRIDIS) - 1)
    i0 = np.minimum(np.floor(u).astype(int), len(_VIRIDIS) - 2)
    f = (u - i0)[..., None]
    rgb = (1.0 - f) * _VIRIDIS[i0] + f * _VIRIDIS[i0 + 1]
    rgb = np.where(finite[..., None], rgb, np.asarray(nan_rgb, dtype=float)[:3])
    out = np.rint(rgb).astype(np.uint8)
    if alpha:
        a_ch = np.where(finite, 255, int(nan_alpha)).astype(np.uint8)[..., None]
        out = np.concatenate([out, a_ch], axis=-1)
    return out[::-1] if origin == "upper" else out


# -- the computation ---------------------------------------------------------------------
@dataclass(frozen=True)
class _Chunk:
    """One picklable work item: a set of cells."""

    index: int
    cells: np.ndarray  # flat cell indices
    starts: np.ndarray  # (k, 3)
    target: tuple[float, float, float]
    solver: str
    config: MPCConfig
    mode: str
    n_steps: int
    hold_steps: int | None


@dataclass
class _ChunkResult:
    index: int
    cells: np.ndarray
    t_conv: np.ndarray
    final_pose: np.ndarray
    steps: int = 0
    solves: int = 0
    solve_time: float = 0.0
    fallbacks: int = 0


def _wrap(a: np.ndarray) -> np.ndarray:
    w = np.arctan2(np.sin(a), np.cos(a))
    w[w == -_PI] = _PI
    return w


class _Batch:
    """Vectorised RK4 over one sample for many cells (see the module docstring)."""

    def __init__(self, config: MPCConfig, target: tuple[float, float, float]) -> None:
        self.tx, self.ty, self.tth = target
        self.c, self.s = math.cos(self.tth), math.sin(self.tth)
        self.vmax, self.wmax = config.v_max, config.w_max
        self.k_theta = config.effective_k_theta
        self.hyst = config.switch_hysteresis
        self.h = config.T / config.substeps
        self.sub = config.substeps

    def _alpha_a(self, x: np.ndarray, y: np.ndarray, th: np.ndarray) -> tuple[np.ndarray, ...]:
        dx, dy = self.tx - x, self.ty - y
        dxp = self.c * dx + self.s * dy
        dyp = -self.s * dx + self.c * dy
        thp = _wrap(th - self.tth)
        rho = np.hypot(dxp, dyp)
        return rho, _wrap(np.arctan2(dyp, dxp) - thp), thp

    def _feedback(self, x, y, th, kind, case, kr, ka, kb, vh, wh, any_law: bool, any_rot: bool, polar=None):
        if not (any_law or any_rot):
            return vh, wh
        rho, al_a, thp = self._alpha_a(x, y, th) if polar is None else polar
        v, w = vh, wh
        if any_law:
            al = np.where(case == 1, al_a, _wrap(al_a + _PI))
            be = _wrap(-thp - al)
            law = kind == _LAW
            v = np.where(law, np.clip(case * kr * rho, -self.vmax, self.vmax), v)
            w = np.where(law, np.clip(ka * al + kb * be, -self.wmax, self.wmax), w)
        if any_rot:
            rot = kind == _ROTATE
            v = np.where(rot, 0.0, v)
            w = np.where(rot, np.clip(-self.k_theta * thp, -self.wmax, self.wmax), w)
        return v, w

    def advance(self, P: np.ndarray, kind: np.ndarray, case: np.ndarray, K: np.ndarray, U: np.ndarray) -> np.ndarray:
        """Poses after one sample. ``kind``: _HELD (input ``U``), _LAW (gains ``K``, case
        re-latched per substep), _ROTATE (rotate-in-place law)."""
        x, y, th = P[:, 0].copy(), P[:, 1].copy(), P[:, 2].copy()
        kr, ka, kb = K[:, 0], K[:, 1], K[:, 2]
        vh, wh = U[:, 0], U[:, 1]
        any_law = bool(np.any(kind == _LAW))
        any_rot = bool(np.any(kind == _ROTATE))
        h, hh, k6 = self.h, 0.5 * self.h, self.h / 6.0
        case = case.copy()
        for _ in range(self.sub):
            polar = None
            if any_law:
                # The case is latched per substep from the pose at its start (as simulate does).
                polar = self._alpha_a(x, y, th)  # also the first stage's
                if self.hyst > 0.0:
                    limit = np.where(case == 1, _HALF_PI + self.hyst, _HALF_PI - self.hyst)
                else:
                    limit = _HALF_PI
                case = np.where(np.abs(polar[1]) <= limit, 1, -1)
            fb = lambda a, b, c, pol=None: self._feedback(a, b, c, kind, case, kr, ka, kb, vh, wh,  # noqa: E731
                                                           any_law, any_rot, pol)
            v1, w1 = fb(x, y, th, polar)
            c1, s1 = v1 * np.cos(th), v1 * np.sin(th)
            x2, y2, t2 = x + hh * c1, y + hh * s1, th + hh * w1
            v2, w2 = fb(x2, y2, t2)
            c2, s2 = v2 * np.cos(t2), v2 * np.sin(t2)
            x3, y3, t3 = x + hh * c2, y + hh * s2, th + hh * w2
            v3, w3 = fb(x3, y3, t3)
            c3, s3 = v3 * np.cos(t3), v3 * np.sin(t3)
            x4, y4, t4 = x + h * c3, y + h * s3, th + h * w3
            v4, w4 = fb(x4, y4, t4)
            c4, s4 = v4 * np.cos(t4), v4 * np.sin(t4)
            x = x + k6 * (c1 + 2 * c2 + 2 * c3 + c4)
            y = y + k6 * (s1 + 2 * s2 + 2 * s3 + s4)
            th = th + k6 * (w1 + 2 * w2 + 2 * w3 + w4)
        return np.stack([x, y, th], axis=1)


def _inside(P: np.ndarray, target: tuple[float, float, float]) -> np.ndarray:
    # The same expressions as compute_metrics.
    rho = np.hypot(P[:, 0] - target[0], P[:, 1] - target[1])
    dth = np.abs(np.arctan2(np.sin(P[:, 2] - target[2]), np.cos(P[:, 2] - target[2])))
    return (rho < CONV_RHO) & (dth < CONV_THETA)


# In worker processes: the parent's cancel event and progress queue (set by the initializer).
_WORKER: dict[str, Any] = {}


def _init_worker(cancel: Any, queue: Any) -> None:
    _WORKER["cancel"], _WORKER["queue"] = cancel, queue


def _run_chunk_in_worker(job: _Chunk) -> _ChunkResult:
    q = _WORKER.get("queue")
    return _run_chunk(job, _WORKER.get("cancel"), None if q is None else q.put)


def _run_chunk(job: _Chunk, cancel: Any = None, on_cells: Callable[[int], Any] | None = None) -> _ChunkResult:
    """Lock-step closed loop of the cells of ``job``; returns their times to converge.

    ``on_cells(count)`` is called whenever cells finish (for progress); ``cancel.is_set()``
    is checked every control step.
    """
    cfg, target, n = job.config, job.target, job.n_steps
    m = job.starts.shape[0]
    ctrls = [build_controller(job.solver, cfg) for _ in range(m)]
    for c in ctrls:
        c.reset()
    probe = ctrls[0]
    if isinstance(probe, _PolarController) and type(probe).feedback is _PolarController.feedback:
        motion = "law"
    elif getattr(probe, "holds_input", False):
        motion = "held"
    else:
        motion = "scalar"  # an unknown feedback law: integrate each cell with simulate's own code
    zoh = job.mode == "zoh"
    batch = _Batch(cfg, target)
    P = np.array(job.starts, dtype=float)
    last_out = np.full(m, -1, dtype=np.int64)
    stop_run = np.zeros(m, dtype=np.int64)
    active = np.arange(m)
    res = _ChunkResult(job.index, job.cells, np.full(m, np.nan), P)
    hold = job.hold_steps
    for k in range(n + 1):
        if cancel is not None and cancel.is_set():
            raise MapCancelled("convergence map cancelled")
        inside = _inside(P[active], target)
        last_out[active[~inside]] = k
        if k == n or active.size == 0:
            break
        rows = P[active].tolist()
        cmds = [ctrls[i].step(rows[j], target) for j, i in enumerate(active.tolist())]
        res.steps += len(cmds)
        st = [c.solve_time for c in cmds]
        res.solves += sum(1 for t in st if t > 0.0)
        res.solve_time += float(sum(st))
        res.fallbacks += sum(1 for c in cmds if c.fallback)
        stopped = np.array([c.mode == "stop" for c in cmds])
        if hold is not None:
            stop_run[active] = np.where(stopped, stop_run[active] + 1, 0)
            done = stopped & (stop_run[active] >= hold)
            if done.any():
                # Stopped for good (exact, see the module docstring): the pose of sample k is
                # the pose of every later sample.
                fin = active[done]
                last_out[fin[~inside[done]]] = n
                keep = ~done
                active, cmds, stopped = active[keep], [c for c, d in zip(cmds, done) if not d], stopped[keep]
                if on_cells is not None:
                    on_cells(int(fin.size))
        move = ~stopped
        if zoh:
            move &= np.array([not (c.v == 0.0 and c.w == 0.0) for c in cmds], dtype=bool)
        if not move.any():
            continue
        idx = active[move]
        mc = [c for c, mv in zip(cmds, move) if mv]
        if motion == "scalar":
            for i, c in zip(idx.tolist(), mc):
                P[i] = advance_interval(ctrls[i], tuple(P[i].tolist()), target, c, (0.0, 0.0, 0.0), job.mode,
                                cfg.substeps, cfg.T / cfg.substeps)
            continue
        if zoh or motion == "held":
            kind = np.full(idx.size, _HELD)
        else:
            kind = np.array([_ROTATE if c.mode == "rotate" else _LAW for c in mc])
        U = np.array([(c.v, c.w) for c in mc], dtype=float)
        K = np.array([c.gains for c in mc], dtype=float) if motion == "law" else np.zeros((idx.size, 3))
        case = np.array([c.case for c in mc], dtype=np.int64)
        P[idx] = batch.advance(P[idx], kind, case, K, U)
    if on_cells is not None and active.size:
        on_cells(int(active.size))
    conv = last_out < n
    res.t_conv = np.where(conv, (last_out + 1) * cfg.T, np.nan)
    return res


def _check_number(name: str, value: Any, lo: float, hi: float, lo_open: bool = False) -> float:
    if isinstance(value, bool) or not isinstance(value, (int, float, np.integer, np.floating)):
        raise ValueError(f"{name} must be a number, got {value!r}")
    v = float(value)
    if not (math.isfinite(v) and (v > lo if lo_open else v >= lo) and v <= hi):
        raise ValueError(f"{name} must be in {'(' if lo_open else '['}{lo:g}, {hi:g}], got {value!r}")
    return v


def grid_axes(target: Sequence[float], extent: float, resolution: int) -> tuple[np.ndarray, np.ndarray]:
    """Cell centres ``(x, y)`` of the grid (see the module docstring)."""
    step = 2.0 * extent / resolution
    off = -extent + (np.arange(resolution) + 0.5) * step
    return target[0] + off, target[1] + off


def convergence_map(
    target: Sequence[float] = (0.0, 0.0, 0.0),
    extent: float = DEFAULT_EXTENT,
    resolution: int = DEFAULT_RESOLUTION,
    heading: float = 0.0,
    solver: str = "exact",
    config: MPCConfig | None = None,
    *,
    duration: float = DEFAULT_DURATION,
    mode: str | None = None,
    early_stop: float | None = DEFAULT_EARLY_STOP,
    workers: int = 0,
    progress: Any = None,
    cancel: Any = None,
    chunks: int | None = None,
) -> ConvergenceMap:
    """Time to converge from every cell of a grid of start positions (fixed start heading).

    Parameters
    ----------
    target : array_like, shape (3,)
        Target pose ``(x, y, theta)``.
    extent : float
        Half-width of the square of start positions around the target (m), in (0, 1e4].
    resolution : int
        Cells per side, in [1, 1000]; the map has ``resolution**2`` runs.
    heading : float
        Start heading of every cell (rad, world frame).
    solver : {"exact", "qp", "reference", "constant", "nmpc"}
        Controller (see :func:`~polarmpc_core.evaluate.build_controller`).
    config : MPCConfig, optional
        Defaults to ``MPCConfig()``.
    duration : float
        Simulated seconds per cell at most, in (0, 1e4]; runs not converged by then are NaN.
    mode : {"continuous", "zoh"}, optional
        Defaults to ``config.mode``.
    early_stop : float or None
        Finish a cell after this many seconds in ``"stop"`` mode (exact; see the module
        docstring); None simulates every cell for the full ``duration``.
    workers : int
        Processes, 0 = one per CPU (default), 1 = in this process.
    progress : None, bool or callable
        As for :func:`~polarmpc_core.evaluate`: ``progress(done_cells, total_cells)``, or a
        bar on a terminal.
    cancel : object with ``is_set()``, optional
        E.g. a ``threading.Event``; when set, the computation stops within a control step
        (the worker processes see it too) and raises :class:`MapCancelled`.
    chunks : int, optional
        Work items (default: 8 per process, at most one per cell).

    Returns
    -------
    ConvergenceMap

    Raises
    ------
    ValueError
        For invalid arguments.
    MapCancelled
        When ``cancel`` is set.
    """
    t0 = time.perf_counter()
    tgt = as_pose(target, "target")
    ext = _check_number("extent", extent, 0.0, 1e4, lo_open=True)
    if isinstance(resolution, bool) or not isinstance(resolution, (int, np.integer)) or not 1 <= resolution <= MAX_RESOLUTION:
        raise ValueError(f"resolution must be an integer in [1, {MAX_RESOLUTION}], got {resolution!r}")
    R = int(resolution)
    hd = _check_number("heading", heading, -1e6, 1e6)
    if solver not in SOLVER_CHOICES:
        raise ValueError(f"solver must be one of {', '.join(SOLVER_CHOICES)}, got {solver!r}")
    cfg = MPCConfig() if config is None else config
    if not isinstance(cfg, MPCConfig):
        raise ValueError(f"config must be an MPCConfig, got {type(cfg).__name__}")
    probe = build_controller(solver, cfg)  # fails early (e.g. nmpc without CasADi)
    mode = cfg.mode if mode is None else mode
    if mode not in MODES:
        raise ValueError(f"mode must be one of {', '.join(MODES)}, got {mode!r}")
    dur = _check_number("duration", duration, 0.0, 1e4, lo_open=True)
    n_steps = max(1, int(round(dur / cfg.T)))
    if early_stop is None:
        hold = None
    else:
        es = _check_number("early_stop", early_stop, 0.0, 1e4)
        hold = max(1, int(math.ceil(es / cfg.T - 1e-9)))
    n_cells = R * R
    n_workers = _check_workers(workers, n_cells)
    if chunks is None:
        # Large chunks vectorise well (measured: ~30 % less time per step at 1000 cells than
        # at 250); a multiple of the workers, at least two each, keeps the load balanced.
        n_chunks = min(n_cells, n_workers * max(2 if n_workers > 1 else 1, math.ceil(n_cells / (_CHUNK_CELLS * n_workers))))
    else:
        if isinstance(chunks, bool) or not isinstance(chunks, (int, np.integer)) or chunks < 1:
            raise ValueError(f"chunks must be a positive integer, got {chunks!r}")
        n_chunks = min(int(chunks), n_cells)

    xs, ys = grid_axes(tgt, ext, R)
    X, Y = np.meshgrid(xs, ys)  # [i, j] = (x[j], y[i])
    starts = np.stack([X.ravel(), Y.ravel(), np.full(n_cells, hd)], axis=1)
    lb = np.array([lower_bound(s, [tgt], cfg.v_max, cfg.w_max) for s in starts.tolist()]).reshape(R, R)
    jobs = [
        _Chunk(c, np.arange(c, n_cells, n_chunks), starts[c::n_chunks], tgt, solver, cfg, mode, n_steps, hold)
        for c in range(n_chunks)
    ]
    if n_workers > 1:
        # One step here first: one-off work (JIT compilation of a solver, building an NLP or
        # a canonicalised QP) is then done once and inherited by forked workers.
        probe.step(tuple(starts[0].tolist()), tgt)
    report = _progress_callback(progress, n_cells)
    t_flat = np.full(n_cells, np.nan)
    final = np.full((n_cells, 3), np.nan)
    totals = [0, 0, 0.0, 0]
    shown = [0, 0]  # cells reported finished so far; cells of completed chunks

    def cells_done(count: int) -> None:  # a lower bound on the finished cells, monotonic
        shown[0] = min(n_cells, max(shown[0] + int(count), shown[1]))
        report(shown[0], n_cells)

    def collect(r: _ChunkResult) -> None:
        t_flat[r.cells] = r.t_conv
        final[r.cells] = r.final_pose
        totals[0] += r.steps
        totals[1] += r.solves
        totals[2] += r.solve_time
        totals[3] += r.fallbacks
        shown[1] += len(r.cells)
        if shown[1] > shown[0]:
            cells_done(0)

    try:
        if n_workers == 1:
            for job in jobs:
                collect(_run_chunk(job, cancel, cells_done))
        else:
            _run_parallel(jobs, n_workers, collect, cells_done, cancel)
    finally:
        report(None, n_cells)
    return ConvergenceMap(
        x=xs, y=ys, t_conv=t_flat.reshape(R, R), lower_bound=lb, final_pose=final.reshape(R, R, 3), target=tgt, heading=hd, extent=ext,
        solver=solver, mode=mode, duration=n_steps * cfg.T, early_stop=None if hold is None else hold * cfg.T,
        config=cfg.to_dict(), elapsed=time.perf_counter() - t0, steps=int(totals[0]), solves=int(totals[1]),
        solve_time=float(totals[2]), fallbacks=int(totals[3]), workers=n_workers,
    )


def _run_parallel(
    jobs: list[_Chunk], n_workers: int, collect: Callable[[_ChunkResult], None],
    cells_done: Callable[[int], None], cancel: Any,
) -> None:
    ctx = multiprocessing.get_context(_start_method())
    queue = ctx.Queue()
    stop = ctx.Event()
    pool = ProcessPoolExecutor(max_workers=n_workers, mp_context=ctx, initializer=_init_worker,
                               initargs=(stop, queue))

    def drain() -> None:
        n = 0
        try:
            while True:
                n += queue.get_nowait()
        except Empty:
            pass
        if n:
            cells_done(n)

    try:
        pending = {pool.submit(_run_chunk_in_worker, job) for job in jobs}
        while pending:
            finished, pending = wait(pending, timeout=0.1, return_when=FIRST_COMPLETED)
            drain()
            for fut in finished:
                collect(fut.result())
            if cancel is not None and cancel.is_set():
                stop.set()
                raise MapCancelled("convergence map cancelled")
    except BaseException:
        # The workers see the event at their next control step; waiting for them also keeps
        # the event and the queue alive while a worker may still be starting.
        stop.set()
        pool.shutdown(wait=True, cancel_futures=True)
        raise
    finally:
        queue.close()
    pool.shutdown(wait=True)
