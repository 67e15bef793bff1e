"""Benchmark of the convexified QP gain solver (SPEC §5.1) against the exact solver.

For each scenario of a set (default the ring benchmark, ``ring64``) and each simulation mode,
the closed loop is driven by ``PolarMPC`` with the QP solver. At every control step the same
state is also handed to

* the exact solver (:func:`~polarmpc_core.gains.solve_exact`), warm-started from its own
  previous result on the same states, and
* optionally the QP through CVXPY's ``problem.solve`` (``backend="cvxpy"``), warm-started
  from the same result as the driving QP, to show what the direct Clarabel path saves,

so all timings come from one run on the same closed-loop states. Printed per mode: wall time
per control step (median, p95; and the process CPU time, which other load on the machine
disturbs less), convex solves per step, the time inside Clarabel versus the CVXPY/Python
overhead, the cost gap to the exact solver, and the closed-loop result.

Usage::

    python benchmarks/bench_qp.py                    # ring64, continuous and zoh
    python benchmarks/bench_qp.py --cases 16 --no-cvxpy
    python benchmarks/bench_qp.py --set sequence3 --modes continuous
"""

from __future__ import annotations

import argparse
import sys
import time
from dataclasses import dataclass, field

import numpy as np

from polarmpc_core import MPCConfig, PolarMPC, compute_metrics, load_scenarios, simulate
from polarmpc_core.gains import GainResult, solve_exact
from polarmpc_core.qp import solve_qp


@dataclass
class _Samples:
    """Per-control-step measurements of one mode."""

    qp_ms: list[float] = field(default_factory=list)
    qp_cpu_ms: list[float] = field(default_factory=list)
    qp_solves: list[int] = field(default_factory=list)
    qp_clarabel_ms: list[float] = field(default_factory=list)
    qp_convex_ms: list[float] = field(default_factory=list)
    cvx_ms: list[float] = field(default_factory=list)
    cvx_solves: list[int] = field(default_factory=list)
    cvx_clarabel_ms: list[float] = field(default_factory=list)
    cvx_convex_ms: list[float] = field(default_factory=list)
    exact_ms: list[float] = field(default_factory=list)
    exact_cpu_ms: list[float] = field(default_factory=list)
    gap: list[float] = field(default_factory=list)
    statuses: dict[str, int] = field(default_factory=dict)


class _Recorder:
    """``solve_fn`` for PolarMPC: solves with the QP, measures the others on the same state."""

    def __init__(self, samples: _Samples, with_cvxpy: bool) -> None:
        self.s = samples
        self.with_cvxpy = with_cvxpy
        self.exact_prev: GainResult | None = None

    def reset(self) -> None:
        self.exact_prev = None

    def __call__(self, x: np.ndarray, config: MPCConfig, warm: object) -> GainResult:
        s = self.s
        c0, t0 = time.process_time(), time.perf_counter()
        res = solve_qp(x, config, warm)
        s.qp_ms.append(1e3 * (time.perf_counter() - t0))
        s.qp_cpu_ms.append(1e3 * (time.process_time() - c0))
        s.qp_solves.append(res.iterations)
        s.qp_clarabel_ms.append(1e3 * res.info.get("solver_time", 0.0))
        s.qp_convex_ms.append(1e3 * res.info.get("convex_time", 0.0))
        s.statuses[res.status] = s.statuses.get(res.status, 0) + 1
        if self.with_cvxpy:
            t0 = time.perf_counter()
            alt = solve_qp(x, config, warm, backend="cvxpy")
            s.cvx_ms.append(1e3 * (time.perf_counter() - t0))
            s.cvx_solves.append(alt.iterations)
            s.cvx_clarabel_ms.append(1e3 * alt.info.get("solver_time", 0.0))
            s.cvx_convex_ms.append(1e3 * alt.info.get("convex_time", 0.0))
        c0, t0 = time.process_time(), time.perf_counter()
        ex = solve_exact(x, config, self.exact_prev)
        s.exact_ms.append(1e3 * (time.perf_counter() - t0))
        s.exact_cpu_ms.append(1e3 * (time.process_time() - c0))
        self.exact_prev = ex
        if res.ok and ex.ok and ex.cost > 0.0:
            s.gap.append((res.cost - ex.cost) / ex.cost)
        return res


def _pct(values: list[float], q: float) -> float:
    return float(np.percentile(values, q)) if values else float("nan")


def run_mode(cases: list, config: MPCConfig, with_cvxpy: bool, duration: float) -> dict:
    """Closed loop of every case in one mode.

    Parameters
    ----------
    cases : list of Scenario
    config : MPCConfig
        Its ``mode`` is the simulation mode.
    with_cvxpy : bool
        Also time the ``problem.solve`` back end on every state.
    duration : float
        Simulated seconds per case.

    Returns
    -------
    dict
        The figures of one column of the table (see :func:`print_table`).
    """
    samples = _Samples()
    rec = _Recorder(samples, with_cvxpy)
    ctrl = PolarMPC(config, solve_fn=rec)
    conv, ratios, fallbacks = 0, [], 0
    for case in cases:
        rec.reset()
        traj = simulate(ctrl, case.start, case.targets, duration=duration)
        m = compute_metrics(traj)
        conv += int(m.converged)
        fallbacks += m.fallbacks
        if m.ratio is not None:
            ratios.append(m.ratio)
    s = samples
    gap = np.array(s.gap)
    out = {
        "steps": len(s.qp_ms),
        "qp_med": _pct(s.qp_ms, 50), "qp_p95": _pct(s.qp_ms, 95),
        "qp_cpu_med": _pct(s.qp_cpu_ms, 50), "qp_cpu_p95": _pct(s.qp_cpu_ms, 95),
        "qp_solves_mean": float(np.mean(s.qp_solves)), "qp_solves_med": _pct(s.qp_solves, 50),
        "qp_solves_max": int(np.max(s.qp_solves)),
        "qp_clarabel_med": _pct(s.qp_clarabel_ms, 50),
        "qp_overhead_med": _pct(list(np.subtract(s.qp_ms, s.qp_clarabel_ms)), 50),
        "qp_per_solve_med": _pct(list(np.divide(s.qp_convex_ms, np.maximum(s.qp_solves, 1))), 50),
        "qp_clarabel_per_solve_med": _pct(list(np.divide(s.qp_clarabel_ms, np.maximum(s.qp_solves, 1))), 50),
        "exact_med": _pct(s.exact_ms, 50), "exact_p95": _pct(s.exact_ms, 95),
        "exact_cpu_med": _pct(s.exact_cpu_ms, 50), "exact_cpu_p95": _pct(s.exact_cpu_ms, 95),
        "gap_med": float(np.median(gap)) if gap.size else float("nan"),
        "gap_p95": _pct(list(gap), 95),
        "gap_share": float(np.mean(gap <= 1e-3)) if gap.size else float("nan"),
        "converged": conv, "cases": len(cases), "fallbacks": fallbacks,
        "ratio_med": float(np.median(ratios)) if ratios else float("nan"),
        "ratio_max": float(np.max(ratios)) if ratios else float("nan"),
        "statuses": dict(sorted(s.statuses.items())),
    }
    if with_cvxpy:
        out.update(
            cvx_med=_pct(s.cvx_ms, 50), cvx_p95=_pct(s.cvx_ms, 95),
            cvx_solves_mean=float(np.mean(s.cvx_solves)),
            cvx_clarabel_med=_pct(s.cvx_clarabel_ms, 50),
            cvx_overhead_med=_pct(list(np.subtract(s.cvx_ms, s.cvx_clarabel_ms)), 50),
            cvx_per_solve_med=_pct(list(np.divide(s.cvx_convex_ms, np.maximum(s.cvx_solves, 1))), 50),
        )
    return out


def print_table(results: dict[str, dict], with_cvxpy: bool, out=sys.stdout) -> None:
    """Print the figures of :func:`run_mode`, one column per mode."""
    modes = list(results)
    rows: list[tuple[str, str]] = [
        ("control steps with a solve", "steps"),
        ("QP  per step median [ms]", "qp_med"),
        ("QP  per step p95 [ms]", "qp_p95"),
        ("QP  per step CPU median [ms]", "qp_cpu_med"),
        ("QP  per step CPU p95 [ms]", "qp_cpu_p95"),
        ("QP  convex solves/step mean", "qp_solves_mean"),
        ("QP  convex solves/step median", "qp_solves_med"),
        ("QP  convex solves/step max", "qp_solves_max"),
        ("QP  in Clarabel/step median [ms]", "qp_clarabel_med"),
        ("QP  overhead/step median [ms]", "qp_overhead_med"),
        ("QP  one convex solve median [ms]", "qp_per_solve_med"),
        ("QP  Clarabel per solve median [ms]", "qp_clarabel_per_solve_med"),
    ]
    if with_cvxpy:
        rows += [
            ("QP via problem.solve median [ms]", "cvx_med"),
            ("QP via problem.solve p95 [ms]", "cvx_p95"),
            ("  convex solves/step mean", "cvx_solves_mean"),
            ("  in Clarabel/step median [ms]", "cvx_clarabel_med"),
            ("  overhead/step median [ms]", "cvx_overhead_med"),
            ("  one convex solve median [ms]", "cvx_per_solve_med"),
        ]
    rows += [
        ("exact per step median [ms]", "exact_med"),
        ("exact per step p95 [ms]", "exact_p95"),
        ("exact per step CPU median [ms]", "exact_cpu_med"),
        ("exact per step CPU p95 [ms]", "exact_cpu_p95"),
        ("cost gap to exact median", "gap_med"),
        ("cost gap to exact p95", "gap_p95"),
        ("share with gap <= 1e-3", "gap_share"),
        ("QP closed loop converged", "converged"),
        ("QP t_conv/LB median", "ratio_med"),
        ("QP t_conv/LB max", "ratio_max"),
        ("QP fallbacks", "fallbacks"),
    ]
    width = max(len(r[0]) for r in rows) + 2
    print(f"{'':<{width}}" + "".join(f"{m:>14}" for m in modes), file=out)
    for label, key in rows:
        cells = []
        for m in modes:
            v = results[m][key]
            if key == "converged":
                cells.append(f"{v}/{results[m]['cases']}")
            elif key.startswith("gap_m") or key == "gap_p95":
                cells.append(f"{v:.2e}")
            elif isinstance(v, int):
                cells.append(str(v))
            else:
                cells.append(f"{v:.3f}")
        print(f"{label:<{width}}" + "".join(f"{c:>14}" for c in cells), file=out)
    for m in modes:
        print(f"QP statuses ({m}): {results[m]['statuses']}", file=out)


def main(argv: list[str] | None = None) -> int:
    """Command-line entry point; returns the exit status."""
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--set", default="ring64", help="built-in scenario set or file (default ring64)")
    parser.add_argument("--cases", type=int, default=None, help="subsample K cases, evenly spaced")
    parser.add_argument("--modes", nargs="+", default=["continuous", "zoh"], choices=["continuous", "zoh"])
    parser.add_argument("--duration", type=float, default=20.0, help="simulated seconds per case (default 20)")
    parser.add_argument("--no-cvxpy", action="store_true", help="skip the problem.solve back end")
    args = parser.parse_args(argv)
    sset = load_scenarios(args.set)
    cases = list(sset.cases)
    if args.cases is not None:
        if args.cases < 1:
            parser.error("--cases must be positive")
        idx = np.unique(np.linspace(0, len(cases) - 1, min(args.cases, len(cases))).round().astype(int))
        cases = [cases[i] for i in idx]
    base = sset.config if sset.config is not None else MPCConfig()
    results = {}
    for mode in args.modes:
        t0 = time.perf_counter()
        results[mode] = run_mode(cases, base.replace(mode=mode), not args.no_cvxpy, args.duration)
        print(f"[{mode}: {len(cases)} cases in {time.perf_counter() - t0:.1f} s]", file=sys.stderr)
    print(f"set {args.set}, {len(cases)} cases, N = {base.N}, T = {base.T}")
    print_table(results, not args.no_cvxpy)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
