"""Evaluate a controller on many scenarios (SPEC §9): :func:`evaluate` and :class:`Evaluation`.

Each case is simulated on its own (fresh controller, its own noise stream), so the cases can
run in any order or in parallel processes and still give the same report.
"""

from __future__ import annotations

import math
import multiprocessing
import os
import sys
import threading
import zlib
from concurrent.futures import ProcessPoolExecutor, as_completed
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Callable, Sequence, TextIO, Union

import numpy as np

from .config import MODES, MPCConfig
from .controllers import CONTROLLERS, make_controller
from .metrics import compute_metrics
from .scenarios import Scenario, ScenarioSet, load_scenarios
from .simulate import simulate

__all__ = ["Evaluation", "evaluate", "build_controller", "SOLVER_CHOICES", "CASE_KEYS", "SUMMARY_KEYS"]

#: Controller names :func:`evaluate` accepts: those of :func:`~polarmpc_core.make_controller`
#: plus ``"nmpc"``, the CasADi baseline (needs the ``bench`` extra).
SOLVER_CHOICES: tuple[str, ...] = (*CONTROLLERS, "nmpc")

#: Keys of each entry of ``Evaluation.cases``, in order.
CASE_KEYS: tuple[str, ...] = (
    "name", "converged", "t_conv", "lower_bound", "ratio", "final_rho", "final_heading_error",
    "path_length", "max_abs_v", "max_abs_w", "reversals", "solve_ms_median", "solve_ms_p95",
    "fallbacks",
)
#: Keys of ``Evaluation.summary``, in order.
SUMMARY_KEYS: tuple[str, ...] = (
    "n", "converged", "t_conv_median", "t_conv_max", "ratio_median", "ratio_max",
    "solve_ms_median", "solve_ms_p95", "fallbacks",
)

Progress = Union[None, bool, Callable[[int, int], Any]]
ScenarioInput = Union[ScenarioSet, Sequence[Scenario], str, Path]

_SEED_MAX = 2**63 - 1


@dataclass(frozen=True)
class _Job:
    """One picklable work item: everything a worker process needs for one case."""

    index: int
    case: Scenario
    config: MPCConfig
    solver: str
    mode: str
    duration: float
    noise_pos: float
    noise_theta: float
    seed: int | None


@dataclass
class Evaluation:
    """The report of :func:`evaluate`.

    Attributes
    ----------
    config : MPCConfig
        Configuration the controller used.
    solver : str
        ``"exact"``, ``"qp"``, ``"reference"``, ``"constant"`` or ``"nmpc"``.
    mode : {"continuous", "zoh"}
        How the input was applied in simulation.
    summary : dict
        Keys :data:`SUMMARY_KEYS`; medians and maxima over converged cases (None when none
        converged), solve times (ms) over all optimising steps of all cases.
    cases : list of dict
        One entry per case, keys :data:`CASE_KEYS`; ``t_conv`` and ``ratio`` are None for a
        case that did not converge.
    source : str
        Where the scenarios came from (file name, set name or ``""``).
    """

    config: MPCConfig
    solver: str
    mode: str
    summary: dict[str, Any]
    cases: list[dict[str, Any]]
    source: str = ""

    def to_dict(self) -> dict[str, Any]:
        """JSON-ready report: ``{"config", "solver", "mode", "summary", "cases"}``, no NaN."""
        return {
            "config": _finite(self.config.to_dict()),
            "solver": self.solver,
            "mode": self.mode,
            "summary": dict(self.summary),
            "cases": [dict(c) for c in self.cases],
        }

    @property
    def failed(self) -> list[str]:
        """Names of the cases that did not converge."""
        return [c["name"] for c in self.cases if not c["converged"]]

    def table(self) -> str:
        """A readable text table: one row per case, then the summary."""
        head = ("case", "conv", "t_conv", "LB", "t/LB", "rho_f", "dth_f", "path", "rev", "ms_med", "fb")
        rows = [head]
        for c in self.cases:
            rows.append((
                c["name"], "yes" if c["converged"] else "NO", _fmt(c["t_conv"], 2), _fmt(c["lower_bound"], 2),
                _fmt(c["ratio"], 2), _fmt(c["final_rho"], 4), _fmt(c["final_heading_error"], 4),
                _fmt(c["path_length"], 2), str(c["reversals"]), _fmt(c["solve_ms_median"], 2), str(c["fallbacks"]),
            ))
        widths = [max(len(r[i]) for r in rows) for i in range(len(head))]
        lines = ["  ".join(cell.ljust(w) if i == 0 else cell.rjust(w) for i, (cell, w) in enumerate(zip(r, widths)))
                 for r in rows]
        lines.insert(1, "-" * len(lines[0]))
        return "\n".join(lines + ["", self.summary_text()])

    def summary_text(self) -> str:
        """The summary as a few readable lines."""
        s = self.summary
        text = [
            f"solver {self.solver}, mode {self.mode}: {s['converged']}/{s['n']} converged",
            f"t_conv median {_fmt(s['t_conv_median'], 2)} s, max {_fmt(s['t_conv_max'], 2)} s; "
            f"t/LB median {_fmt(s['ratio_median'], 3)}, max {_fmt(s['ratio_max'], 3)}",
            f"solve time median {_fmt(s['solve_ms_median'], 2)} ms, p95 {_fmt(s['solve_ms_p95'], 2)} ms; "
            f"fallbacks {s['fallbacks']}",
        ]
        if self.failed:
            text.append("not converged: " + ", ".join(self.failed))
        return "\n".join(text)


def evaluate(
    scenarios: ScenarioInput,
    config: MPCConfig | None = None,
    *,
    solver: str = "exact",
    mode: str | None = None,
    duration: float = 30.0,
    noise_pos: float = 0.0,
    noise_theta: float = 0.0,
    seed: int | None = None,
    workers: int = 1,
    progress: Progress = None,
) -> Evaluation:
    """Simulate every scenario in closed loop and collect the metrics of SPEC §9.

    Parameters
    ----------
    scenarios : ScenarioSet, list of Scenario, str or path
        The cases; a string or path is passed to :func:`~polarmpc_core.load_scenarios`
        (a file, or a built-in set name such as ``"ring64"``).
    config : MPCConfig, optional
        Defaults to the scenario set's own configuration, else ``MPCConfig()``.
    solver : {"exact", "qp", "reference", "constant", "nmpc"}
        Controller (see :func:`build_controller`).
    mode : {"continuous", "zoh"}, optional
        How the input is applied in simulation; defaults to ``config.mode``.
    duration : float
        Simulated seconds per case, in (0, 1e5].
    noise_pos, noise_theta : float
        Measurement-noise standard deviations (m in [0, 10], rad in [0, 3.2]).
    seed : int, optional
        Base seed of the noise, in [0, 2**63). Each case gets a seed derived from this and
        its name, so results do not depend on the order of the cases or on ``workers``.
    workers : int
        Processes to use; 1 runs in this process, 0 means ``os.cpu_count()``.
    progress : None, bool or callable
        None: a progress bar on stderr when stderr is a terminal; True/False forces it on
        or off; a callable is called as ``progress(done, total)`` after each case.

    Returns
    -------
    Evaluation

    Raises
    ------
    ValueError
        For an invalid scenario source, solver, mode, duration, noise level, seed or
        worker count.
    """
    cases, cfg, source = _resolve_cases(scenarios, config)
    mode = cfg.mode if mode is None else mode
    jobs = _jobs(cases, cfg, solver, mode, duration, noise_pos, noise_theta, seed)
    n_workers = _check_workers(workers, len(jobs))
    report = _progress_callback(progress, len(jobs))
    try:
        results = _run_serial(jobs, report) if n_workers == 1 else _run_parallel(jobs, n_workers, report)
    finally:
        report(None, len(jobs))
    case_dicts = [r[0] for r in results]
    solve_ms = np.concatenate([r[1] for r in results])
    return Evaluation(cfg, solver, mode, _summary(case_dicts, solve_ms), case_dicts, source)


def build_controller(name: str, config: MPCConfig | None = None) -> Any:
    """:func:`~polarmpc_core.make_controller`, plus ``"nmpc"`` (:class:`~polarmpc_core.nmpc.NMPC`).

    Raises
    ------
    ValueError
        For an unknown name, or ``"nmpc"`` without CasADi (the message says how to install it).
    """
    if name == "nmpc":
        from .nmpc import NMPC, CasadiUnavailable

        try:
            return NMPC(config)
        except CasadiUnavailable as exc:
            raise ValueError(f"solver 'nmpc' is unavailable: {exc}") from None
    if name not in CONTROLLERS:
        raise ValueError(f"solver must be one of {', '.join(SOLVER_CHOICES)}, got {name!r}")
    return make_controller(name, config)


# -- inputs ---------------------------------------------------------------------------------
def _resolve_cases(scenarios: ScenarioInput, config: MPCConfig | None) -> tuple[list[Scenario], MPCConfig, str]:
    source, set_config = "", None
    if isinstance(scenarios, (str, Path)):
        scenarios = load_scenarios(scenarios)
    if isinstance(scenarios, ScenarioSet):
        source, set_config, cases = scenarios.source, scenarios.config, list(scenarios.cases)
    else:
        try:
            cases = list(scenarios)
        except TypeError:
            raise ValueError(f"scenarios must be a ScenarioSet, a list of Scenario or a path, got {scenarios!r}") from None
    if not cases:
        raise ValueError("scenarios must hold at least one case")
    bad = [i for i, c in enumerate(cases) if not isinstance(c, Scenario)]
    if bad:
        raise ValueError(f"scenarios[{bad[0]}] must be a Scenario, got {type(cases[bad[0]]).__name__}")
    names = [c.name for c in cases]
    if len(set(names)) != len(names):
        dup = next(n for n in names if names.count(n) > 1)
        raise ValueError(f"scenario names must be unique (they derive the noise seeds), {dup!r} repeats")
    cfg = config if config is not None else (set_config or MPCConfig())
    if not isinstance(cfg, MPCConfig):
        raise ValueError(f"config must be an MPCConfig, got {type(cfg).__name__}")
    return cases, cfg, source


def _check_range(name: str, value: Any, lo: float, hi: float, lo_open: bool = False) -> float:
    if isinstance(value, bool) or not isinstance(value, (int, float, np.integer, np.floating)):
        raise ValueError(f"{name} must be a number, got {value!r}")
    v = float(value)
    if not (math.isfinite(v) and (v > lo if lo_open else v >= lo) and v <= hi):
        raise ValueError(f"{name} must be in {'(' if lo_open else '['}{lo:g}, {hi:g}], got {value!r}")
    return v


def _check_seed(seed: Any) -> int | None:
    if seed is None:
        return None
    if isinstance(seed, bool) or not isinstance(seed, (int, np.integer)) or not 0 <= int(seed) <= _SEED_MAX:
        raise ValueError(f"seed must be an integer in [0, 2**63), got {seed!r}")
    return int(seed)


def _check_workers(workers: Any, n_jobs: int) -> int:
    if isinstance(workers, bool) or not isinstance(workers, (int, np.integer)) or not 0 <= workers <= 1024:
        raise ValueError(f"workers must be an integer in [0, 1024] (0: one per CPU), got {workers!r}")
    n = int(workers) or (os.cpu_count() or 1)
    return max(1, min(n, n_jobs))


def case_seed(seed: int, name: str) -> int:
    """The noise seed of the case ``name`` under the base ``seed`` (order-independent)."""
    state = np.random.SeedSequence([seed, zlib.crc32(name.encode("utf-8"))]).generate_state(2, np.uint32)
    return int(state[0]) << 32 | int(state[1])


def _jobs(
    cases: list[Scenario], cfg: MPCConfig, solver: str, mode: str, duration: float,
    noise_pos: float, noise_theta: float, seed: Any,
) -> list[_Job]:
    # Validate everything here, before any worker starts.
    build_controller(solver, cfg)
    if mode not in MODES:
        raise ValueError(f"mode must be one of {', '.join(MODES)}, got {mode!r}")
    dur = _check_range("duration", duration, 0.0, 1e5, lo_open=True)
    s_pos = _check_range("noise_pos", noise_pos, 0.0, 10.0)
    s_th = _check_range("noise_theta", noise_theta, 0.0, 3.2)
    base = _check_seed(seed)
    return [
        _Job(i, c, cfg, solver, mode, dur, s_pos, s_th, None if base is None else case_seed(base, c.name))
        for i, c in enumerate(cases)
    ]


# -- running ------------------------------------------------------------------------------
def _run_case(job: _Job) -> tuple[dict[str, Any], np.ndarray]:
    """Simulate one case; returns its report entry and its solve times (ms)."""
    controller = build_controller(job.solver, job.config)
    traj = simulate(
        controller, job.case.start, job.case.targets, duration=job.duration, mode=job.mode,
        noise_pos=job.noise_pos, noise_theta=job.noise_theta, seed=job.seed,
    )
    metrics = compute_metrics(traj).to_dict()
    entry = _finite({"name": job.case.name, **{k: metrics[k] for k in CASE_KEYS[1:]}})
    return entry, 1e3 * traj.solve_time[traj.solve_time > 0.0]


def _run_serial(jobs: list[_Job], report: Callable[[int | None, int], None]) -> list[tuple[dict[str, Any], np.ndarray]]:
    out = []
    for job in jobs:
        out.append(_run_case(job))
        report(len(out), len(jobs))
    return out


def _run_parallel(
    jobs: list[_Job], n_workers: int, report: Callable[[int | None, int], None]
) -> list[tuple[dict[str, Any], np.ndarray]]:
    ctx = multiprocessing.get_context(_start_method())
    results: list[Any] = [None] * len(jobs)
    with ProcessPoolExecutor(max_workers=n_workers, mp_context=ctx) as pool:
        futures = {pool.submit(_run_case, job): job.index for job in jobs}
        try:
            for done, fut in enumerate(as_completed(futures), start=1):
                results[futures[fut]] = fut.result()
                report(done, len(jobs))
        except BaseException:
            for fut in futures:
                fut.cancel()
            raise
    return results


def _start_method() -> str:
    """``fork`` when this process has a single thread (fast, works from any ``__main__``),
    else ``forkserver``/``spawn``: forking a multi-threaded process (the app) can deadlock."""
    methods = multiprocessing.get_all_start_methods()
    if "fork" in methods and threading.active_count() == 1:
        return "fork"
    return "forkserver" if "forkserver" in methods else "spawn"


# -- progress --------------------------------------------------------------------------------
def _progress_callback(progress: Progress, total: int) -> Callable[[int | None, int], None]:
    """``report(done, total)``; ``report(None, total)`` means finished."""
    if callable(progress) and not isinstance(progress, bool):
        return lambda done, n: None if done is None else progress(done, n)
    if progress is None:
        progress = _is_terminal(sys.stderr)
    if not progress:
        return lambda done, n: None
    return _Bar(sys.stderr, total).update


def _is_terminal(stream: TextIO | None) -> bool:
    try:
        return bool(stream is not None and stream.isatty())
    except (AttributeError, ValueError):
        return False


class _Bar:
    """A one-line text progress bar, redrawn in place."""

    def __init__(self, stream: TextIO, total: int, width: int = 30) -> None:
        self.stream, self.total, self.width, self.drawn = stream, total, width, False

    def update(self, done: int | None, total: int) -> None:
        if done is None:
            if self.drawn:
                self.stream.write("\n")
                self.stream.flush()
            return
        filled = int(self.width * done / max(total, 1))
        self.stream.write(f"\r[{'#' * filled}{'.' * (self.width - filled)}] {done}/{total}")
        self.stream.flush()
        self.drawn = True


# -- summary ---------------------------------------------------------------------------------
def _summary(cases: list[dict[str, Any]], solve_ms: np.ndarray) -> dict[str, Any]:
    conv = [c for c in cases if c["converged"]]
    t = [c["t_conv"] for c in conv if c["t_conv"] is not None]
    r = [c["ratio"] for c in conv if c["ratio"] is not None]
    return _finite({
        "n": len(cases),
        "converged": len(conv),
        "t_conv_median": float(np.median(t)) if t else None,
        "t_conv_max": float(np.max(t)) if t else None,
        "ratio_median": float(np.median(r)) if r else None,
        "ratio_max": float(np.max(r)) if r else None,
        "solve_ms_median": float(np.median(solve_ms)) if solve_ms.size else 0.0,
        "solve_ms_p95": float(np.percentile(solve_ms, 95)) if solve_ms.size else 0.0,
        "fallbacks": int(sum(c["fallbacks"] for c in cases)),
    })


def _finite(value: Any) -> Any:
    """Replace non-finite floats by None (recursively) and numpy scalars by Python ones."""
    if isinstance(value, dict):
        return {k: _finite(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [_finite(v) for v in value]
    if isinstance(value, (bool, np.bool_)):
        return bool(value)
    if isinstance(value, (int, np.integer)):
        return int(value)
    if isinstance(value, (float, np.floating)):
        return float(value) if math.isfinite(value) else None
    return value


def _fmt(value: float | None, digits: int) -> str:
    return "-" if value is None else f"{value:.{digits}f}"
