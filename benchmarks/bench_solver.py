"""Benchmark of the exact gain solver: compiled fast path vs the grid method vs plain SLSQP.

1. Closed-loop states: every scenario of a set (default the ring benchmark, ``ring64``) is
   simulated once at the defaults with ``PolarMPC`` (driven by ``--driver``, default the
   grid method) and the polar state ``x`` of every gain solve is recorded per trajectory.
2. Along each recorded trajectory, ``solve_gains(x, config, warm_start=previous_result,
   solver=S)`` is timed for S = ``exact`` (the default, compiled with numba when installed),
   ``grid`` (the pure NumPy/SciPy method, SLSQP polish) and ``reference`` (multi-start
   SLSQP), each warm-started from its own previous result, as a user would call it. All
   solvers see the same states in the same run, so the ratios hold on a noisy machine.
3. Cold solves (no warm start) on random states (``--random``, default 300).

Printed: median and p95 time per solve, ratios to ``exact``, and the cost gap of each
solver to the best of all three on the same state (median, worst, and the share of states
within 1e-6 relative).

Usage::

    python benchmarks/bench_solver.py                       # ring64, continuous
    python benchmarks/bench_solver.py --modes continuous zoh --random 300
    python benchmarks/bench_solver.py --cases 16 --no-reference --json out.json
"""

from __future__ import annotations

import argparse
import json
import platform
import sys
import time

import numpy as np

from polarmpc_core import MPCConfig, PolarMPC, load_scenarios, simulate
from polarmpc_core.gains import HAVE_NUMBA, GainResult, is_feasible, solve_gains

SOLVER_NAMES = ("exact", "grid", "reference")
REL = 1e-6


def collect_states(set_name: str, config: MPCConfig, driver: str, cases: int | None, duration: float) -> list[np.ndarray]:
    """States of every gain solve of the closed loop, one array (n_i, 3) per case."""
    trajs: list[list[np.ndarray]] = []

    def solve_fn(x: np.ndarray, cfg: MPCConfig, warm: object) -> GainResult:
        res = solve_gains(x, cfg, warm, solver=driver)
        trajs[-1].append(np.array(x, dtype=float))
        return res

    ctrl = PolarMPC(config, solve_fn=solve_fn)
    scen = list(load_scenarios(set_name))
    if cases is not None:
        scen = scen[:cases]
    for case in scen:
        trajs.append([])
        simulate(ctrl, case.start, case.targets, duration=duration)
    return [np.array(t).reshape(-1, 3) for t in trajs if t]


def random_states(n: int, seed: int) -> np.ndarray:
    rng = np.random.default_rng(seed)
    return np.stack([rng.uniform(0.01, 2.0, n), rng.uniform(-np.pi / 2, np.pi / 2, n), rng.uniform(-np.pi, np.pi, n)], 1)


def time_solvers(trajs: list[np.ndarray], config: MPCConfig, solvers: tuple[str, ...], warm: bool) -> dict:
    """Time every solver on every state; warm-start each from its own previous result."""
    ms = {s: [] for s in solvers}
    cost = {s: [] for s in solvers}
    feasible = {s: 0 for s in solvers}
    statuses: dict[str, dict[str, int]] = {s: {} for s in solvers}
    for traj in trajs:
        # Solver-major within each trajectory: every solver runs through the same states
        # minutes apart at most (same machine load), but without another solver's Python
        # and SciPy code evicting its caches between two of its own calls.
        for s in solvers:
            prev = None
            res_list = []
            for x in traj:
                t0 = time.perf_counter()
                res = solve_gains(x, config, warm_start=prev if warm else None, solver=s)
                ms[s].append(1e3 * (time.perf_counter() - t0))
                prev = res
                res_list.append(res)
            for x, res in zip(traj, res_list):
                cost[s].append(res.cost if res.ok else np.inf)
                statuses[s][res.status] = statuses[s].get(res.status, 0) + 1
                feasible[s] += int(res.ok and is_feasible(res.gains, x, config, input_constraints=res.status != "relaxed"))
    C = np.array([cost[s] for s in solvers])
    best = C.min(axis=0)
    out = {"n": int(C.shape[1])}
    for i, s in enumerate(solvers):
        t = np.array(ms[s])
        gap = np.where(best > 0, (C[i] - best) / np.where(best > 0, best, 1.0), 0.0)
        out[s] = {
            "median_ms": float(np.median(t)), "p95_ms": float(np.percentile(t, 95)), "max_ms": float(t.max()),
            "gap_median": float(np.median(gap)), "gap_max": float(np.max(gap)),
            "within_1e-6": float(np.mean(gap <= REL)), "feasible": feasible[s], "statuses": statuses[s],
        }
    return out


def print_table(title: str, res: dict, out=sys.stdout) -> None:
    solvers = [s for s in SOLVER_NAMES if s in res]
    base = res["exact"]["median_ms"] if "exact" in res else None
    print(f"\n{title}  ({res['n']} solves)", file=out)
    head = f"{'solver':<10} {'median ms':>10} {'p95 ms':>9} {'max ms':>9} {'x exact':>8} {'gap med':>9} {'gap max':>9} {'<=1e-6':>7} {'feasible':>9}"
    print(head, file=out)
    print("-" * len(head), file=out)
    for s in solvers:
        r = res[s]
        ratio = f"{r['median_ms'] / base:8.1f}" if base else "       -"
        print(f"{s:<10} {r['median_ms']:10.3f} {r['p95_ms']:9.3f} {r['max_ms']:9.2f} {ratio} {r['gap_median']:9.1e} "
              f"{r['gap_max']:9.1e} {100 * r['within_1e-6']:6.1f}% {r['feasible']:>4}/{res['n']}", file=out)
    for s in solvers:
        print(f"  {s} statuses: {dict(sorted(res[s]['statuses'].items()))}", file=out)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0], formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--set", default="ring64", help="scenario set or file (default ring64)")
    ap.add_argument("--modes", nargs="+", default=["continuous"], choices=["continuous", "zoh"])
    ap.add_argument("--cases", type=int, default=None, help="only the first N cases")
    ap.add_argument("--duration", type=float, default=30.0, help="simulated seconds per case")
    ap.add_argument("--driver", default="grid", choices=["grid", "exact"], help="solver driving the closed loop")
    ap.add_argument("--random", type=int, default=300, help="cold solves on this many random states (0: none)")
    ap.add_argument("--seed", type=int, default=7)
    ap.add_argument("--no-reference", action="store_true", help="skip the SLSQP reference")
    ap.add_argument("--json", default=None, help="also write the figures to this file")
    args = ap.parse_args(argv)

    solvers = tuple(s for s in SOLVER_NAMES if not (s == "reference" and args.no_reference))
    print(f"machine: {platform.machine()} {platform.processor() or ''} python {platform.python_version()} "
          f"numpy {np.__version__}; numba {'yes' if HAVE_NUMBA else 'NO (exact = grid fallback)'}")
    # compile / load the kernels before timing anything
    solve_gains([1.0, 0.3, -0.4], MPCConfig())
    results: dict = {"numba": HAVE_NUMBA}
    for mode in args.modes:
        cfg = MPCConfig(mode=mode)
        t0 = time.perf_counter()
        trajs = collect_states(args.set, cfg, args.driver, args.cases, args.duration)
        n = sum(len(t) for t in trajs)
        print(f"\n[{mode}] collected {n} closed-loop states on {len(trajs)} trajectories "
              f"(driver {args.driver}) in {time.perf_counter() - t0:.1f} s")
        res = time_solvers(trajs, cfg, solvers, warm=True)
        print_table(f"{args.set}, {mode}: warm-started along the closed-loop trajectories", res)
        results[f"{mode}_closed_loop"] = res
        if args.random:
            xs = random_states(args.random, args.seed)
            res = time_solvers([xs], cfg, solvers, warm=False)
            print_table(f"{mode}: cold solves on {args.random} random states", res)
            results[f"{mode}_random"] = res
    if args.json:
        with open(args.json, "w") as fh:
            json.dump(results, fh, indent=1)
    return 0


if __name__ == "__main__":
    sys.exit(main())
