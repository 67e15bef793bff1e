"""Race and many-starts views (app/race.py and their wiring in app/state.py, app/panel.py)."""

from __future__ import annotations

import io
import math
import threading
import time
from typing import Iterator

import pytest

from polarmpc_core import MPCConfig, compute_metrics, make_controller, simulate

from app._testing import FakeClient
from app.race import BatchJob, BatchResult, BatchWorker, RaceEntry, race_entries, race_table, ring_starts
from app.server import AppHandle, start
from app.state import KeepTuning, SetConfig, SetManyStarts, SetPose, StartRace, StopRace

START = (-1.5, -1.0, 0.0)
TARGET = (0.0, 0.0, math.pi / 2)


@pytest.fixture(scope="module")
def app() -> Iterator[AppHandle]:
    handle = start("127.0.0.1", 0, preview_duration=10.0, solver="constant", out=io.StringIO())
    assert handle.loop.wait_preview(30) is not None
    yield handle
    handle.stop()


def _wait(pred, timeout: float = 10.0) -> bool:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if pred():
            return True
        time.sleep(0.02)
    return bool(pred())


def test_batch_worker_equals_simulate_and_newest_wins() -> None:
    got: list[BatchResult] = []
    done = threading.Event()

    def deliver(r: BatchResult) -> None:
        got.append(r)
        if r.complete and r.generation == 2:
            done.set()

    w = BatchWorker(deliver)
    try:
        slow = tuple(RaceEntry(f"e{i}", "exact", MPCConfig(), START, (TARGET,)) for i in range(4))
        w.submit(BatchJob(1, slow, 30.0))
        fast = (RaceEntry("a", "constant", MPCConfig(), START, (TARGET,)),
                RaceEntry("b", "constant", MPCConfig().replace(T=0.2), START, (TARGET,)))
        w.submit(BatchJob(2, fast, 8.0))
        assert done.wait(30)
    finally:
        w.stop()
    assert not any(r.complete for r in got if r.generation == 1), "the abandoned job completed"
    final = [r for r in got if r.generation == 2 and r.complete][-1]
    ref = simulate(make_controller("constant", MPCConfig()), START, TARGET, duration=8.0)
    a = final.trajectories[0]
    assert a is not None and a.poses.shape == ref.poses.shape
    assert abs(a.poses - ref.poses).max() < 1e-12
    assert final.metrics[0] == compute_metrics(ref)
    assert final.trajectories[1] is not None and final.trajectories[1].T == 0.2


def test_race_entries_and_table() -> None:
    mine = (MPCConfig().replace(N=8), "qp")
    entries = race_entries(("constant", "mine", "bogus"), mine, START, [TARGET])
    assert [e.label for e in entries] == ["my tuning (qp)", "constant gains"]
    assert entries[0].config.N == 8 and entries[1].config == MPCConfig()
    assert "Race" in race_table((), None, ())
    starts = ring_starts((1.0, 2.0, 0.0), 8, 1.5)
    assert len(starts) == 8 and all(abs(math.hypot(x - 1.0, y - 2.0) - 1.5) < 1e-12 for x, y, _ in starts)


def test_race_in_app(app: AppHandle) -> None:
    loop = app.loop
    loop.submit(SetConfig(config=MPCConfig().replace(Q=[3.0, 7.0, 7.0]), solver="constant"))
    loop.submit(StartRace(racers=("mine", "constant")))
    snap = loop.wait_for(lambda s: s.race_complete and len(s.race_labels) == 2, 30)
    assert snap is not None
    assert snap.race_labels == ("my tuning (constant)", "constant gains")
    assert all(m is not None and m.converged for m in snap.race_metrics)
    # Constant gains ignore Q: both racers drive the same path.
    assert snap.race_metrics[0].t_conv == snap.race_metrics[1].t_conv
    assert "| my tuning (constant) |" in app.panel.race_table.content
    # The ghosts move (the race clock runs in the loop, the animation never blocks it).
    t0 = loop.snapshot().race_time
    assert _wait(lambda: loop.snapshot().race_time > t0 + 0.3, 10)
    # A moved target re-runs the race.
    loop.submit(SetPose(kind="target", index=0, pose=(0.5, 0.5, 0.0)))
    snap = loop.wait_for(lambda s: s.race_complete and s.targets[0] == (0.5, 0.5, 0.0), 30)
    assert snap is not None and snap.race_metrics[0].lower_bound != pytest.approx(3.6, abs=1e-3)
    loop.submit(StopRace())
    assert loop.wait_for(lambda s: s.race_labels == (), 10) is not None
    loop.submit(SetPose(kind="target", index=0, pose=TARGET))
    loop.wait_preview(30)


def test_race_two_tunings(app: AppHandle) -> None:
    loop = app.loop
    loop.submit(SetConfig(config=MPCConfig().replace(T=0.2), solver="constant"))
    loop.submit(KeepTuning())
    loop.submit(SetConfig(config=MPCConfig(), solver="constant"))
    loop.submit(StartRace(racers=("mine", "kept")))
    snap = loop.wait_for(lambda s: s.race_complete and len(s.race_labels) == 2, 30)
    assert snap is not None
    assert snap.race_labels == ("my tuning (constant)", "kept tuning (constant)")
    mine, kept = snap.race_metrics
    assert mine is not None and kept is not None and mine.t_conv != kept.t_conv
    table = app.panel.race_table.content
    assert "median kρ, kα, kβ" in table and "3.00, 8.00, -1.50" in table
    loop.submit(StopRace())
    assert loop.wait_for(lambda s: s.race_labels == (), 10) is not None


def test_many_starts_in_app(app: AppHandle) -> None:
    loop = app.loop
    loop.submit(SetManyStarts(enabled=True, count=8))
    snap = loop.wait_for(lambda s: s.many_complete and s.many_count == 8, 30)
    assert snap is not None and snap.many_converged >= 6
    loop.submit(SetPose(kind="target", index=0, pose=(1.0, 0.0, 0.0)))
    assert loop.wait_for(lambda s: s.many_complete and s.targets[0] == (1.0, 0.0, 0.0), 30) is not None
    loop.submit(SetManyStarts(enabled=False))
    assert loop.wait_for(lambda s: s.many_count == 0, 10) is not None
    loop.submit(SetPose(kind="target", index=0, pose=TARGET))
    loop.wait_preview(30)


def test_race_button_from_a_client(app: AppHandle) -> None:
    with FakeClient(app.port) as client:
        assert _wait(lambda: len(app.server.get_clients()) >= 1)
        for key, box in app.panel.racers.items():
            client.set_gui_value(box, key == "constant")
        time.sleep(0.2)
        mark = client.mark()
        client.click(app.panel.race)
        snap = app.loop.wait_for(lambda s: s.race_complete and s.race_labels == ("constant gains",), 30)
        assert snap is not None
        node = client.wait_for(lambda m: m.get("type") == "FrameMessage" and m.get("name") == "/race/robot_0",
                               since=mark)
        assert node is not None
        client.set_gui_value(app.panel.many, True)
        assert app.loop.wait_for(lambda s: s.many_complete and s.many_count == 16, 30) is not None
        client.set_gui_value(app.panel.many, False)
        assert app.loop.wait_for(lambda s: s.many_count == 0, 10) is not None
        client.click(app.panel.stop_race)
        assert app.loop.wait_for(lambda s: s.race_labels == (), 10) is not None
