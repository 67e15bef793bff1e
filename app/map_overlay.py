"""Convergence-region map in the app: a coloured overlay on the ground plane.

The map (:func:`polarmpc_core.maps.convergence_map`: the time to converge from every cell
of a grid of start positions around the first target, one start heading) is computed in
:class:`MapWorker`, a daemon thread that follows the preview's pattern
(:class:`app.state.PreviewWorker`): the newest job wins, and submitting a job sets the
``cancel`` event of the running one, which :func:`convergence_map` checks every control
step (so an abandoned map stops within one step). It runs with ``workers=1`` (in this
process, no pool start-up, one core) and reports progress at most ~10 times a second.
Results go to the loop through ``deliver``; the loop owns the state and renders the
overlay and the panel inside ``server.atomic()`` (:class:`MapOverlay` only draws what the
loop gives it).

Image orientation. viser draws ``scene.add_image`` as a plane in the node's local xy
plane, textured with three.js's default ``flipY`` and then rotated by pi about x (its
images follow the camera convention, rows going down = -y): with the identity
orientation, image **row 0 lands at local -y** and column 0 at -x. The overlay therefore
uses ``map_to_rgb(..., origin="lower")`` (row 0 = ``y[0]``, the southern row) and the
identity orientation, which puts cell ``t_conv[i, j]`` at world ``(x[j], y[i])``;
:func:`image_pixel_to_local` models the client's mapping for the tests.
"""

from __future__ import annotations

import logging
import math
import threading
import time
from dataclasses import dataclass
from typing import Callable, Sequence

import numpy as np
import viser

from polarmpc_core import MPCConfig
from polarmpc_core.maps import ConvergenceMap, MapCancelled, convergence_map, map_to_rgb

from ._worker import FrameGate, background_priority
from .validate import NumberSpec

__all__ = [
    "MapJob", "MapUpdate", "MapWorker", "MapOverlay", "overlay_image", "image_pixel_to_local",
    "legend_markdown", "status_markdown", "MAP_NODE", "MAP_Z", "RESOLUTION_SPEC", "EXTENT_SPEC",
    "HEADING_DEG_SPEC", "DURATION_SPEC", "MAP_SOLVERS", "SLOW_SOLVERS",
]

_log = logging.getLogger(__name__)

#: Scene node of the overlay.
MAP_NODE = "/map"
#: Slightly below the grid (z = 0), so that the grid, the trail and the paths stay visible.
MAP_Z = -0.004
#: Server-side limits of the panel's map controls (clamped; NaN/inf rejected).
RESOLUTION_SPEC = NumberSpec(4, 60, 1, integer=True)
EXTENT_SPEC = NumberSpec(0.25, 5.0, 0.25)
HEADING_DEG_SPEC = NumberSpec(-180.0, 180.0, 1.0)
DURATION_SPEC = NumberSpec(2.0, 60.0, 1.0)
#: Solver choices of the map: "tuning" = the Tuning folder's solver.
MAP_SOLVERS: tuple[str, ...] = ("tuning", "constant", "exact", "qp")
#: Solvers that run an optimisation per cell and step (a map takes minutes, not seconds).
SLOW_SOLVERS: frozenset[str] = frozenset({"exact", "qp", "reference", "nmpc"})

_ALPHA_CONVERGED = 215
_ALPHA_NAN = 90
_NAN_RGB = (128, 128, 128)
_MIN_PIXELS = 240  # cells are upsampled (nearest) to at least this many pixels per side
_PROGRESS_EVERY = 0.1  # seconds between progress deliveries


@dataclass(frozen=True)
class MapJob:
    """One map computation (arguments of :func:`convergence_map`)."""

    generation: int
    target: tuple[float, float, float]
    extent: float
    resolution: int
    heading: float
    solver: str
    config: MPCConfig
    duration: float


@dataclass(frozen=True)
class MapUpdate:
    """Progress or the result of a :class:`MapJob`.

    Attributes:
        generation: Of the job it answers.
        done, total: Cells finished so far, cells in all.
        elapsed: Wall seconds since the job started.
        result: The map (final update only).
        error: Set when the computation failed (final update).
    """

    generation: int
    done: int
    total: int
    elapsed: float
    result: ConvergenceMap | None = None
    error: str | None = None

    @property
    def final(self) -> bool:
        return self.result is not None or self.error is not None


class MapWorker:
    """Computes maps in a daemon thread; the newest job wins, older ones are cancelled.

    Args:
        deliver: Called from the worker thread with every :class:`MapUpdate`.
        name: Thread name.
        gate: Wait, between chunks of cells, while the loop renders a frame.
    """

    def __init__(self, deliver: Callable[[MapUpdate], None], name: str = "polarmpc-map",
                 gate: FrameGate | None = None) -> None:
        self._deliver = deliver
        self._gate = gate
        self._cond = threading.Condition()
        self._job: MapJob | None = None
        self._cancel = threading.Event()  # of the running job
        self._stopped = False
        self.cancelled = 0
        """Computations abandoned part-way (tests)."""
        self.completed = 0
        """Computations finished (tests)."""
        self._thread = threading.Thread(target=self._run, name=name, daemon=True)
        self._thread.start()

    def submit(self, job: MapJob) -> None:
        """Replace any pending job and cancel the running one."""
        with self._cond:
            self._job = job
            self._cancel.set()
            self._cond.notify()

    def cancel(self) -> None:
        """Drop the pending job and cancel the running one (the map was hidden)."""
        with self._cond:
            self._job = None
            self._cancel.set()

    def stop(self) -> None:
        with self._cond:
            self._stopped = True
            self._job = None
            self._cancel.set()
            self._cond.notify()
        self._thread.join(timeout=5.0)

    def _run(self) -> None:
        background_priority()
        while True:
            with self._cond:
                while self._job is None and not self._stopped:
                    self._cond.wait()
                if self._stopped:
                    return
                job, self._job = self._job, None
                cancel = self._cancel = threading.Event()
            try:
                self._compute(job, cancel)
            except MapCancelled:
                self.cancelled += 1
            except Exception as exc:  # noqa: BLE001 - report, never kill the worker
                _log.exception("convergence map failed")
                self._deliver(MapUpdate(job.generation, 0, job.resolution ** 2, 0.0,
                                        error=f"{type(exc).__name__}: {exc}"))

    def _compute(self, job: MapJob, cancel: threading.Event) -> None:
        t0 = time.perf_counter()
        last = [t0 - 1.0]
        total = job.resolution ** 2

        def progress(done: int, n: int) -> None:
            if self._gate is not None:
                self._gate.yield_to_frame()
            now = time.perf_counter()
            if now - last[0] >= _PROGRESS_EVERY and done < n and not cancel.is_set():
                last[0] = now
                self._deliver(MapUpdate(job.generation, int(done), int(n), now - t0))

        self._deliver(MapUpdate(job.generation, 0, total, 0.0))
        # Constant gains vectorise across cells (one chunk is fastest); a solver that
        # optimises per cell gains nothing from large chunks, so use one per column for a
        # progress bar that moves.
        chunks = 1 if job.solver == "constant" else job.resolution
        m = convergence_map(job.target, job.extent, job.resolution, job.heading, solver=job.solver,
                            config=job.config, duration=job.duration, workers=1, progress=progress,
                            cancel=cancel, chunks=chunks)
        if cancel.is_set():
            raise MapCancelled("superseded")
        self.completed += 1
        self._deliver(MapUpdate(job.generation, total, total, time.perf_counter() - t0, result=m))


# -- images ------------------------------------------------------------------------------------
def overlay_image(m: ConvergenceMap, *, min_pixels: int = _MIN_PIXELS) -> np.ndarray:
    """RGBA texture of ``m`` for viser's ``add_image`` with the identity orientation.

    Row 0 is ``y[0]`` (south; see the module docstring), column 0 is ``x[0]``; converged
    cells are opaque-ish viridis, the others translucent grey. Each cell is repeated
    (nearest neighbour) so that the texture's linear filtering does not blur cells.
    """
    rgba = map_to_rgb(m.t_conv, alpha=True, nan_rgb=_NAN_RGB, nan_alpha=_ALPHA_NAN, origin="lower")
    rgba[..., 3] = np.where(rgba[..., 3] == 255, _ALPHA_CONVERGED, _ALPHA_NAN).astype(np.uint8)
    k = max(1, math.ceil(min_pixels / max(1, m.resolution)))
    return np.ascontiguousarray(np.repeat(np.repeat(rgba, k, axis=0), k, axis=1))


def image_pixel_to_local(row: float, col: float, height: int, width: int,
                         render_width: float, render_height: float) -> tuple[float, float]:
    """Where viser's client draws the pixel centre ``(row, col)`` of an ``add_image``, in the
    node's local frame (identity orientation): three.js ``PlaneGeometry`` with ``flipY``
    textures (row 0 at +y) inside a mesh rotated by pi about x (``y -> -y``)."""
    u = (col + 0.5) / width  # texture u: 0 at the left edge
    v = 1.0 - (row + 0.5) / height  # flipY: row 0 at v = 1, the plane's +y edge
    x_plane, y_plane = (u - 0.5) * render_width, (v - 0.5) * render_height
    return x_plane, -y_plane  # Euler(pi, 0, 0)


def _rgb(c: Sequence[int]) -> str:
    return f"rgb({int(c[0])},{int(c[1])},{int(c[2])})"


def legend_markdown(m: ConvergenceMap | None) -> str:
    """Colour key: viridis from the fastest to the slowest converging cell; grey = not converged."""
    if m is None:
        return "*Colour: time to converge from each start cell (dark purple fast → yellow slow; " \
               "grey: not converged).*"
    t = m.t_conv[np.isfinite(m.t_conv)]
    grey = f"<span style='color:{_rgb(_NAN_RGB)}'>■</span> not converged in {m.duration:g} s"
    if t.size == 0:
        return f"**Legend** {grey}"
    lo, hi = float(t.min()), float(t.max())
    stops = np.linspace(lo, hi, 6)
    cols = map_to_rgb(stops[None, :], lo, hi)[0]
    swatches = "".join(f"<span style='color:{_rgb(c)}'>■</span>" for c in cols)
    return (f"**Legend** time to converge: {lo:.1f} s {swatches} {hi:.1f} s &nbsp; {grey}  \n"
            f"*target (first) at the centre, every cell starts with heading {math.degrees(m.heading):.0f}°*")


def status_markdown(*, on: bool, solver: str, done: int, total: int, elapsed: float,
                    result: ConvergenceMap | None, computing: bool, error: str | None, stale: bool) -> str:
    """The map folder's status line(s)."""
    if error:
        return f"**map failed**: {error}"
    if not on:
        return "*Tick **Show map** or press **Compute**.*"
    lines = []
    if computing:
        pct = 100.0 * done / total if total else 0.0
        eta = ""
        if 0 < done < total and elapsed > 0.5:
            eta = f", ≈ {elapsed / done * (total - done):.0f} s left"
        lines.append(f"**computing** {done}/{total} cells ({pct:.0f} %), {elapsed:.1f} s{eta}")
        if solver in SLOW_SOLVERS:
            lines.append(f"*solver {solver} optimises at every step of every cell: a map takes minutes "
                         "(constant gains: seconds)*")
        if stale and result is not None:
            lines.append("*the map shown is out of date (target, heading or tuning changed)*")
    if result is not None and not (computing and not stale):
        s = result.summary()
        share = 100.0 * s["converged"] / s["cells"] if s["cells"] else 0.0
        med = "—" if s["t_conv_median"] is None else f"{s['t_conv_median']:.2f} s"
        lines.append(f"**{result.resolution}×{result.resolution}** cells ({result.solver}) in {result.elapsed:.1f} s; "
                     f"**converged {share:.0f} %** ({s['converged']}/{s['cells']}), median t_conv {med}")
    return "  \n".join(lines) if lines else "*waiting…*"


class MapOverlay:
    """The ground-plane image node :data:`MAP_NODE`. Loop thread only, inside ``server.atomic()``."""

    def __init__(self, server: viser.ViserServer) -> None:
        self._server = server
        self.node: viser.ImageHandle | None = None
        self.shown: ConvergenceMap | None = None

    def show(self, m: ConvergenceMap) -> None:
        """Draw ``m`` (replacing the previous map) centred on its target, just below z = 0."""
        if m is not self.shown or self.node is None:
            x0, x1, y0, y1 = m.bounds
            self.node = self._server.scene.add_image(
                MAP_NODE, overlay_image(m), render_width=x1 - x0, render_height=y1 - y0, format="png",
                cast_shadow=False, receive_shadow=False,
                position=(0.5 * (x0 + x1), 0.5 * (y0 + y1), MAP_Z), wxyz=(1.0, 0.0, 0.0, 0.0),
            )
            self.shown = m
        elif not self.node.visible:
            self.node.visible = True

    def hide(self) -> None:
        """Hide the node (kept, so showing the same map again sends nothing new)."""
        if self.node is not None and self.node.visible:
            self.node.visible = False

    @property
    def visible(self) -> bool:
        return self.node is not None and bool(self.node.visible)
