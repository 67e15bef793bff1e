"""Run every benchmark and write ``benchmarks/RESULTS.md``.

Sections: the machine (CPU model, cores, load, Python and library versions, commit, date);
closed loop on ring64 and sequence3 for exact, QP, constant gains and — with CasADi — the
NMPC, side by side in one process (``bench_closed_loop.py``), with the NMPC / exact per-step
time ratio; the convergence-map timing (``bench_map.py``); then the output of the other
scripts when they exist: the QP solver's benchmark (``bench_qp.py``), the exact solver's
(``bench_solver.py``), the app's preview latency (``bench_preview.py``) and any other
``bench_*.py`` (run at its defaults). Progress goes to stderr.

Usage::

    python benchmarks/run_all.py                 # the full run (tens of minutes; a quiet machine please)
    python benchmarks/run_all.py --quick         # smoke run: subsampled cases, 12x12 maps (a few minutes)
    python benchmarks/run_all.py --map-resolution 50 --skip qp --out /tmp/RESULTS.md
    python benchmarks/run_all.py --map-solvers constant exact:30   # a smaller exact map

The full run does 64 + 1 cases x 4 controllers x 30 s simulated, a 100 x 100 map per map
solver, and ``bench_qp.py`` on ring64 (continuous and zoh).
"""

from __future__ import annotations

import argparse
import datetime as _dt
import json
import os
import platform
import shlex
import subprocess
import sys
import time
from importlib import metadata
from pathlib import Path
from typing import Any

HERE = Path(__file__).resolve().parent
ROOT = HERE.parent
sys.path.insert(0, str(HERE))

import bench_closed_loop  # noqa: E402
import bench_map  # noqa: E402

SECTIONS = ("closed_loop", "map", "qp", "solver", "preview", "others")
#: Sub-scripts with known arguments: (section, script, full-run args, --quick args).
SCRIPTS = (
    ("qp", "bench_qp.py", [], ["--cases", "4", "--modes", "continuous", "--no-cvxpy"]),
    ("solver", "bench_solver.py", [], ["--cases", "4", "--random", "50", "--no-reference"]),
    ("preview", "bench_preview.py", [], ["--updates", "5"]),
)
_OWN = {"run_all.py", "bench_closed_loop.py", "bench_map.py"} | {s[1] for s in SCRIPTS}


# -- machine ------------------------------------------------------------------------------
def _cpuinfo() -> tuple[str, int | None]:
    model, cores = platform.processor() or "unknown", None
    try:
        text = Path("/proc/cpuinfo").read_text()
    except OSError:
        return model, cores
    phys = set()
    cur = {}
    for line in text.splitlines() + [""]:
        if not line.strip():
            if cur:
                phys.add((cur.get("physical id"), cur.get("core id")))
            cur = {}
            continue
        k, _, v = line.partition(":")
        k, v = k.strip(), v.strip()
        cur[k] = v
        if k == "model name" and model in ("unknown", "", platform.processor()):
            model = v
    cores = len(phys) if phys and None not in {p for pair in phys for p in pair} else None
    return model, cores


def _version(dist: str) -> str:
    try:
        return metadata.version(dist)
    except metadata.PackageNotFoundError:
        return "not installed"


def _git(*args: str) -> str:
    try:
        return subprocess.run(["git", *args], cwd=ROOT, capture_output=True, text=True, timeout=10).stdout.strip()
    except (OSError, subprocess.SubprocessError):
        return ""


def machine() -> dict[str, Any]:
    model, phys = _cpuinfo()
    try:
        mem = next(line.split()[1] for line in Path("/proc/meminfo").read_text().splitlines()
                   if line.startswith("MemTotal"))
        mem_gb = f"{int(mem) / 1024 ** 2:.1f} GB"
    except (OSError, StopIteration, ValueError):
        mem_gb = "unknown"
    try:
        affinity = len(os.sched_getaffinity(0))
    except (AttributeError, OSError):
        affinity = os.cpu_count()
    dirty = _git("status", "--porcelain")
    return {
        "cpu": model,
        "logical_cpus": os.cpu_count(),
        "physical_cores": phys,
        "usable_cpus": affinity,
        "memory": mem_gb,
        "os": f"{platform.system()} {platform.release()}",
        "python": f"{platform.python_implementation()} {platform.python_version()}",
        "versions": {d: _version(d) for d in ("numpy", "scipy", "cvxpy", "clarabel", "casadi", "numba", "matplotlib", "polarmpc")},
        "commit": (_git("rev-parse", "--short", "HEAD") or "unknown")
                  + (f" + {len(dirty.splitlines())} uncommitted change(s)" if dirty else ""),
        "date": _dt.datetime.now(_dt.timezone.utc).strftime("%Y-%m-%d %H:%M UTC"),
        "load_start": _load(),
    }


def _load() -> str:
    try:
        return " ".join(f"{v:.2f}" for v in os.getloadavg())
    except OSError:
        return "unknown"


# -- sub-scripts ----------------------------------------------------------------------------
def run_script(name: str, args: list[str], log: Any) -> tuple[str, float, int]:
    """Run ``benchmarks/<name>`` with this interpreter; returns (stdout, seconds, exit code)."""
    cmd = [sys.executable, str(HERE / name), *args]
    log.write(f"[{name}] {' '.join(shlex.quote(a) for a in args)}\n")
    log.flush()
    t0 = time.perf_counter()
    proc = subprocess.run(cmd, cwd=ROOT, capture_output=True, text=True)
    if proc.returncode != 0:
        log.write(proc.stderr[-2000:])
    return proc.stdout + (f"\n(exit {proc.returncode})\n{proc.stderr[-2000:]}" if proc.returncode else ""), \
        time.perf_counter() - t0, proc.returncode


def _help_mentions(name: str, flag: str) -> bool:
    try:
        proc = subprocess.run([sys.executable, str(HERE / name), "--help"], cwd=ROOT, capture_output=True, text=True,
                              timeout=120)
    except (OSError, subprocess.SubprocessError):
        return False
    return flag in proc.stdout


# -- report ---------------------------------------------------------------------------------
def _x(v: float | None) -> str:
    if v is None:
        return "-"
    return f"{v:.2f}x (exact faster)" if v >= 1.0 else f"{v:.2f}x (exact {1.0 / v:.1f}x slower)"


def report(m: dict[str, Any], parts: dict[str, Any], argv: list[str], total: float) -> str:
    v = m["versions"]
    lines = [
        "# polarmpc benchmark results",
        "",
        f"Generated by `python benchmarks/run_all.py{(' ' + ' '.join(argv)) if argv else ''}` "
        f"in {total / 60:.1f} min. Do not edit by hand.",
        "",
        "## Machine",
        "",
        f"- CPU: {m['cpu']}; {m['logical_cpus']} logical CPUs"
        + (f", {m['physical_cores']} physical cores" if m["physical_cores"] else "")
        + f", {m['usable_cpus']} usable; memory {m['memory']}",
        f"- OS: {m['os']}; {m['python']}",
        f"- numpy {v['numpy']}, scipy {v['scipy']}, cvxpy {v['cvxpy']}, clarabel {v['clarabel']}, "
        f"casadi {v['casadi']}, numba {v['numba']}, matplotlib {v['matplotlib']}, polarmpc {v['polarmpc']}",
        f"- commit {m['commit']}; {m['date']}",
        f"- load average (1, 5, 15 min) at start {m['load_start']}, at end {m.get('load_end', '?')} "
        "(a load above the core count means the timings are inflated by other work)",
        "",
    ]
    if "closed_loop" in parts:
        cl = parts["closed_loop"]
        lines += [
            "## Closed loop: per-step solve time and quality",
            "",
            "Every case is run with every controller in turn, in one process, so the timings are side by side. "
            "`solve ms`: solver wall time per control step that ran an optimisation (the polar MPC optimises only "
            "in its `mpc` mode; the NMPC at every sample); `while driving`: the steps before convergence.",
            "",
        ]
        for r in cl["results"]:
            lines += [bench_closed_loop.markdown(r), ""]
        ring = next((r for r in cl["results"] if r["set"] == "ring64"), None)
        if ring is not None:
            rat = bench_closed_loop.ratios(ring)
            if "exact" in rat and rat["exact"]["median"]:
                x = rat["exact"]
                lines += [f"**Exact solver vs NMPC on ring64, same run: NMPC / exact per-step time = "
                          f"{_x(x['median'])} at the median, {_x(x['p95'])} at p95 (wall); {_x(x['cpu_median'])} and "
                          f"{_x(x['cpu_p95'])} in CPU time. Target: >= 20x.**", ""]
            elif "nmpc" not in ring["controllers"]:
                lines += ["NMPC not measured: CasADi is not installed (`pip install 'polarmpc[bench]'`).", ""]
    if "map" in parts:
        mp = parts["map"]
        lines += [
            "## Convergence-region map",
            "",
            f"`polarmpc map` defaults: target (0, 0, 0), extent 1.5 m, start heading 0, duration 20 s, early stop "
            f"after 1 s in the stop mode, one process per CPU. Requirement: 100 x 100 in <= 60 s on 2 cores. "
            f"Wall time {mp['seconds']:.0f} s for this section.",
            "",
            bench_map.markdown(mp["rows"]),
            "",
            "Reproduce one: `polarmpc map --resolution 100 --solver exact --out map.npz` "
            "(or `python benchmarks/bench_map.py --resolution R --solvers ...`).",
            "",
        ]
    titles = {"qp": "QP solver benchmark", "solver": "Exact gain solver benchmark", "preview": "App preview latency"}
    for key, p in parts.items():
        if key in ("closed_loop", "map"):
            continue
        title = titles.get(key, "Other benchmark")
        lines += [f"## {title} (`{p['script']}`)", "", f"`python benchmarks/{p['script']} {' '.join(p['args'])}` "
                  f"({p['seconds']:.0f} s):", "", "```", p["stdout"].rstrip(), "```", ""]
    if "preview" not in parts:
        lines += ["## App preview latency", "", "`benchmarks/bench_preview.py` was not run (missing or skipped).", ""]
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--quick", action="store_true",
                        help="smoke run: 8 ring cases, 12x12 maps, bench_qp and bench_solver on 4 cases, "
                             "bench_preview with 5 updates")
    parser.add_argument("--out", default=str(HERE / "RESULTS.md"), help="report file (default benchmarks/RESULTS.md)")
    parser.add_argument("--json", metavar="FILE", help="also write the raw results as JSON")
    parser.add_argument("--cases", type=int, default=None, help="ring cases to run (default all; --quick 8)")
    parser.add_argument("--map-resolution", type=int, default=None, help="map cells per side (default 100; --quick 12)")
    parser.add_argument("--map-solvers", nargs="+", default=["constant", "exact"], metavar="SOLVER[:R]",
                        help="controllers to map, each optionally with its own resolution, e.g. 'constant exact:30' "
                             "(default constant exact, both at --map-resolution)")
    parser.add_argument("--map-workers", type=int, default=0, help="map processes, 0 = one per CPU (default)")
    parser.add_argument("--skip", nargs="+", default=[], choices=SECTIONS, help="sections to leave out")
    args = parser.parse_args(argv)
    log = sys.stderr
    t0 = time.perf_counter()
    m = machine()
    parts: dict[str, Any] = {}
    cases = args.cases if args.cases is not None else (8 if args.quick else None)
    if "closed_loop" not in args.skip:
        ctl = [c for c in bench_closed_loop.CONTROLLERS if c != "nmpc" or bench_closed_loop.nmpc_available()]
        ts = time.perf_counter()
        results = [bench_closed_loop.run_set("ring64", ctl, cases=cases, log=log),
                   bench_closed_loop.run_set("sequence3", ctl, log=log)]
        parts["closed_loop"] = {"results": results, "seconds": time.perf_counter() - ts}
    if "map" not in args.skip:
        R = args.map_resolution or (12 if args.quick else 100)
        ts = time.perf_counter()
        solvers, res = [], {}
        for item in args.map_solvers:
            name, _, r = item.partition(":")
            if r and not (r.isdigit() and int(r) >= 1):
                parser.error(f"--map-solvers: bad resolution in {item!r}")
            solvers.append(name)
            if r:
                res[name] = int(r)
        rows = bench_map.run(solvers, R, workers=args.map_workers, resolutions=res, log=log)
        parts["map"] = {"rows": rows, "seconds": time.perf_counter() - ts}
    for key, script, full_args, quick_args in SCRIPTS:
        if key in args.skip or not (HERE / script).exists():
            continue
        sargs = list(quick_args if args.quick else full_args)
        if key == "qp" and cases is not None and not args.quick:
            sargs = ["--cases", str(cases)]
        if args.quick and key == "preview" and _help_mentions(script, "--quick"):
            sargs = ["--quick"]
        if sargs and not _help_mentions(script, sargs[0]):
            sargs = []  # the script's options changed: run it at its defaults
        out, sec, _ = run_script(script, sargs, log)
        parts[key] = {"script": script, "args": sargs, "stdout": out, "seconds": sec}
    if "others" not in args.skip:
        for path in sorted(HERE.glob("bench_*.py")):
            if path.name in _OWN:
                continue
            sargs = ["--quick"] if args.quick and _help_mentions(path.name, "--quick") else []
            out, sec, _ = run_script(path.name, sargs, log)
            parts[f"other:{path.name}"] = {"script": path.name, "args": sargs, "stdout": out, "seconds": sec}
    m["load_end"] = _load()
    total = time.perf_counter() - t0
    text = report(m, parts, argv, total)
    Path(args.out).write_text(text + "\n", encoding="utf-8")
    if args.json:
        Path(args.json).write_text(json.dumps({"machine": m, **parts}, indent=1, default=str), encoding="utf-8")
    log.write(f"wrote {args.out} in {total / 60:.1f} min\n")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
