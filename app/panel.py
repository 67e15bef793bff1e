"""Tuning panel and run controls: callbacks turn browser values into validated requests.

Every callback follows the same rule: read the value viser stored, validate and clamp it
on the server (:mod:`app.validate`), write the clamped value back when it differs (so
every tab shows what is used), and :meth:`~app.state.AppLoop.submit` a request. A value
that cannot be used (NaN, inf, an unknown option, a malformed gizmo pose) is reverted to
the last accepted one and the sender gets a notification. Nothing raises out of a
callback.

Writes made by the app itself (the loop syncing the GUI to its state, or a callback
writing a clamped value back) happen with a thread-local guard set: viser runs update
callbacks synchronously on server-side assignment, and those echoes must not turn into
requests. A value assigned server-side by anyone else goes through validation like a
client's.
"""

from __future__ import annotations

import contextlib
import logging
import math
import threading
from typing import Any, Callable, Iterator, Sequence

import viser

from polarmpc_core import MPCConfig

from .geometry import Pose
from .map_overlay import DURATION_SPEC, EXTENT_SPEC, HEADING_DEG_SPEC, MAP_SOLVERS, RESOLUTION_SPEC
from .race import RACE_CHOICES
from .presets import PARAM_SPECS, SOLVER_NAMES, Preset, SolverName
from .scene import GizmoKey, place_gizmo
from .state import (
    AddTarget,
    ComputeMap,
    SetMapOptions,
    Export,
    RemoveTarget,
    Request,
    ResetRun,
    SetConfig,
    SetGhosts,
    SetManyStarts,
    KeepTuning,
    StartRace,
    StopRace,
    SetParam,
    SetPose,
    SetSolver,
    SetSpeed,
    StepOnce,
    TogglePlay,
)
from .validate import NumberSpec, Rejected, choice, planar_pose

__all__ = ["ControlPanel", "CUSTOM_PRESET", "SPEED_SPEC", "MODES", "GHOST_KINDS"]

_log = logging.getLogger(__name__)

CUSTOM_PRESET = "custom"
SPEED_SPEC = NumberSpec(0.25, 10.0, 0.25)
MODES: tuple[str, ...] = ("continuous", "zoh")
GHOST_KINDS: tuple[str, ...] = ("rollout", "model")

# (label, hint) of each numeric parameter.
_LABELS: dict[str, tuple[str, str]] = {
    "Q0": ("Q ρ", "State weight on the distance ρ (diagonal of Q)."),
    "Q1": ("Q α", "State weight on α, the bearing of the target seen from the robot."),
    "Q2": ("Q β", "State weight on β, the remaining heading error at arrival."),
    "R0": ("R v", "Input weight on the linear speed v (diagonal of R, > 0)."),
    "R1": ("R ω", "Input weight on the angular speed ω (diagonal of R, > 0)."),
    "N": ("N (horizon)", "Prediction horizon in samples."),
    "T": ("T [s]", "Sampling time: gains are re-optimised every T seconds."),
    "v_max": ("v max [m/s]", "Linear speed limit."),
    "w_max": ("ω max [rad/s]", "Angular speed limit."),
    "eps": ("ε (margin)", "Stability margin of the gain constraints: kρ ≥ ε, kβ ≤ −ε, kα − kρ ≥ ε."),
    "k_max": ("k max (gain box)", "Gain box |k| ≤ k_max; must stay above the default gains (3, 8, −1.5)."),
}


def _resend(handle: Any) -> None:
    """Send a control's current server-side value to every tab again.

    viser's public setter sends only when the value changes, so this queues the message
    that setter would send (viser 1.1's private message path; see ``show_config``).
    """
    from viser._messages import GuiUpdateMessage

    impl = handle._impl  # noqa: SLF001
    impl.gui_api._websock_interface.queue_message(GuiUpdateMessage(impl.uuid, {"value": impl.value}))  # noqa: SLF001


def _config_values(config: MPCConfig) -> dict[str, float | int]:
    return {
        "Q0": float(config.Q[0, 0]), "Q1": float(config.Q[1, 1]), "Q2": float(config.Q[2, 2]),
        "R0": float(config.R[0, 0]), "R1": float(config.R[1, 1]),
        "N": float(config.N), "T": float(config.T), "v_max": float(config.v_max), "w_max": float(config.w_max),
        "eps": float(config.eps), "k_max": float(config.k_max),
    }


class ControlPanel:
    """The GUI: run controls, readout, tuning sliders, advanced settings.

    Args:
        server: The viser server.
        submit: Where requests go (``AppLoop.submit``).
        presets: Presets for the dropdown.
        defaults: Configuration and solver of "Reset to defaults".
    """

    def __init__(
        self,
        server: viser.ViserServer,
        submit: Callable[[Request], None],
        presets: Sequence[Preset],
        defaults: tuple[MPCConfig, SolverName],
    ) -> None:
        self._server = server
        self._submit_fn = submit
        self._presets = {p.name: p for p in presets}
        self._defaults = defaults
        self._local = threading.local()
        self._lock = threading.RLock()  # serialises validate -> write back -> submit
        self._last: dict[str, Any] = {}
        self._last_pose: dict[GizmoKey, Pose] = {}
        config, solver = defaults
        gui = server.gui

        with gui.add_folder("Run"):
            self.play = gui.add_button("Play", icon=viser.Icon.PLAYER_PLAY, color="green",
                                       hint="Drive the robot from where it is, in real time × speed.")
            self.step = gui.add_button("Step", icon=viser.Icon.PLAYER_TRACK_NEXT,
                                       hint="Pause and advance exactly one sample T.")
            self.reset = gui.add_button("Reset to start", icon=viser.Icon.PLAYER_SKIP_BACK,
                                        hint="Put the robot back on the start pose.")
            self.speed = gui.add_slider("Speed ×", SPEED_SPEC.lo, SPEED_SPEC.hi, SPEED_SPEC.step, 1.0,
                                        marks=(0.25, 1.0, 5.0, 10.0), hint="Playback speed, multiple of real time.")
            self.add_target = gui.add_button("Add target", icon=viser.Icon.MAP_PIN_PLUS,
                                             hint="Append a target; the robot visits them in order (paper Fig. 12).")
            self.remove_target = gui.add_button("Remove last target", icon=viser.Icon.MINUS, disabled=True)
        with gui.add_folder("Status"):
            self.status = gui.add_markdown("*starting…*")
        with gui.add_folder("Tuning"):
            names = tuple(self._presets) + (CUSTOM_PRESET,)
            self.preset = gui.add_dropdown("Preset", names, initial_value=self._preset_name(config, solver),
                                           hint="Load a configuration from assets/presets/.")
            self.solver = gui.add_dropdown("Solver", SOLVER_NAMES, initial_value=solver,
                                           hint="exact: global optimum; qp: convexified CVXPY/Clarabel; "
                                                "constant: fixed Siegwart gains.")
            self.mode = gui.add_dropdown("Mode", MODES, initial_value=config.mode,
                                         hint="continuous: feedback evaluated continuously with gains held "
                                              "(paper); zoh: input computed every T and held.")
            values = _config_values(config)
            self.params: dict[str, viser.GuiSliderHandle | viser.GuiNumberHandle] = {}
            for key in ("Q0", "Q1", "Q2", "R0", "R1", "N", "T", "v_max", "w_max"):
                spec = PARAM_SPECS[key]
                label, hint = _LABELS[key]
                self.params[key] = gui.add_slider(label, spec.lo, spec.hi, spec.step, values[key], hint=hint)
            self.defaults = gui.add_button("Reset to defaults", icon=viser.Icon.ARROW_BACK_UP,
                                           hint="Back to the configuration the app started with.")
        with gui.add_folder("Advanced", expand_by_default=False):
            for key in ("eps", "k_max"):
                spec = PARAM_SPECS[key]
                label, hint = _LABELS[key]
                self.params[key] = gui.add_number(label, values[key], min=spec.lo, max=spec.hi, step=spec.step,
                                                  hint=hint)
            self.ghosts = gui.add_dropdown("Horizon ghosts", GHOST_KINDS, initial_value="rollout",
                                           hint="rollout: the unicycle integrated N samples with the gains held; "
                                                "model: the MPC's linearised prediction mapped back to poses.")
        with gui.add_folder("Race", expand_by_default=False):
            self.racers: dict[str, viser.GuiCheckboxHandle] = {
                key: gui.add_checkbox(label, initial_value=key in ("mine", "kept", "exact", "constant"),
                                      hint="my tuning: the panel's solver and sliders; the others: the paper's "
                                           "configuration (SPEC §6) with their solver." if key == "mine" else None)
                for key, label, _ in RACE_CHOICES
            }
            self.keep = gui.add_button("Keep this tuning", icon=viser.Icon.BOOKMARK,
                                       hint="Store the current solver and sliders as 'kept tuning'; then tune "
                                            "something else and race the two.")
            self.race = gui.add_button("Race", icon=viser.Icon.FLAG, color="grape",
                                       hint="Run the ticked controllers from the start pose at once, as coloured "
                                            "ghost robots; re-run on every change of tuning or poses.")
            self.stop_race = gui.add_button("Clear race", icon=viser.Icon.X)
            self.race_table = gui.add_markdown("*Pick racers and press **Race**.*")
        with gui.add_folder("Many starts", expand_by_default=False):
            self.many = gui.add_checkbox("Show paths from 16 starts", initial_value=False,
                                         hint="Paper Fig. 5: paths from a ring of starts 1.5 m around the first "
                                              "target, with the current tuning; re-simulated when it changes.")
        with gui.add_folder("Convergence map", expand_by_default=False):
            self.map_show = gui.add_checkbox(
                "Show map", initial_value=False,
                hint="Colour the ground around the first target by the time to converge from each start "
                     "position (all with the same start heading); recomputed in the background whenever the "
                     "target, the heading or the tuning changes.")
            # A float control although the value is an integer: viser casts a client's value to
            # the control's type before any callback, and int(NaN) would fail inside viser;
            # as a float, NaN reaches the validation below and is rejected with a message.
            self.map_resolution = gui.add_number("Cells per side", 24.0, min=RESOLUTION_SPEC.lo,
                                                 max=RESOLUTION_SPEC.hi, step=1,
                                                 hint="Resolution R: R × R closed-loop runs.")
            self.map_extent = gui.add_number("Extent ± [m]", 1.5, min=EXTENT_SPEC.lo, max=EXTENT_SPEC.hi,
                                             step=EXTENT_SPEC.step,
                                             hint="Half-width of the square of start positions around the target.")
            self.map_follow = gui.add_checkbox("Heading from /start", initial_value=True,
                                               hint="Every cell starts with the start gizmo's heading; untick to "
                                                    "fix it below.")
            self.map_heading = gui.add_number("Start heading [°]", 0.0, min=HEADING_DEG_SPEC.lo,
                                              max=HEADING_DEG_SPEC.hi, step=HEADING_DEG_SPEC.step, disabled=True,
                                              hint="Start heading of every cell (world frame, 0° = +x).")
            self.map_solver = gui.add_dropdown("Map solver", MAP_SOLVERS, initial_value="constant",
                                               hint="tuning: the Tuning folder's solver. constant gains take "
                                                    "seconds for a 24 × 24 map; exact and qp optimise at every "
                                                    "step of every cell and take minutes.")
            self.map_duration = gui.add_number("Duration [s]", 20.0, min=DURATION_SPEC.lo, max=DURATION_SPEC.hi,
                                               step=DURATION_SPEC.step,
                                               hint="Simulated seconds per cell; cells not converged by then "
                                                    "are grey.")
            self.map_compute = gui.add_button("Compute", icon=viser.Icon.GRID_DOTS,
                                              hint="Compute (and show) the map now.")
            self.map_progress = gui.add_progress_bar(0.0, animated=False, color="teal")
            self.map_status = gui.add_markdown("*Tick **Show map** or press **Compute**.*")
            self.map_legend = gui.add_markdown("")
        with gui.add_folder("Export", expand_by_default=False):
            self.exports: dict[str, viser.GuiButtonHandle] = {
                "csv": gui.add_button("Trajectory CSV", icon=viser.Icon.DOWNLOAD,
                                      hint="The live run once started, else the preview: t, pose, v/ω, ρ/α/β, "
                                           "gains, case, mode, solver status."),
                "json": gui.add_button("Trajectory JSON", icon=viser.Icon.DOWNLOAD,
                                       hint="The same columns plus configuration, solver and metrics."),
                "config": gui.add_button("Configuration JSON", icon=viser.Icon.DOWNLOAD,
                                         hint="A preset file: polarmpc simulate --config FILE and the app's "
                                              "--config read it back identically."),
                "html": gui.add_button("Recording (HTML, offline)", icon=viser.Icon.MOVIE,
                                       hint="One self-contained HTML file that plays the run (or the race) in any "
                                            "browser, without Python."),
                "viser": gui.add_button("Recording (.viser)", icon=viser.Icon.MOVIE,
                                        hint="viser's scene recording of the run (or the race)."),
            }
        self._last.update(values)
        self._last.update(preset=self.preset.value, solver=solver, mode=config.mode, ghosts="rollout", speed=1.0)
        self._last.update(map_show=False, map_resolution=24, map_extent=1.5, map_follow=True, map_heading=0.0,
                          map_solver="constant", map_duration=20.0)
        self._bind()

    # -- guard ---------------------------------------------------------------------------------
    @contextlib.contextmanager
    def _syncing(self) -> Iterator[None]:
        depth = getattr(self._local, "depth", 0)
        self._local.depth = depth + 1
        try:
            yield
        finally:
            self._local.depth = depth

    def _is_syncing(self) -> bool:
        return getattr(self._local, "depth", 0) > 0

    def _write(self, handle: Any, value: Any) -> None:
        with self._syncing():
            handle.value = value

    def _safe(self, fn: Callable[[], None]) -> None:
        if self._is_syncing():
            return
        try:
            with self._lock:
                fn()
        except Exception:  # noqa: BLE001 - no exception may escape a callback
            _log.exception("GUI callback failed")

    def _submit(self, request: Request) -> None:
        self._submit_fn(request)

    @staticmethod
    def _tell(client: viser.ClientHandle | None, title: str, body: str) -> None:
        if client is None:
            return
        try:
            client.add_notification(title, body, auto_close_seconds=5.0, color="yellow")
        except Exception:  # noqa: BLE001 - the tab may be closing
            pass

    # -- callbacks ----------------------------------------------------------------------------
    def _bind(self) -> None:
        for key, handle in self.params.items():
            self._bind_number(key, handle)
        self.speed.on_update(lambda e: self._safe(lambda: self._on_speed(e)))
        self.solver.on_update(lambda e: self._safe(lambda: self._on_choice(e, "solver", SOLVER_NAMES)))
        self.mode.on_update(lambda e: self._safe(lambda: self._on_choice(e, "mode", MODES)))
        self.ghosts.on_update(lambda e: self._safe(lambda: self._on_choice(e, "ghosts", GHOST_KINDS)))
        self.preset.on_update(lambda e: self._safe(lambda: self._on_preset(e)))
        self.play.on_click(lambda e: self._safe(lambda: self._submit(TogglePlay(origin=e.client_id))))
        self.step.on_click(lambda e: self._safe(lambda: self._submit(StepOnce(origin=e.client_id))))
        self.reset.on_click(lambda e: self._safe(lambda: self._submit(ResetRun(origin=e.client_id))))
        self.add_target.on_click(lambda e: self._safe(lambda: self._submit(AddTarget(origin=e.client_id))))
        self.remove_target.on_click(lambda e: self._safe(lambda: self._submit(RemoveTarget(origin=e.client_id))))
        self.race.on_click(lambda e: self._safe(lambda: self._submit(StartRace(
            racers=tuple(k for k, h in self.racers.items() if h.value is True), origin=e.client_id))))
        self.keep.on_click(lambda e: self._safe(lambda: self._submit(KeepTuning(origin=e.client_id))))
        self.stop_race.on_click(lambda e: self._safe(lambda: self._submit(StopRace(origin=e.client_id))))
        self.many.on_update(lambda e: self._safe(lambda: self._on_many(e)))
        for key, spec in (("map_resolution", RESOLUTION_SPEC), ("map_extent", EXTENT_SPEC),
                          ("map_heading", HEADING_DEG_SPEC), ("map_duration", DURATION_SPEC)):
            h = getattr(self, key)
            h.on_update(lambda e, k=key, hh=h, sp=spec: self._safe(lambda: self._on_map_number(e, k, hh, sp)))
        for key in ("map_show", "map_follow"):
            h = getattr(self, key)
            h.on_update(lambda e, k=key, hh=h: self._safe(lambda: self._on_map_bool(e, k, hh)))
        self.map_solver.on_update(lambda e: self._safe(lambda: self._on_map_solver(e)))
        self.map_compute.on_click(lambda e: self._safe(lambda: self._submit(ComputeMap(origin=e.client_id))))
        for kind, button in self.exports.items():
            button.on_click(lambda e, k=kind: self._safe(lambda: self._submit(Export(kind=k, origin=e.client_id))))
        self.defaults.on_click(lambda e: self._safe(lambda: self._submit(
            SetConfig(config=self._defaults[0], solver=self._defaults[1], label="defaults", origin=e.client_id))))

    def _bind_number(self, key: str, handle: viser.GuiSliderHandle | viser.GuiNumberHandle) -> None:
        spec = PARAM_SPECS[key]
        handle.on_update(lambda e: self._safe(lambda: self._on_number(e, key, handle, spec)))

    def _on_number(self, event: viser.GuiEvent, key: str, handle: Any, spec: NumberSpec) -> None:
        raw = handle.value
        try:
            value = spec.coerce(raw)
        except Rejected as exc:
            self._write(handle, self._last[key])
            self._tell(event.client, "Value ignored", f"{_LABELS[key][0]}: {exc}")
            return
        # N is integer-valued but float-typed on the viser side: viser casts a client's value
        # to the handle's type and broadcasts it before this callback runs, and an int of
        # 1e300 cannot be encoded, which disconnects every other tab.
        shown = float(value) if key == "N" else value
        if shown != raw or type(shown) is not type(raw):
            self._write(handle, shown)  # show every tab the value actually used
        self._last[key] = shown
        self._submit(SetParam(name=key, value=value, origin=event.client_id))  # type: ignore[arg-type]

    def _on_speed(self, event: viser.GuiEvent) -> None:
        try:
            value = SPEED_SPEC.coerce(self.speed.value)
        except Rejected as exc:
            self._write(self.speed, self._last["speed"])
            self._tell(event.client, "Value ignored", f"Speed: {exc}")
            return
        if value != self.speed.value:
            self._write(self.speed, value)
        self._last["speed"] = value
        self._submit(SetSpeed(speed=float(value), origin=event.client_id))

    def _on_choice(self, event: viser.GuiEvent, what: str, options: Sequence[str]) -> None:
        handle = {"solver": self.solver, "mode": self.mode, "ghosts": self.ghosts}[what]
        try:
            value = choice(handle.value, options)
        except Rejected as exc:
            self._write(handle, self._last[what])
            self._tell(event.client, "Value ignored", f"{what}: {exc}")
            return
        self._last[what] = value
        origin = event.client_id
        if what == "solver":
            self._submit(SetSolver(solver=value, origin=origin))  # type: ignore[arg-type]
        elif what == "mode":
            self._submit(SetParam(name="mode", value=value, origin=origin))
        else:
            self._submit(SetGhosts(kind=value, origin=origin))  # type: ignore[arg-type]

    def _on_many(self, event: viser.GuiEvent) -> None:
        value = self.many.value
        if not isinstance(value, bool):  # a hostile client may send anything
            self._write(self.many, bool(self._last.get("many", False)))
            self._tell(event.client, "Value ignored", f"Many starts: {value!r} is not a boolean")
            return
        self._last["many"] = value
        self._submit(SetManyStarts(enabled=value, origin=event.client_id))

    # -- convergence map ------------------------------------------------------------------------
    def _map_request(self, origin: int | None) -> SetMapOptions:
        L = self._last
        return SetMapOptions(show=L["map_show"], resolution=int(L["map_resolution"]), extent=float(L["map_extent"]),
                             follow_start=L["map_follow"], heading=math.radians(float(L["map_heading"])),
                             solver=L["map_solver"], duration=float(L["map_duration"]), origin=origin)

    def _on_map_number(self, event: viser.GuiEvent, key: str, handle: Any, spec: NumberSpec) -> None:
        raw = handle.value
        try:
            value = spec.coerce(raw)
        except Rejected as exc:
            self._write(handle, self._last[key])
            self._tell(event.client, "Value ignored", f"{handle.label}: {exc}")
            return
        if value != raw:
            self._write(handle, value)
        if value == self._last[key]:
            return
        self._last[key] = value
        self._submit(self._map_request(event.client_id))

    def _on_map_bool(self, event: viser.GuiEvent, key: str, handle: Any) -> None:
        value = handle.value
        if not isinstance(value, bool):
            self._write(handle, bool(self._last[key]))
            self._tell(event.client, "Value ignored", f"{handle.label}: {value!r} is not a boolean")
            return
        if key == "map_follow":
            self.map_heading.disabled = value
            if not value:
                # Fix the heading the number shows (the start gizmo's, while it was followed).
                try:
                    self._last["map_heading"] = HEADING_DEG_SPEC.coerce(self.map_heading.value)
                except Rejected:
                    pass
        self._last[key] = value
        self._submit(self._map_request(event.client_id))

    def _on_map_solver(self, event: viser.GuiEvent) -> None:
        try:
            value = choice(self.map_solver.value, MAP_SOLVERS)
        except Rejected as exc:
            self._write(self.map_solver, self._last["map_solver"])
            self._tell(event.client, "Value ignored", f"Map solver: {exc}")
            return
        self._last["map_solver"] = value
        self._submit(self._map_request(event.client_id))

    def show_map(self, *, progress: float, computing: bool, status: str, legend: str, options: SetMapOptions,
                 start_heading: float) -> None:
        """Progress bar, status, legend and the map controls as the loop uses them."""
        with self._lock, self._syncing():
            pct = float(min(100.0, max(0.0, progress)))
            if self.map_progress.value != pct:
                self.map_progress.value = pct
            if self.map_progress.animated != computing:
                self.map_progress.animated = computing
            if self.map_status.content != status:
                self.map_status.content = status
            if self.map_legend.content != legend:
                self.map_legend.content = legend
            heading_deg = math.degrees(start_heading if options.follow_start else options.heading)
            values = {"map_show": options.show, "map_resolution": float(options.resolution),
                      "map_extent": float(options.extent), "map_follow": options.follow_start,
                      "map_solver": options.solver, "map_duration": float(options.duration)}
            for key, value in values.items():
                h = getattr(self, key)
                if h.value != value:
                    h.value = value
                self._last[key] = value
            if options.follow_start and abs(self.map_heading.value - heading_deg) > 1e-9:
                self.map_heading.value = heading_deg
            if self.map_heading.disabled != options.follow_start:
                self.map_heading.disabled = options.follow_start

    def _on_preset(self, event: viser.GuiEvent) -> None:
        options = tuple(self._presets) + (CUSTOM_PRESET,)
        try:
            name = choice(self.preset.value, options)
        except Rejected as exc:
            self._write(self.preset, self._last["preset"])
            self._tell(event.client, "Value ignored", f"Preset: {exc}")
            return
        if name == CUSTOM_PRESET:
            return  # "custom" only labels a hand-tuned configuration
        preset = self._presets[name]
        self._submit(SetConfig(config=preset.config, solver=preset.solver, label=name, origin=event.client_id))

    def on_gizmo(self, key: GizmoKey, handle: viser.TransformControlsHandle,
                 event: viser.TransformControlsEvent) -> None:
        """Scene callback for gizmo updates (see :class:`app.scene.SceneView`)."""
        if event.phase != "update":
            return  # start/end carry the pose of the surrounding updates
        self._safe(lambda: self._on_gizmo(key, handle, event))

    def _on_gizmo(self, key: GizmoKey, handle: viser.TransformControlsHandle,
                  event: viser.TransformControlsEvent) -> None:
        if handle._impl.removed:  # a drag still in flight for a target removed meanwhile
            return
        try:
            pose, changed = planar_pose(handle.position, handle.wxyz)
        except Rejected as exc:
            last = self._last_pose.get(key)
            if last is not None:
                with contextlib.suppress(RuntimeError):  # the loop may remove it meanwhile
                    place_gizmo(handle, last)
            self._tell(event.client, "Pose ignored", str(exc))
            return
        if changed:
            with contextlib.suppress(RuntimeError):  # the loop may remove it meanwhile
                place_gizmo(handle, pose)  # keep the gizmo on the ground plane, inside the limits
        self._last_pose[key] = pose
        self._submit(SetPose(kind=key[0], index=key[1], pose=pose, origin=event.client_id))

    def remember_poses(self, start: Pose, targets: Sequence[Pose]) -> None:
        """Record the gizmo poses the app placed (reverting to them needs a last value)."""
        with self._lock:
            self._last_pose[("start", 0)] = start
            for i, t in enumerate(targets):
                self._last_pose[("target", i)] = t
            for k in [k for k in self._last_pose if k[0] == "target" and k[1] >= len(targets)]:
                del self._last_pose[k]

    # -- sync from the loop -------------------------------------------------------------------
    def _preset_name(self, config: MPCConfig, solver: str) -> str:
        for p in self._presets.values():
            if p.config == config and p.solver == solver:
                return p.name
        return CUSTOM_PRESET

    def preset_name_for(self, config: MPCConfig, solver: str) -> str:
        """Name of the preset equal to ``config`` and ``solver``, else ``"custom"``."""
        return self._preset_name(config, solver)

    def differs(self, config: MPCConfig, solver: SolverName) -> bool:
        """True when a control's server-side value is not the one ``config`` and ``solver`` give."""
        with self._lock:
            return (any(self.params[k].value != v for k, v in _config_values(config).items())
                    or self.solver.value != solver or self.mode.value != config.mode)

    def show_config(self, config: MPCConfig, solver: SolverName, *, rebroadcast: bool = False) -> None:
        """Make every control show ``config`` and ``solver`` (the loop's valid state).

        Args:
            config: The loop's configuration.
            solver: The loop's solver.
            rebroadcast: Also re-send the values that did not change on the server. viser
                relays a tab's value to the other tabs on its event-loop thread; when a
                write-back from this thread (a clamp, this re-sync) lands between its
                store and its relay, the other tabs keep the relayed value while the server
                holds ours, and no later comparison on the server can see that.
        """
        with self._lock, self._syncing():
            for key, value in _config_values(config).items():
                handle = self.params[key]
                if handle.value != value:
                    handle.value = value
                elif rebroadcast:
                    _resend(handle)
                self._last[key] = value
            for what, handle, value in (("solver", self.solver, solver), ("mode", self.mode, config.mode)):
                if handle.value != value:
                    handle.value = value
                elif rebroadcast:
                    _resend(handle)
                self._last[what] = value
        self.show_preset(config, solver)

    def show_preset(self, config: MPCConfig, solver: SolverName) -> None:
        """Select the preset matching ``config`` and ``solver``, else "custom"."""
        with self._lock, self._syncing():
            name = self._preset_name(config, solver)
            if self.preset.value != name:
                self.preset.value = name
            self._last["preset"] = name

    def show_run(self, playing: bool) -> None:
        """Play/pause button face."""
        with self._lock, self._syncing():
            self.play.label = "Pause" if playing else "Play"
            self.play.icon = viser.Icon.PLAYER_PAUSE if playing else viser.Icon.PLAYER_PLAY
            self.play.color = "orange" if playing else "green"

    def show_targets(self, count: int) -> None:
        """Enable "Remove last target" only when there is more than one."""
        self.remove_target.disabled = count <= 1

    def show_race(self, markdown: str) -> None:
        """The race table."""
        if self.race_table.content != markdown:
            self.race_table.content = markdown

    def show_status(self, markdown: str) -> None:
        """The readout."""
        if self.status.content != markdown:
            self.status.content = markdown

    @property
    def numeric_values(self) -> dict[str, float | int]:
        """Current values of the numeric controls (for tests)."""
        return {k: h.value for k, h in self.params.items()}
