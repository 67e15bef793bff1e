"""Race and many-starts views: batches of closed-loop runs computed off the loop.

* **Race**: several controllers (exact MPC, QP, constant gains, NMPC when CasADi is
  installed, and "my tuning" = whatever the panel shows) from the same start to the same
  target(s), drawn as coloured ghost robots with trails and a live table of t_conv, t/LB,
  path length and reversals.
* **Many starts** (paper Fig. 5): runs from a ring of start poses around the (first)
  target, drawn as paths; re-simulated whenever the target or the tuning changes.

:class:`BatchWorker` follows the preview's pattern (:class:`app.state.PreviewWorker`): a
daemon thread, the newest job wins, a running job is abandoned between two samples as soon
as a newer one is submitted, and every finished run is delivered at once (a slow solver
shows results progressively). The loop owns all state and renders inside
``server.atomic()``; :class:`RaceScene` only draws what the loop gives it.
"""

from __future__ import annotations

import dataclasses
import importlib.util
import logging
import math
import time
from dataclasses import dataclass
from typing import Callable, Sequence

import numpy as np
import viser

from polarmpc_core import MPCConfig, RunMetrics, Trajectory, compute_metrics

from ._worker import FrameGate, LatestJobWorker
from .geometry import Pose, path_segments, yaw_to_wxyz
from .presets import SolverName
from .sim import StepRecord, Stepper, build_controller, n_samples, records_to_trajectory

__all__ = [
    "RaceEntry", "BatchJob", "BatchResult", "BatchWorker", "RaceScene", "race_table", "ring_starts",
    "RACE_CHOICES", "RACE_COLORS", "nmpc_available",
]

_log = logging.getLogger(__name__)

#: Colours of the racers, in the order of :data:`RACE_CHOICES`.
RACE_COLORS: tuple[tuple[int, int, int], ...] = (
    (230, 110, 20), (40, 160, 70), (200, 40, 120), (20, 160, 170), (120, 80, 200), (150, 120, 40),
)


def nmpc_available() -> bool:
    """True when the CasADi NMPC baseline can run (the bench extra is installed)."""
    return importlib.util.find_spec("casadi") is not None


#: (key, label, solver) of the racers the panel offers; "mine" is the panel's tuning, "kept"
#: one the user stored earlier with "Keep this tuning" (to race two tunings).
RACE_CHOICES: tuple[tuple[str, str, str], ...] = (
    ("mine", "my tuning", ""),
    ("kept", "kept tuning", ""),
    ("exact", "exact MPC (paper)", "exact"),
    ("qp", "QP MPC (paper)", "qp"),
    ("constant", "constant gains", "constant"),
) + ((("nmpc", "NMPC (CasADi)", "nmpc"),) if nmpc_available() else ())


@dataclass(frozen=True)
class RaceEntry:
    """One run of a batch: a label, a solver and its own configuration, start and targets."""

    label: str
    solver: str
    config: MPCConfig
    start: Pose
    targets: tuple[Pose, ...]


@dataclass(frozen=True)
class BatchJob:
    generation: int
    entries: tuple[RaceEntry, ...]
    duration: float


@dataclass(frozen=True)
class BatchResult:
    """Runs finished so far (in entry order; None where not computed yet).

    Attributes:
        generation: Of the job it answers.
        trajectories, metrics: Per entry.
        complete: Every entry is done.
        errors: Per entry, a message when its run failed.
    """

    generation: int
    trajectories: tuple[Trajectory | None, ...]
    metrics: tuple[RunMetrics | None, ...]
    complete: bool
    errors: tuple[str | None, ...]
    compute_time: float


def _at_rest(prev: StepRecord, rec: StepRecord, last: int) -> bool:
    return (rec.cmd.mode == "stop" and prev.cmd.mode == "stop" and rec.target_index == prev.target_index == last
            and rec.pose == prev.pose == rec.next_pose and rec.cmd.case == prev.cmd.case)


class BatchWorker(LatestJobWorker[BatchJob]):
    """Computes batches of runs in a daemon thread; the newest job wins.

    Args:
        deliver: Called from the worker thread with every (partial or final) result.
        name: Thread name.
    """

    def __init__(self, deliver: Callable[[BatchResult], None], name: str = "polarmpc-batch",
                 gate: FrameGate | None = None) -> None:
        self._deliver = deliver
        super().__init__(name, gate)

    def _compute(self, job: BatchJob) -> None:
        t0 = time.perf_counter()
        n = len(job.entries)
        trajs: list[Trajectory | None] = [None] * n
        mets: list[RunMetrics | None] = [None] * n
        errs: list[str | None] = [None] * n
        for i, e in enumerate(job.entries):
            try:
                traj = self._one(job, e)
            except Exception as exc:  # noqa: BLE001 - e.g. NMPC without CasADi: report it in the table
                errs[i] = f"{type(exc).__name__}: {exc}"
                traj = None
            if self._stale(job.generation):
                return
            if traj is not None:
                trajs[i], mets[i] = traj, compute_metrics(traj)
            self._deliver(BatchResult(job.generation, tuple(trajs), tuple(mets), i == n - 1, tuple(errs),
                                      time.perf_counter() - t0))

    def _one(self, job: BatchJob, e: RaceEntry) -> Trajectory | None:
        if e.solver == "nmpc":
            from polarmpc_core.evaluate import build_controller as core_build

            controller = core_build("nmpc", e.config)
        else:
            controller = build_controller(e.solver, e.config)  # type: ignore[arg-type]
        stepper = Stepper(controller, e.start, e.targets)
        steps = n_samples(job.duration, e.config.T)
        records: list[StepRecord] = []
        last = len(e.targets) - 1
        for _ in range(steps + 1):
            if self._stale(job.generation):
                return None
            rec = stepper.step()
            records.append(rec)
            if len(records) >= 2 and _at_rest(records[-2], rec, last):
                records.extend(dataclasses.replace(rec, k=k, t=k * e.config.T) for k in range(len(records), steps + 1))
                break
        return records_to_trajectory(records, e.start, e.targets, controller)


def ring_starts(target: Sequence[float], count: int = 16, radius: float = 1.5) -> tuple[Pose, ...]:
    """``count`` starts on a circle around ``target``, headings alternating between the
    target's heading and the opposite one (forward and backward cases)."""
    out = []
    for i in range(count):
        a = 2.0 * math.pi * i / count
        th = float(target[2]) + (0.0 if i % 2 == 0 else math.pi / 2)
        out.append((float(target[0]) + radius * math.cos(a), float(target[1]) + radius * math.sin(a),
                    math.atan2(math.sin(th), math.cos(th))))
    return tuple(out)


def race_table(labels: Sequence[str], result: BatchResult | None, colors: Sequence[tuple[int, int, int]]) -> str:
    """Markdown table of the race: t_conv, t/LB, path, reversals, solver time."""
    if result is None:
        return "*Pick racers and press **Race**.*"
    rows = ["| | racer | t_conv [s] | t/LB | path [m] | rev. | median kρ, kα, kβ | solve ms |",
            "|---|---|---|---|---|---|---|---|"]
    best = min((m.t_conv for m in result.metrics if m is not None and m.t_conv is not None), default=None)
    for i, label in enumerate(labels):
        c = colors[i % len(colors)]
        dot = f"<span style='color:rgb{c}'>●</span>"
        m = result.metrics[i] if i < len(result.metrics) else None
        err = result.errors[i] if i < len(result.errors) else None
        if m is None:
            rows.append(f"| {dot} | {label} | {'error' if err else '…'} | | | | | |")
            continue
        t = f"{m.t_conv:.2f}" if m.t_conv is not None else "—"
        if m.t_conv is not None and best is not None and m.t_conv == best:
            t = f"**{t}**"
        ratio = f"{m.ratio:.2f}" if m.ratio is not None else "—"
        traj = result.trajectories[i] if i < len(result.trajectories) else None
        rows.append(f"| {dot} | {label} | {t} | {ratio} | {m.path_length:.2f} | {m.reversals} "
                    f"| {_median_gains(traj)} | {m.solve_ms_median:.1f} |")
    note = [e for e in result.errors if e]
    tail = f"\n\n*{note[0]}*" if note else ""
    state = "" if result.complete else "\n\n*computing…*"
    return "\n".join(rows) + state + tail


def _median_gains(traj: Trajectory | None) -> str:
    """Median gains over the optimising (``mpc``/``constant``) steps before convergence: why a racer is
    faster is mostly in how hard it pushes (kρ) and turns (kα)."""
    if traj is None:
        return ""
    sel = np.isin(traj.mode, ("mpc", "constant"))
    if not sel.any():
        sel = np.ones(len(traj), dtype=bool)
    g = np.median(traj.gains[sel], axis=0)
    return f"{g[0]:.2f}, {g[1]:.2f}, {g[2]:.2f}"


class RaceScene:
    """Scene nodes of the race (``/race/robot_<i>``, ``/race/trail_<i>``) and of the many-starts
    view (``/many``). Loop thread only, inside ``server.atomic()``."""

    def __init__(self, server: viser.ViserServer) -> None:
        self._server = server
        self._robots: list[viser.FrameHandle] = []
        self._trails: list[viser.SceneNodeHandle | None] = []
        self._last_k: list[int] = []
        self._many: viser.SceneNodeHandle | None = None

    # -- race ----------------------------------------------------------------------------------
    def set_racers(self, labels: Sequence[str]) -> None:
        """(Re)create one ghost robot per racer, placed later by :meth:`place`."""
        self.clear_race()
        s = self._server.scene
        for i, label in enumerate(labels):
            color = RACE_COLORS[i % len(RACE_COLORS)]
            name = f"/race/robot_{i}"
            frame = s.add_frame(name, show_axes=False, visible=False)
            s.add_box(f"{name}/chassis", color=color, dimensions=(0.26, 0.18, 0.06), opacity=0.6,
                      position=(0.0, 0.0, 0.05))
            v = np.array([[0.11, 0.0, 0.085], [-0.07, 0.06, 0.085], [-0.035, 0.0, 0.085], [-0.07, -0.06, 0.085]],
                         dtype=np.float32)
            s.add_mesh_simple(f"{name}/heading", v, np.array([[0, 1, 2], [0, 2, 3]], dtype=np.uint32),
                              color=color, side="double")
            s.add_label(f"{name}/label", label, position=(0.0, 0.0, 0.16 + 0.09 * i), anchor="bottom-center")  # staggered
            self._robots.append(frame)
            self._trails.append(None)
            self._last_k.append(-2)

    def place(self, trajectories: Sequence[Trajectory | None], t: float) -> None:
        """Racer i at time ``t`` of its trajectory, its trail up to there."""
        s = self._server.scene
        for i, traj in enumerate(trajectories):
            if i >= len(self._robots) or traj is None:
                continue
            k = min(len(traj) - 1, max(0, int(np.searchsorted(traj.t, t, side="right")) - 1))
            if k < len(traj) - 1:
                a = (t - traj.t[k]) / (traj.t[k + 1] - traj.t[k])
                pose = (1.0 - a) * traj.poses[k] + a * traj.poses[k + 1]
            else:
                pose = traj.poses[-1]
            r = self._robots[i]
            r.position = (float(pose[0]), float(pose[1]), 0.0)
            r.wxyz = yaw_to_wxyz(float(pose[2]))
            if not r.visible:
                r.visible = True
            if k != self._last_k[i]:
                pts = np.vstack([traj.poses[: k + 1], pose[None, :]])
                self._trails[i] = s.add_line_segments(
                    f"/race/trail_{i}", path_segments(pts, 0.02 + 0.002 * i), RACE_COLORS[i % len(RACE_COLORS)],
                    thickness=0.012)
                self._last_k[i] = k

    def clear_race(self) -> None:
        for r in self._robots:
            r.remove()
        for tr in self._trails:
            if tr is not None:
                tr.remove()
        self._robots, self._trails, self._last_k = [], [], []

    # -- many starts ---------------------------------------------------------------------------
    def set_many(self, trajectories: Sequence[Trajectory | None]) -> None:
        """All paths of the many-starts view as one line-segment node (``/many``)."""
        segs = [path_segments(t.poses, 0.008) for t in trajectories if t is not None]
        if not segs:
            self.clear_many()
            return
        self._many = self._server.scene.add_line_segments("/many", np.concatenate(segs, axis=0), (90, 110, 140),
                                                          thickness=0.008)

    def clear_many(self) -> None:
        if self._many is not None:
            self._many.remove()
            self._many = None


def race_entries(keys: Sequence[str], mine: tuple[MPCConfig, SolverName], start: Pose,
                 targets: Sequence[Pose], kept: tuple[MPCConfig, SolverName] | None = None) -> tuple[RaceEntry, ...]:
    """Entries for the selected racer keys (of :data:`RACE_CHOICES`), same start and targets.

    "my tuning" uses the panel's configuration and solver; the others the paper's
    configuration (``MPCConfig()``) with their solver, so that a race answers "does my
    tuning beat the paper's?".
    """
    out = []
    tg = tuple(targets)
    for key, label, solver in RACE_CHOICES:
        if key not in keys:
            continue
        if key == "mine":
            out.append(RaceEntry(f"my tuning ({mine[1]})", mine[1], mine[0], start, tg))
        elif key == "kept":
            if kept is not None:
                out.append(RaceEntry(f"kept tuning ({kept[1]})", kept[1], kept[0], start, tg))
        else:
            out.append(RaceEntry(label, solver, MPCConfig(), start, tg))
    return tuple(out)
