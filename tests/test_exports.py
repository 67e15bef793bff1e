"""Exports: trajectory CSV/JSON and the configuration JSON, from the app (browser
downloads, received by a FakeClient) and their round trip through the loaders of
``polarmpc simulate --config`` and the app's ``--config`` / presets."""

from __future__ import annotations

import csv
import io
import json
import time
from pathlib import Path

import pytest

from polarmpc_core import MPCConfig, make_controller, simulate
from polarmpc_core.simulate import CSV_COLUMNS

from app._testing import FakeClient
from app.export import config_json, trajectory_csv, trajectory_json
from app.presets import load_config_file, load_preset
from app.server import start
from app.state import SetConfig


def _traj(cfg: MPCConfig | None = None):
    cfg = cfg or MPCConfig()
    return simulate(make_controller("constant", cfg), (-1.5, -1.0, 0.0), (0.0, 0.0, 1.5708), duration=5.0)


def test_trajectory_csv_and_json_columns() -> None:
    traj = _traj()
    rows = list(csv.reader(io.StringIO(trajectory_csv(traj).decode())))
    assert tuple(rows[0]) == CSV_COLUMNS
    assert len(rows) == len(traj) + 1
    assert float(rows[-1][1]) == pytest.approx(traj.poses[-1, 0], abs=1e-8)
    doc = json.loads(trajectory_json(traj, "constant"))
    assert doc["solver"] == "constant" and doc["metrics"]["converged"] in (True, False)
    assert set(CSV_COLUMNS) <= set(doc["columns"]) and len(doc["columns"]["t"]) == len(traj)
    assert doc["columns"]["status"][0] == str(traj.status[0])


def test_json_is_strict_even_with_non_finite_values() -> None:
    traj = _traj()
    traj.gains[0, 0] = float("nan")
    text = trajectory_json(traj, "constant").decode()
    assert "NaN" not in text
    assert json.loads(text)["columns"]["k_rho"][0] is None


@pytest.mark.parametrize("solver", ["exact", "constant"])
def test_config_json_round_trip(tmp_path: Path, solver: str, capsys: pytest.CaptureFixture[str]) -> None:
    cfg = MPCConfig().replace(T=0.05, N=7, v_max=0.8, mode="zoh")
    cfg = cfg.replace(Q=[2.0, 3.0, 0.5], R=[0.2, 0.3])
    path = tmp_path / "tuned.json"
    path.write_bytes(config_json(cfg, solver, name="my tuning"))
    # The app's --config and the preset loader.
    loaded, loaded_solver = load_config_file(path)
    assert loaded == cfg and loaded_solver == solver
    preset = load_preset(path)
    assert preset.config == cfg and preset.solver == solver and preset.name == "my tuning"
    # polarmpc simulate --config FILE --json: the configuration and solver it ran with.
    from polarmpc_core import cli

    capsys.readouterr()
    rc = cli.main(["simulate", "--config", str(path), "--start", "-1", "0", "0", "--target", "0", "0", "0",
                   "--duration", "0.2", "--json"])
    assert rc == 0
    doc = json.loads(capsys.readouterr().out)
    assert MPCConfig.from_dict(doc["config"]) == cfg and doc["solver"] == solver


def test_app_downloads(tmp_path: Path) -> None:
    handle = start("127.0.0.1", 0, preview_duration=6.0, solver="constant", out=io.StringIO())
    try:
        assert handle.loop.wait_preview(30) is not None
        with FakeClient(handle.port) as client:
            deadline = time.monotonic() + 10
            while not handle.server.get_clients() and time.monotonic() < deadline:
                time.sleep(0.02)
            cfg = MPCConfig().replace(T=0.05)
            handle.loop.submit(SetConfig(config=cfg, solver="constant"))
            assert handle.loop.wait_preview(30) is not None
            got: dict[str, bytes] = {}
            for kind in ("csv", "json", "config"):
                mark = client.mark()
                client.click(handle.panel.exports[kind])
                start_msg = client.wait_for(lambda m: m.get("type") == "FileTransferStartDownload", since=mark)
                assert start_msg is not None, kind
                uuid = start_msg.message["transfer_uuid"]
                part = client.wait_for(lambda m: m.get("type") == "FileTransferPart" and m["transfer_uuid"] == uuid,
                                       since=mark)
                assert part is not None
                content = part.message["content"]
                got[kind] = bytes(content) if not hasattr(content, "tobytes") else content.tobytes()
                assert start_msg.message["filename"].endswith(".csv" if kind == "csv" else ".json")
            rows = list(csv.reader(io.StringIO(got["csv"].decode())))
            assert tuple(rows[0]) == CSV_COLUMNS and len(rows) == 6.0 / 0.05 + 2
            doc = json.loads(got["json"])
            assert doc["source"] == "preview" and doc["T"] == 0.05 and doc["solver"] == "constant"
            p = tmp_path / "c.json"
            p.write_bytes(got["config"])
            assert load_config_file(p) == (cfg, "constant")
            # Recordings render in a thread and then arrive as downloads too.
            for kind, head in (("html", b"<!doctype html"), ("viser", None)):
                mark = client.mark()
                client.click(handle.panel.exports[kind])
                start_msg = client.wait_for(lambda m: m.get("type") == "FileTransferStartDownload", since=mark,
                                            timeout=30)
                assert start_msg is not None and start_msg.message["filename"] == f"polarmpc_recording.{kind}"
                assert start_msg.message["size_bytes"] > (800_000 if kind == "html" else 500)
                if head is not None:
                    part = client.wait_for(lambda m: m.get("type") == "FileTransferPart" and m["part_index"] == 0,
                                           since=mark, timeout=10)
                    assert part is not None
                    content = part.message["content"]
                    data = bytes(content) if not hasattr(content, "tobytes") else content.tobytes()
                    assert data.lower().startswith(head) and b"__VISER_EMBED_DATA__" in data
    finally:
        handle.stop()
