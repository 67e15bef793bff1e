"""Closed-loop benchmark: the polar MPC (exact and QP solvers), constant gains and the NMPC.

Every case of a scenario set is simulated with every controller *in turn* (case 1 with all
controllers, then case 2, ...), in this one process, so that the per-step times are measured
side by side and their ratios hold on a noisy machine. Per controller: convergence count,
t_conv and t_conv / LB (median, worst), direction reversals, path length, solver time per
control step (median, p95; over every step that ran an optimisation, and over the steps
before convergence, "while driving"; wall time as the controllers report it, and the process
CPU time of the same calls, which other load on the machine does not inflate), fallbacks and
wall time per case.

The NMPC (SPEC §8) is included when CasADi is installed (the ``bench`` extra). Its per-step
time is IPOPT's, at every sample (it has no stop mode); the polar MPC optimises only in its
``"mpc"`` mode.

Usage::

    python benchmarks/bench_closed_loop.py                       # ring64 and sequence3, all controllers
    python benchmarks/bench_closed_loop.py --cases 8 --controllers exact nmpc
    python benchmarks/bench_closed_loop.py --json results.json
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from typing import Any, Sequence

import numpy as np

from polarmpc_core import MPCConfig, compute_metrics, load_scenarios, simulate
from polarmpc_core.evaluate import build_controller

#: Controllers in table order; "nmpc" is dropped without CasADi.
CONTROLLERS = ("exact", "qp", "constant", "nmpc")

#: SPEC §6/§9 yardsticks (median t_conv in s, t/LB median and worst), for the tables.
SPEC_REFERENCE: dict[str, dict[str, str]] = {
    "ring64": {"exact": "64/64, 4.0 s, t/LB 1.33 (worst 1.5)", "constant": "6.5 s (2.2x)",
               "nmpc": "4.6 s (1.5x), reversals in most cases"},
    "sequence3": {"exact": "10.8 s (LB 9.26 s)"},
}


def nmpc_available() -> bool:
    try:
        from polarmpc_core.nmpc import casadi_available
    except Exception:  # noqa: BLE001
        return False
    return casadi_available()


def subsample(cases: list, k: int | None) -> list:
    """``k`` cases evenly spaced over the set (all when ``k`` is None or too large)."""
    if k is None or k >= len(cases):
        return list(cases)
    idx = np.unique(np.linspace(0, len(cases) - 1, max(1, k)).round().astype(int))
    return [cases[i] for i in idx]


def _cpu_probe(ctrl: Any, samples: list[float]) -> None:
    """Record the process CPU time of every solver call of ``ctrl`` (the polar MPC's
    ``_solve``, the NMPC's ``_call``) into ``samples`` (ms): unlike the wall time it is not
    inflated by other load on the machine."""
    name = "_call" if getattr(ctrl, "holds_input", False) else "_solve"
    inner = getattr(ctrl, name, None)
    if inner is None or getattr(ctrl, "name", "") == "constant":
        return

    def timed(*args: Any, **kwargs: Any) -> Any:
        c0 = time.process_time()
        try:
            return inner(*args, **kwargs)
        finally:
            samples.append(1e3 * (time.process_time() - c0))

    setattr(ctrl, name, timed)


def _pct(values: Sequence[float], q: float) -> float | None:
    return float(np.percentile(values, q)) if len(values) else None


def run_set(
    name: str,
    controllers: Sequence[str],
    *,
    cases: int | None = None,
    duration: float = 30.0,
    log: Any = sys.stderr,
) -> dict[str, Any]:
    """Benchmark ``controllers`` on the scenario set ``name``; returns a JSON-ready dict."""
    sset = load_scenarios(name)
    cfg = sset.config if sset.config is not None else MPCConfig()
    todo = subsample(list(sset.cases), cases)
    acc: dict[str, dict[str, list]] = {c: {"ms": [], "drive_ms": [], "cpu_ms": [], "m": [], "wall": []}
                                       for c in controllers}
    t_start = time.perf_counter()
    for k, case in enumerate(todo, start=1):
        for c in controllers:
            ctrl = build_controller(c, cfg)
            _cpu_probe(ctrl, acc[c]["cpu_ms"])
            t0 = time.perf_counter()
            traj = simulate(ctrl, case.start, case.targets, duration=duration)
            wall = time.perf_counter() - t0
            m = compute_metrics(traj)
            solved = traj.solve_time > 0.0
            ms = 1e3 * traj.solve_time[solved]
            t_end = m.t_conv if m.t_conv is not None else traj.t[-1]
            drive = 1e3 * traj.solve_time[solved & (traj.t < t_end)]
            a = acc[c]
            a["ms"].extend(ms.tolist())
            a["drive_ms"].extend(drive.tolist())
            a["m"].append(m)
            a["wall"].append(wall)
        if log is not None:
            log.write(f"\r[{name}] {k}/{len(todo)} cases, {time.perf_counter() - t_start:.0f} s")
            log.flush()
    if log is not None:
        log.write("\n")
    out: dict[str, Any] = {"set": name, "cases": len(todo), "of": len(sset.cases), "duration": duration,
                           "config": cfg.to_dict(), "controllers": {}}
    for c in controllers:
        a = acc[c]
        ms = a["ms"]
        conv = [m for m in a["m"] if m.converged]
        t = [m.t_conv for m in conv]
        r = [m.ratio for m in conv if m.ratio is not None]
        rev = [m.reversals for m in a["m"]]
        out["controllers"][c] = {
            "converged": len(conv),
            "n": len(a["m"]),
            "t_conv_median": float(np.median(t)) if t else None,
            "t_conv_max": float(np.max(t)) if t else None,
            "ratio_median": float(np.median(r)) if r else None,
            "ratio_max": float(np.max(r)) if r else None,
            "reversals_median": float(np.median(rev)),
            "cases_with_reversals": int(sum(1 for v in rev if v > 0)),
            "path_median": float(np.median([m.path_length for m in a["m"]])),
            "final_rho_max": float(np.max([m.final_rho for m in a["m"]])),
            "solves": len(ms),
            "solve_ms_median": _pct(ms, 50),
            "solve_ms_p95": _pct(ms, 95),
            "solve_ms_max": float(np.max(ms)) if ms else None,
            "cpu_ms_median": _pct(a["cpu_ms"], 50),
            "cpu_ms_p95": _pct(a["cpu_ms"], 95),
            "drive_ms_median": _pct(a["drive_ms"], 50),
            "drive_ms_p95": _pct(a["drive_ms"], 95),
            "fallbacks": int(sum(m.fallbacks for m in a["m"])),
            "wall_s_per_case": float(np.mean(a["wall"])),
        }
    out["wall_s"] = time.perf_counter() - t_start
    return out


def ratios(result: dict[str, Any], base: str = "nmpc") -> dict[str, dict[str, float | None]]:
    """Per-step time of ``base`` divided by each controller's (how many times faster)."""
    ctl = result["controllers"]
    if base not in ctl:
        return {}
    b = ctl[base]
    out = {}
    for c, v in ctl.items():
        if c == base or not v["solves"]:
            continue
        f = lambda key: (b[key] / v[key]) if (b[key] and v[key]) else None  # noqa: E731
        out[c] = {"median": f("solve_ms_median"), "p95": f("solve_ms_p95"), "drive_median": f("drive_ms_median"),
                  "cpu_median": f("cpu_ms_median"), "cpu_p95": f("cpu_ms_p95")}
    return out


def _f(v: Any, d: int = 2) -> str:
    return "-" if v is None else (f"{v:.{d}f}" if isinstance(v, float) else str(v))


def markdown(result: dict[str, Any]) -> str:
    """Markdown tables of one set's result."""
    name = result["set"]
    lines = [
        f"### {name} ({result['cases']} of {result['of']} cases, {result['duration']:g} s each, "
        f"{result['wall_s']:.0f} s wall)",
        "",
        "| controller | converged | t_conv median [s] | t/LB median | t/LB worst | reversals median "
        "(cases with any) | path median [m] | solve ms median | p95 | CPU ms median | CPU p95 "
        "| while driving ms median | fallbacks | wall s/case |",
        "|---|---|---|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    for c, v in result["controllers"].items():
        lines.append(
            f"| {c} | {v['converged']}/{v['n']} | {_f(v['t_conv_median'])} | {_f(v['ratio_median'], 3)} | "
            f"{_f(v['ratio_max'], 3)} | {_f(v['reversals_median'], 1)} ({v['cases_with_reversals']}) | "
            f"{_f(v['path_median'])} | {_f(v['solve_ms_median'], 3)} | {_f(v['solve_ms_p95'], 3)} | "
            f"{_f(v['cpu_ms_median'], 3)} | {_f(v['cpu_ms_p95'], 3)} | "
            f"{_f(v['drive_ms_median'], 3)} | {v['fallbacks']} | "
            f"{_f(v['wall_s_per_case'], 2)} |"
        )
    ref = SPEC_REFERENCE.get(name)
    if ref:
        lines += ["", "SPEC yardsticks: " + "; ".join(f"{k}: {v}" for k, v in ref.items()) + "."]
    rat = ratios(result)
    if rat:
        lines += ["", "Speed-up over the NMPC: its per-step solver time divided by each controller's (same run; "
                  "> 1: faster than the NMPC, < 1: slower):", ""]
        lines.append("| controller | wall median | wall p95 | CPU median | CPU p95 | while driving (wall median) |")
        lines.append("|---|---|---|---|---|---|")
        for c, v in rat.items():
            lines.append(f"| {c} | {_f(v['median'], 2)}x | {_f(v['p95'], 2)}x | {_f(v['cpu_median'], 2)}x | "
                         f"{_f(v['cpu_p95'], 2)}x | {_f(v['drive_median'], 2)}x |")
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--sets", nargs="+", default=["ring64", "sequence3"], help="scenario sets (default ring64 sequence3)")
    parser.add_argument("--controllers", nargs="+", default=None, choices=CONTROLLERS,
                        help="default: all (nmpc only with CasADi)")
    parser.add_argument("--cases", type=int, default=None, help="subsample K cases per set, evenly spaced")
    parser.add_argument("--duration", type=float, default=30.0, help="simulated seconds per case (default 30)")
    parser.add_argument("--json", metavar="FILE", help="also write the raw results as JSON")
    args = parser.parse_args(argv)
    if args.cases is not None and args.cases < 1:
        parser.error("--cases must be positive")
    ctl = list(args.controllers or [c for c in CONTROLLERS if c != "nmpc" or nmpc_available()])
    if "nmpc" in ctl and not nmpc_available():
        parser.error("--controllers nmpc needs CasADi: pip install 'polarmpc[bench]'")
    results = [run_set(s, ctl, cases=args.cases, duration=args.duration) for s in args.sets]
    for r in results:
        print(markdown(r))
        print()
    if args.json:
        with open(args.json, "w", encoding="utf-8") as fh:
            json.dump(results, fh, indent=1)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
