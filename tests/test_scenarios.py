"""Scenario files: validation messages (case and field) and the built-in sets."""

from __future__ import annotations

import json
import math
from pathlib import Path

import pytest

from polarmpc_core.evaluate import evaluate
from polarmpc_core.scenarios import MAX_FILE_BYTES, builtin_sets, load_scenarios, parse_scenarios

NEW_SETS = {"offset_targets": 24, "near_target": 24, "rotations": 24, "lateral_behind": 32, "sequences": 5}


def _write(tmp_path: Path, text: str, name: str = "cases.json") -> str:
    path = tmp_path / name
    path.write_text(text, encoding="utf-8")
    return str(path)


def _case(**fields: object) -> dict:
    case = {"name": "a", "start": [1.0, 0.0, 0.0], "targets": [[0.0, 0.0, 0.0]]}
    case.update(fields)
    return {key: value for key, value in case.items() if value is not None}


# -- validation ------------------------------------------------------------------------------
@pytest.mark.parametrize(
    "text, expected",
    [
        (json.dumps({"cases": [_case(start=None)]}), ["case 0 ('a')", "missing field 'start'"]),
        (json.dumps({"cases": [_case(targets=None)]}), ["case 0 ('a')", "missing field 'targets'"]),
        (json.dumps({"cases": [_case(start=[1.0, 0.0])]}), ["case 0 ('a')", "'start'", "three numbers"]),
        (json.dumps({"cases": [_case(start=[1.0, 0.0, 0.0, 0.0])]}), ["case 0 ('a')", "'start'"]),
        (json.dumps({"cases": [_case(start=[1.0, "NaN", 0.0])]}), ["case 0 ('a')", "'start'", "'NaN'"]),
        ('{"cases": [{"name": "a", "start": [1, NaN, 0], "targets": [[0, 0, 0]]}]}',
         ["case 0 ('a')", "'start'", "finite"]),
        ('{"cases": [{"name": "a", "start": [1, 0, 0], "targets": [[0, -Infinity, 0]]}]}',
         ["case 0 ('a')", "'targets'[0]", "finite"]),
        (json.dumps({"cases": [_case(targets=5)]}), ["case 0 ('a')", "'targets'", "list"]),
        (json.dumps({"cases": [_case(targets=[1.0, 2.0, 3.0])]}), ["case 0 ('a')", "'targets'[0]"]),
        (json.dumps({"cases": [_case(targets=[])]}), ["case 0 ('a')", "'targets'"]),
        (json.dumps({"cases": [_case(speed=1.0)]}), ["case 0 ('a')", "unknown field(s) speed"]),
        (json.dumps({"cases": [_case(), _case(start=[2.0, 0.0, 0.0])]}), ["case 1 ('a')", "duplicate"]),
        (json.dumps({"cases": [_case(name="")]}), ["case 0", "'name'"]),
        (json.dumps({"cases": [_case(), 7]}), ["case 1", "object"]),
        (json.dumps([_case()]), ["JSON object"]),
        (json.dumps({"cases": []}), ["'cases'", "non-empty"]),
        (json.dumps({"cases": [_case()], "speed": 1}), ["unknown top-level field(s) speed"]),
        (json.dumps({"cases": [_case()], "description": 3}), ["'description'", "string"]),
        (json.dumps({"cases": [_case()], "config": {"T": 0.0}}), ["config", "T must be in"]),
        ('{"cases": [{"name": "a", "start": [1, 0, 0], "targets": [[0, 0, 0]]}], "config": {"T": NaN}}',
         ["config", "T must be in"]),
        ('{"cases": [', ["not valid JSON"]),
    ],
)
def test_invalid_scenario_file_names_case_and_field(tmp_path: Path, text: str, expected: list[str]) -> None:
    path = _write(tmp_path, text)
    with pytest.raises(ValueError) as info:
        load_scenarios(path)
    message = str(info.value)
    for part in expected:
        assert part in message
    assert path in message  # the source is named too
    assert "\n" not in message


def test_parse_scenarios_rejects_nan_float() -> None:
    with pytest.raises(ValueError, match=r"case 0 \('a'\): 'start'.*finite"):
        parse_scenarios({"cases": [_case(start=[math.nan, 0.0, 0.0])]})


def test_missing_and_oversized_files(tmp_path: Path) -> None:
    with pytest.raises(ValueError, match="cannot read scenario file"):
        load_scenarios(tmp_path / "nope.json")
    with pytest.raises(ValueError, match="is not a file"):
        load_scenarios(tmp_path)
    big = tmp_path / "big.json"
    with open(big, "wb") as fh:
        fh.truncate(MAX_FILE_BYTES + 1)  # sparse: nothing is written
    with pytest.raises(ValueError, match="larger than"):
        load_scenarios(big)
    bad = tmp_path / "bad.json"
    bad.write_bytes(b"\xff\xfe{}")
    with pytest.raises(ValueError, match="cannot read scenario file"):
        load_scenarios(bad)


def test_valid_file_with_config_round_trips(tmp_path: Path) -> None:
    doc = {"name": "mine", "description": "two cases", "config": {"T": 0.05},
           "cases": [_case(), _case(name="b", targets=[[0, 0, 1], [1, 1, 0]])]}
    s = load_scenarios(_write(tmp_path, json.dumps(doc)))
    assert [c.name for c in s] == ["a", "b"]
    assert s.config is not None and s.config.T == 0.05
    assert s[1].targets == ((0.0, 0.0, 1.0), (1.0, 1.0, 0.0))
    assert s[1].to_dict()["targets"] == [[0.0, 0.0, 1.0], [1.0, 1.0, 0.0]]


# -- built-in sets -----------------------------------------------------------------------------
def test_builtin_sets_are_listed() -> None:
    names = builtin_sets()
    assert {"ring64", "sequence3", *NEW_SETS} <= set(names)


@pytest.mark.parametrize("name", sorted({"ring64", "sequence3", *NEW_SETS}))
def test_builtin_set_loads_with_finite_poses(name: str) -> None:
    s = load_scenarios(name)
    assert len(s) == NEW_SETS.get(name, len(s)) and len(s) > 0
    assert len({c.name for c in s}) == len(s)
    for case in s:
        for p in (case.start, *case.targets):
            assert len(p) == 3 and all(math.isfinite(v) for v in p)


def test_builtin_sets_cover_what_they_promise() -> None:
    for case in load_scenarios("rotations"):
        (tg,) = case.targets
        assert case.start[:2] == tg[:2] and case.start[2] != tg[2]
    for case in load_scenarios("near_target"):
        (tg,) = case.targets
        assert 0.02 - 1e-9 <= math.dist(case.start[:2], tg[:2]) <= 0.20 + 1e-9
    for case in load_scenarios("offset_targets"):
        (tg,) = case.targets
        assert tg[:2] != (0.0, 0.0) and tg[2] != 0.0
        assert 1.0 - 1e-9 <= math.dist(case.start[:2], tg[:2]) <= 2.0 + 1e-9
    assert all(2 <= len(c.targets) <= 4 for c in load_scenarios("sequences"))
    exact = {c.name: c.start for c in load_scenarios("lateral_behind") if c.name.startswith("tgt0_")}
    assert exact["tgt0_left_h000"] == (0.0, 1.0, 0.0)
    assert exact["tgt0_front_h+090"] == (1.0, 0.0, math.pi / 2)


def test_sequence3_converges_with_the_exact_solver() -> None:
    result = evaluate("sequence3", solver="exact", progress=False)
    (case,) = result.cases
    assert case["converged"] is True
    assert case["fallbacks"] == 0
    assert case["lower_bound"] == pytest.approx(9.262, abs=1e-3)
    assert 9.26 < case["t_conv"] < 13.0


@pytest.mark.parametrize("name", sorted(NEW_SETS))
def test_new_sets_converge_with_constant_gains(name: str) -> None:
    result = evaluate(name, solver="constant", progress=False)
    assert result.failed == []
    assert result.summary["fallbacks"] == 0


@pytest.mark.slow
@pytest.mark.parametrize("name", sorted(NEW_SETS))
def test_new_sets_converge_with_the_exact_solver(name: str) -> None:
    result = evaluate(name, solver="exact", progress=False)
    assert result.failed == []
    assert result.summary["fallbacks"] == 0
    assert result.summary["ratio_median"] < 3.0
