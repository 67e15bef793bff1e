"""Sample-by-sample closed loop for the app: :class:`Stepper`, the horizon prediction, and
the preview trajectory.

:func:`polarmpc_core.simulate` runs a whole trajectory in one call. The app needs the
same loop one sample at a time (live stepping, and a preview that can be abandoned as soon
as a newer request arrives), so :class:`Stepper` replays ``simulate``'s per-sample body:
the multi-target switching rule, ``controller.step``, the polar error of the true pose
and the core's own RK4 interval integrator (``polarmpc_core.simulate.advance_interval``, imported
rather than re-written). ``tests/test_app.py`` checks that a Stepper trajectory equals
``simulate``'s to the last bit. No viser here.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from typing import Literal, Sequence

import numpy as np

from polarmpc_core import Command, Controller, MPCConfig, Trajectory, make_controller, polar_error
from polarmpc_core.gains import predict
from polarmpc_core.kinematics import as_pose
from polarmpc_core.simulate import advance_interval as _advance  # the core's interval integrator

from .geometry import Pose, polar_to_pose
from .presets import SolverName

__all__ = ["GhostKind", "StepRecord", "Stepper", "TrajectoryLog", "build_controller", "predict_poses",
           "records_to_trajectory", "n_samples"]

GhostKind = Literal["rollout", "model"]
_NO_NOISE = (0.0, 0.0, 0.0)


def build_controller(solver: SolverName, config: MPCConfig) -> Controller:
    """The controller the app runs for a solver choice (``make_controller``)."""
    return make_controller(solver, config)


@dataclass(frozen=True)
class StepRecord:
    """One control step: the row ``simulate`` would record at sample k.

    Attributes:
        k: Sample index.
        t: Time of the sample in seconds.
        pose: True pose at the sample.
        cmd: The command computed there (held over the next interval).
        rho, alpha, beta, theta_p: Polar error of the true pose towards the active target,
            in the command's case.
        target_index: Index of the active target.
        target: The active target pose.
        next_pose: Pose at the next sample after integrating ``cmd`` over T.
        T: The sampling time used for this interval.
    """

    k: int
    t: float
    pose: Pose
    cmd: Command
    rho: float
    alpha: float
    beta: float
    theta_p: float
    target_index: int
    target: Pose
    next_pose: Pose
    T: float


class Stepper:
    """``simulate`` (noise-free) one sample at a time, with live changes.

    Args:
        controller: A ``polarmpc_core`` controller; it is reset.
        start: Start pose.
        targets: Target poses visited in order.

    The controller, targets and mode may be replaced between steps (the app does this
    when the user tunes a running robot); time and pose carry on.
    """

    def __init__(self, controller: Controller, start: Sequence[float], targets: Sequence[Sequence[float]]) -> None:
        self.controller = controller
        self.start: Pose = as_pose(start, "start")
        self.targets: list[Pose] = [as_pose(t, f"targets[{i}]") for i, t in enumerate(targets)]
        if not self.targets:
            raise ValueError("targets must hold at least one pose")
        controller.reset()
        self.pose: Pose = self.start
        self.k = 0
        self.target_index = 0
        # Time is t0 + (k - k0) T, like simulate's k T; rebased when T changes mid-run.
        self._t0, self._k0 = 0.0, 0

    @property
    def t(self) -> float:
        """Time of the current pose (the next sample to record)."""
        return self._t0 + (self.k - self._k0) * self.config.T

    @property
    def config(self) -> MPCConfig:
        """The controller's configuration."""
        return self.controller.config

    def set_controller(self, controller: Controller) -> None:
        """Use another controller from the next step on (it is reset)."""
        self._t0, self._k0 = self.t, self.k
        controller.reset()
        self.controller = controller

    def set_targets(self, targets: Sequence[Sequence[float]]) -> None:
        """Replace the target list; the active index is kept when it still exists."""
        tg = [as_pose(t, f"targets[{i}]") for i, t in enumerate(targets)]
        if not tg:
            raise ValueError("targets must hold at least one pose")
        self.targets = tg
        self.target_index = min(self.target_index, len(tg) - 1)

    def step(self) -> StepRecord:
        """Record sample k at the current pose and integrate to sample k + 1."""
        c = self.config
        p = self.pose
        tg = self.targets
        # The switching rule of simulate (paper Fig. 12), on the (noise-free) measurement.
        if self.target_index < len(tg) - 1:
            e = polar_error(p, tg[self.target_index])
            if e.rho < c.switch_rho and abs(e.theta_p) < c.switch_theta:
                self.target_index += 1
        target = tg[self.target_index]
        cmd = self.controller.step(p, target)
        e = polar_error(p, target, case=cmd.case)
        nxt = _advance(self.controller, p, target, cmd, _NO_NOISE, c.mode, c.substeps, c.T / c.substeps)
        rec = StepRecord(
            self.k, self.t, p, cmd, e.rho, e.alpha, e.beta, e.theta_p, self.target_index, target, nxt, c.T
        )
        self.pose = nxt
        self.k += 1
        return rec


def records_to_trajectory(records: Sequence[StepRecord], start: Sequence[float], targets: Sequence[Sequence[float]],
                          controller: Controller) -> Trajectory:
    """A :class:`polarmpc_core.Trajectory` (as ``simulate`` returns) from step records."""
    cfg = controller.config
    n = len(records)
    cmds = [r.cmd for r in records]
    return Trajectory(
        t=np.arange(n) * cfg.T,
        poses=np.array([r.pose for r in records], dtype=float).reshape(n, 3),
        inputs=np.array([[c.v, c.w] for c in cmds], dtype=float).reshape(n, 2),
        rho=np.array([r.rho for r in records]),
        alpha=np.array([r.alpha for r in records]),
        beta=np.array([r.beta for r in records]),
        theta_p=np.array([r.theta_p for r in records]),
        gains=np.array([np.asarray(c.gains, dtype=float) for c in cmds]).reshape(n, 3),
        case=np.array([c.case for c in cmds], dtype=int),
        mode=np.array([c.mode for c in cmds]),
        target_index=np.array([r.target_index for r in records], dtype=int),
        solve_time=np.array([c.solve_time for c in cmds]),
        status=np.array([c.status for c in cmds]),
        fallback=np.array([c.fallback for c in cmds], dtype=bool),
        targets=np.array(targets, dtype=float).reshape(-1, 3),
        start=np.array(as_pose(start, "start")),
        T=cfg.T,
        controller=getattr(controller, "name", type(controller).__name__),
        config=cfg.to_dict(),
        mode_sim=cfg.mode,
    )


_LOG_COLUMNS = ("t", "x", "y", "theta", "v", "w", "rho", "alpha", "beta", "theta_p", "k_rho", "k_alpha", "k_beta",
                "case", "target_index", "solve_time", "fallback", "mode", "status")
_COL = {name: i for i, name in enumerate(_LOG_COLUMNS)}
_MAX_LABELS = 64  # distinct mode/status strings kept verbatim; further ones keep their prefix


class TrajectoryLog:
    """The live run's samples for the export, packed into float64 blocks.

    A :class:`StepRecord` with its command and polar error costs about 700 bytes of Python
    objects; a row here costs ``8 * 19`` bytes, allocated in blocks of ``block`` rows. The
    log keeps the first ``max_rows`` samples of a run and then stops (``truncated`` says
    so), so a tab left playing for hours cannot grow the server without bound.

    Args:
        max_rows: Rows kept (>= 1).
        block: Rows per allocated block (>= 1).
    """

    def __init__(self, max_rows: int = 100_000, block: int = 4096) -> None:
        if max_rows < 1 or block < 1:
            raise ValueError(f"max_rows and block must be >= 1, got {max_rows} and {block}")
        self.max_rows, self._block = int(max_rows), int(block)
        self._blocks: list[np.ndarray] = []
        self._n = 0
        self.truncated = False
        self._labels: dict[str, int] = {}

    def __len__(self) -> int:
        return self._n

    def clear(self) -> None:
        """Forget every row (a new run)."""
        self._blocks.clear()
        self._n = 0
        self.truncated = False
        self._labels.clear()

    def _label(self, text: str) -> int:
        code = self._labels.get(text)
        if code is None:
            if len(self._labels) >= _MAX_LABELS:  # e.g. fallback reasons with varying text
                text = text.split(":", 1)[0]
                code = self._labels.get(text)
                if code is not None:
                    return code
            code = self._labels[text] = len(self._labels)
        return code

    def append(self, rec: StepRecord) -> bool:
        """Add one sample; False (and ``truncated``) once ``max_rows`` are held."""
        if self._n >= self.max_rows:
            self.truncated = True
            return False
        i = self._n % self._block
        if i == 0:
            self._blocks.append(np.empty((self._block, len(_LOG_COLUMNS))))
        c = rec.cmd
        g = np.asarray(c.gains, dtype=float).reshape(3)
        self._blocks[-1][i] = (rec.t, *rec.pose, c.v, c.w, rec.rho, rec.alpha, rec.beta, rec.theta_p, *g, c.case,
                               rec.target_index, c.solve_time, c.fallback, self._label(str(c.mode)),
                               self._label(str(c.status)))
        self._n += 1
        return True

    def table(self) -> np.ndarray:
        """The rows, shape ``(len(self), 19)``, columns as in ``_LOG_COLUMNS``."""
        if not self._n:
            return np.empty((0, len(_LOG_COLUMNS)))
        return np.concatenate(self._blocks)[: self._n]

    def to_trajectory(self, start: Sequence[float], targets: Sequence[Sequence[float]],
                      controller: Controller) -> Trajectory:
        """A :class:`polarmpc_core.Trajectory` as :func:`records_to_trajectory` builds from the
        same records, with times taken from the records (T may change during a live run)."""
        a = self.table()
        names = np.array(list(self._labels) or [""], dtype=object)
        cfg = controller.config

        def col(name: str) -> np.ndarray:
            return a[:, _COL[name]].copy()

        def labels(name: str) -> np.ndarray:
            return np.array(names[a[:, _COL[name]].astype(int)].tolist())

        return Trajectory(
            t=col("t"), poses=a[:, 1:4].copy(), inputs=a[:, 4:6].copy(), rho=col("rho"), alpha=col("alpha"),
            beta=col("beta"), theta_p=col("theta_p"), gains=a[:, 10:13].copy(), case=col("case").astype(int),
            mode=labels("mode"), target_index=col("target_index").astype(int), solve_time=col("solve_time"),
            status=labels("status"), fallback=col("fallback").astype(bool),
            targets=np.array(targets, dtype=float).reshape(-1, 3), start=np.array(as_pose(start, "start")),
            T=cfg.T, controller=getattr(controller, "name", type(controller).__name__), config=cfg.to_dict(),
            mode_sim=cfg.mode,
        )


def predict_poses(controller: Controller, rec: StepRecord, kind: GhostKind = "rollout") -> np.ndarray:
    """Poses over the horizon of the command of ``rec``: ``(N + 1, 3)``, row 0 = ``rec.pose``.

    ``"rollout"``: the unicycle integrated N samples ahead with the command's gains held,
    the same law and integrator as the simulation (``controller.feedback`` at every RK4
    stage in continuous mode; recomputed at each sample and held in ZOH mode): what the
    robot would actually do if the gains were frozen. ``"model"``: the MPC's own
    prediction (``polarmpc_core.gains.predict``, the linearised Euler model of SPEC §5)
    mapped back to poses around the target; only defined for an ``"mpc"`` step (other
    steps fall back to the rollout).
    """
    c = controller.config
    cmd = rec.cmd
    if kind == "model" and cmd.mode == "mpc":
        try:
            X, _ = predict(cmd.gains, [rec.rho, rec.alpha, rec.beta], c)
        except ValueError:
            X = None
        if X is not None and np.all(np.isfinite(X)):
            return np.array([polar_to_pose(x[0], x[1], x[2], cmd.case, rec.target) for x in X])
    out = np.empty((c.N + 1, 3))
    p = rec.pose
    out[0] = p
    h = c.T / c.substeps
    case = cmd.case
    for j in range(c.N):
        if c.mode == "zoh" and cmd.mode != "stop":
            case = polar_error(p, rec.target, prev_case=case, hysteresis=c.switch_hysteresis).case
            v, w = controller.feedback(p, rec.target, cmd, case)
            p = _advance(controller, p, rec.target, dataclasses.replace(cmd, v=v, w=w), _NO_NOISE, "zoh",
                         c.substeps, h)
        else:
            p = _advance(controller, p, rec.target, cmd, _NO_NOISE, c.mode, c.substeps, h)
        out[j + 1] = p
    return out


def n_samples(duration: float, T: float) -> int:
    """Number of intervals of a ``duration`` run, as ``simulate`` rounds it."""
    return max(1, int(round(duration / T)))
