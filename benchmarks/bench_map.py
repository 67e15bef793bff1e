"""Timing of the convergence-region map (``polarmpc map``) per controller.

Runs :func:`~polarmpc_core.maps.convergence_map` at the CLI defaults (target (0, 0, 0),
extent 1.5 m, start heading 0, duration 20 s, early stop after 1 s in the stop mode, one
process per CPU) for each controller and reports the wall time, cells per second, control
steps and solver calls, the mean solver time, and the map's convergence figures. The
requirement (issue 5): 100 x 100 at the defaults in <= 60 s on this 2-core machine.

Usage::

    python benchmarks/bench_map.py                          # 100 x 100, constant and exact
    python benchmarks/bench_map.py --resolution 30 --solvers constant exact qp
    python benchmarks/bench_map.py --resolution 100 --solvers constant --workers 1
"""

from __future__ import annotations

import argparse
import os
import sys
from typing import Any, Sequence

from polarmpc_core.evaluate import SOLVER_CHOICES
from polarmpc_core.maps import DEFAULT_DURATION, DEFAULT_EXTENT, DEFAULT_RESOLUTION, convergence_map


def run(
    solvers: Sequence[str] = ("constant", "exact"),
    resolution: int = DEFAULT_RESOLUTION,
    *,
    extent: float = DEFAULT_EXTENT,
    heading: float = 0.0,
    duration: float = DEFAULT_DURATION,
    workers: int = 0,
    resolutions: dict[str, int] | None = None,
    log: Any = sys.stderr,
) -> list[dict[str, Any]]:
    """One map per solver (``resolutions`` may override the resolution per solver)."""
    out = []
    for s in solvers:
        R = (resolutions or {}).get(s, resolution)
        if log is not None:
            log.write(f"[map] {s} {R}x{R} ...\n")
            log.flush()
        m = convergence_map((0.0, 0.0, 0.0), extent, R, heading, s, duration=duration, workers=workers,
                            progress=log is not None and log.isatty())
        out.append({"solver": s, "resolution": R, "extent": extent, "heading": heading, "duration": duration,
                    **m.summary()})
    return out


def markdown(rows: list[dict[str, Any]]) -> str:
    f = lambda v, d=2: "-" if v is None else f"{v:.{d}f}"  # noqa: E731
    lines = [
        "| solver | grid | processes | wall [s] | cells/s | control steps | solver calls | solver ms/call "
        "| converged | t_conv median [s] | t/LB median | t/LB worst | 100x100 at this rate [s] |",
        "|---|---|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    for r in rows:
        est = 10000 / r["cells_per_second"] if r["cells_per_second"] else None
        lines.append(
            f"| {r['solver']} | {r['resolution']}x{r['resolution']} | {r['workers']} | {f(r['elapsed'])} | "
            f"{f(r['cells_per_second'], 0)} | {r['steps']} | {r['solves']} | {f(r['solve_ms_mean'], 3)} | "
            f"{r['converged']}/{r['cells']} | {f(r['t_conv_median'])} | {f(r['ratio_median'], 3)} | "
            f"{f(r['ratio_max'], 2)} | {f(est, 0)} |"
        )
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--solvers", nargs="+", default=["constant", "exact"], choices=SOLVER_CHOICES)
    parser.add_argument("--resolution", type=int, default=DEFAULT_RESOLUTION, help="cells per side (default 100)")
    parser.add_argument("--extent", type=float, default=DEFAULT_EXTENT)
    parser.add_argument("--heading", type=float, default=0.0)
    parser.add_argument("--duration", type=float, default=DEFAULT_DURATION)
    parser.add_argument("--workers", type=int, default=0, help="processes, 0 = one per CPU (default)")
    args = parser.parse_args(argv)
    rows = run(args.solvers, args.resolution, extent=args.extent, heading=args.heading, duration=args.duration,
               workers=args.workers)
    print(f"machine: {os.cpu_count()} CPUs")
    print(markdown(rows))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
