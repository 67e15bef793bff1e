"""Preview latency and loop rate of the browser app, measured through a real websocket.

What it measures (at the defaults unless told otherwise: exact solver, N = 4, T = 0.1,
30 s preview):

* **preview latency**: from a client sending a GUI slider update or a gizmo update to
  that client receiving the new full ``/preview`` path (median, p95 over ``--updates``
  updates, alternating sliders and gizmos; the next update is sent once the previous
  preview has arrived). Also the time to the first partial path and the server-side
  part (callback -> preview handed to viser).
* **drag**: ``--drag`` gizmo updates 50 ms apart (viser's client throttles drags to
  that), then the time from the last one to its preview: stale previews are abandoned.
* **loop rate** while playing: frames per second of the simulation loop, and robot pose
  messages per second seen by the client.

The client is :class:`app._testing.FakeClient`, which speaks viser's protocol (as the web
client does), so the numbers include viser's message handling and websocket transport.

Usage::

    python benchmarks/bench_preview.py [--updates 20] [--solver exact] [--json out.json]
"""

from __future__ import annotations

import argparse
import io
import json
import math
import statistics
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from app._testing import FakeClient  # noqa: E402
from app.geometry import yaw_to_wxyz  # noqa: E402
from app.server import start  # noqa: E402


def _is_preview(name: str):
    return lambda m: m.get("type") == "LineSegmentsMessage" and m.get("name") == name


def _pct(xs: list[float], q: float) -> float:
    return float(np.percentile(np.array(xs), q)) if xs else math.nan


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--updates", type=int, default=20)
    ap.add_argument("--drag", type=int, default=10, help="gizmo updates in the drag scenario")
    ap.add_argument("--solver", default="exact", choices=("exact", "qp", "constant"))
    ap.add_argument("--duration", type=float, default=30.0, help="preview horizon (s)")
    ap.add_argument("--play-seconds", type=float, default=3.0)
    ap.add_argument("--json", type=Path, help="also write the figures here")
    args = ap.parse_args(argv)

    handle = start("127.0.0.1", 0, solver=args.solver, preview_duration=args.duration, out=io.StringIO())
    out: dict[str, object] = {"solver": args.solver, "preview_duration_s": args.duration}
    try:
        loop = handle.loop
        assert loop.wait_preview(120) is not None
        with FakeClient(handle.port) as client:
            time.sleep(0.5)
            q_alpha = handle.panel.params["Q1"]
            full: list[float] = []
            first: list[float] = []
            kinds: list[str] = []
            loop.preview_latencies.clear()
            for i in range(args.updates + 2):  # two warm-up updates
                mark = client.mark()
                if i % 2 == 0:
                    t0 = client.set_gui_value(q_alpha, 7.5 if (i // 2) % 2 == 0 else 8.0)  # always a change
                    kind = "slider"
                else:
                    x = 0.1 * ((i % 5) - 2)
                    t0 = client.move_gizmo("/target", (x, 0.05 * (i % 3), 0.0), yaw_to_wxyz(math.pi / 2 + 0.1 * (i % 4)))
                    kind = "gizmo"
                got = client.wait_for(_is_preview("/preview"), since=mark, timeout=60)
                if got is None:
                    raise RuntimeError("no preview arrived")
                part = client.wait_for(_is_preview("/preview_partial"), since=mark, timeout=0)
                if i >= 2:
                    full.append(got.t - t0)
                    first.append(min(got.t, part.t if part is not None else got.t) - t0)
                    kinds.append(kind)
                loop.wait_preview(120)
            server_side = list(loop.preview_latencies)[-args.updates:]
            compute = list(loop.preview_compute_times)[-args.updates:]
            out["preview_latency_ms"] = {
                "median": 1e3 * statistics.median(full), "p95": 1e3 * _pct(full, 95),
                "min": 1e3 * min(full), "max": 1e3 * max(full), "n": len(full),
                "slider_median": 1e3 * statistics.median([f for f, k in zip(full, kinds) if k == "slider"]),
                "gizmo_median": 1e3 * statistics.median([f for f, k in zip(full, kinds) if k == "gizmo"]),
            }
            out["first_feedback_ms"] = {"median": 1e3 * statistics.median(first), "p95": 1e3 * _pct(first, 95)}
            out["server_side_ms"] = {"median": 1e3 * statistics.median(server_side),
                                     "p95": 1e3 * _pct(server_side, 95)}
            out["preview_compute_ms"] = {"median": 1e3 * statistics.median(compute), "p95": 1e3 * _pct(compute, 95)}

            # A drag: updates every 50 ms; only the last one's preview matters.
            gen0 = loop.snapshot().preview_generation
            mark = client.mark()
            t_last = 0.0
            for j in range(args.drag):
                t_last = client.move_gizmo("/target", (0.02 * j, 0.3, 0.0), yaw_to_wxyz(math.pi / 2), drag=False)
                time.sleep(0.05)
            snap = loop.wait_preview(120)
            client.wait_for(_is_preview("/preview"), since=mark, timeout=60)
            time.sleep(0.2)
            completed = [r for r in client.received()[mark:] if _is_preview("/preview")(r.message)]
            out["drag"] = {
                "updates": args.drag,
                "last_update_to_preview_ms": 1e3 * (completed[-1].t - t_last) if completed else math.nan,
                "previews_completed": len(completed),
                "previews_requested": (snap.preview_generation - gen0) if snap else None,
            }

            # Loop rate while playing.
            handle.loop.wait_preview(120)
            mark = client.mark()
            client.click(handle.panel.play)
            time.sleep(args.play_seconds)
            snap = loop.snapshot()
            client.click(handle.panel.play)
            msgs = [r for r in client.received()[mark:]
                    if r.type == "SetPositionMessage" and r.message.get("name") == "/robot"]
            span = (msgs[-1].t - msgs[0].t) if len(msgs) > 1 else math.nan
            out["playing"] = {
                "loop_hz": snap.loop_hz if snap else math.nan,
                "robot_updates_per_s_at_client": (len(msgs) - 1) / span if len(msgs) > 1 else math.nan,
                "sim_time_s": snap.t if snap else math.nan,
                "wall_s": args.play_seconds,
            }
    finally:
        handle.stop()

    lat, ff, ss, dr, pl = (out["preview_latency_ms"], out["first_feedback_ms"], out["server_side_ms"],
                           out["drag"], out["playing"])  # type: ignore[misc]
    print(f"preview latency (update sent -> full {args.duration:g} s preview received), solver={args.solver}, "
          f"{lat['n']} updates:")
    print(f"  median {lat['median']:.0f} ms, p95 {lat['p95']:.0f} ms (min {lat['min']:.0f}, max {lat['max']:.0f}); "
          f"slider {lat['slider_median']:.0f} ms, gizmo {lat['gizmo_median']:.0f} ms")
    print(f"  first visible feedback (partial path): median {ff['median']:.0f} ms, p95 {ff['p95']:.0f} ms")
    print(f"  server side (callback -> preview handed to viser): median {ss['median']:.0f} ms, p95 {ss['p95']:.0f} ms")
    pc = out["preview_compute_ms"]
    print(f"  of which the closed-loop simulation itself: median {pc['median']:.0f} ms, p95 {pc['p95']:.0f} ms")
    print(f"drag of {dr['updates']} updates at 20 Hz: {dr['previews_requested']} previews requested, "
          f"{dr['previews_completed']} completed, last update -> its preview {dr['last_update_to_preview_ms']:.0f} ms")
    print(f"playing: loop {pl['loop_hz']:.1f} Hz, robot updates at the client {pl['robot_updates_per_s_at_client']:.1f}/s, "
          f"{pl['sim_time_s']:.2f} s simulated in {pl['wall_s']:g} s")
    if args.json:
        args.json.write_text(json.dumps(out, indent=2))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
