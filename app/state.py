"""App state and the single simulation loop that owns it.

Data flow (one way)::

    browser -> viser callback (panel) -> validated Request -> submit() -> loop thread
            -> polarmpc_core (step / preview) -> render inside server.atomic() -> browsers

* GUI callbacks never touch the controller: they only :meth:`AppLoop.submit` frozen
  request dataclasses (a list under a lock) and wake the loop.
* :class:`AppLoop` is the one owner of the configuration, the live controller, the
  stepper and the render state. It drains all pending requests at once, applies them,
  steps the live robot in real time x speed while playing and renders at ``frame_rate``
  (idle, blocked on an event, while paused).
* The closed-loop preview (30 s from the start pose) runs in :class:`PreviewWorker`: the
  latest request wins, a running preview is abandoned between two samples as soon as a
  newer one is requested (generation counter), and partial paths are published every
  ~50 ms so a slow solver still gives immediate feedback. The loop renders only the
  newest generation.
* The convergence map (:mod:`app.map_overlay`) follows the same rules in its own
  :class:`~app.map_overlay.MapWorker`: while "Show map" is on, the loop compares the map
  it last requested with what the current state asks for (first target, start heading or
  a fixed one, solver, tuning, resolution, extent, duration) after every batch of
  requests and, when they differ, submits a new job, which cancels the running one. The
  previous map stays on the ground until the new one is complete (the status says it is
  out of date). Progress and the result come back through the inbox like previews.
"""

from __future__ import annotations

import dataclasses
import logging
import math
import threading
import time
from collections import deque
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Callable, Literal, Sequence, Union

import numpy as np
import viser

from polarmpc_core import MPCConfig, RunMetrics, Trajectory, compute_metrics, lower_bound, wrap_angle
from polarmpc_core.metrics import CONV_RHO, CONV_THETA

from ._worker import FrameGate, LatestJobWorker, background_priority
from .export import config_json, export_filename, trajectory_csv, trajectory_json
from .geometry import Pose, lerp_pose
from .map_overlay import DURATION_SPEC, EXTENT_SPEC, HEADING_DEG_SPEC, MAP_SOLVERS, RESOLUTION_SPEC, MapJob, \
    MapOverlay, MapUpdate, MapWorker, legend_markdown, status_markdown
from .plots import LiveBuffer, LivePlots, PlotSeries
from .presets import SolverName
from .race import RACE_CHOICES, RACE_COLORS, BatchJob, BatchResult, BatchWorker, RaceEntry, RaceScene, race_entries, \
    race_table, ring_starts
from .record import record_trajectories
from .sim import GhostKind, Stepper, StepRecord, TrajectoryLog, build_controller, n_samples, predict_poses, records_to_trajectory

if TYPE_CHECKING:  # panel imports the request types from here
    from polarmpc_core.maps import ConvergenceMap

    from .panel import ControlPanel
    from .scene import SceneView

__all__ = [
    "ParamName",
    "SetParam",
    "SetSolver",
    "SetConfig",
    "SetPose",
    "AddTarget",
    "RemoveTarget",
    "TogglePlay",
    "SetPlaying",
    "StepOnce",
    "ResetRun",
    "SetSpeed",
    "SetGhosts",
    "Export",
    "ExportKind",
    "StartRace",
    "StopRace",
    "KeepTuning",
    "SetManyStarts",
    "SetMapOptions",
    "ComputeMap",
    "Request",
    "PreviewJob",
    "PreviewResult",
    "PreviewWorker",
    "Snapshot",
    "AppLoop",
    "MAX_TARGETS",
    "DEFAULT_START",
    "DEFAULT_TARGETS",
]

_log = logging.getLogger(__name__)

ParamName = Literal["Q0", "Q1", "Q2", "R0", "R1", "N", "T", "v_max", "w_max", "eps", "k_max", "mode"]
MAX_TARGETS = 8
DEFAULT_START: Pose = (-1.5, -1.0, 0.0)
DEFAULT_TARGETS: tuple[Pose, ...] = ((0.0, 0.0, math.pi / 2),)
# Where "Add target" puts targets 2, 3, 4 (the paper's Fig. 12 / sequence3 legs), then
# further ones offset from the last.
_NEXT_TARGETS: tuple[Pose, ...] = ((1.0, 1.0, 0.0), (2.0, 0.0, -math.pi / 2), (1.0, -1.0, math.pi))


def _now() -> float:
    return time.perf_counter()


# -- requests (what callbacks may ask for) ---------------------------------------------------
@dataclass(frozen=True, kw_only=True)
class _Request:
    origin: int | None = None
    """Client id of the tab that asked (notifications go there); None: the server."""
    t: float = field(default_factory=_now)
    """perf_counter() when the request was made (for latency figures)."""


@dataclass(frozen=True, kw_only=True)
class SetParam(_Request):
    """Change one tuning value (already clamped to its control's range)."""

    name: ParamName
    value: float | int | str


@dataclass(frozen=True, kw_only=True)
class SetSolver(_Request):
    """Switch the gain solver."""

    solver: SolverName


@dataclass(frozen=True, kw_only=True)
class SetConfig(_Request):
    """Replace the whole configuration (a preset, or reset to defaults)."""

    config: MPCConfig
    solver: SolverName | None = None
    label: str = ""


@dataclass(frozen=True, kw_only=True)
class SetPose(_Request):
    """Move the start pose or target ``index``."""

    kind: Literal["start", "target"]
    index: int
    pose: Pose


@dataclass(frozen=True, kw_only=True)
class AddTarget(_Request):
    """Append a target to the sequence."""


@dataclass(frozen=True, kw_only=True)
class RemoveTarget(_Request):
    """Drop the last target (the first one always stays)."""


@dataclass(frozen=True, kw_only=True)
class TogglePlay(_Request):
    """Play if paused, pause if playing."""


@dataclass(frozen=True, kw_only=True)
class SetPlaying(_Request):
    """Play or pause."""

    playing: bool


@dataclass(frozen=True, kw_only=True)
class StepOnce(_Request):
    """Pause and advance exactly one sample."""


@dataclass(frozen=True, kw_only=True)
class ResetRun(_Request):
    """Put the robot back at the start pose (paused)."""


@dataclass(frozen=True, kw_only=True)
class SetSpeed(_Request):
    """Playback speed, a multiple of real time (already clamped)."""

    speed: float


@dataclass(frozen=True, kw_only=True)
class SetGhosts(_Request):
    """Which horizon prediction to draw."""

    kind: GhostKind


ExportKind = Literal["csv", "json", "config", "viser", "html"]


@dataclass(frozen=True, kw_only=True)
class Export(_Request):
    """Send the asking tab a download: the trajectory (live run once started, else the
    preview) as CSV or JSON, the configuration as JSON, or a recording (.viser / HTML)."""

    kind: ExportKind


@dataclass(frozen=True, kw_only=True)
class StartRace(_Request):
    """Race the racers ``racers`` (keys of :data:`app.race.RACE_CHOICES`) from the start pose;
    re-run whenever the tuning, the start or the targets change, until :class:`StopRace`."""

    racers: tuple[str, ...]


@dataclass(frozen=True, kw_only=True)
class KeepTuning(_Request):
    """Store the current configuration and solver as the race's "kept tuning" (race two tunings)."""


@dataclass(frozen=True, kw_only=True)
class StopRace(_Request):
    """Remove the race from the scene."""


@dataclass(frozen=True, kw_only=True)
class SetManyStarts(_Request):
    """Show (or hide) the paths from a ring of starts to the first target (paper Fig. 5)."""

    enabled: bool
    count: int = 16


@dataclass(frozen=True, kw_only=True)
class SetMapOptions(_Request):
    """Convergence-map settings (the loop clamps them again; NaN/inf are rejected).

    Attributes:
        show: Show the overlay (and keep it up to date with the target and the tuning).
        resolution: Cells per side.
        extent: Half-width of the square around the first target (m).
        follow_start: Every cell starts with the /start gizmo's heading; else ``heading``.
        heading: Fixed start heading (rad), used when ``follow_start`` is False.
        solver: ``"tuning"`` (the Tuning folder's solver) or a solver name.
        duration: Simulated seconds per cell at most.
    """

    show: bool
    resolution: int = 24
    extent: float = 1.5
    follow_start: bool = True
    heading: float = 0.0
    solver: str = "constant"
    duration: float = 20.0


@dataclass(frozen=True, kw_only=True)
class ComputeMap(_Request):
    """Compute the map now (and show it), even if the one shown is up to date."""


Request = Union[
    SetParam, SetSolver, SetConfig, SetPose, AddTarget, RemoveTarget, TogglePlay, SetPlaying, StepOnce,
    ResetRun, SetSpeed, SetGhosts, Export, StartRace, StopRace, SetManyStarts, KeepTuning, SetMapOptions,
    ComputeMap,
]


# -- the preview worker ------------------------------------------------------------------------
@dataclass(frozen=True)
class PreviewJob:
    """One preview computation."""

    generation: int
    solver: SolverName
    config: MPCConfig
    start: Pose
    targets: tuple[Pose, ...]
    duration: float
    t_request: float


@dataclass(frozen=True)
class PreviewResult:
    """A (partial or complete) preview.

    Attributes:
        generation: Of the job it answers.
        poses: ``(n, 3)`` poses computed so far.
        complete: The whole duration was simulated.
        trajectory: The full trajectory (complete results only).
        metrics: Its metrics (complete results only).
        compute_time: Seconds spent so far.
        t_request: When the request that caused it was made.
        error: Set when the computation failed.
    """

    generation: int
    poses: np.ndarray
    complete: bool
    trajectory: Trajectory | None
    metrics: RunMetrics | None
    compute_time: float
    t_request: float
    error: str | None = None


class PreviewWorker(LatestJobWorker[PreviewJob]):
    """Computes previews in a daemon thread; the latest job wins.

    Args:
        deliver: Called (from the worker thread) with every result.
        partial_every: Seconds between partial results.
        gate: Wait, between samples, while the loop renders a frame.
    """

    def __init__(self, deliver: Callable[[PreviewResult], None], *, partial_every: float = 0.05,
                 gate: FrameGate | None = None) -> None:
        self._deliver = deliver
        self._partial_every = partial_every
        super().__init__("polarmpc-preview", gate)

    def _failed(self, job: PreviewJob, exc: Exception) -> None:
        self._deliver(PreviewResult(job.generation, np.array([job.start]), False, None, None, 0.0,
                                    job.t_request, f"{type(exc).__name__}: {exc}"))

    def _compute(self, job: PreviewJob) -> None:
        t0 = _now()
        controller = build_controller(job.solver, job.config)
        stepper = Stepper(controller, job.start, job.targets)
        n = n_samples(job.duration, job.config.T)
        records: list[StepRecord] = []
        last_publish = t0
        last_target = len(job.targets) - 1
        for _ in range(n + 1):  # n intervals -> n + 1 rows, as simulate
            if self._stale(job.generation):
                return
            rec = stepper.step()
            records.append(rec)
            if len(records) >= 2 and _at_rest(records[-2], rec, last_target):
                # A fixed point: stopped on the final target, pose and command unchanged
                # from the previous row, so every later row is this one (simulate would
                # spend the rest of the horizon recomputing it).
                records.extend(dataclasses.replace(rec, k=k, t=k * job.config.T) for k in range(len(records), n + 1))
                break
            now = _now()
            if now - last_publish >= self._partial_every:
                last_publish = now
                poses = np.array([r.pose for r in records] + [records[-1].next_pose])
                self._deliver(PreviewResult(job.generation, poses, False, None, None, now - t0, job.t_request))
        traj = records_to_trajectory(records, job.start, job.targets, controller)
        metrics = compute_metrics(traj)
        if self._stale(job.generation):
            return
        self._deliver(PreviewResult(job.generation, traj.poses, True, traj, metrics, _now() - t0, job.t_request))


def _map_fields(o: SetMapOptions) -> tuple:
    return (o.show, o.resolution, o.extent, o.follow_start, o.heading, o.solver, o.duration)


def _strict_bool(value: object, name: str) -> bool:
    if not isinstance(value, bool):
        raise ValueError(f"{name}: expected true or false, got {value!r}")
    return value


def _finite(value: object, name: str) -> float:
    if isinstance(value, bool) or not isinstance(value, (int, float, np.integer, np.floating)) \
            or not math.isfinite(float(value)):
        raise ValueError(f"{name}: expected a finite number, got {value!r}")
    return float(value)


def _bad_solver(value: object) -> str:
    raise ValueError(f"solver: expected one of {', '.join(MAP_SOLVERS)}, got {value!r}")


def _race_active_end(traj: Trajectory) -> float:
    """When a racer came to rest for good (+0.5 s), or the end of its run."""
    d = np.abs(np.diff(traj.poses, axis=0)).sum(axis=1)
    moving = np.flatnonzero(d > 1e-9)
    return float(traj.t[-1]) if moving.size == 0 else float(min(traj.t[-1], traj.t[moving[-1] + 1] + 0.5))


def _at_rest(prev: StepRecord, rec: StepRecord, last_target: int) -> bool:
    return (
        rec.cmd.mode == "stop" and prev.cmd.mode == "stop"
        and rec.target_index == prev.target_index == last_target
        and rec.pose == prev.pose == rec.next_pose
        and rec.cmd.case == prev.cmd.case
    )


# -- the published snapshot (tests, benchmarks) -------------------------------------------
@dataclass(frozen=True)
class Snapshot:
    """What the loop last rendered; a consistent copy for other threads."""

    config: MPCConfig
    solver: SolverName
    start: Pose
    targets: tuple[Pose, ...]
    playing: bool
    speed: float
    ghosts: GhostKind
    t: float
    pose: Pose
    k: int
    target_index: int
    mode: str
    status: str
    case: int
    gains: tuple[float, float, float]
    fallbacks: int
    converged: bool
    t_conv: float | None
    ratio: float | None
    preview_generation: int
    preview_rendered: int
    preview_metrics: RunMetrics | None
    preview_poses: np.ndarray | None
    preview_fallbacks: int
    frames: int
    loop_hz: float
    applied: int
    race_labels: tuple[str, ...] = ()
    race_complete: bool = False
    race_metrics: tuple[RunMetrics | None, ...] = ()
    race_time: float = 0.0
    many_count: int = 0
    many_complete: bool = False
    many_converged: int = 0
    map_on: bool = False
    map_generation: int = 0
    map_rendered: int = -1
    """Generation of the map on the ground (-1: none)."""
    map_done: int = 0
    map_total: int = 0
    map_progress: float = 0.0
    """Percent shown by the progress bar."""
    map_visible: bool = False
    map_cells: int = 0
    map_converged: int = 0
    map_error: str | None = None
    map_resolution: int = 24
    map_extent: float = 1.5
    map_solver: str = "constant"


_MAX_EXPORT_ROWS = 50_000  # live samples kept for the trajectory export (83 min at T = 0.1 s, 7.6 MB)
_FRAME_BUDGET = 0.6  # share of a frame the live stepping may use before it lets time lag
_SLOW_RATE = 10.0  # Hz of plot, trail and readout updates while playing
_SETTLE_S = 0.3  # quiet time after slider steps before the panel is re-synced from the loop
_AUDIT_S = 1.0  # period of the check that the controls still show the loop's configuration


class AppLoop:
    """The simulation loop: owns the state, applies requests, steps, renders.

    Args:
        server: The viser server.
        scene: Scene renderer.
        panel: Control panel (for GUI sync and the readout).
        plots: uPlot charts.
        config: Initial configuration.
        solver: Initial solver.
        start: Initial start pose.
        targets: Initial targets.
        preview_duration: Seconds of closed loop in the preview.
        frame_rate: Render rate while playing (Hz).
    """

    def __init__(
        self,
        server: viser.ViserServer,
        scene: SceneView,
        panel: ControlPanel,
        plots: LivePlots,
        *,
        config: MPCConfig,
        solver: SolverName,
        start: Pose = DEFAULT_START,
        targets: Sequence[Pose] = DEFAULT_TARGETS,
        preview_duration: float = 30.0,
        frame_rate: float = 30.0,
    ) -> None:
        self._server = server
        self._scene = scene
        self._panel = panel
        self._plots = plots
        self._frame_dt = 1.0 / frame_rate
        self._preview_duration = preview_duration
        # Request inbox (the only state callbacks touch).
        self._inbox_lock = threading.Lock()
        self._inbox: list[Request] = []
        self._submitted = 0
        self._results: list[PreviewResult] = []
        self._wake = threading.Event()
        self._settle_at: float | None = None
        self._last_audit = 0.0
        self._stop = threading.Event()
        # Owned by the loop thread from start() on.
        self._config = config
        self._solver: SolverName = solver
        self._start: Pose = start
        self._targets: list[Pose] = list(targets)
        self._playing = False
        self._speed = 1.0
        self._ghost_kind: GhostKind = "rollout"
        self._generation = 0
        self._preview_rendered = -1
        self._preview_metrics: RunMetrics | None = None
        self._preview_traj: Trajectory | None = None
        self._preview_poses: np.ndarray | None = None
        self._fallback_noted: str | None = None
        self._plots_dirty = True
        self._buffer = LiveBuffer()
        self._records = TrajectoryLog(_MAX_EXPORT_ROWS)
        self._frames = 0
        self._applied = 0
        self._loop_hz = 0.0
        self._last_slow = 0.0
        self._actual_speed = 0.0
        self.preview_latencies: deque[float] = deque(maxlen=500)
        self.preview_compute_times: deque[float] = deque(maxlen=500)
        self.frame_times: deque[float] = deque(maxlen=500)
        self.exports: deque[tuple[str, int]] = deque(maxlen=50)
        """(file name, size) of every download sent (tests)."""
        self._snapshot_cond = threading.Condition()
        self._snapshot: Snapshot | None = None
        # The workers step aside while the loop is inside a frame (see app._worker.FrameGate).
        self._gate = FrameGate()
        self._worker = PreviewWorker(self._deliver, gate=self._gate)
        # Race and many-starts views (app/race.py): their own workers, the same rules.
        self._race_scene = RaceScene(server)
        self._race_worker = BatchWorker(lambda r: self._deliver_batch("race", r), "polarmpc-race", self._gate)
        self._many_worker = BatchWorker(lambda r: self._deliver_batch("many", r), "polarmpc-many", self._gate)
        self._batch_results: list[tuple[str, BatchResult]] = []
        self._race_keys: tuple[str, ...] | None = None
        self._race_labels: tuple[str, ...] = ()
        self._race_gen = 0
        self._race_result: BatchResult | None = None
        self._race_t0 = 0.0
        self._race_time = 0.0
        self._race_end = 0.0
        self._race_trajectories: tuple[tuple[Trajectory, ...], tuple[str, ...]] | None = None
        self._kept: tuple[MPCConfig, SolverName] | None = None
        self._many_on = False
        self._many_count = 16
        self._many_gen = 0
        self._many_result: BatchResult | None = None
        # Convergence map (app/map_overlay.py).
        self._map_overlay = MapOverlay(server)
        self._map_worker = MapWorker(self._deliver_map, gate=self._gate)
        self._map_updates: list[MapUpdate] = []
        self._map_opts = SetMapOptions(show=False)
        self._map_gen = 0
        self._map_job: MapJob | None = None  # the newest job submitted
        self._map_result: ConvergenceMap | None = None  # newest complete map (any generation)
        self._map_result_gen = -1
        self._map_progress: MapUpdate | None = None  # newest update of the current generation
        self._map_error: str | None = None
        self._reset_run()
        self._thread = threading.Thread(target=self._run, name="polarmpc-loop", daemon=True)

    # -- API for other threads -------------------------------------------------------------
    def start(self) -> None:
        """Start the loop thread (renders the initial state and requests a preview)."""
        self._thread.start()

    def stop(self) -> None:
        """Stop the loop and the preview worker."""
        self._stop.set()
        self._wake.set()
        self._thread.join(timeout=5.0)
        self._worker.stop()
        self._race_worker.stop()
        self._many_worker.stop()
        self._map_worker.stop()

    def submit(self, request: Request) -> None:
        """Queue a request (thread-safe; never blocks on the loop)."""
        with self._inbox_lock:
            self._inbox.append(request)
            self._submitted += 1
        self._wake.set()

    def snapshot(self) -> Snapshot | None:
        """The last published state."""
        with self._snapshot_cond:
            return self._snapshot

    def wait_for(self, predicate: Callable[[Snapshot], bool], timeout: float = 10.0) -> Snapshot | None:
        """Block until a published snapshot satisfies ``predicate`` (None on timeout)."""
        deadline = time.monotonic() + timeout
        with self._snapshot_cond:
            while True:
                if self._snapshot is not None and predicate(self._snapshot):
                    return self._snapshot
                left = deadline - time.monotonic()
                if left <= 0:
                    return None
                self._snapshot_cond.wait(left)

    def wait_preview(self, timeout: float = 30.0) -> Snapshot | None:
        """Block until every request so far is applied and its complete preview rendered."""
        with self._inbox_lock:
            submitted = self._submitted
        return self.wait_for(
            lambda s: s.applied >= submitted and s.preview_rendered == s.preview_generation, timeout
        )

    def _deliver_map(self, update: MapUpdate) -> None:
        with self._inbox_lock:
            self._map_updates.append(update)
        self._wake.set()

    def _deliver_batch(self, kind: str, result: BatchResult) -> None:
        with self._inbox_lock:
            self._batch_results.append((kind, result))
        self._wake.set()

    def _animating(self) -> bool:
        return self._playing or self._race_animating()

    def _race_animating(self) -> bool:
        return self._race_keys is not None and self._race_result is not None and self._race_time < self._race_end

    def _deliver(self, result: PreviewResult) -> None:
        with self._inbox_lock:
            self._results.append(result)
        self._wake.set()

    # -- the loop --------------------------------------------------------------------------
    def _run(self) -> None:
        self._request_preview(_now())
        self._guarded(self._render_initial)
        last_tick = _now()
        next_frame = last_tick
        while not self._stop.is_set():
            # Paused: sleep until a request or a preview result arrives. Playing: also wake
            # for the next frame.
            timeout = max(0.0, next_frame - _now()) if self._animating() else 0.5
            self._wake.wait(timeout)
            self._wake.clear()
            if self._stop.is_set():
                break
            now = _now()
            was_playing = self._playing
            with self._gate.frame():
                self._guarded(lambda: self._iteration(now, now - last_tick if was_playing else 0.0))
            last_tick = now
            if self._animating():
                if now >= next_frame:
                    next_frame += self._frame_dt
                    # Behind (a slow frame): start the next one shortly, never busy-wait.
                    next_frame = max(next_frame, _now() + 0.002)
            else:
                next_frame = now

    def _guarded(self, fn: Callable[[], None]) -> None:
        # Nothing may kill the loop: log, tell the tabs, carry on with the last good state.
        try:
            fn()
        except Exception as exc:  # noqa: BLE001
            _log.exception("simulation loop error")
            self._notify(None, "Internal error", f"{type(exc).__name__}: {exc}", "red")

    def _iteration(self, now: float, dt: float) -> None:
        with self._inbox_lock:
            requests, self._inbox = self._inbox, []
            results, self._results = self._results, []
            batches, self._batch_results = self._batch_results, []
            map_updates, self._map_updates = self._map_updates, []
        dirty: set[str] = set()
        preview_t: float | None = None
        for r in requests:
            if self._apply(r, dirty):
                preview_t = r.t  # the newest change the preview must reflect
            self._applied += 1
            if isinstance(r, SetParam):
                self._settle_at = now + _SETTLE_S
        if self._settle_at is not None and now >= self._settle_at:
            # Accepted slider steps are not written back (that would fight a drag), but tabs
            # may race: re-show the loop's configuration once the sliders have been quiet,
            # and re-send it, as a tab may hold a value the server no longer has (below).
            self._settle_at = None
            self._last_audit = now
            dirty.update(("panel", "rebroadcast"))
        elif self._settle_at is None and now - self._last_audit >= _AUDIT_S:
            # A tab that sends a value and disconnects at once: viser stores and relays it
            # but runs no callback (its client is gone), so no request ever arrives.
            self._last_audit = now
            if self._panel.differs(self._config, self._solver):
                dirty.update(("panel", "rebroadcast"))
        if preview_t is not None:
            self._request_preview(preview_t)
            # The race and the many-starts view follow every change of tuning or poses.
            if self._race_keys is not None:
                self._request_race(dirty)
            if self._many_on:
                self._request_many()
        self._maybe_request_map(dirty)
        self._take_map_updates(map_updates, dirty)
        for kind, res in batches:
            if kind == "race" and res.generation == self._race_gen and self._race_keys is not None:
                if self._race_result is None:
                    self._race_t0 = now  # the race clock starts with the first finished racer
                self._race_result = res
                self._race_end = max((_race_active_end(t) for t in res.trajectories if t is not None), default=0.0)
                done = tuple(t for t in res.trajectories if t is not None)
                if res.complete and len(done) == len(self._race_labels):
                    self._race_trajectories = (done, self._race_labels)
                dirty.add("race_table")
            elif kind == "many" and res.generation == self._many_gen and self._many_on:
                self._many_result = res
                dirty.add("many")
        if self._race_animating():
            self._race_time = min(self._race_end, (now - self._race_t0) * self._speed)
            dirty.add("race")
        newest = next((r for r in reversed(results) if r.generation == self._generation), None)
        if newest is not None:
            if newest.error:
                self._notify(None, "Preview failed", newest.error, "red")
                self._preview_rendered = newest.generation
            dirty.add("preview")
        if self._playing and dt > 0.0:
            self._advance_live(now, dt)
            dirty.add("robot")
        frame = self._animating() or bool(dirty)
        if not frame:
            self._publish()
            return
        slow_due = (now - self._last_slow) >= 1.0 / _SLOW_RATE
        with self._server.atomic():
            if "preview" in dirty and newest is not None and newest.error is None:
                self._render_preview(newest)
            if {"robot", "reset"} & dirty:
                self._render_robot()
            if "gizmos" in dirty:
                self._scene.set_target_count(self._targets)
                self._panel.show_targets(len(self._targets))
                self._panel.remember_poses(self._start, self._targets)
            if "gizmo_poses" in dirty:
                self._sync_target_gizmos()
            if "reset" in dirty:
                self._scene.trail.reset(self._start)
            if "panel" in dirty:
                self._panel.show_config(self._config, self._solver, rebroadcast="rebroadcast" in dirty)
            elif "preset" in dirty:
                self._panel.show_preset(self._config, self._solver)
            if "run" in dirty:
                self._panel.show_run(self._playing)
            if "race_new" in dirty:
                self._race_scene.set_racers(self._race_labels)
            if "race_clear" in dirty:
                self._race_scene.clear_race()
            if ({"race", "race_table"} & dirty) and self._race_result is not None:
                self._race_scene.place(self._race_result.trajectories, self._race_time)
            if {"race_table", "race_new", "race_clear"} & dirty:
                self._panel.show_race(race_table(self._race_labels, self._race_result, RACE_COLORS)
                                      if self._race_keys is not None else race_table((), None, RACE_COLORS))
            if "many" in dirty:
                if self._many_on and self._many_result is not None:
                    self._race_scene.set_many(self._many_result.trajectories)
                else:
                    self._race_scene.clear_many()
            if "map" in dirty:
                self._render_map()
            if {"map_status", "map_options"} & dirty:
                self._render_map_status()
            if slow_due or not self._playing or {"reset", "step"} & dirty:
                self._last_slow = now
                self._scene.trail.render()
                if self._plots_dirty:
                    self._render_plots()
                self._panel.show_status(self._status_markdown())
        if newest is not None and newest.complete and newest.error is None:
            self.preview_latencies.append(_now() - newest.t_request)
            self.preview_compute_times.append(newest.compute_time)
        if self._playing:
            self._frames += 1
            self.frame_times.append(now)
            if len(self.frame_times) >= 2:
                span = self.frame_times[-1] - self.frame_times[0]
                self._loop_hz = (len(self.frame_times) - 1) / span if span > 0 else 0.0
        self._publish()

    def _render_initial(self) -> None:
        with self._server.atomic():
            self._render_robot()
            self._scene.trail.render()
            self._panel.show_config(self._config, self._solver)
            self._panel.show_run(self._playing)
            self._panel.show_targets(len(self._targets))
            self._panel.remember_poses(self._start, self._targets)
            self._render_plots()
            self._panel.show_status(self._status_markdown())
            self._render_map_status()
        self._publish()

    # -- requests ----------------------------------------------------------------------------
    def _apply(self, r: Request, dirty: set[str]) -> bool:
        """Apply one request; True when the preview must be recomputed."""
        if isinstance(r, SetParam):
            return self._apply_config(self._param_config(r), self._solver, r.origin, dirty, sync_all=False)
        if isinstance(r, SetSolver):
            return self._apply_config(self._config, r.solver, r.origin, dirty, sync_all=False)
        if isinstance(r, SetConfig):
            return self._apply_config(r.config, r.solver or self._solver, r.origin, dirty, sync_all=True)
        if isinstance(r, SetPose):
            return self._apply_pose(r, dirty)
        if isinstance(r, AddTarget):
            if len(self._targets) >= MAX_TARGETS:
                self._notify(r.origin, "Target limit", f"At most {MAX_TARGETS} targets.", "yellow")
                return False
            n = len(self._targets)
            if n - 1 < len(_NEXT_TARGETS):
                pose = _NEXT_TARGETS[n - 1]
            else:
                last = self._targets[-1]
                pose = (max(-9.0, min(9.0, last[0] + 1.0)), max(-9.0, min(9.0, last[1] + 0.5)), last[2])
            self._targets.append(pose)
            self._targets_changed(dirty)
            return True
        if isinstance(r, RemoveTarget):
            if len(self._targets) <= 1:
                return False
            self._targets.pop()
            self._targets_changed(dirty)
            return True
        if isinstance(r, TogglePlay):
            self._set_playing(not self._playing, dirty)
            return False
        if isinstance(r, SetPlaying):
            self._set_playing(r.playing, dirty)
            return False
        if isinstance(r, StepOnce):
            self._set_playing(False, dirty)
            self._step_live()
            self._live_started = True
            dirty.update({"robot", "step"})
            return False
        if isinstance(r, ResetRun):
            self._reset_run()
            dirty.update({"reset", "run"})
            return False
        if isinstance(r, SetSpeed):
            self._speed = float(r.speed)
            return False
        if isinstance(r, SetGhosts):
            self._ghost_kind = r.kind
            self._ghosts = None
            dirty.add("robot")
            return False
        if isinstance(r, Export):
            self._export(r)
            return False
        if isinstance(r, StartRace):
            keys = tuple(k for k, _, _ in RACE_CHOICES if k in r.racers)
            if not keys:
                self._notify(r.origin, "No racers", "Tick at least one racer.", "yellow")
                return False
            self._race_keys = keys
            self._request_race(dirty)
            return False
        if isinstance(r, KeepTuning):
            self._kept = (self._config, self._solver)
            self._notify(r.origin, "Tuning kept",
                         "Tick 'kept tuning' in Race to race it against what you tune next.", "blue")
            if self._race_keys is not None and "kept" in self._race_keys:
                self._request_race(dirty)
            return False
        if isinstance(r, StopRace):
            self._race_keys = None
            self._race_gen += 1
            self._race_worker.cancel(self._race_gen)
            self._race_result, self._race_labels, self._race_trajectories = None, (), None
            dirty.update({"race_clear"})
            return False
        if isinstance(r, SetManyStarts):
            self._many_on = bool(r.enabled)
            self._many_count = int(r.count)
            if self._many_on:
                self._request_many()
            else:
                self._many_gen += 1
                self._many_worker.cancel(self._many_gen)
                self._many_result = None
            dirty.add("many")
            return False
        if isinstance(r, SetMapOptions):
            self._apply_map_options(r, dirty)
            return False
        if isinstance(r, ComputeMap):
            if not self._map_opts.show:
                self._map_opts = dataclasses.replace(self._map_opts, show=True)
                dirty.update({"map", "map_options"})
            self._request_map(dirty)
            return False
        raise TypeError(f"unknown request {r!r}")

    def _param_config(self, r: SetParam) -> MPCConfig | str:
        c = self._config
        try:
            if r.name in ("Q0", "Q1", "Q2"):
                q = np.diag(c.Q).copy()
                q[int(r.name[1])] = float(r.value)
                return c.replace(Q=q)
            if r.name in ("R0", "R1"):
                rr = np.diag(c.R).copy()
                rr[int(r.name[1])] = float(r.value)
                return c.replace(R=rr)
            return c.replace(**{r.name: r.value})
        except ValueError as exc:
            return str(exc)

    def _apply_config(
        self, config: MPCConfig | str, solver: SolverName, origin: int | None, dirty: set[str], *, sync_all: bool
    ) -> bool:
        # The controls are re-synced from the loop's state only when they may show something
        # else (a rejected value, a preset): re-writing them after every accepted slider step
        # would drag a slider back to a value the user has already moved past.
        if isinstance(config, str):
            # An invalid combination (e.g. k_max below a default gain): keep the last valid one.
            self._notify(origin, "Invalid setting", f"{config}. Keeping the last valid configuration.", "red")
            dirty.add("panel")
            return False
        dirty.add("panel" if sync_all else "preset")
        if config == self._config and solver == self._solver:
            return False
        if solver != self._solver:
            self._fallback_noted = None
        self._config, self._solver = config, solver
        self._ghosts = None
        if self._live_started:
            self._fallback_base += self._stepper.controller.fallbacks
            self._stepper.set_controller(build_controller(solver, config))
        else:
            self._reset_run()
            dirty.add("reset")
        dirty.add("robot")
        return True

    def _apply_pose(self, r: SetPose, dirty: set[str]) -> bool:
        if r.kind == "start":
            if r.pose == self._start:
                return False
            self._start = r.pose
            if not self._live_started:
                self._reset_run()
                dirty.update({"reset", "robot"})
            return True
        if not 0 <= r.index < len(self._targets) or self._targets[r.index] == r.pose:
            return False
        self._targets[r.index] = r.pose
        # The gizmo may be a re-added one that never saw this pose (remove + add + stale drag).
        dirty.add("gizmo_poses")
        self._stepper.set_targets(self._targets)
        if not self._live_started:
            self._reset_run()
            dirty.update({"reset", "robot"})
        return True

    def _sync_target_gizmos(self) -> None:
        """Move any target gizmo that does not show its target's pose."""
        for i, t in enumerate(self._targets[: len(self._scene.target_gizmos)]):
            g = self._scene.target_gizmos[i]
            pos, q = np.asarray(g.position, dtype=float), np.asarray(g.wxyz, dtype=float)
            if pos.shape == (3,) and q.shape == (4,):
                yaw = 2.0 * math.atan2(q[3], q[0])
                if abs(pos[0] - t[0]) < 1e-9 and abs(pos[1] - t[1]) < 1e-9 and \
                        abs(math.remainder(yaw - t[2], 2 * math.pi)) < 1e-9:
                    continue
            self._scene.place_gizmo(("target", i), t)

    def _targets_changed(self, dirty: set[str]) -> None:
        self._stepper.set_targets(self._targets)
        dirty.add("gizmos")
        if not self._live_started:
            self._reset_run()
            dirty.update({"reset", "robot"})

    def _set_playing(self, playing: bool, dirty: set[str]) -> None:
        if playing == self._playing:
            return
        self._playing = playing
        if playing:
            self._live_started = True
            self.frame_times.clear()
        dirty.add("run")

    def _request_race(self, dirty: set[str]) -> None:
        assert self._race_keys is not None
        entries = race_entries(self._race_keys, (self._config, self._solver), self._start, self._targets,
                               self._kept)
        if not entries:
            entries = race_entries(("mine",), (self._config, self._solver), self._start, self._targets)
        self._race_gen += 1
        self._race_labels = tuple(e.label for e in entries)
        self._race_result = None
        self._race_time = 0.0
        self._race_trajectories = None
        self._race_worker.submit(BatchJob(self._race_gen, entries, self._preview_duration))
        dirty.update({"race_new", "race_table"})

    def _request_many(self) -> None:
        target = self._targets[0]
        entries = tuple(RaceEntry(f"start {i + 1}", self._solver, self._config, st, (target,))
                        for i, st in enumerate(ring_starts(target, self._many_count)))
        self._many_gen += 1
        self._many_worker.submit(BatchJob(self._many_gen, entries, min(self._preview_duration, 15.0)))

    def _request_preview(self, t_request: float) -> None:
        self._generation += 1
        self._worker.submit(PreviewJob(
            self._generation, self._solver, self._config, self._start, tuple(self._targets),
            self._preview_duration, t_request,
        ))

    # -- the convergence map ----------------------------------------------------------------
    def _apply_map_options(self, r: SetMapOptions, dirty: set[str]) -> None:
        try:
            opts = SetMapOptions(
                show=_strict_bool(r.show, "show"),
                resolution=int(RESOLUTION_SPEC.coerce(r.resolution)),
                extent=float(EXTENT_SPEC.coerce(r.extent)),
                follow_start=_strict_bool(r.follow_start, "follow_start"),
                heading=math.radians(float(HEADING_DEG_SPEC.coerce(math.degrees(_finite(r.heading, "heading"))))),
                solver=r.solver if isinstance(r.solver, str) and r.solver in MAP_SOLVERS else _bad_solver(r.solver),
                duration=float(DURATION_SPEC.coerce(r.duration)),
            )
        except ValueError as exc:
            self._notify(r.origin, "Map setting ignored", str(exc), "yellow")
            dirty.add("map_options")  # show the tabs the settings in use
            return
        if _map_fields(opts) != _map_fields(r):
            dirty.add("map_options")  # something was clamped: show the tabs the value used
        was_computing = self._map_computing()
        self._map_opts = opts
        if was_computing and not opts.show:
            # Hidden part-way: stop computing (showing it again starts afresh). A finished
            # map is kept, so showing it again with nothing changed costs nothing.
            self._map_worker.cancel()
            self._map_job = None
            self._map_progress = None
        dirty.update({"map", "map_status"})

    def _map_wanted(self) -> MapJob:
        """The job the current state asks for (generation not yet assigned)."""
        o = self._map_opts
        heading = self._start[2] if o.follow_start else o.heading
        solver = self._solver if o.solver == "tuning" else o.solver
        return MapJob(self._map_gen + 1, tuple(float(v) for v in self._targets[0]), o.extent,  # type: ignore[arg-type]
                      o.resolution, float(heading), solver, self._config, o.duration)

    def _maybe_request_map(self, dirty: set[str]) -> None:
        if not self._map_opts.show:
            return
        want = self._map_wanted()
        if self._map_job is None or dataclasses.replace(self._map_job, generation=want.generation) != want:
            self._request_map(dirty, want)

    def _request_map(self, dirty: set[str], job: MapJob | None = None) -> None:
        job = job or self._map_wanted()
        self._map_gen = job.generation
        self._map_job = job
        self._map_error = None
        self._map_progress = MapUpdate(job.generation, 0, job.resolution ** 2, 0.0)
        self._map_worker.submit(job)
        dirty.add("map_status")

    def _take_map_updates(self, updates: list[MapUpdate], dirty: set[str]) -> None:
        for u in updates:
            if u.generation != self._map_gen or self._map_job is None:
                continue  # an abandoned computation's last words
            self._map_progress = u
            if u.error is not None:
                self._map_error = u.error
                self._notify(None, "Convergence map failed", u.error, "red")
            elif u.result is not None:
                self._map_result, self._map_result_gen = u.result, u.generation
                dirty.add("map")
            dirty.add("map_status")

    def _map_computing(self) -> bool:
        p = self._map_progress
        return self._map_opts.show and self._map_job is not None and p is not None and not p.final

    def _render_map(self) -> None:
        if self._map_opts.show and self._map_result is not None:
            self._map_overlay.show(self._map_result)
        else:
            self._map_overlay.hide()

    def _render_map_status(self) -> None:
        p = self._map_progress
        o = self._map_opts
        computing = self._map_computing()
        done, total, elapsed = (p.done, p.total, p.elapsed) if p is not None else (0, 0, 0.0)
        pct = 100.0 if not computing and self._map_result_gen == self._map_gen and self._map_result is not None \
            else (100.0 * done / total if total else 0.0)
        solver = self._map_job.solver if self._map_job is not None else (self._solver if o.solver == "tuning"
                                                                         else o.solver)
        self._panel.show_map(
            progress=pct, computing=computing,
            status=status_markdown(on=o.show, solver=solver, done=done, total=total, elapsed=elapsed,
                                   result=self._map_result if o.show else None, computing=computing,
                                   error=self._map_error, stale=self._map_result_gen != self._map_gen),
            legend=legend_markdown(self._map_result if o.show else None),
            options=o, start_heading=self._start[2],
        )

    def map_result(self) -> ConvergenceMap | None:
        """The newest complete map (tests; loop thread or after the loop has settled)."""
        return self._map_result

    # -- the live run -----------------------------------------------------------------------
    def _reset_run(self) -> None:
        self._stepper = Stepper(build_controller(self._solver, self._config), self._start, self._targets)
        self._fallback_base = 0
        self._live_started = False
        self._playing = False
        self._buffer.clear()
        self._plots_dirty = True
        self._inside_since: float | None = None
        self._run_start = self._start
        self._prev_rec: StepRecord | None = None
        self._rec = self._stepper.step()  # row 0: the command at the start pose
        self._records.clear()
        self._records.append(self._rec)
        self._buffer.append(self._rec)
        self._sim_time = 0.0
        self._ghosts = predict_poses(self._stepper.controller, self._rec, self._ghost_kind)
        self._ghosts_sent = False
        self._note_fallbacks()

    def _step_live(self) -> None:
        """Advance exactly to the next sample and compute its command."""
        self._sim_time = self._rec.t + self._rec.T
        self._prev_rec = self._rec
        self._rec = self._stepper.step()
        self._records.append(self._rec)
        self._buffer.append(self._rec)
        self._plots_dirty = True
        self._scene.trail.append(self._rec.pose)
        self._update_convergence(self._rec)
        self._note_fallbacks()
        self._ghosts = None  # computed once per rendered frame, not per sample

    def _advance_live(self, now: float, dt: float) -> None:
        goal = self._sim_time + dt * self._speed
        budget_end = now + _FRAME_BUDGET * self._frame_dt
        t_before = self._sim_time
        while goal >= self._rec.t + self._rec.T:
            if _now() > budget_end:
                goal = self._rec.t + self._rec.T  # cannot keep up: let simulated time lag
                break
            self._step_live()
        self._sim_time = goal
        # Smoothed so that the readout does not flicker between frames with and without a solve.
        inst = (self._sim_time - t_before) / dt if dt > 0 else 0.0
        self._actual_speed = 0.9 * self._actual_speed + 0.1 * inst if self._actual_speed else inst

    def _update_convergence(self, rec: StepRecord) -> None:
        final = self._targets[-1]
        last = len(self._targets) - 1
        inside = (
            rec.target_index == last
            and math.hypot(rec.pose[0] - final[0], rec.pose[1] - final[1]) < CONV_RHO
            and abs(wrap_angle(rec.pose[2] - final[2])) < CONV_THETA
        )
        if not inside:
            self._inside_since = None
        elif self._inside_since is None:
            self._inside_since = rec.t

    def _note_fallbacks(self) -> None:
        # Tell the tabs once per solver choice why the controller is falling back.
        cmd = self._rec.cmd
        if cmd.fallback and self._fallback_noted != self._solver:
            self._fallback_noted = self._solver
            self._notify(None, f"Solver '{self._solver}' is falling back",
                         f"{cmd.status}. The controller uses its previous or default gains.", "yellow")

    def _display_pose(self) -> Pose:
        rec = self._rec
        if self._prev_rec is None or self._sim_time >= rec.t:
            # Between sample k (rec) and k + 1 (its next_pose).
            s = (self._sim_time - rec.t) / rec.T if rec.T > 0 else 0.0
            return lerp_pose(rec.pose, rec.next_pose, s)
        return rec.pose

    # -- rendering -------------------------------------------------------------------------
    def _render_robot(self) -> None:
        self._scene.set_robot_pose(self._display_pose())
        # Ghosts change once per sample (or on a config change), not once per frame.
        if self._ghosts is None or not self._ghosts_sent:
            if self._ghosts is None:
                self._ghosts = predict_poses(self._stepper.controller, self._rec, self._ghost_kind)
            self._scene.set_ghosts(self._ghosts)
            self._ghosts_sent = True

    def _render_preview(self, result: PreviewResult) -> None:
        self._scene.set_preview(result.poses, result.complete)
        if result.complete:
            self._preview_rendered = result.generation
            self._preview_metrics = result.metrics
            self._preview_traj = result.trajectory
            self._preview_poses = result.poses
            self._plots_dirty = True

    def _render_plots(self) -> None:
        self._plots_dirty = False
        if self._live_started:
            self._plots.show(self._buffer.series())
        elif self._preview_traj is not None:
            self._plots.show(PlotSeries.from_trajectory(self._preview_traj))

    def _status_markdown(self) -> str:
        rec = self._rec
        cmd = rec.cmd
        k = cmd.gains
        lb = lower_bound(self._run_start, self._targets, self._config.v_max, self._config.w_max)
        lines = [
            f"**t** = {rec.t:.2f} s &nbsp; **case** {'forward (A)' if cmd.case > 0 else 'backward (B)'}"
            f" &nbsp; **mode** {cmd.mode}",
            f"**gains** kρ = {k[0]:.3f}, kα = {k[1]:.3f}, kβ = {k[2]:.3f}",
            f"**v** = {cmd.v:+.3f} m/s, **ω** = {cmd.w:+.3f} rad/s &nbsp; ρ = {rec.rho:.3f} m",
            f"**solver** {self._solver}: {cmd.status} ({1e3 * cmd.solve_time:.1f} ms)",
            f"**fallbacks** {self._fallback_base + self._stepper.controller.fallbacks}"
            + (f" &nbsp; **target** {rec.target_index + 1}/{len(self._targets)}" if len(self._targets) > 1 else ""),
        ]
        if self._inside_since is not None:
            ratio = f", t/LB = {self._inside_since / lb:.2f}" if lb > 0 else ""
            lines.append(f"**converged** at t = {self._inside_since:.2f} s (LB {lb:.2f} s{ratio})")
        elif self._live_started:
            lines.append(f"**not converged yet** (LB {lb:.2f} s)")
        m = self._preview_metrics
        if m is not None:
            if m.converged and m.t_conv is not None:
                lines.append(f"**preview** converges at {m.t_conv:.2f} s, t/LB = {m.ratio:.2f}"
                             f", path {m.path_length:.2f} m, {m.reversals} reversal(s)")
            else:
                lines.append(f"**preview** does not converge in {self._preview_duration:g} s"
                             f" (final ρ = {m.final_rho:.3f} m)")
            if m.fallbacks:
                lines.append(f"**preview fallbacks** {m.fallbacks}")
        if self._playing:
            lines.append(f"*playing at {self._actual_speed:.2f}× (asked {self._speed:g}×), {self._loop_hz:.0f} fps*")
        return "  \n".join(lines)

    # -- exports (browser downloads) ------------------------------------------------------
    def export_trajectory(self) -> tuple[Trajectory | None, str]:
        """The trajectory an export uses: the live run once it has moved, else the preview.

        Loop thread only (tests call it after the loop has settled).
        """
        if self._live_started and len(self._records) > 1:
            return self._records.to_trajectory(self._run_start, self._targets, self._stepper.controller), "live"
        return self._preview_traj, "preview"

    def _export(self, r: Export) -> None:
        if r.kind == "config":
            name = self._panel.preset_name_for(self._config, self._solver)
            self._send_file(r.origin, export_filename("config", self._solver, ""),
                            config_json(self._config, self._solver, name=name if name != "custom" else "exported"))
            return
        traj, source = self.export_trajectory()
        if traj is None:
            self._notify(r.origin, "Nothing to export yet", "The preview is still being computed.", "yellow")
            return
        if source == "live" and self._records.truncated:
            self._notify(r.origin, "Export truncated",
                         f"The export holds the first {self._records.max_rows} samples of this run.", "yellow")
        if r.kind == "csv":
            self._send_file(r.origin, export_filename("csv", self._solver, source), trajectory_csv(traj))
        elif r.kind == "json":
            metrics = self._preview_metrics if source == "preview" else None
            self._send_file(r.origin, export_filename("json", self._solver, source),
                            trajectory_json(traj, self._solver, source=source, metrics=metrics))
        else:
            trajs, labels = [traj], [f"{self._solver} ({source})"]
            extra = getattr(self, "_race_trajectories", None)
            if extra:
                trajs, labels = list(extra[0]), list(extra[1])
            kind, origin = r.kind, r.origin

            def work() -> None:  # off the loop: a recording takes a second or two
                background_priority()
                try:
                    rec = record_trajectories(trajs, labels)
                    data = rec.data if kind == "viser" else rec.html().encode("utf-8")
                    self._send_file(origin, f"polarmpc_recording.{kind}", data)
                except Exception as exc:  # noqa: BLE001 - report, never raise in a thread
                    _log.exception("recording failed")
                    self._notify(origin, "Recording failed", f"{type(exc).__name__}: {exc}", "red")

            threading.Thread(target=work, name="polarmpc-record", daemon=True).start()
            self._notify(origin, "Recording", "Rendering the recording; the download starts when it is ready.",
                         "blue")

    def _send_file(self, origin: int | None, filename: str, data: bytes) -> None:
        try:
            clients = self._server.get_clients()
            targets = [clients[origin]] if origin is not None and origin in clients else list(clients.values())
            for client in targets:
                client.send_file_download(filename, data, save_immediately=True)
            self.exports.append((filename, len(data)))
        except Exception:  # noqa: BLE001 - a closing tab must not break the loop
            _log.debug("download failed", exc_info=True)

    def _notify(self, origin: int | None, title: str, body: str, color: str) -> None:
        try:
            clients = self._server.get_clients()
            targets = [clients[origin]] if origin is not None and origin in clients else list(clients.values())
            for client in targets:
                client.add_notification(title, body, auto_close_seconds=6.0, color=color)  # type: ignore[arg-type]
        except Exception:  # noqa: BLE001 - a closing tab must not break the loop
            _log.debug("notification failed", exc_info=True)

    def _publish(self) -> None:
        rec = self._rec
        lb = lower_bound(self._run_start, self._targets, self._config.v_max, self._config.w_max)
        traj = self._preview_traj
        snap = Snapshot(
            config=self._config,
            solver=self._solver,
            start=self._start,
            targets=tuple(self._targets),
            playing=self._playing,
            speed=self._speed,
            ghosts=self._ghost_kind,
            t=self._sim_time,
            pose=self._display_pose(),
            k=rec.k,
            target_index=rec.target_index,
            mode=rec.cmd.mode,
            status=rec.cmd.status,
            case=rec.cmd.case,
            gains=tuple(float(g) for g in rec.cmd.gains),  # type: ignore[arg-type]
            fallbacks=self._fallback_base + self._stepper.controller.fallbacks,
            converged=self._inside_since is not None,
            t_conv=self._inside_since,
            ratio=(self._inside_since / lb if self._inside_since is not None and lb > 0 else None),
            preview_generation=self._generation,
            preview_rendered=self._preview_rendered,
            preview_metrics=self._preview_metrics,
            preview_poses=self._preview_poses,
            preview_fallbacks=traj.fallbacks if traj is not None else 0,
            frames=self._frames,
            loop_hz=self._loop_hz,
            applied=self._applied,
            race_labels=self._race_labels,
            race_complete=bool(self._race_result is not None and self._race_result.complete),
            race_metrics=self._race_result.metrics if self._race_result is not None else (),
            race_time=self._race_time,
            many_count=(sum(t is not None for t in self._many_result.trajectories)
                        if self._many_result is not None else 0),
            many_complete=bool(self._many_result is not None and self._many_result.complete),
            many_converged=(sum(bool(m is not None and m.converged) for m in self._many_result.metrics)
                            if self._many_result is not None else 0),
            **self._map_snapshot(),
        )
        with self._snapshot_cond:
            self._snapshot = snap
            self._snapshot_cond.notify_all()

    def _map_snapshot(self) -> dict:
        p = self._map_progress
        m = self._map_result
        done, total = (p.done, p.total) if p is not None else (0, 0)
        complete = m is not None and self._map_result_gen == self._map_gen
        return dict(
            map_on=self._map_opts.show, map_generation=self._map_gen,
            map_rendered=self._map_result_gen if self._map_overlay.visible else -1,
            map_done=total if complete else done, map_total=total,
            map_progress=self._panel.map_progress.value,
            map_visible=self._map_overlay.visible,
            map_cells=int(m.t_conv.size) if m is not None else 0,
            map_converged=int(m.converged.sum()) if m is not None else 0,
            map_error=self._map_error,
            map_resolution=self._map_opts.resolution, map_extent=self._map_opts.extent,
            map_solver=self._map_opts.solver,
        )
