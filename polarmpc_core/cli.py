"""The ``polarmpc`` command line: ``simulate``, ``evaluate``, ``map`` and ``app``.

Examples
--------
::

    polarmpc simulate --start -1.5 -1 0 --target 0 0 1.5708 --target 1 1 0 --json
    polarmpc evaluate ring64 --workers 2
    polarmpc evaluate my_cases.json --solver constant --json > report.json
    polarmpc evaluate ring64 --solver nmpc          # CasADi baseline (bench extra)
    polarmpc map --target 0 0 0 --extent 1.5 --resolution 100 --heading 0 --out map.npz
    polarmpc app --port 8080

Configuration precedence: defaults < the scenario file's ``config`` < ``--config FILE`` <
explicit flags. Bad input exits with status 2 and one line on stderr,
``polarmpc: error: <message>``.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import re
import sys
from pathlib import Path
from typing import Any, Mapping, NoReturn, Sequence

from .config import MODES, MPCConfig
from .figures import add_figures_parser, cmd_figures
from .evaluate import SOLVER_CHOICES, Evaluation, _check_range, _finite, build_controller, evaluate
from .maps import (DEFAULT_DURATION, DEFAULT_EARLY_STOP, DEFAULT_EXTENT, DEFAULT_RESOLUTION, MAX_RESOLUTION,
                   convergence_map)
from .metrics import compute_metrics
from .scenarios import ScenarioSet, builtin_sets, load_scenarios, read_json_file
from .simulate import Trajectory, simulate

__all__ = ["main", "build_parser", "CLIError"]

PROG = "polarmpc"
EXIT_USAGE = 2

# Numbers such as -1e-3 or -.5 must read as values of --start/--target, not as options.
_NEGATIVE_NUMBER = re.compile(r"^-(\d+\.?\d*|\.\d+)([eE][-+]?\d+)?$|^-(inf|infinity|nan)$", re.IGNORECASE)

# Flags that set MPCConfig fields: (argparse dest, config field).
_CONFIG_FLAGS: tuple[tuple[str, str], ...] = (
    ("T", "T"), ("N", "N"), ("Q", "Q"), ("R", "R"), ("vmax", "v_max"), ("wmax", "w_max"), ("mode", "mode"),
)


class CLIError(Exception):
    """A user error: printed as one line, exit status 2."""


class _Parser(argparse.ArgumentParser):
    """ArgumentParser whose errors are one line, ``polarmpc: error: ...``, never usage text."""

    def __init__(self, *args: Any, **kwargs: Any) -> None:
        super().__init__(*args, **kwargs)
        self._negative_number_matcher = _NEGATIVE_NUMBER

    def error(self, message: str) -> NoReturn:
        raise CLIError(message)


# -- argument types ------------------------------------------------------------------------
def _finite_float(text: str) -> float:
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r} is not a number") from None
    if not math.isfinite(value):
        raise argparse.ArgumentTypeError(f"{text!r} is not a finite number")
    return value


def _int(text: str, lo: int, hi: int, what: str) -> int:
    try:
        value = int(text, 10)
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r} is not an integer") from None
    if not lo <= value <= hi:
        raise argparse.ArgumentTypeError(f"{what} must be in [{lo}, {hi}], got {value}")
    return value


def _horizon(text: str) -> int:
    # The range itself is MPCConfig's to check; this only bounds the parse.
    return _int(text, -(10**9), 10**9, "N")


def _seed(text: str) -> int:
    return _int(text, 0, 2**63 - 1, "the seed")


def _workers(text: str) -> int:
    return _int(text, 0, 1024, "the worker count (0: one per CPU)")


# -- parser --------------------------------------------------------------------------------
def _add_controller(g: Any, duration: float) -> None:
    g.add_argument("--solver", choices=SOLVER_CHOICES,
                   help="gain solver, 'constant' for the Siegwart/Astolfi baseline, or 'nmpc' for the CasADi "
                        "nonlinear MPC baseline (needs the bench extra) (default: the --config preset's solver, else exact)")
    g.add_argument("--T", type=_finite_float, metavar="SEC", help="sampling time in seconds (default 0.1)")
    g.add_argument("--N", type=_horizon, metavar="N", help="prediction horizon in samples (default 4)")
    g.add_argument("--Q", type=_finite_float, nargs=3, metavar=("Q1", "Q2", "Q3"),
                   help="state weight diagonal on rho, alpha, beta (default 1 7 7)")
    g.add_argument("--R", type=_finite_float, nargs=2, metavar=("R1", "R2"),
                   help="input weight diagonal on v, omega (default 0.1 0.1)")
    g.add_argument("--vmax", type=_finite_float, metavar="M_S", help="linear speed limit in m/s (default 0.5)")
    g.add_argument("--wmax", type=_finite_float, metavar="RAD_S", help="angular speed limit in rad/s (default 5)")
    g.add_argument("--mode", choices=MODES, help="continuous feedback (paper) or zero-order hold (default continuous)")
    g.add_argument("--duration", type=_finite_float, default=duration, metavar="SEC",
                   help=f"simulated time per run in seconds (default {duration:g})")


def _add_config_and_json(g: Any) -> None:
    g.add_argument("--config", metavar="FILE.json",
                   help="configuration file: an MPCConfig object, or a preset {\"name\", \"solver\", \"config\": {...}} "
                        "as the app writes them")
    g.add_argument("--json", action="store_true", help="print one JSON document on stdout")


def _add_common(p: argparse.ArgumentParser) -> None:
    g = p.add_argument_group("controller and simulation")
    _add_controller(g, 30.0)
    g.add_argument("--noise-pos", type=_finite_float, default=0.0, metavar="M",
                   help="std. dev. of the measured-position noise in m (default 0)")
    g.add_argument("--noise-theta", type=_finite_float, default=0.0, metavar="RAD",
                   help="std. dev. of the measured-heading noise in rad (default 0)")
    g.add_argument("--seed", type=_seed, metavar="INT", help="seed of the noise (non-negative integer)")
    _add_config_and_json(g)


def _resolution(text: str) -> int:
    return _int(text, 1, MAX_RESOLUTION, "the resolution")


def _add_map(sub: Any) -> None:
    mp = sub.add_parser(
        "map", help="convergence-region map over a grid of start positions",
        description="Simulate the closed loop from every cell of a resolution x resolution grid of start positions "
                    "around the target (one start heading) and report the time to converge per cell. "
                    "--out FILE.npz or FILE.json writes the map (and FILE.png when matplotlib is installed); "
                    "--out FILE.png writes only the heat map.")
    g = mp.add_argument_group("grid")
    g.add_argument("--target", type=_finite_float, nargs=3, default=[0.0, 0.0, 0.0], metavar=("X", "Y", "TH"),
                   help="target pose (default 0 0 0)")
    g.add_argument("--extent", type=_finite_float, default=DEFAULT_EXTENT, metavar="M",
                   help=f"half-width of the square of start positions in m (default {DEFAULT_EXTENT:g})")
    g.add_argument("--resolution", type=_resolution, default=DEFAULT_RESOLUTION, metavar="R",
                   help=f"cells per side, 1..{MAX_RESOLUTION} (default {DEFAULT_RESOLUTION})")
    g.add_argument("--heading", type=_finite_float, default=0.0, metavar="TH",
                   help="start heading of every cell in rad (default 0)")
    g.add_argument("--workers", type=_workers, default=0, metavar="N",
                   help="processes to use, 0 = one per CPU (default 0)")
    g.add_argument("--early-stop", type=_finite_float, default=DEFAULT_EARLY_STOP, metavar="SEC",
                   help=f"finish a cell after this long in the stop mode, exact without noise "
                        f"(default {DEFAULT_EARLY_STOP:g}; negative: never, simulate the full duration)")
    g.add_argument("--out", metavar="FILE", help="write the map: .npz or .json (plus a .png), or .png only")
    g.add_argument("--no-png", action="store_true", help="with --out FILE.npz/.json, do not write FILE.png")
    c = mp.add_argument_group("controller and simulation")
    _add_controller(c, DEFAULT_DURATION)
    _add_config_and_json(c)


def build_parser() -> argparse.ArgumentParser:
    """The ``polarmpc`` argument parser (errors raise :class:`CLIError`)."""
    parser = _Parser(prog=PROG, description="Point stabilisation of differential-drive robots with polar-frame MPC.")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND", required=True, parser_class=_Parser)

    sim = sub.add_parser("simulate", help="simulate one run", description="Simulate one closed-loop run.")
    sim.add_argument("--start", type=_finite_float, nargs=3, required=True, metavar=("X", "Y", "TH"),
                     help="start pose (m, m, rad)")
    sim.add_argument("--target", type=_finite_float, nargs=3, action="append", required=True,
                     metavar=("X", "Y", "TH"), help="target pose; repeat for a sequence visited in order")
    _add_common(sim)
    sim.add_argument("--csv", metavar="FILE", help="write the trajectory as CSV")

    ev = sub.add_parser("evaluate", help="evaluate a scenario set",
                        description="Simulate every case of a scenario set and report the metrics of SPEC §9.")
    ev.add_argument("scenarios", metavar="SCENARIOS", help="scenario file (.json) or built-in set name")
    _add_common(ev)
    ev.add_argument("--workers", type=_workers, default=1, metavar="N",
                    help="processes to use, 0 = one per CPU (default 1)")

    _add_map(sub)
    add_figures_parser(sub)

    sub.add_parser("app", help="start the browser app (arguments are passed on: --host --port --config)",
                   add_help=False)
    return parser


# -- configuration -------------------------------------------------------------------------
def _config_file(path: str) -> tuple[dict[str, Any], str | None]:
    """The MPCConfig fields and the solver (or None) of a --config file (plain, or a preset)."""
    data = read_json_file(path, "config file")
    where = f"config file {path!r}"
    if not isinstance(data, Mapping):
        raise ValueError(f"{where} must hold a JSON object, got {type(data).__name__}")
    data = dict(data)
    solver = data.pop("solver", None)
    if solver is not None and solver not in SOLVER_CHOICES:
        raise ValueError(f"{where}: 'solver' must be one of {', '.join(SOLVER_CHOICES)}, got {solver!r}")
    if "config" in data:  # the app's preset form: {"name", "description", "solver", "config"}
        for key in ("name", "description"):
            if key in data and not isinstance(data[key], str):
                raise ValueError(f"{where}: '{key}' must be a string")
        extra = sorted(str(k) for k in data if k not in ("config", "name", "description"))
        if extra:
            raise ValueError(
                f"{where}: unknown top-level field(s) {', '.join(extra)}; allowed: config, name, description, solver"
            )
        data = data["config"]
        if not isinstance(data, Mapping):
            raise ValueError(f"{where}: 'config' must be a JSON object, got {type(data).__name__}")
    return dict(data), solver


def resolve_config(args: argparse.Namespace, base: MPCConfig | None = None) -> tuple[MPCConfig, str]:
    """Configuration and solver: defaults < ``base`` (a scenario file's config) < ``--config`` < flags.

    Parameters
    ----------
    args : argparse.Namespace
        Parsed arguments of ``simulate`` or ``evaluate``.
    base : MPCConfig, optional
        The scenario file's configuration.

    Returns
    -------
    config : MPCConfig
    solver : str
        ``--solver``, else the ``--config`` preset's solver, else ``"exact"``.

    Raises
    ------
    ValueError
        If a file is unreadable or the merged configuration is invalid.
    """
    fields = (base or MPCConfig()).to_dict()
    file_solver = None
    if args.config is not None:
        file_fields, file_solver = _config_file(args.config)
        fields.update(file_fields)
        try:  # validated before the flags apply, so that its errors name the file
            MPCConfig.from_dict(fields)
        except ValueError as exc:
            raise ValueError(f"config file {args.config!r}: {exc}") from None
    for dest, name in _CONFIG_FLAGS:
        value = getattr(args, dest)
        if value is not None:
            fields[name] = value
    try:
        config = MPCConfig.from_dict(fields)
    except ValueError as exc:
        raise ValueError(f"invalid configuration: {exc}") from None
    return config, args.solver or file_solver or "exact"


# -- commands ------------------------------------------------------------------------------
def _dumps(doc: Any) -> str:
    return json.dumps(_finite(doc), allow_nan=False)


def _cmd_simulate(args: argparse.Namespace) -> int:
    cfg, solver = resolve_config(args)
    _check_range("duration", args.duration, 0.0, 1e5, lo_open=True)
    controller = build_controller(solver, cfg)
    traj = simulate(controller, args.start, args.target, duration=args.duration,
                    noise_pos=args.noise_pos, noise_theta=args.noise_theta, seed=args.seed)
    metrics = compute_metrics(traj)
    if args.csv is not None:
        try:
            traj.to_csv(args.csv)
        except OSError as exc:
            raise ValueError(f"cannot write CSV file {args.csv!r}: {exc.strerror or exc}") from None
    final = [float(v) for v in traj.poses[-1]]
    if args.json:
        print(_dumps({
            "config": cfg.to_dict(), "solver": solver, "mode": traj.mode_sim,
            "metrics": metrics.to_dict(), "final_pose": final, "trajectory": traj.to_dict()["columns"],
        }))
    else:
        print(_simulate_text(solver, args.csv, traj, metrics.to_dict(), final))
    return 0


def _simulate_text(solver: str, csv_path: str | None, traj: Trajectory, m: dict[str, Any], final: list[float]) -> str:
    def f(v: Any, d: int = 3) -> str:
        return "-" if v is None else f"{v:.{d}f}"

    legs = " -> ".join("(" + ", ".join(f"{c:g}" for c in t) + ")" for t in traj.targets.tolist())
    lines = [
        f"solver {solver}, mode {traj.mode_sim}, T {traj.T:g} s, {traj.t[-1]:g} s simulated",
        f"start ({', '.join(f'{c:g}' for c in traj.start)}) -> {legs}",
        f"converged      {'yes' if m['converged'] else 'NO'}",
        f"t_conv         {f(m['t_conv'], 2)} s (lower bound {f(m['lower_bound'], 2)} s, ratio {f(m['ratio'])})",
        f"final pose     ({final[0]:.4f}, {final[1]:.4f}, {final[2]:.4f})",
        f"final error    rho {m['final_rho']:.4f} m, heading {m['final_heading_error']:.4f} rad",
        f"path length    {m['path_length']:.3f} m, max |v| {m['max_abs_v']:.3f} m/s, max |w| {m['max_abs_w']:.3f} rad/s",
        f"reversals      {m['reversals']}",
        f"solve time     median {m['solve_ms_median']:.2f} ms, p95 {m['solve_ms_p95']:.2f} ms; "
        f"fallbacks {m['fallbacks']}",
    ]
    if csv_path is not None:
        lines.append(f"trajectory written to {csv_path}")
    return "\n".join(lines)


def _cmd_evaluate(args: argparse.Namespace) -> int:
    scenarios: ScenarioSet = _load(args.scenarios)
    cfg, solver = resolve_config(args, scenarios.config)
    result: Evaluation = evaluate(
        scenarios, cfg, solver=solver, duration=args.duration, noise_pos=args.noise_pos,
        noise_theta=args.noise_theta, seed=args.seed, workers=args.workers,
    )
    print(_dumps(result.to_dict()) if args.json else result.table())
    return 0


def _map_outputs(args: argparse.Namespace) -> tuple[Path | None, Path | None]:
    """(data file, PNG file) of ``--out``; checked before the (long) computation."""
    if args.out is None:
        return None, None
    out = Path(args.out)
    ext = out.suffix.lower()
    if ext not in (".npz", ".json", ".png"):
        raise ValueError(f"--out must end in .npz, .json or .png, got {args.out!r}")
    parent = out.parent if str(out.parent) else Path(".")
    if not parent.is_dir():
        raise ValueError(f"cannot write {args.out!r}: directory {str(parent)!r} does not exist")
    if ext == ".png":
        if not _have_matplotlib():
            raise ValueError("--out FILE.png needs matplotlib: pip install 'polarmpc[figures]'")
        return None, out
    return out, (None if args.no_png or not _have_matplotlib() else out.with_suffix(".png"))


def _have_matplotlib() -> bool:
    try:
        import matplotlib  # noqa: F401
    except Exception:  # noqa: BLE001
        return False
    return True


def _cmd_map(args: argparse.Namespace) -> int:
    cfg, solver = resolve_config(args)
    data_path, png_path = _map_outputs(args)
    early = None if args.early_stop < 0 else args.early_stop
    result = convergence_map(
        args.target, args.extent, args.resolution, args.heading, solver, cfg, duration=args.duration,
        early_stop=early, workers=args.workers,
    )
    written = []
    if data_path is not None:
        result.save(data_path)
        written.append(str(data_path))
    if png_path is not None:
        try:
            result.save_png(png_path)
        except OSError as exc:
            raise ValueError(f"cannot write PNG file {str(png_path)!r}: {exc.strerror or exc}") from None
        written.append(str(png_path))
    if args.json:
        print(_dumps({**result.meta(), "files": written}))
    else:
        text = result.summary_text()
        if written:
            text += "\nwritten: " + ", ".join(written)
        if data_path is not None and png_path is None and not args.no_png:
            text += "\n(no PNG: matplotlib is not installed; pip install 'polarmpc[figures]')"
        print(text)
    return 0


def _load(source: str) -> ScenarioSet:
    if not source.endswith(".json") and source not in builtin_sets() and not Path(source).exists():
        raise ValueError(
            f"{source!r} is neither a scenario file nor a built-in set ({', '.join(builtin_sets())})"
        )
    return load_scenarios(source)


def _cmd_app(argv: list[str]) -> int:
    try:
        from app.server import main as app_main
    except Exception as exc:  # noqa: BLE001 - any import failure: one line, not a traceback
        _error(f"cannot start the app: importing app.server failed ({type(exc).__name__}: {exc})")
        return EXIT_USAGE
    try:
        return int(app_main(argv) or 0)
    except SystemExit as exc:  # the app's own argparse
        return exc.code if isinstance(exc.code, int) else (0 if exc.code is None else EXIT_USAGE)


def _silence_stdout() -> None:
    # Python would report the broken pipe again when it flushes stdout at exit.
    try:
        devnull = os.open(os.devnull, os.O_WRONLY)
        os.dup2(devnull, sys.stdout.fileno())
    except (OSError, ValueError, AttributeError):
        pass


def _error(message: str) -> None:
    one_line = " ".join(str(message).split())
    print(f"{PROG}: error: {one_line}", file=sys.stderr)


def main(argv: Sequence[str] | None = None) -> int:
    """Run the ``polarmpc`` command line.

    Parameters
    ----------
    argv : sequence of str, optional
        Arguments without the program name; defaults to ``sys.argv[1:]``.

    Returns
    -------
    int
        Exit status: 0 on success, 2 on bad input (with one line on stderr).
    """
    argv = list(sys.argv[1:] if argv is None else argv)
    if argv and argv[0] == "app":
        return _cmd_app(argv[1:])
    try:
        args = build_parser().parse_args(argv)
        commands = {"simulate": _cmd_simulate, "evaluate": _cmd_evaluate, "map": _cmd_map, "figures": cmd_figures}
        return commands[args.command](args)
    except SystemExit as exc:  # --help
        return exc.code if isinstance(exc.code, int) else 0
    except (CLIError, ValueError) as exc:
        _error(str(exc))
        return EXIT_USAGE
    except BrokenPipeError:  # e.g. `polarmpc evaluate ... | head`: stop quietly
        _silence_stdout()
        return 1
    except KeyboardInterrupt:
        _error("interrupted")
        return 130


if __name__ == "__main__":
    sys.exit(main())
