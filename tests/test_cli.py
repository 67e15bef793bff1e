"""The polarmpc command line: JSON schemas, CSV, config precedence, and one-line errors."""

from __future__ import annotations

import csv
import json
import os
import subprocess
import sys
import types
from pathlib import Path

import pytest

from polarmpc_core.cli import main
from polarmpc_core.config import MPCConfig
from polarmpc_core.evaluate import CASE_KEYS, SUMMARY_KEYS
from polarmpc_core.metrics import RunMetrics
from polarmpc_core.scenarios import MAX_FILE_BYTES
from polarmpc_core.simulate import CSV_COLUMNS

SIM = ["simulate", "--start", "0.3", "0.1", "0.4", "--target", "0", "0", "0", "--solver", "constant", "--duration", "3"]
PREFIX = "polarmpc: error: "


def _run(capsys: pytest.CaptureFixture[str], argv: list[str]) -> tuple[int, str, str]:
    code = main(argv)
    out, err = capsys.readouterr()
    return code, out, err


def _cases_file(tmp_path: Path, config: dict | None = None, name: str = "cases.json") -> str:
    doc: dict = {"cases": [
        {"name": "spin", "start": [0.0, 0.0, 1.0], "targets": [[0.0, 0.0, 0.0]]},
        {"name": "far", "start": [1.0, 0.0, 0.0], "targets": [[0.0, 0.0, 0.0]]},
    ]}
    if config is not None:
        doc["config"] = config
    path = tmp_path / name
    path.write_text(json.dumps(doc), encoding="utf-8")
    return str(path)


def _json_file(tmp_path: Path, doc: object, name: str = "cfg.json") -> str:
    path = tmp_path / name
    path.write_text(json.dumps(doc), encoding="utf-8")
    return str(path)


# -- success paths ------------------------------------------------------------------------------
def test_simulate_json_schema(capsys: pytest.CaptureFixture[str]) -> None:
    code, out, err = _run(capsys, [*SIM, "--target", "0.2", "0", "0.5", "--json"])
    assert code == 0 and err == ""
    doc = json.loads(out)
    assert list(doc) == ["config", "solver", "mode", "metrics", "final_pose", "trajectory"]
    assert doc["config"] == MPCConfig().to_dict()
    assert doc["solver"] == "constant" and doc["mode"] == "continuous"
    assert list(doc["metrics"]) == [f for f in RunMetrics.__dataclass_fields__]
    assert isinstance(doc["metrics"]["converged"], bool)
    assert len(doc["final_pose"]) == 3 and all(isinstance(v, float) for v in doc["final_pose"])
    cols = doc["trajectory"]
    assert list(cols) == list(CSV_COLUMNS)
    assert len({len(v) for v in cols.values()}) == 1 and len(cols["t"]) == 31
    assert set(cols["target"]) <= {0, 1} and cols["x"][-1] == doc["final_pose"][0]


def test_simulate_json_nulls_when_not_converged(capsys: pytest.CaptureFixture[str]) -> None:
    code, out, _ = _run(capsys, ["simulate", "--start", "1", "0", "0", "--target", "0", "0", "0",
                                 "--duration", "0.5", "--json"])
    metrics = json.loads(out)["metrics"]
    assert code == 0 and metrics["converged"] is False
    assert metrics["t_conv"] is None and metrics["ratio"] is None


def test_simulate_text_and_csv(capsys: pytest.CaptureFixture[str], tmp_path: Path) -> None:
    path = tmp_path / "run.csv"
    code, out, err = _run(capsys, [*SIM, "--csv", str(path)])
    assert code == 0 and err == ""
    assert "converged" in out and "final pose" in out and str(path) in out
    with open(path, newline="", encoding="utf-8") as fh:
        rows = list(csv.reader(fh))
    assert tuple(rows[0]) == CSV_COLUMNS
    assert len(rows) == 1 + 31 and all(len(r) == len(CSV_COLUMNS) for r in rows)
    assert float(rows[1][CSV_COLUMNS.index("x")]) == pytest.approx(0.3)


def test_evaluate_json_is_exactly_the_report(capsys: pytest.CaptureFixture[str], tmp_path: Path) -> None:
    code, out, err = _run(capsys, ["evaluate", _cases_file(tmp_path), "--duration", "1", "--json"])
    assert code == 0 and err == ""
    doc = json.loads(out)  # the whole of stdout is one JSON document
    assert list(doc) == ["config", "solver", "mode", "summary", "cases"]
    assert doc["solver"] == "exact" and doc["mode"] == "continuous"
    assert list(doc["summary"]) == list(SUMMARY_KEYS)
    assert [list(c) for c in doc["cases"]] == [list(CASE_KEYS)] * 2
    spin, far = doc["cases"]
    assert spin["converged"] is True and isinstance(spin["t_conv"], float)
    assert far["converged"] is False and far["t_conv"] is None and far["ratio"] is None
    assert doc["summary"]["n"] == 2 and doc["summary"]["converged"] == 1
    assert "NaN" not in out and "Infinity" not in out


def test_evaluate_builtin_set_prints_table(capsys: pytest.CaptureFixture[str]) -> None:
    code, out, err = _run(capsys, ["evaluate", "rotations", "--solver", "constant", "--duration", "2"])
    assert code == 0 and err == ""
    assert "tgt0_rot_pi" in out and "24/24 converged" in out


def test_evaluate_workers_match_serial(capsys: pytest.CaptureFixture[str], tmp_path: Path) -> None:
    argv = ["evaluate", _cases_file(tmp_path), "--solver", "constant", "--duration", "2",
            "--noise-pos", "0.003", "--seed", "3", "--json"]
    serial = json.loads(_run(capsys, argv)[1])
    parallel = json.loads(_run(capsys, [*argv, "--workers", "2"])[1])
    assert serial == parallel  # constant gains: no solve times to differ


# -- configuration precedence ------------------------------------------------------------------
def _config_of(capsys: pytest.CaptureFixture[str], argv: list[str]) -> dict:
    code, out, err = _run(capsys, [*argv, "--json"])
    assert code == 0, err
    return json.loads(out)["config"]


def test_precedence_scenario_file_config_file_flags(capsys: pytest.CaptureFixture[str], tmp_path: Path) -> None:
    cases = _cases_file(tmp_path, config={"T": 0.05, "N": 3, "v_max": 0.45, "w_max": 4.0})
    cfg_file = _json_file(tmp_path, {"N": 5, "v_max": 0.4})
    base = ["evaluate", cases, "--solver", "constant", "--duration", "1"]
    assert _config_of(capsys, base) == MPCConfig(T=0.05, N=3, v_max=0.45, w_max=4.0).to_dict()
    both = _config_of(capsys, [*base, "--config", cfg_file])
    assert (both["T"], both["N"], both["v_max"], both["w_max"]) == (0.05, 5, 0.4, 4.0)
    flags = _config_of(capsys, [*base, "--config", cfg_file, "--vmax", "0.3", "--N", "6", "--Q", "2", "3", "4",
                                "--R", "0.2", "0.3", "--T", "0.08", "--wmax", "3", "--mode", "zoh"])
    assert (flags["T"], flags["N"], flags["v_max"], flags["w_max"], flags["mode"]) == (0.08, 6, 0.3, 3.0, "zoh")
    assert flags["Q"] == [2.0, 3.0, 4.0] and flags["R"] == [0.2, 0.3]


def test_config_file_in_preset_form(capsys: pytest.CaptureFixture[str], tmp_path: Path) -> None:
    preset = _json_file(tmp_path, {"name": "fast", "description": "a preset", "solver": "qp",
                                   "config": {"T": 0.05, "switch_hysteresis": 0.1}})
    code, out, err = _run(capsys, [*SIM, "--config", preset, "--json"])
    doc = json.loads(out)
    assert code == 0 and err == ""
    assert doc["config"]["T"] == 0.05 and doc["config"]["switch_hysteresis"] == 0.1
    assert doc["solver"] == "constant"  # an explicit --solver wins over the preset's
    assert len(doc["trajectory"]["t"]) == 61  # 3 s at T = 0.05
    no_flag = [a for a in SIM if a not in ("--solver", "constant")]
    constant = _json_file(tmp_path, {"solver": "constant", "config": {}}, "constant.json")
    assert json.loads(_run(capsys, [*no_flag, "--config", constant, "--json"])[1])["solver"] == "constant"
    assert json.loads(_run(capsys, [*no_flag, "--json", "--duration", "0.2"])[1])["solver"] == "exact"
    # The plain form may carry a "solver" key too, and the file config is complete.
    plain = _json_file(tmp_path, {**MPCConfig(N=2).to_dict(), "solver": "exact"}, "plain.json")
    assert _config_of(capsys, [*SIM, "--config", plain]) == MPCConfig(N=2).to_dict()


# -- errors: exit 2 and one line on stderr ----------------------------------------------------
def _expect_error(capsys: pytest.CaptureFixture[str], argv: list[str], *parts: str) -> str:
    code, out, err = _run(capsys, argv)
    assert code == 2, (argv, out, err)
    assert out == ""
    assert err.endswith("\n") and err.count("\n") == 1, err
    assert err.startswith(PREFIX), err
    for part in parts:
        assert part in err, (part, err)
    return err


@pytest.mark.parametrize("value", ["nan", "inf", "-inf", "1e999", "abc", "NaN"])
def test_non_finite_or_malformed_number(capsys: pytest.CaptureFixture[str], value: str) -> None:
    _expect_error(capsys, [*SIM, "--T", value], "--T", repr(value))
    _expect_error(capsys, ["simulate", "--start", "0", value, "0", "--target", "0", "0", "0"], "--start")


@pytest.mark.parametrize(
    "extra, parts",
    [
        (["--Q", "1", "2"], ["--Q", "expected 3 arguments"]),
        (["--R", "1"], ["--R", "expected 2 arguments"]),
        (["--N", "4.5"], ["--N", "not an integer"]),
        (["--N", "0"], ["invalid configuration", "N must be in"]),
        (["--T", "0"], ["invalid configuration", "T must be in"]),
        (["--vmax", "-1"], ["invalid configuration", "v_max"]),
        (["--wmax", "1e9"], ["invalid configuration", "w_max"]),
        (["--R", "0", "0"], ["invalid configuration", "R must be"]),
        (["--Q", "1", "-7", "7"], ["invalid configuration", "Q must be"]),
        (["--solver", "fast"], ["--solver", "invalid choice"]),
        (["--mode", "analog"], ["--mode", "invalid choice"]),
        (["--duration", "0"], ["duration"]),
        (["--noise-pos", "-0.1"], ["noise_pos"]),
        (["--noise-theta", "5"], ["noise_theta"]),
        (["--seed", "-1"], ["--seed"]),
        (["--seed", "1.5"], ["--seed", "not an integer"]),
        (["--bogus"], ["unrecognized arguments", "--bogus"]),
    ],
)
def test_bad_simulate_options(capsys: pytest.CaptureFixture[str], extra: list[str], parts: list[str]) -> None:
    _expect_error(capsys, [*SIM, *extra], *parts)


def test_wrong_pose_counts_and_missing_arguments(capsys: pytest.CaptureFixture[str]) -> None:
    _expect_error(capsys, ["simulate", "--start", "1", "0", "--target", "0", "0", "0"], "--start", "3")
    _expect_error(capsys, ["simulate", "--start", "1", "0", "0", "--target", "0", "0"], "--target", "3")
    _expect_error(capsys, ["simulate", "--start", "1", "0", "0"], "--target")
    _expect_error(capsys, ["simulate", "--start", "1e7", "0", "0", "--target", "0", "0", "0"], "start")
    _expect_error(capsys, [], "COMMAND")
    _expect_error(capsys, ["fly"], "invalid choice", "fly")
    _expect_error(capsys, ["evaluate"], "SCENARIOS")
    _expect_error(capsys, ["evaluate", "ring64", "--workers", "-1"], "--workers")


def test_bad_config_files(capsys: pytest.CaptureFixture[str], tmp_path: Path) -> None:
    def bad(name: str, text: str | bytes) -> str:
        path = tmp_path / name
        path.write_bytes(text if isinstance(text, bytes) else text.encode())
        return str(path)

    cases = [
        (str(tmp_path / "missing.json"), ["cannot read config file", "missing.json"]),
        (str(tmp_path), ["is not a file"]),
        (bad("broken.json", '{"T": 0.1,'), ["broken.json", "not valid JSON"]),
        (bad("nan.json", '{"T": NaN}'), ["nan.json", "NaN"]),
        (bad("list.json", "[1, 2]"), ["list.json", "JSON object"]),
        (bad("unknown.json", '{"speed": 1}'), ["unknown.json", "unknown field(s) speed"]),
        (bad("range.json", '{"T": 20}'), ["range.json", "T must be in"]),
        (bad("wrapped.json", '{"config": [1]}'), ["wrapped.json", "'config' must be a JSON object"]),
        (bad("extra.json", '{"config": {}, "theme": "dark"}'), ["extra.json", "theme"]),
        (bad("solver.json", '{"config": {}, "solver": "fast"}'), ["solver.json", "'solver' must be one of"]),
        (bad("name.json", '{"config": {}, "name": 3}'), ["name.json", "'name' must be a string"]),
        (bad("binary.json", b"\xff\xfe\x00"), ["cannot read config file"]),
    ]
    for path, parts in cases:
        _expect_error(capsys, [*SIM, "--config", path], *parts)
    big = tmp_path / "big.json"
    with open(big, "wb") as fh:
        fh.truncate(MAX_FILE_BYTES + 1)
    _expect_error(capsys, [*SIM, "--config", str(big)], "larger than")


def test_bad_scenario_files(capsys: pytest.CaptureFixture[str], tmp_path: Path) -> None:
    _expect_error(capsys, ["evaluate", "no_such_set"], "no_such_set", "built-in set", "ring64")
    _expect_error(capsys, ["evaluate", str(tmp_path / "gone.json")], "cannot read scenario file")
    missing_start = _json_file(tmp_path, {"cases": [{"name": "x", "targets": [[0, 0, 0]]}]}, "s.json")
    _expect_error(capsys, ["evaluate", missing_start], "case 0 ('x')", "'start'")
    nan_text = tmp_path / "nan.json"
    nan_text.write_text('{"cases": [{"name": "y", "start": [0, 0, NaN], "targets": [[0, 0, 0]]}]}')
    _expect_error(capsys, ["evaluate", str(nan_text)], "case 0 ('y')", "'start'", "finite")
    bad_cfg = _cases_file(tmp_path, config={"T": -1}, name="badcfg.json")
    _expect_error(capsys, ["evaluate", bad_cfg], "config", "T must be in")
    big = tmp_path / "big.json"
    with open(big, "wb") as fh:
        fh.truncate(MAX_FILE_BYTES + 1)
    _expect_error(capsys, ["evaluate", str(big)], "larger than")


def test_csv_unwritable(capsys: pytest.CaptureFixture[str], tmp_path: Path) -> None:
    _expect_error(capsys, [*SIM, "--csv", str(tmp_path / "no" / "dir" / "x.csv")], "cannot write CSV file")


def test_help_exits_zero(capsys: pytest.CaptureFixture[str]) -> None:
    for argv in (["--help"], ["simulate", "--help"], ["evaluate", "-h"]):
        code, out, err = _run(capsys, argv)
        assert code == 0 and "usage: polarmpc" in out and err == ""
    assert "--noise-theta" in _run(capsys, ["evaluate", "--help"])[1]


# -- app forwarding --------------------------------------------------------------------------
def test_app_forwards_arguments(capsys: pytest.CaptureFixture[str], monkeypatch: pytest.MonkeyPatch) -> None:
    seen: list[list[str] | None] = []
    fake = types.ModuleType("app.server")
    fake.main = lambda argv: seen.append(argv) or 0  # type: ignore[attr-defined]
    monkeypatch.setitem(sys.modules, "app.server", fake)
    assert main(["app", "--port", "8099", "--host", "127.0.0.1"]) == 0
    assert seen == [["--port", "8099", "--host", "127.0.0.1"]]


def test_app_import_failure_is_one_line(capsys: pytest.CaptureFixture[str], monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setitem(sys.modules, "app.server", None)  # makes the import raise ImportError
    _expect_error(capsys, ["app", "--port", "8099"], "app")


# -- as a real process -----------------------------------------------------------------------
def _subprocess(*args: str) -> subprocess.CompletedProcess[str]:
    env = {**os.environ, "PYTHONWARNINGS": "error"}
    return subprocess.run([sys.executable, "-m", "polarmpc_core.cli", *args], capture_output=True,
                          text=True, timeout=120, env=env, check=False)


def test_module_entry_point_success_and_help() -> None:
    ok = _subprocess(*SIM, "--json")
    assert ok.returncode == 0 and ok.stderr == ""
    assert json.loads(ok.stdout)["solver"] == "constant"
    helped = _subprocess("--help")
    assert helped.returncode == 0 and "simulate" in helped.stdout


@pytest.mark.parametrize("argv", [[*SIM, "--T", "nan"], ["evaluate", "missing_file.json"], [*SIM, "--N", "0"]])
def test_module_entry_point_errors(argv: list[str]) -> None:
    res = _subprocess(*argv)
    assert res.returncode == 2 and res.stdout == ""
    assert res.stderr.startswith(PREFIX) and res.stderr.count("\n") == 1
    assert "Traceback" not in res.stderr
