"""``polarmpc figures``: the paper's §5 figures, reproduced with this implementation.

Files (PNG and SVG each, in ``--out DIR``)::

    fig05_trajectories        Fig. 5   trajectories from eight starting points (exact MPC)
    fig06_trajectory_start3   Fig. 6   the trajectory from start #3
    fig07_errors_start3       Fig. 7   position and angle errors rho, alpha, beta
    fig08_velocities_start3   Fig. 8   linear and angular velocities
    fig09_gains_start3        Fig. 9   optimal feedback factors k_rho, k_alpha, k_beta
    fig10_trajectory_start4   Fig. 10  the trajectory from start #4
    fig11_errors_start4       Fig. 11  its position and angle errors
    fig12_sequence3           Fig. 12  one start, three consecutive targets (sequence3)
    cmp_constant_gains        exact MPC vs the constant Siegwart gains: paths, t_conv of all 8 starts
    t_sensitivity             T = 0.05, 0.1, 0.2 s: paths from three starts, t_conv of all 8

matplotlib is imported lazily (the ``figures`` extra); the rest of the core never needs it.
The paper gives no numbered start poses and no T: the starts are :data:`STARTS` (1.5 m
from the target, headings chosen to exercise forward, lateral and backward cases) and
T = 0.1 s (:class:`~polarmpc_core.MPCConfig` defaults).

CLI wiring (``polarmpc_core/cli.py``)::

    from .figures import add_figures_parser, cmd_figures   # with the other imports
    add_figures_parser(sub)                                 # in build_parser(), after _add_map(sub)
    "figures": cmd_figures,                                 # in main()'s commands dict
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Callable, Sequence

import numpy as np

from .config import MPCConfig
from .controllers import make_controller
from .metrics import RunMetrics, compute_metrics
from .simulate import Trajectory, simulate

__all__ = ["STARTS", "TARGET", "SEQUENCE3", "FIGURES", "main_figures", "add_figures_parser", "cmd_figures",
           "run_figures"]

TARGET = (0.0, 0.0, 0.0)
#: Starting points #1..#8 of Fig. 5 (x, y, theta), 1.5 m from the target.
STARTS: tuple[tuple[float, float, float], ...] = (
    (-1.5, 0.0, 0.0),
    (-1.06, 1.06, -math.pi / 2),
    (0.0, 1.5, math.pi),
    (1.06, 1.06, math.pi / 2),
    (1.5, 0.0, 0.0),
    (1.06, -1.06, math.pi),
    (0.0, -1.5, math.pi / 2),
    (-1.06, -1.06, math.pi / 4),
)
#: The sequence3 scenario of Fig. 12 (polarmpc_core/data/sequence3.json).
SEQUENCE3 = ((-1.5, -1.0, 0.0), ((0.0, 0.0, math.pi / 2), (1.0, 1.0, 0.0), (2.0, 0.0, -math.pi / 2)))

_C_EXACT = "#1f5fbf"
_C_CONST = "#e07010"
_T_COLORS = {0.05: "#2a9d4a", 0.1: "#1f5fbf", 0.2: "#c0307a"}


def _plt() -> Any:
    try:
        import matplotlib
    except ImportError:  # pragma: no cover - depends on the environment
        raise ValueError("polarmpc figures needs matplotlib: pip install 'polarmpc[figures]'") from None
    matplotlib.use("Agg", force=False)
    import matplotlib.pyplot as plt

    plt.rcParams.update({
        "figure.dpi": 100, "savefig.dpi": 90, "font.size": 9, "axes.grid": True, "grid.alpha": 0.3,
        "axes.spines.top": False, "axes.spines.right": False, "legend.fontsize": 8, "lines.linewidth": 1.4,
        "svg.fonttype": "none", "path.simplify": True, "path.simplify_threshold": 0.5,
    })
    return plt


@dataclass
class _Runs:
    """Simulations shared between figures (each computed once)."""

    solver: str
    duration: float
    cache: dict[tuple, Trajectory]

    def get(self, start: Sequence[float], targets: Any, *, solver: str | None = None, T: float = 0.1,
            duration: float | None = None) -> Trajectory:
        s = solver or self.solver
        key = (s, tuple(start), repr(targets), T, duration)
        if key not in self.cache:
            cfg = MPCConfig().replace(T=T)
            self.cache[key] = simulate(make_controller(s, cfg), start, targets,
                                       duration=self.duration if duration is None else duration)
        return self.cache[key]


def _arrow(ax: Any, pose: Sequence[float], color: str, size: float = 0.16, **kw: Any) -> None:
    ax.annotate("", xy=(pose[0] + size * math.cos(pose[2]), pose[1] + size * math.sin(pose[2])),
                xytext=(pose[0], pose[1]), arrowprops=dict(arrowstyle="-|>", color=color, lw=1.3, **kw))


def _xy_axes(ax: Any, title: str) -> None:
    ax.set_aspect("equal", adjustable="datalim")
    ax.set_xlabel("x [m]")
    ax.set_ylabel("y [m]")
    ax.set_title(title)


def _target(ax: Any, pose: Sequence[float], label: str | None = "target") -> None:
    ax.plot([pose[0]], [pose[1]], marker="*", ms=11, color="#228b22", zorder=5, ls="none", label=label)
    _arrow(ax, pose, "#228b22", 0.22)


def _path(ax: Any, traj: Trajectory, color: str, label: str | None = None, **kw: Any) -> None:
    ax.plot(traj.poses[:, 0], traj.poses[:, 1], color=color, label=label, **kw)


def _conv_text(m: RunMetrics) -> str:
    return f"t_conv {m.t_conv:.1f} s (t/LB {m.ratio:.2f})" if m.converged and m.t_conv is not None else "not converged"


def _trim(traj: Trajectory, extra: float = 1.5) -> slice:
    """Rows up to shortly after convergence (the time axis of the paper's plots)."""
    m = compute_metrics(traj)
    if m.t_conv is None:
        return slice(None)
    return slice(0, int(min(len(traj), round((m.t_conv + extra) / traj.T) + 1)))


# -- the figures ---------------------------------------------------------------------------------
def fig05(plt: Any, runs: _Runs) -> Any:
    fig, ax = plt.subplots(figsize=(5.6, 5.0))
    for i, st in enumerate(STARTS):
        traj = runs.get(st, TARGET)
        _path(ax, traj, _C_EXACT, "exact MPC" if i == 0 else None)
        _arrow(ax, st, "#555555")
        ax.annotate(f"#{i + 1}", (st[0], st[1]), textcoords="offset points", xytext=(-14, 6), fontsize=8)
    _target(ax, TARGET)
    _xy_axes(ax, "Fig. 5: trajectories from several starting points")
    ax.legend(loc="lower right")
    return fig


def _fig_trajectory(plt: Any, runs: _Runs, index: int, fig_no: int) -> Any:
    st = STARTS[index]
    traj = runs.get(st, TARGET)
    m = compute_metrics(traj)
    fig, ax = plt.subplots(figsize=(5.0, 4.2))
    _path(ax, traj, _C_EXACT, "exact MPC")
    sl = _trim(traj, 0.0)
    for k in range(0, len(traj.t[sl]), max(1, int(round(0.5 / traj.T)))):
        _arrow(ax, traj.poses[k], _C_EXACT, 0.1)
    _arrow(ax, st, "#555555")
    _target(ax, TARGET)
    _xy_axes(ax, f"Fig. {fig_no}: trajectory from point #{index + 1}\n{_conv_text(m)}")
    ax.legend(loc="best")
    return fig


def _fig_errors(plt: Any, runs: _Runs, index: int, fig_no: int) -> Any:
    traj = runs.get(STARTS[index], TARGET)
    sl = _trim(traj)
    fig, ax = plt.subplots(figsize=(5.6, 3.4))
    ax.plot(traj.t[sl], traj.rho[sl], label="ρ [m]", color="#1f5fbf")
    ax.plot(traj.t[sl], traj.alpha[sl], label="α [rad]", color="#e07010")
    ax.plot(traj.t[sl], traj.beta[sl], label="β [rad]", color="#2a9d4a")
    ax.set_xlabel("t [s]")
    ax.set_title(f"Fig. {fig_no}: position and angle errors (point #{index + 1})")
    ax.text(0.98, 0.3, "once ρ ≈ 0, α and β are undefined;\nα + β = heading error → 0", transform=ax.transAxes,
            ha="right", va="center", fontsize=7, color="#666666")
    ax.legend()
    return fig


def fig08(plt: Any, runs: _Runs) -> Any:
    traj = runs.get(STARTS[2], TARGET)
    sl = _trim(traj)
    fig, (a1, a2) = plt.subplots(2, 1, figsize=(5.6, 4.2), sharex=True)
    a1.plot(traj.t[sl], traj.inputs[sl, 0], color="#1f5fbf")
    a1.axhline(0.5, color="grey", ls=":", lw=1)
    a1.axhline(-0.5, color="grey", ls=":", lw=1)
    a1.set_ylabel("v [m/s]")
    a1.set_title("Fig. 8: linear and angular velocities (point #3)")
    a2.plot(traj.t[sl], traj.inputs[sl, 1], color="#e07010")
    a2.set_ylabel("ω [rad/s]")
    a2.set_xlabel("t [s]")
    return fig


def fig09(plt: Any, runs: _Runs) -> Any:
    traj = runs.get(STARTS[2], TARGET)
    sl = _trim(traj)
    mpc = traj.mode[sl] == "mpc"
    fig, ax = plt.subplots(figsize=(5.6, 3.4))
    for j, (name, color) in enumerate((("k_ρ", "#1f5fbf"), ("k_α", "#e07010"), ("k_β", "#2a9d4a"))):
        g = np.where(mpc, traj.gains[sl, j], np.nan)
        ax.step(traj.t[sl], g, where="post", label=name, color=color)
    for j, (k, color) in enumerate(((3.0, "#1f5fbf"), (8.0, "#e07010"), (-1.5, "#2a9d4a"))):
        ax.axhline(k, color=color, ls=":", lw=1, label="constant gains" if j == 0 else None)
    ax.set_xlabel("t [s]")
    ax.set_title("Fig. 9: optimal feedback factors (point #3; dotted: constant)")
    ax.legend(ncol=2)
    return fig


def fig12(plt: Any, runs: _Runs) -> Any:
    start, targets = SEQUENCE3
    traj = runs.get(start, targets, duration=max(runs.duration, 20.0))
    m = compute_metrics(traj)
    fig, ax = plt.subplots(figsize=(5.6, 4.4))
    _path(ax, traj, _C_EXACT, "exact MPC")
    _arrow(ax, start, "#555555")
    for i, tg in enumerate(targets):
        _target(ax, tg, "targets" if i == 0 else None)
        ax.annotate(f"#{i + 1}", (tg[0], tg[1]), textcoords="offset points", xytext=(6, 6), fontsize=8)
    _xy_axes(ax, f"Fig. 12: three consecutive targets\n{_conv_text(m)}")
    ax.legend(loc="lower right")
    return fig


def _bars(ax: Any, values: np.ndarray, labels: Sequence[str], colors: Sequence[str], title: str) -> None:
    """Grouped bars: ``values[start, series]`` (NaN: did not converge, drawn as an x)."""
    n, m = values.shape
    w = 0.8 / m
    x = np.arange(n)
    handles = []
    for j in range(m):
        off = x + (j - (m - 1) / 2) * w
        handles.append(ax.bar(off, np.nan_to_num(values[:, j], nan=0.0), w, color=colors[j], label=labels[j]))
        miss = np.isnan(values[:, j])
        ax.plot(off[miss], np.full(miss.sum(), 0.2), "x", color=colors[j], ms=7)
    ax.set_xticks(x, [f"#{i + 1}" for i in range(n)])
    ax.set_xlabel("starting point")
    ax.set_ylabel("t_conv [s]")
    ax.set_title(title)
    med = np.nanmedian(values, axis=0)
    ax.legend(handles, [f"{lab} (median {v:.1f} s)" for lab, v in zip(labels, med)], loc="upper center", ncol=m,
              bbox_to_anchor=(0.5, -0.14), frameon=False)


def _tconv(traj: Trajectory) -> float:
    m = compute_metrics(traj)
    return m.t_conv if m.t_conv is not None else float("nan")


def cmp_constant(plt: Any, runs: _Runs) -> Any:
    fig, (a1, a2) = plt.subplots(1, 2, figsize=(9.6, 4.6))
    for n, i in enumerate((1, 2, 5, 6)):
        e = runs.get(STARTS[i], TARGET)
        c = runs.get(STARTS[i], TARGET, solver="constant")
        _path(a1, e, _C_EXACT, "exact MPC" if n == 0 else None)
        _path(a1, c, _C_CONST, "constant gains" if n == 0 else None, ls="--")
        _arrow(a1, STARTS[i], "#555555")
        a1.annotate(f"#{i + 1}", STARTS[i][:2], textcoords="offset points", xytext=(-14, 6), fontsize=8)
    _target(a1, TARGET)
    _xy_axes(a1, "exact MPC vs constant gains (Siegwart 3, 8, -1.5)")
    a1.legend(loc="lower right")
    vals = np.array([[_tconv(runs.get(st, TARGET)), _tconv(runs.get(st, TARGET, solver="constant"))]
                     for st in STARTS])
    _bars(a2, vals, ("exact MPC", "constant gains"), (_C_EXACT, _C_CONST), "convergence time (ρ < 1 cm, |Δθ| < 0.02)")
    fig.tight_layout()
    return fig


def t_sensitivity(plt: Any, runs: _Runs) -> Any:
    fig, (a1, a2) = plt.subplots(1, 2, figsize=(9.6, 4.6))
    Ts = (0.05, 0.1, 0.2)
    for n, i in enumerate((1, 2, 7)):
        for T in Ts:
            _path(a1, runs.get(STARTS[i], TARGET, T=T), _T_COLORS[T], f"T = {T:g} s" if n == 0 else None)
        _arrow(a1, STARTS[i], "#555555")
        a1.annotate(f"#{i + 1}", STARTS[i][:2], textcoords="offset points", xytext=(-14, 6), fontsize=8)
    _target(a1, TARGET)
    _xy_axes(a1, "sampling time T: paths (exact MPC)")
    a1.legend(loc="lower right")
    vals = np.array([[_tconv(runs.get(st, TARGET, T=T)) for T in Ts] for st in STARTS])
    _bars(a2, vals, [f"T = {T:g} s" for T in Ts], [_T_COLORS[T] for T in Ts], "convergence time vs T (exact MPC)")
    fig.tight_layout()
    return fig


FIGURES: dict[str, Callable[[Any, _Runs], Any]] = {
    "fig05_trajectories": fig05,
    "fig06_trajectory_start3": lambda plt, r: _fig_trajectory(plt, r, 2, 6),
    "fig07_errors_start3": lambda plt, r: _fig_errors(plt, r, 2, 7),
    "fig08_velocities_start3": fig08,
    "fig09_gains_start3": fig09,
    "fig10_trajectory_start4": lambda plt, r: _fig_trajectory(plt, r, 3, 10),
    "fig11_errors_start4": lambda plt, r: _fig_errors(plt, r, 3, 11),
    "fig12_sequence3": fig12,
    "cmp_constant_gains": cmp_constant,
    "t_sensitivity": t_sensitivity,
}


def run_figures(out_dir: str | Path, *, names: Sequence[str] | None = None, solver: str = "exact",
                duration: float = 10.0, formats: Sequence[str] = ("png", "svg"),
                log: Callable[[str], None] | None = None) -> list[Path]:
    """Write the figures ``names`` (default all) to ``out_dir``; returns the files written.

    Raises:
        ValueError: Unknown figure name or format, bad duration, or matplotlib missing.
    """
    names = list(FIGURES) if names is None else list(names)
    unknown = [n for n in names if n not in FIGURES]
    if unknown:
        raise ValueError(f"unknown figure(s) {', '.join(unknown)}; choose from {', '.join(FIGURES)}")
    bad = [f for f in formats if f not in ("png", "svg")]
    if bad:
        raise ValueError(f"unknown format(s) {', '.join(bad)}; choose png and/or svg")
    if not (math.isfinite(duration) and 0.5 <= duration <= 120.0):
        raise ValueError(f"duration must be in [0.5, 120] s, got {duration!r}")
    plt = _plt()
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    runs = _Runs(solver, duration, {})
    written: list[Path] = []
    for name in names:
        t0 = time.perf_counter()
        fig = FIGURES[name](plt, runs)
        if not fig.get_constrained_layout():
            fig.tight_layout()
        for fmt in formats:
            p = out / f"{name}.{fmt}"
            fig.savefig(p, format=fmt, metadata={"Date": None} if fmt == "svg" else None)
            written.append(p)
        plt.close(fig)
        if log is not None:
            log(f"{name}: {time.perf_counter() - t0:.1f} s")
    return written


def main_figures(out_dir: str = "figures", *, names: Sequence[str] | None = None, solver: str = "exact",
                 duration: float = 10.0, formats: Sequence[str] = ("png", "svg"), quiet: bool = False) -> int:
    """Entry point of ``polarmpc figures``: 0 on success (errors raise ValueError)."""
    say = None if quiet else (lambda msg: print(msg, flush=True))
    files = run_figures(out_dir, names=names, solver=solver, duration=duration, formats=formats, log=say)
    if not quiet:
        print(f"wrote {len(files)} files to {out_dir}")
    return 0


def add_figures_parser(subparsers: Any) -> Any:
    """Add the ``figures`` subcommand to the ``polarmpc`` parser's subparsers."""
    p = subparsers.add_parser(
        "figures", help="reproduce the paper's figures (needs matplotlib)",
        description="Reproduce the paper's §5 figures (Fig. 5-12), the comparison with constant gains and the "
                    "T-sensitivity as PNG and SVG (needs the figures extra: matplotlib).",
    )
    p.add_argument("--out", default="figures", metavar="DIR", help="output directory (default: figures)")
    p.add_argument("--only", action="append", choices=tuple(FIGURES), metavar="NAME",
                   help=f"only this figure (repeatable): {', '.join(FIGURES)}")
    p.add_argument("--solver", default="exact", choices=("exact", "qp", "constant"),
                   help="gain solver of the MPC runs (default exact)")
    p.add_argument("--duration", type=float, default=10.0, metavar="SEC",
                   help="simulated seconds per run (default 10; sequence3 uses at least 20)")
    p.add_argument("--format", action="append", choices=("png", "svg"), dest="formats",
                   help="output format (repeatable; default png and svg)")
    p.add_argument("--quiet", action="store_true", help="print nothing")
    return p


def cmd_figures(args: Any) -> int:
    """Handler of ``polarmpc figures`` (``args`` from :func:`add_figures_parser`)."""
    return main_figures(args.out, names=args.only, solver=args.solver, duration=args.duration,
                        formats=args.formats or ("png", "svg"), quiet=args.quiet)


def _standalone(argv: Sequence[str] | None = None) -> int:
    """``python -m polarmpc_core.figures [--out DIR] ...`` (the same options as ``polarmpc figures``)."""
    import argparse
    import sys

    parser = argparse.ArgumentParser(prog="python -m polarmpc_core.figures")
    sub = parser.add_subparsers(dest="command")
    add_figures_parser(sub)
    args = parser.parse_args(["figures", *(sys.argv[1:] if argv is None else argv)])
    try:
        return cmd_figures(args)
    except ValueError as exc:
        print(f"polarmpc figures: error: {exc}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    raise SystemExit(_standalone())
