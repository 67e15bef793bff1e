"""Soak test of the app: N minutes of programmatic random retargeting and slider changes
while playing; asserts bounded buffers, a bounded scene and flat memory.

Every second it samples, from the running app (in this process):

* the live plot buffer (``AppLoop._buffer``, a ring of ``maxlen`` samples) and the
  size of the last plot data sent (``LivePlots.max_points`` per series at most);
* the trail (``SceneView.trail``: frozen chunks <= ``max_chunks``, open points <= chunk);
* the loop's latency / frame-time history deques;
* the scene nodes viser keeps (``server.scene._handle_from_node_name``) and the messages
  it keeps for late-joining tabs (the broadcast buffer's ``message_from_id``);
* the process RSS (``/proc/self/status`` VmRSS).

Pass: every buffer within its bound at every sample; scene nodes and persistent messages
bounded (no growth beyond the worst warm-up level plus what the maximum number of targets
and a full trail add; removal tombstones are counted apart: at most one per trail chunk
name, the trail's names being a ring); RSS growth from the end of the warm-up (first 20 %, at least 3 s) to the end
<= ``--max-growth-mb`` (default 20).

Usage::

    python benchmarks/soak.py                      # 10 minutes
    python benchmarks/soak.py --minutes 2 --json
    python benchmarks/soak.py --seconds 10         # what tests/test_load.py runs

The constant-gain solver is the default (``--solver exact`` to soak the MPC): the point is
the app's bookkeeping, not the solver's CPU time. Exit status 0 on pass, 1 on failure.
"""

from __future__ import annotations

import argparse
import io
import json
import math
import random
import sys
import time
from pathlib import Path
from typing import Any

ROOT = Path(__file__).resolve().parent.parent
if str(ROOT) not in sys.path:
    sys.path.insert(0, str(ROOT))

from app.presets import PARAM_SPECS  # noqa: E402
from app.server import start  # noqa: E402
from app.state import MAX_TARGETS, AddTarget, RemoveTarget, SetParam, SetPlaying, SetPose, SetSpeed  # noqa: E402


def rss_mb() -> float:
    for line in Path("/proc/self/status").read_text().splitlines():
        if line.startswith("VmRSS:"):
            return int(line.split()[1]) / 1024.0
    return math.nan


def sample(handle: Any) -> dict[str, Any]:
    loop, scene, server = handle.loop, handle.scene, handle.server
    trail = scene.trail
    plots = handle.plots
    kept = list(server._websock_server._broadcast_buffer.message_from_id.values())  # noqa: SLF001
    return {
        "t": time.perf_counter(),
        "rss_mb": rss_mb(),
        "buffer": len(loop._buffer),  # noqa: SLF001
        "buffer_max": loop._buffer.maxlen,  # noqa: SLF001
        "plot_points": int(len(plots.errors.data[0])),
        "plot_points_max": plots.max_points + 1,  # decimate keeps the last sample too
        "trail_chunks": len(trail._frozen),  # noqa: SLF001
        "trail_chunks_max": trail._max_chunks,  # noqa: SLF001
        "trail_points": len(trail._points),  # noqa: SLF001
        # The open chunk plus the samples appended since the last render: trail renders run
        # at 10 Hz, at most 100 samples apart (10x speed at T = 0.01 s), fewer than a chunk.
        "trail_points_max": 2 * trail._chunk + 1,  # noqa: SLF001
        "history": max(len(loop.frame_times), len(loop.preview_latencies), len(loop.preview_compute_times)),
        "history_max": 500,
        "scene_nodes": len(server.scene._handle_from_node_name),  # noqa: SLF001
        "persistent_messages": len(kept),
        "tombstones": sum(1 for m in kept if type(m).__name__ == "RemoveSceneNodeMessage"),
        "trail_tombstones": sum(1 for m in kept if type(m).__name__ == "RemoveSceneNodeMessage"
                                and str(getattr(m, "name", "")).startswith("/trail/")),
        "targets": len(loop.snapshot().targets),
        "frames": loop.snapshot().frames,
        "playing": loop.snapshot().playing,
    }


def run(seconds: float, *, seed: int = 0, solver: str = "constant", rate: float = 20.0,
        max_growth_mb: float = 20.0, out: Any = sys.stderr) -> dict[str, Any]:
    """Soak for ``seconds``; returns the report (``report["ok"]`` tells pass/fail)."""
    rng = random.Random(seed)
    handle = start("127.0.0.1", 0, solver=solver, preview_duration=10.0, out=io.StringIO())  # type: ignore[arg-type]
    loop = handle.loop
    samples: list[dict[str, Any]] = []
    failures: list[str] = []
    requests = 0
    try:
        if loop.wait_preview(60) is None:
            raise RuntimeError("the first preview did not complete")
        loop.submit(SetSpeed(speed=5.0))  # long runs: many samples, a long trail
        loop.submit(SetPlaying(playing=True))
        t0 = time.perf_counter()
        next_sample = t0
        while (now := time.perf_counter()) - t0 < seconds:
            r = rng.random()
            if r < 0.45:
                loop.submit(SetPose(kind="target", index=rng.randrange(len(loop.snapshot().targets)),
                                    pose=(rng.uniform(-3, 3), rng.uniform(-3, 3), rng.uniform(-math.pi, math.pi))))
            elif r < 0.5:
                loop.submit(SetPose(kind="start", index=0, pose=(rng.uniform(-3, 3), rng.uniform(-3, 3), 0.0)))
            elif r < 0.85:
                key = rng.choice(["Q0", "Q1", "Q2", "R0", "R1", "v_max", "w_max", "T", "N"])
                spec = PARAM_SPECS[key]
                loop.submit(SetParam(name=key, value=spec.coerce(rng.uniform(spec.lo, spec.hi))))  # type: ignore[arg-type]
            elif r < 0.92:
                loop.submit(AddTarget() if rng.random() < 0.5 else RemoveTarget())
            else:
                loop.submit(SetSpeed(speed=rng.choice([1.0, 2.0, 5.0, 10.0])))
            requests += 1
            if not loop.snapshot().playing:
                loop.submit(SetPlaying(playing=True))
            if now >= next_sample:
                next_sample += 1.0
                s = sample(handle)
                samples.append(s)
                for name in ("buffer", "plot_points", "trail_chunks", "trail_points", "history"):
                    if s[name] > s[f"{name}_max"]:
                        failures.append(f"{name} = {s[name]} > {s[f'{name}_max']} at {now - t0:.0f} s")
                if len(samples) % 30 == 0:
                    print(f"soak {now - t0:5.0f} s: RSS {s['rss_mb']:.1f} MB, nodes {s['scene_nodes']}, "
                          f"persistent {s['persistent_messages']}, buffer {s['buffer']}, trail {s['trail_chunks']}",
                          file=out, flush=True)
            time.sleep(1.0 / rate)
        elapsed = time.perf_counter() - t0
    finally:
        handle.stop()

    warm = max(3, len(samples) // 5)
    if len(samples) <= warm:
        failures.append(f"too few samples ({len(samples)}) for a warm-up of {warm}")
        base = end = samples[-1] if samples else {"rss_mb": math.nan, "scene_nodes": 0, "persistent_messages": 0}
        peak_nodes = peak_msgs = 0
    else:
        base, end = samples[warm - 1], samples[-1]
        # Allowed beyond the warm-up's peak: each target adds a gizmo with its children
        # (marker, footprint, label), and the trail may still be filling its ring of chunk
        # names (a node each, and per name its creation, visibility and removal messages).
        per_target = 4
        ring = samples[0]["trail_chunks_max"] + 2
        extra = per_target * MAX_TARGETS + ring
        extra_msgs = 4 * per_target * MAX_TARGETS + 2 * ring
        worst_tombs = max(s["trail_tombstones"] for s in samples)
        if worst_tombs > ring:
            failures.append(f"{worst_tombs} removed trail chunks are kept for late tabs (> {ring} names)")
        peak_nodes = max(s["scene_nodes"] for s in samples[:warm])
        peak_msgs = max(s["persistent_messages"] - s["tombstones"] for s in samples[:warm])
        later_nodes = max(s["scene_nodes"] for s in samples[warm:])
        later_msgs = max(s["persistent_messages"] - s["tombstones"] for s in samples[warm:])
        if later_nodes > peak_nodes + extra:
            failures.append(f"scene nodes grew from {peak_nodes} to {later_nodes}")
        if later_msgs > peak_msgs + extra_msgs:
            failures.append(f"persistent messages grew from {peak_msgs} to {later_msgs}")
        growth = end["rss_mb"] - base["rss_mb"]
        if growth > max_growth_mb:
            failures.append(f"RSS grew by {growth:.1f} MB (> {max_growth_mb:g} MB) after the warm-up")
    frames = samples[-1]["frames"] - samples[0]["frames"] if len(samples) > 1 else 0
    span = samples[-1]["t"] - samples[0]["t"] if len(samples) > 1 else 1.0
    return {
        "ok": not failures,
        "failures": failures,
        "seconds": round(elapsed, 1),
        "requests": requests,
        "samples": len(samples),
        "rss_start_mb": round(samples[0]["rss_mb"], 1) if samples else None,
        "rss_after_warmup_mb": round(base["rss_mb"], 1),
        "rss_end_mb": round(end["rss_mb"], 1),
        "max_scene_nodes": max((s["scene_nodes"] for s in samples), default=0),
        "max_persistent_messages": max((s["persistent_messages"] for s in samples), default=0),
        "max_buffer": max((s["buffer"] for s in samples), default=0),
        "max_trail_chunks": max((s["trail_chunks"] for s in samples), default=0),
        "loop_hz": round(frames / span, 1) if span > 0 else None,
    }


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    g = p.add_mutually_exclusive_group()
    g.add_argument("--minutes", type=float, default=10.0, help="duration in minutes (default 10)")
    g.add_argument("--seconds", type=float, help="duration in seconds (overrides --minutes)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--solver", choices=("constant", "exact", "qp"), default="constant")
    p.add_argument("--max-growth-mb", type=float, default=20.0)
    p.add_argument("--json", action="store_true", help="print the report as JSON")
    args = p.parse_args(argv)
    seconds = args.seconds if args.seconds is not None else 60.0 * args.minutes
    if not (math.isfinite(seconds) and 0 < seconds <= 24 * 3600):
        p.error("the duration must be in (0, 24 h]")
    report = run(seconds, seed=args.seed, solver=args.solver, max_growth_mb=args.max_growth_mb)
    if args.json:
        print(json.dumps(report))
    else:
        for k, v in report.items():
            print(f"{k:26s} {v}")
    return 0 if report["ok"] else 1


if __name__ == "__main__":
    sys.exit(main())
