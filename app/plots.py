"""Live uPlot charts: ρ/α/β (paper Fig. 7/11), v/ω (Fig. 8), gains (Fig. 9), solve time.

The charts show the live run once one has started and the closed-loop preview (from the
start pose) before that, so that moving a slider immediately shows *why* the path
changes. :class:`LiveBuffer` keeps the live samples in bounded ring buffers;
:class:`LivePlots` decimates whatever it shows to at most ``max_points`` per series,
so a long run never grows the messages sent to the browsers.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal

import numpy as np
import viser
import viser.uplot

from polarmpc_core import Trajectory

from .sim import StepRecord

__all__ = ["PlotSeries", "LiveBuffer", "LivePlots", "decimate"]

PlotSource = Literal["live", "preview", "empty"]
_COLUMNS = ("t", "rho", "alpha", "beta", "v", "w", "k_rho", "k_alpha", "k_beta", "solve_ms")


@dataclass(frozen=True)
class PlotSeries:
    """Columns of one run, equal lengths.

    Attributes:
        t: Time (s).
        rho, alpha, beta: Polar error (m, rad, rad).
        v, w: Commanded inputs (m/s, rad/s).
        k_rho, k_alpha, k_beta: Gains held over each interval.
        solve_ms: Gain-solver time per step (ms).
        source: Where the data come from.
    """

    t: np.ndarray
    rho: np.ndarray
    alpha: np.ndarray
    beta: np.ndarray
    v: np.ndarray
    w: np.ndarray
    k_rho: np.ndarray
    k_alpha: np.ndarray
    k_beta: np.ndarray
    solve_ms: np.ndarray
    source: PlotSource = "empty"

    @staticmethod
    def empty() -> PlotSeries:
        """Two zero samples (uPlot needs data to draw axes)."""
        z = np.zeros(2)
        return PlotSeries(np.array([0.0, 1.0]), *(z for _ in _COLUMNS[1:]), source="empty")

    @staticmethod
    def from_trajectory(traj: Trajectory) -> PlotSeries:
        """The columns of a simulated trajectory."""
        return PlotSeries(
            traj.t, traj.rho, traj.alpha, traj.beta, traj.inputs[:, 0], traj.inputs[:, 1],
            traj.gains[:, 0], traj.gains[:, 1], traj.gains[:, 2], 1e3 * traj.solve_time, source="preview",
        )


class LiveBuffer:
    """A bounded ring buffer of the live run's samples.

    One ``(maxlen, 10)`` float64 array allocated up front (480 kB by default): appending
    never allocates, so the buffer's memory does not grow while a run fills it.

    Args:
        maxlen: Samples kept (older ones are dropped), >= 1.
    """

    def __init__(self, maxlen: int = 6000) -> None:
        if maxlen < 1:
            raise ValueError(f"maxlen must be >= 1, got {maxlen}")
        self.maxlen = int(maxlen)
        self._data = np.zeros((self.maxlen, len(_COLUMNS)))
        self._n = 0  # samples appended since the last clear

    def __len__(self) -> int:
        return min(self._n, self.maxlen)

    def clear(self) -> None:
        """Forget every sample."""
        self._n = 0

    def append(self, rec: StepRecord) -> None:
        """Add one control step."""
        c, k = rec.cmd, rec.cmd.gains
        self._data[self._n % self.maxlen] = (rec.t, rec.rho, rec.alpha, rec.beta, c.v, c.w, k[0], k[1], k[2],
                                              1e3 * c.solve_time)
        self._n += 1

    def series(self) -> PlotSeries:
        """The buffered samples as arrays, oldest first."""
        n = len(self)
        if n == 0:
            return PlotSeries.empty()
        start = self._n % self.maxlen if self._n > self.maxlen else 0
        rows = np.roll(self._data, -start, axis=0) if start else self._data[:n]
        return PlotSeries(*np.ascontiguousarray(rows.T), source="live")


def decimate(series: PlotSeries, max_points: int) -> PlotSeries:
    """At most ``max_points`` samples, evenly strided, always keeping the last one."""
    n = int(series.t.shape[0])
    if n <= max_points:
        return series
    idx = np.unique(np.concatenate([np.linspace(0, n - 1, max_points).astype(int), [n - 1]]))
    return PlotSeries(*(getattr(series, c)[idx] for c in _COLUMNS), source=series.source)


def _series(label: str, color: str, width: float = 1.5) -> viser.uplot.Series:
    return viser.uplot.Series(label=label, stroke=color, width=width)


class LivePlots:
    """The four charts, in a "Plots" folder of the control panel.

    Args:
        server: The viser server.
        max_points: Samples sent per series at most.
    """

    def __init__(self, server: viser.ViserServer, *, max_points: int = 600) -> None:
        self.max_points = max_points
        gui = server.gui
        empty = PlotSeries.empty()
        time_axis = viser.uplot.Series(label="t [s]")
        common = dict(
            legend=viser.uplot.Legend(show=True),
            scales={"x": viser.uplot.Scale(time=False, auto=True), "y": viser.uplot.Scale(auto=True)},
            aspect=1.8,
        )
        with gui.add_folder("Plots", expand_by_default=True):
            self.caption = gui.add_markdown("*Plots: preview from the start pose*")
            self.errors = gui.add_uplot(
                (empty.t, empty.rho, empty.alpha, empty.beta),
                (time_axis, _series("ρ [m]", "#1f77b4"), _series("α [rad]", "#d62728"), _series("β [rad]", "#2ca02c")),
                title="Polar error", **common,
            )
            self.inputs = gui.add_uplot(
                (empty.t, empty.v, empty.w),
                (time_axis, _series("v [m/s]", "#1f77b4"), _series("ω [rad/s]", "#ff7f0e")),
                title="Inputs", **common,
            )
            self.gains = gui.add_uplot(
                (empty.t, empty.k_rho, empty.k_alpha, empty.k_beta),
                (time_axis, _series("kρ", "#1f77b4"), _series("kα", "#d62728"), _series("kβ", "#2ca02c")),
                title="Gains", **common,
            )
            self.solve = gui.add_uplot(
                (empty.t, empty.solve_ms),
                (time_axis, _series("solve [ms]", "#9467bd")),
                title="Solve time per step", **common,
            )
        self.source: PlotSource = "empty"

    def show(self, series: PlotSeries) -> None:
        """Replace the charts' data (call inside ``server.atomic()``)."""
        s = decimate(series, self.max_points)
        t = np.asarray(s.t, dtype=np.float64)
        f = lambda a: np.nan_to_num(np.asarray(a, dtype=np.float64))  # noqa: E731 - never send NaN to uPlot
        self.errors.data = (t, f(s.rho), f(s.alpha), f(s.beta))
        self.inputs.data = (t, f(s.v), f(s.w))
        self.gains.data = (t, f(s.k_rho), f(s.k_alpha), f(s.k_beta))
        self.solve.data = (t, f(s.solve_ms))
        if s.source != self.source:
            self.source = s.source
            self.caption.content = {
                "live": "*Plots: live run*",
                "preview": "*Plots: preview from the start pose (press Play for the live run)*",
                "empty": "*Plots: waiting for the preview*",
            }[s.source]
