"""Scenario files (SPEC §10) and the built-in scenario sets.

A scenario file is JSON::

    {"config": {...optional MPCConfig fields...},
     "cases": [{"name": "...", "start": [x, y, theta], "targets": [[x, y, theta], ...]}, ...]}

Built-in sets live in ``polarmpc_core/data/`` and are loaded by name, e.g.
``load_scenarios("ring64")``.
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass
from importlib import resources
from pathlib import Path
from typing import Any, Mapping

from .config import MPCConfig

__all__ = ["Scenario", "ScenarioSet", "load_scenarios", "parse_scenarios", "builtin_sets", "MAX_FILE_BYTES"]

#: Scenario and configuration files larger than this are refused (bounded parsing).
MAX_FILE_BYTES = 16 * 1024 * 1024
_MAX_CASES = 100_000
_MAX_TARGETS = 1000
_COORD_MAX = 1e6


@dataclass(frozen=True)
class Scenario:
    """One case: a start pose and the target poses visited in order."""

    name: str
    start: tuple[float, float, float]
    targets: tuple[tuple[float, float, float], ...]

    def to_dict(self) -> dict[str, Any]:
        return {"name": self.name, "start": list(self.start), "targets": [list(t) for t in self.targets]}


@dataclass(frozen=True)
class ScenarioSet:
    """The cases of a file and its optional configuration (None when the file has none)."""

    cases: tuple[Scenario, ...]
    config: MPCConfig | None = None
    source: str = ""

    def __len__(self) -> int:
        return len(self.cases)

    def __iter__(self):
        return iter(self.cases)

    def __getitem__(self, i: int) -> Scenario:
        return self.cases[i]


def _pose(value: Any, where: str) -> tuple[float, float, float]:
    if not isinstance(value, (list, tuple)) or len(value) != 3:
        raise ValueError(f"{where} must be a list of three numbers [x, y, theta], got {value!r}")
    out = []
    for v in value:
        if isinstance(v, bool) or not isinstance(v, (int, float)):
            raise ValueError(f"{where} must hold numbers, got {v!r}")
        # abs() first: math.isfinite() of an integer beyond float range raises OverflowError.
        if abs(v) > _COORD_MAX or not math.isfinite(v):
            shown = f"an integer of {v.bit_length()} bits" if isinstance(v, int) else repr(v)
            raise ValueError(f"{where} must hold finite numbers with |value| <= {_COORD_MAX:g}, got {shown}")
        out.append(float(v))
    return (out[0], out[1], out[2])


def parse_scenarios(data: Any, source: str = "<data>") -> ScenarioSet:
    """Validate a decoded scenario document; errors name the case and the field."""
    if not isinstance(data, Mapping):
        raise ValueError(f"{source}: a scenario file must be a JSON object with a 'cases' list")
    extra = sorted(str(k) for k in data if k not in ("cases", "config", "description", "name"))
    if extra:
        raise ValueError(f"{source}: unknown top-level field(s) {', '.join(extra)}; allowed: cases, config, description, name")
    for key in ("description", "name"):
        if key in data and not isinstance(data[key], str):
            raise ValueError(f"{source}: top-level '{key}' must be a string, got {type(data[key]).__name__}")
    cases = data.get("cases")
    if not isinstance(cases, list) or not cases:
        raise ValueError(f"{source}: 'cases' must be a non-empty list")
    if len(cases) > _MAX_CASES:
        raise ValueError(f"{source}: at most {_MAX_CASES} cases, got {len(cases)}")
    config = None
    if "config" in data:
        try:
            config = MPCConfig.from_dict(data["config"])
        except ValueError as exc:
            raise ValueError(f"{source}: config: {exc}") from None
    out, seen = [], set()
    for i, case in enumerate(cases):
        label = f"case {i}"
        if not isinstance(case, Mapping):
            raise ValueError(f"{source}: {label} must be an object with name, start, targets")
        name = case.get("name", f"case_{i}")
        if not isinstance(name, str) or not name or len(name) > 200:
            raise ValueError(f"{source}: {label}: 'name' must be a non-empty string of at most 200 characters")
        label = f"case {i} ({name!r})"
        unknown = sorted(str(k) for k in case if k not in ("name", "start", "targets"))
        if unknown:
            raise ValueError(f"{source}: {label}: unknown field(s) {', '.join(unknown)}; allowed: name, start, targets")
        if "start" not in case:
            raise ValueError(f"{source}: {label}: missing field 'start'")
        if "targets" not in case:
            raise ValueError(f"{source}: {label}: missing field 'targets'")
        start = _pose(case["start"], f"{source}: {label}: 'start'")
        targets = case["targets"]
        if not isinstance(targets, list) or not targets:
            raise ValueError(f"{source}: {label}: 'targets' must be a non-empty list of poses")
        if len(targets) > _MAX_TARGETS:
            raise ValueError(f"{source}: {label}: at most {_MAX_TARGETS} targets, got {len(targets)}")
        tg = tuple(_pose(t, f"{source}: {label}: 'targets'[{j}]") for j, t in enumerate(targets))
        if name in seen:
            raise ValueError(f"{source}: {label}: duplicate case name")
        seen.add(name)
        out.append(Scenario(name, start, tg))
    return ScenarioSet(tuple(out), config, source)


def builtin_sets() -> list[str]:
    """Names of the built-in scenario sets."""
    root = resources.files("polarmpc_core") / "data"
    return sorted(p.name[:-5] for p in root.iterdir() if p.name.endswith(".json"))


def read_json_file(path: str | Path, what: str = "file", *, constants: bool = False) -> Any:
    """Read a bounded-size JSON file; bad JSON raises ValueError.

    NaN/Infinity literals raise ValueError too, unless ``constants`` is true (see
    :func:`loads_json`).
    """
    p = Path(path)
    try:
        size = p.stat().st_size
    except OSError as exc:
        raise ValueError(f"cannot read {what} {str(path)!r}: {exc.strerror or exc}") from None
    if not p.is_file():
        raise ValueError(f"{what} {str(path)!r} is not a file")
    if size > MAX_FILE_BYTES:
        raise ValueError(f"{what} {str(path)!r} is larger than {MAX_FILE_BYTES // (1024 * 1024)} MiB")
    try:
        text = p.read_text(encoding="utf-8")
    except (OSError, UnicodeDecodeError) as exc:
        raise ValueError(f"cannot read {what} {str(path)!r}: {exc}") from None
    return loads_json(text, f"{what} {str(path)!r}", constants=constants)


def loads_json(text: str, where: str, *, constants: bool = False) -> Any:
    """``json.loads`` that reports errors as ValueError.

    NaN/Infinity literals are refused, unless ``constants`` is true: then they decode to
    non-finite floats, which the caller must reject with a message naming the field.
    """

    def reject(name: str) -> Any:
        raise ValueError(f"{where} contains {name}, which is not a finite number")

    try:
        return json.loads(text, parse_constant=float if constants else reject)
    except json.JSONDecodeError as exc:
        raise ValueError(f"{where} is not valid JSON: {exc}") from None
    except RecursionError:
        raise ValueError(f"{where} is nested too deeply") from None


def load_scenarios(source: str | Path) -> ScenarioSet:
    """Load a scenario file, or a built-in set by name (``"ring64"``, ``"sequence3"``, ...).

    Raises
    ------
    ValueError
        If the file is missing, too large, not valid JSON, or a case is malformed (the
        message names the case and the field).
    """
    s = str(source)
    if not s.endswith(".json") and s in builtin_sets() and not Path(s).exists():
        text = (resources.files("polarmpc_core") / "data" / f"{s}.json").read_text(encoding="utf-8")
        return parse_scenarios(loads_json(text, f"built-in set {s!r}"), s)
    # NaN literals are decoded so that the validator's error names the case and the field.
    return parse_scenarios(read_json_file(s, "scenario file", constants=True), s)
