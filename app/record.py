"""Recordings: a run (or a race of several) as a ``.viser`` file and as one self-contained
HTML file that plays the 3D animation offline, without Python.

How: a private, headless :class:`viser.ViserServer` (port 0, never shown to a browser)
builds the scene (grid, targets, one robot and trail per trajectory); its scene serializer
(``server.get_scene_serializer()``) records every scene message, and
``insert_sleep(1 / fps)`` between frames gives the timeline. ``serialize()`` gives the
``.viser`` bytes; the HTML is viser's own single-file static client
(``viser/client/build/index.html``, shipped in the wheel, all JS/CSS/WASM inlined) with the
recording injected as ``window.__VISER_EMBED_DATA__`` -- exactly what viser's
``StateSerializer.as_html()`` does, done here from the bytes so that one recording gives
both files. The player loops the animation and has its own play/pause/scrub bar.

This module never touches the app's live server or state: the loop hands it immutable
trajectories, and it may run in a worker thread.
"""

from __future__ import annotations

import base64
import contextlib
import io
import math
from dataclasses import dataclass
from pathlib import Path
from typing import Sequence

import numpy as np
import viser

from polarmpc_core import Trajectory

from .geometry import path_segments, yaw_to_wxyz

__all__ = ["Recording", "record_trajectories", "recording_html", "CLIENT_HTML", "PALETTE"]

#: The static viser client shipped inside the viser wheel (one self-contained file).
CLIENT_HTML = Path(viser.__file__).resolve().parent / "client" / "build" / "index.html"

#: Colours of the robots of a race (first = the main run).
PALETTE: tuple[tuple[int, int, int], ...] = (
    (55, 100, 185), (230, 110, 20), (40, 160, 70), (200, 40, 120), (120, 80, 200), (20, 160, 170),
)


@dataclass(frozen=True)
class Recording:
    """A serialized scene animation.

    Attributes:
        data: The ``.viser`` bytes.
        frames: Number of animation frames.
        duration: Simulated seconds covered.
    """

    data: bytes
    frames: int
    duration: float

    def html(self, dark_mode: bool = False) -> str:
        """The self-contained offline HTML player of this recording."""
        return recording_html(self.data, dark_mode=dark_mode)

    def save(self, path: str | Path) -> Path:
        """Write ``.viser`` (binary) or ``.html`` depending on the suffix."""
        p = Path(path)
        if p.suffix.lower() in (".html", ".htm"):
            p.write_text(self.html(), encoding="utf-8")
        else:
            p.write_bytes(self.data)
        return p


def recording_html(data: bytes, *, dark_mode: bool = False) -> str:
    """Inject ``.viser`` bytes into viser's single-file client (as ``StateSerializer.as_html``)."""
    client = CLIENT_HTML.read_text(encoding="utf-8")
    b64 = base64.b64encode(data).decode("ascii")
    inject = (
        f'<script>window.__VISER_EMBED_DATA__="{b64}";'
        f"window.__VISER_EMBED_CONFIG__={{darkMode:{'true' if dark_mode else 'false'}}};</script>"
    )
    head_end = client.index("</head>")
    return client[:head_end] + inject + client[head_end:]


def _robot(s: viser.SceneApi, name: str, color: tuple[int, int, int]) -> viser.FrameHandle:
    frame = s.add_frame(name, show_axes=False)
    s.add_box(f"{name}/chassis", color=color, dimensions=(0.28, 0.20, 0.08), position=(0.0, 0.0, 0.07))
    q = (math.cos(math.pi / 4), math.sin(math.pi / 4), 0.0, 0.0)
    for side, y in (("left", 0.118), ("right", -0.118)):
        s.add_cylinder(f"{name}/wheel_{side}", radius=0.05, height=0.03, color=(35, 35, 35), wxyz=q,
                       position=(0.0, y, 0.05))
    v = np.array([[0.12, 0.0, 0.112], [-0.08, 0.07, 0.112], [-0.04, 0.0, 0.112], [-0.08, -0.07, 0.112]],
                 dtype=np.float32)
    f = np.array([[0, 1, 2], [0, 2, 3]], dtype=np.uint32)
    s.add_mesh_simple(f"{name}/heading", v, f, color=(225, 55, 40), side="double")
    return frame


def _marker(s: viser.SceneApi, name: str, pose: Sequence[float], color: tuple[int, int, int], label: str) -> None:
    v = np.array([[0.17, 0.0, 0.006], [-0.11, 0.1, 0.006], [-0.06, 0.0, 0.006], [-0.11, -0.1, 0.006]],
                 dtype=np.float32)
    f = np.array([[0, 1, 2], [0, 2, 3]], dtype=np.uint32)
    s.add_mesh_simple(name, v, f, color=color, opacity=0.75, side="double",
                      position=(float(pose[0]), float(pose[1]), 0.0), wxyz=yaw_to_wxyz(float(pose[2])))
    s.add_label(f"{name}/label", label, position=(0.0, 0.0, 0.12), anchor="bottom-center")


def record_trajectories(
    trajectories: Sequence[Trajectory],
    labels: Sequence[str] | None = None,
    *,
    fps: float = 20.0,
    speed: float = 1.0,
    max_duration: float | None = None,
    hold: float = 1.0,
) -> Recording:
    """Record one or several trajectories (a race) as a looping 3D animation.

    Args:
        trajectories: Runs to animate together (the first one's start and targets are drawn).
        labels: Legend text per run (default: the controller names).
        fps: Frames per second of the recording.
        speed: Simulated seconds per recorded second.
        max_duration: Stop the animation at this simulated time (default: the longest run,
            trimmed to 2 s after the last robot came to rest).
        hold: Seconds the final frame is held before the loop restarts.

    Returns:
        The recording (``.viser`` bytes; ``.html()`` for the offline player).
    """
    if not trajectories:
        raise ValueError("record_trajectories needs at least one trajectory")
    if not (math.isfinite(fps) and 1.0 <= fps <= 60.0):
        raise ValueError(f"fps must be in [1, 60], got {fps!r}")
    if not (math.isfinite(speed) and 0.1 <= speed <= 50.0):
        raise ValueError(f"speed must be in [0.1, 50], got {speed!r}")
    labels = list(labels) if labels is not None else [t.controller for t in trajectories]
    end = max_duration if max_duration is not None else max(_active_end(t) for t in trajectories)
    end = max(end, max(t.T for t in trajectories))
    n_frames = max(2, int(math.ceil(end * fps / speed)) + 1)

    with contextlib.redirect_stdout(io.StringIO()):
        server = viser.ViserServer(host="127.0.0.1", port=0, verbose=False)
    try:
        s = server.scene
        s.set_up_direction("+z")
        first = trajectories[0]
        pts = np.vstack([t.poses[:, :2] for t in trajectories] + [first.targets[:, :2]])
        lo, hi = pts.min(axis=0), pts.max(axis=0)
        c = 0.5 * (lo + hi)
        span = float(max(1.0, *(hi - lo)))
        server.initial_camera.look_at = (float(c[0]), float(c[1]), 0.0)
        server.initial_camera.position = (float(c[0]), float(c[1]) - 1.2 * span, 1.0 * span)
        server.initial_camera.up = (0.0, 0.0, 1.0)
        s.add_grid("/grid", width=10.0, height=10.0, plane="xy", cell_size=0.25, section_size=1.0)
        _marker(s, "/start", first.start, (120, 130, 150), "start")
        for i, tg in enumerate(first.targets):
            _marker(s, "/target" if i == 0 else f"/target_{i + 1}", tg, (40, 170, 80),
                    "target" if i == 0 else f"target {i + 1}")
        robots = []
        for i, (traj, label) in enumerate(zip(trajectories, labels)):
            color = PALETTE[i % len(PALETTE)]
            robots.append(_robot(s, f"/robot_{i}", color))
            # Legend: a label floating above each robot's start.
            s.add_label(f"/robot_{i}/name", label, position=(0.0, 0.0, 0.22 + 0.1 * i), anchor="bottom-center")
        serializer = server.get_scene_serializer()
        last_k = [-1] * len(trajectories)
        for frame in range(n_frames):
            t_sim = min(end, frame * speed / fps)
            for i, traj in enumerate(trajectories):
                k = min(len(traj) - 1, int(np.searchsorted(traj.t, t_sim, side="right")) - 1)
                pose = _interp(traj, t_sim)
                robots[i].position = (float(pose[0]), float(pose[1]), 0.0)
                robots[i].wxyz = yaw_to_wxyz(float(pose[2]))
                if k != last_k[i] and k >= 1:
                    pts = np.vstack([traj.poses[: k + 1], pose[None, :]])
                    s.add_line_segments(f"/trail_{i}", path_segments(pts, 0.01 + 0.002 * i),
                                        PALETTE[i % len(PALETTE)], thickness=0.012)
                    last_k[i] = k
            serializer.insert_sleep(1.0 / fps)
        serializer.insert_sleep(max(0.0, hold))
        data = serializer.serialize()
    finally:
        with contextlib.redirect_stdout(io.StringIO()):
            server.stop()
    return Recording(data, n_frames, float(end))


def _interp(traj: Trajectory, t: float) -> np.ndarray:
    if t <= traj.t[0]:
        return traj.poses[0].copy()
    if t >= traj.t[-1]:
        return traj.poses[-1].copy()
    k = int(np.searchsorted(traj.t, t, side="right")) - 1
    s = (t - traj.t[k]) / (traj.t[k + 1] - traj.t[k])
    return (1.0 - s) * traj.poses[k] + s * traj.poses[k + 1]


def _active_end(traj: Trajectory) -> float:
    """Time the robot stopped moving for good, plus 2 s (the whole run if it never does)."""
    d = np.hypot(np.diff(traj.poses[:, 0]), np.diff(traj.poses[:, 1])) + np.abs(np.diff(traj.poses[:, 2]))
    moving = np.flatnonzero(d > 1e-6)
    if moving.size == 0:
        return float(min(traj.t[-1], 2.0))
    return float(min(traj.t[-1], traj.t[moving[-1] + 1] + 2.0))


def main(argv: Sequence[str] | None = None) -> int:
    """``python -m app.record``: simulate and write a recording (.html and/or .viser).

    Example::

        python -m app.record --start -1.5 -1 0 --target 0 0 1.5708 --solver exact --solver constant \\
            --out race.html
    """
    import argparse
    import sys

    from polarmpc_core import MPCConfig, make_controller, simulate

    p = argparse.ArgumentParser(prog="python -m app.record", description=main.__doc__.splitlines()[0])
    p.add_argument("--start", type=float, nargs=3, default=[-1.5, -1.0, 0.0], metavar=("X", "Y", "TH"))
    p.add_argument("--target", type=float, nargs=3, action="append", metavar=("X", "Y", "TH"),
                   help="target pose; repeat for a sequence (default 0 0 pi/2)")
    p.add_argument("--solver", action="append", choices=("exact", "qp", "constant"),
                   help="controller; repeat to race several (default exact)")
    p.add_argument("--config", metavar="FILE.json", help="configuration (a preset or MPCConfig file)")
    p.add_argument("--duration", type=float, default=15.0)
    p.add_argument("--fps", type=float, default=20.0)
    p.add_argument("--out", action="append", required=True, metavar="FILE",
                   help="run.html (offline player) or run.viser; repeatable")
    args = p.parse_args(argv)
    cfg = MPCConfig()
    if args.config:
        from .presets import load_config_file

        try:
            cfg, _ = load_config_file(args.config)
        except ValueError as exc:
            print(f"python -m app.record: error: {exc}", file=sys.stderr)
            return 2
    targets = args.target or [[0.0, 0.0, math.pi / 2]]
    solvers = args.solver or ["exact"]
    try:
        trajs = [simulate(make_controller(s, cfg), args.start, targets, duration=args.duration) for s in solvers]
        rec = record_trajectories(trajs, solvers, fps=args.fps)
        for out in args.out:
            print(f"wrote {rec.save(out)}")
    except (ValueError, OSError) as exc:
        print(f"python -m app.record: error: {exc}", file=sys.stderr)
        return 2
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
