"""What the app's "Export" buttons download: trajectory CSV/JSON and the configuration.

Pure functions from core objects to bytes (no viser here): the loop thread calls them
and hands the bytes to ``client.send_file_download``. The formats are the core's:

* CSV: :meth:`polarmpc_core.Trajectory.to_csv` (columns
  :data:`polarmpc_core.simulate.CSV_COLUMNS`: t, pose, inputs, ρ/α/β, θ', gains, case,
  mode, target, solve_ms, status), the same file ``polarmpc simulate --csv`` writes.
* JSON: :meth:`~polarmpc_core.Trajectory.to_dict` plus ``solver``, ``metrics`` and
  ``source`` (``"live"`` or ``"preview"``).
* Configuration: the preset form ``{"name", "solver", "config"}`` that both
  ``polarmpc simulate --config FILE`` and the app's ``--config`` / preset loader
  (:func:`app.presets.load_config_file`, :func:`app.presets.load_preset`) read back to an
  identical :class:`~polarmpc_core.MPCConfig` and solver.
"""

from __future__ import annotations

import json
import math
from typing import Any

import numpy as np

from polarmpc_core import MPCConfig, RunMetrics, Trajectory, compute_metrics


__all__ = ["trajectory_csv", "trajectory_json", "config_json", "export_filename"]


def _finite(obj: Any) -> Any:
    """JSON-safe copy: non-finite floats become None (strict JSON has no NaN/inf)."""
    if isinstance(obj, float):
        return obj if math.isfinite(obj) else None
    if isinstance(obj, dict):
        return {k: _finite(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [_finite(v) for v in obj]
    if isinstance(obj, np.generic):
        return _finite(obj.item())
    return obj


def trajectory_csv(traj: Trajectory) -> bytes:
    """The trajectory as CSV bytes (``Trajectory.to_csv``)."""
    return traj.to_csv().encode("utf-8")


def trajectory_json(traj: Trajectory, solver: str, *, source: str = "preview",
                    metrics: RunMetrics | None = None) -> bytes:
    """The trajectory as strict JSON bytes: ``Trajectory.to_dict()`` + solver, metrics, source."""
    m = compute_metrics(traj) if metrics is None else metrics
    doc = {"solver": solver, "source": source, "metrics": m.to_dict(), **traj.to_dict()}
    return json.dumps(_finite(doc), allow_nan=False).encode("utf-8")


def config_json(config: MPCConfig, solver: str, name: str = "exported") -> bytes:
    """The configuration in preset form (``{"name", "solver", "config"}``), strict JSON bytes."""
    doc = {"name": name, "solver": solver, "config": config.to_dict()}
    return (json.dumps(_finite(doc), allow_nan=False, indent=1) + "\n").encode("utf-8")


def export_filename(kind: str, solver: str, source: str) -> str:
    """``polarmpc_<source>_<solver>.csv`` / ``.json``, ``polarmpc_config_<solver>.json``."""
    if kind == "config":
        return f"polarmpc_config_{solver}.json"
    return f"polarmpc_{source}_{solver}.{ 'csv' if kind == 'csv' else 'json'}"
