"""polarmpc_core: point stabilisation (drive-to-pose) of differential-drive robots with the
polar-frame model predictive control of the paper, headless (never imports the viewer).

The public API is re-exported here; one module per concept:

- :mod:`~polarmpc_core.config`: :class:`MPCConfig`
- :mod:`~polarmpc_core.kinematics`: unicycle model, RK4
- :mod:`~polarmpc_core.polar`: :func:`polar_error` (SPEC §3, cases A/B)
- :mod:`~polarmpc_core.gains`: the gain problem and its exact solver, :func:`solve_gains`
- :mod:`~polarmpc_core.qp`: the convexified CVXPY/Clarabel solver
- :mod:`~polarmpc_core.controllers`: :class:`PolarMPC`, :class:`ConstantGain`, :class:`Command`
- :mod:`~polarmpc_core.simulate`: :func:`simulate`, :class:`Trajectory`
- :mod:`~polarmpc_core.metrics`: :func:`compute_metrics`, :func:`lower_bound`
- :mod:`~polarmpc_core.scenarios`: :func:`load_scenarios`
- :mod:`~polarmpc_core.evaluate`: :func:`evaluate`
"""

from __future__ import annotations

from .config import DEFAULT_GAINS, MPCConfig
from .evaluate import SOLVER_CHOICES, Evaluation, build_controller, evaluate
from .maps import ConvergenceMap, MapCancelled, convergence_map, load_map, map_to_rgb
from .controllers import Command, ConstantGain, Controller, PolarMPC, make_controller
from .gains import GainResult, cost, is_feasible, residual_jacobian, residuals, solve_gains
from .kinematics import rk4_step, unicycle, wrap_angle
from .metrics import RunMetrics, compute_metrics, lower_bound
from .polar import PolarError, polar_error
from .scenarios import Scenario, ScenarioSet, load_scenarios
from .simulate import Trajectory, simulate

__version__ = "0.1.0"

__all__ = [
    "DEFAULT_GAINS",
    "MPCConfig",
    "Command",
    "ConstantGain",
    "Controller",
    "PolarMPC",
    "make_controller",
    "GainResult",
    "cost",
    "is_feasible",
    "residual_jacobian",
    "residuals",
    "solve_gains",
    "rk4_step",
    "unicycle",
    "wrap_angle",
    "RunMetrics",
    "compute_metrics",
    "lower_bound",
    "PolarError",
    "polar_error",
    "Scenario",
    "ScenarioSet",
    "load_scenarios",
    "Trajectory",
    "simulate",
    "Evaluation",
    "evaluate",
    "SOLVER_CHOICES",
    "build_controller",
    "ConvergenceMap",
    "MapCancelled",
    "convergence_map",
    "load_map",
    "map_to_rgb",
]
