"""Presets (``assets/presets/*.json``) and ``--config`` files.

A preset file is ``{"name": ..., "solver": ..., "config": {MPCConfig.to_dict() fields}}``;
missing config fields take their defaults. ``--config`` accepts either a preset file or a
bare MPCConfig dictionary. Every configuration the app accepts must also be representable
by the tuning panel (diagonal weights, values inside the slider ranges), so that what the
panel shows is what runs.
"""

from __future__ import annotations

import json
import logging
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Literal, Mapping

import numpy as np

from polarmpc_core import MPCConfig
from polarmpc_core.scenarios import MAX_FILE_BYTES

from .validate import NumberSpec

__all__ = [
    "SolverName",
    "SOLVER_NAMES",
    "PARAM_SPECS",
    "Preset",
    "PRESET_DIR",
    "load_preset",
    "load_presets",
    "load_config_file",
    "check_representable",
    "builtin_presets",
]

_log = logging.getLogger(__name__)

SolverName = Literal["exact", "qp", "constant"]
SOLVER_NAMES: tuple[SolverName, ...] = ("exact", "qp", "constant")

#: The presets shipped with the repository (a checkout or an editable install).
PRESET_DIR = Path(__file__).resolve().parent.parent / "assets" / "presets"

#: Ranges of the numeric tuning controls, keyed by panel parameter name. Q0..Q2 and
#: R0, R1 are the diagonals of Q and R.
PARAM_SPECS: dict[str, NumberSpec] = {
    "Q0": NumberSpec(0.0, 50.0, 0.1),
    "Q1": NumberSpec(0.0, 50.0, 0.1),
    "Q2": NumberSpec(0.0, 50.0, 0.1),
    "R0": NumberSpec(0.01, 5.0, 0.01),
    "R1": NumberSpec(0.01, 5.0, 0.01),
    "N": NumberSpec(1, 20, 1, integer=True),
    "T": NumberSpec(0.01, 0.5, 0.01),
    "v_max": NumberSpec(0.05, 2.0, 0.05),
    "w_max": NumberSpec(0.1, 10.0, 0.1),
    "eps": NumberSpec(1e-4, 0.9, 1e-4),
    "k_max": NumberSpec(1.0, 1000.0, 1.0),
}


@dataclass(frozen=True)
class Preset:
    """A named configuration and solver.

    Attributes:
        name: Shown in the preset dropdown.
        solver: ``"exact"``, ``"qp"`` or ``"constant"``.
        config: The controller configuration.
        path: The file it came from (None for built-ins).
    """

    name: str
    solver: SolverName
    config: MPCConfig
    path: Path | None = None


def _reject_constant(name: str) -> float:
    raise ValueError(f"contains {name}, which is not a finite number")


def _read_json(path: Path) -> Any:
    try:
        if path.stat().st_size > MAX_FILE_BYTES:
            raise ValueError(f"{path} is larger than {MAX_FILE_BYTES // (1024 * 1024)} MiB")
        text = path.read_text(encoding="utf-8")
    except OSError as exc:
        raise ValueError(f"cannot read {path}: {exc.strerror or exc}") from None
    try:
        return json.loads(text, parse_constant=_reject_constant)
    except json.JSONDecodeError as exc:
        raise ValueError(f"{path} is not valid JSON: {exc.msg} (line {exc.lineno}, column {exc.colno})") from None
    except RecursionError:
        raise ValueError(f"{path} is nested too deeply") from None
    except ValueError as exc:
        raise ValueError(f"{path} {exc}") from None


def check_representable(config: MPCConfig) -> None:
    """Raise ValueError unless the tuning panel can show ``config`` exactly.

    Raises:
        ValueError: Non-diagonal Q or R, or a value outside a control's range.
    """
    for name, mat in (("Q", config.Q), ("R", config.R)):
        if not np.array_equal(np.diag(np.diag(mat)), mat):
            raise ValueError(f"{name} must be diagonal for the app (its panel edits the diagonal)")
    values = {
        "Q0": config.Q[0, 0], "Q1": config.Q[1, 1], "Q2": config.Q[2, 2],
        "R0": config.R[0, 0], "R1": config.R[1, 1],
        "N": config.N, "T": config.T, "v_max": config.v_max, "w_max": config.w_max,
        "eps": config.eps, "k_max": config.k_max,
    }
    for key, value in values.items():
        spec = PARAM_SPECS[key]
        if not spec.contains(float(value)):
            label = {"Q0": "Q[0]", "Q1": "Q[1]", "Q2": "Q[2]", "R0": "R[0]", "R1": "R[1]"}.get(key, key)
            raise ValueError(f"{label} = {float(value):g} is outside the app's range [{spec.lo:g}, {spec.hi:g}]")


def _parse(data: Any, where: str) -> tuple[str | None, SolverName | None, MPCConfig]:
    if not isinstance(data, Mapping):
        raise ValueError(f"{where} must hold a JSON object, got {type(data).__name__}")
    if "config" in data and isinstance(data["config"], Mapping):
        extra = sorted(set(data) - {"name", "solver", "config", "description"})
        if extra:
            raise ValueError(f"{where} has unknown key(s) {', '.join(extra)}; allowed: name, solver, config, description")
        name = data.get("name")
        if name is not None and (not isinstance(name, str) or not name.strip()):
            raise ValueError(f"{where}: name must be a non-empty string, got {name!r}")
        solver = data.get("solver")
        if solver is not None and solver not in SOLVER_NAMES:
            raise ValueError(f"{where}: solver must be one of {', '.join(SOLVER_NAMES)}, got {solver!r}")
        body = data["config"]
    else:
        name, solver, body = None, None, data
    try:
        config = MPCConfig.from_dict(body)
        check_representable(config)
    except ValueError as exc:
        raise ValueError(f"{where}: {exc}") from None
    return (name.strip() if isinstance(name, str) else None), solver, config


def load_preset(path: str | Path) -> Preset:
    """Load one preset file.

    Raises:
        ValueError: With a one-line message naming the file and the problem.
    """
    p = Path(path)
    name, solver, config = _parse(_read_json(p), str(p))
    return Preset(name or p.stem, solver or "exact", config, p)


def builtin_presets() -> tuple[Preset, ...]:
    """The two presets the app needs even without ``assets/`` (e.g. a wheel install)."""
    paper = MPCConfig()
    return (
        Preset("Paper §5", "exact", paper),
        Preset("Siegwart constant gains", "constant", paper),
    )


def load_presets(directory: str | Path | None = None) -> tuple[Preset, ...]:
    """All valid presets of ``directory`` (default :data:`PRESET_DIR`), sorted by file name.

    Invalid files are skipped with a logged warning (a broken asset must not stop the
    app); when no valid preset is found the built-in ones are returned.
    """
    d = PRESET_DIR if directory is None else Path(directory)
    out: list[Preset] = []
    seen: set[str] = set()
    for path in sorted(d.glob("*.json")) if d.is_dir() else []:
        try:
            preset = load_preset(path)
        except ValueError as exc:
            _log.warning("skipping preset %s", exc)
            continue
        if preset.name in seen:
            _log.warning("skipping preset %s: duplicate name %r", path, preset.name)
            continue
        seen.add(preset.name)
        out.append(preset)
    return tuple(out) if out else builtin_presets()


def load_config_file(path: str | Path) -> tuple[MPCConfig, SolverName | None]:
    """Configuration (and solver, for a preset file) of a ``--config`` file.

    Raises:
        ValueError: With a one-line message naming the file and the problem.
    """
    p = Path(path)
    _, solver, config = _parse(_read_json(p), str(p))
    return config, solver
