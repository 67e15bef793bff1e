"""evaluate(): the report schema, determinism (seeds, workers), progress and argument checks."""

from __future__ import annotations

import json
import math

import pytest

from polarmpc_core.config import MPCConfig
from polarmpc_core.evaluate import CASE_KEYS, SUMMARY_KEYS, Evaluation, case_seed, evaluate
from polarmpc_core.scenarios import Scenario, ScenarioSet, load_scenarios

ORIGIN = ((0.0, 0.0, 0.0),)


def _cases() -> list[Scenario]:
    return [
        Scenario("near", (0.3, 0.1, 0.4), ORIGIN),
        Scenario("spin", (0.0, 0.0, 2.0), ORIGIN),
        Scenario("behind", (-0.5, 0.2, 3.0), ORIGIN),
    ]


def _without_timing(result: Evaluation) -> list[dict]:
    # Solve times are wall-clock: everything else must match exactly.
    return [{k: v for k, v in c.items() if not k.startswith("solve_ms")} for c in result.cases]


@pytest.fixture(scope="module")
def mixed() -> Evaluation:
    """A converged and a non-converged case (the duration is too short for 'far')."""
    cases = [Scenario("spin", (0.0, 0.0, 1.0), ORIGIN), Scenario("far", (1.0, 0.0, 0.0), ORIGIN)]
    return evaluate(cases, solver="exact", duration=1.0, progress=False)


def test_report_schema(mixed: Evaluation) -> None:
    doc = json.loads(json.dumps(mixed.to_dict(), allow_nan=False))
    assert list(doc) == ["config", "solver", "mode", "summary", "cases"]
    assert doc["config"] == MPCConfig().to_dict()
    assert doc["solver"] == "exact" and doc["mode"] == "continuous"
    assert list(doc["summary"]) == list(SUMMARY_KEYS)
    assert [list(c) for c in doc["cases"]] == [list(CASE_KEYS)] * 2
    spin, far = doc["cases"]
    assert spin["name"] == "spin" and spin["converged"] is True
    assert isinstance(spin["t_conv"], float) and isinstance(spin["ratio"], float)
    assert far["converged"] is False and far["t_conv"] is None and far["ratio"] is None
    for case in doc["cases"]:
        assert isinstance(case["reversals"], int) and isinstance(case["fallbacks"], int)
        for key in ("lower_bound", "final_rho", "final_heading_error", "path_length", "max_abs_v",
                    "max_abs_w", "solve_ms_median", "solve_ms_p95"):
            assert isinstance(case[key], float) and math.isfinite(case[key])
    s = doc["summary"]
    assert (s["n"], s["converged"], s["fallbacks"]) == (2, 1, 0)
    assert s["t_conv_median"] == s["t_conv_max"] == spin["t_conv"]
    assert s["ratio_median"] == s["ratio_max"] == spin["ratio"]
    assert s["solve_ms_median"] > 0.0 and s["solve_ms_p95"] >= s["solve_ms_median"]


def test_summary_is_null_when_nothing_converges() -> None:
    result = evaluate([Scenario("far", (1.0, 0.0, 0.0), ORIGIN)], solver="constant", duration=0.5, progress=False)
    s = result.to_dict()["summary"]
    assert s["converged"] == 0
    assert s["t_conv_median"] is s["t_conv_max"] is s["ratio_median"] is s["ratio_max"] is None
    assert s["solve_ms_median"] == 0.0  # no optimising step with constant gains
    assert result.failed == ["far"]
    assert "not converged: far" in result.table()


def test_table_lists_every_case(mixed: Evaluation) -> None:
    table = mixed.table()
    assert "spin" in table and "far" in table and "1/2 converged" in table
    assert "nan" not in table.lower()


def test_serial_equals_parallel_with_noise() -> None:
    kwargs = dict(solver="exact", duration=2.0, noise_pos=0.002, noise_theta=0.005, seed=7, progress=False)
    serial = evaluate(_cases(), **kwargs)
    parallel = evaluate(_cases(), workers=2, **kwargs)
    assert _without_timing(serial) == _without_timing(parallel)
    assert [c["name"] for c in parallel.cases] == ["near", "spin", "behind"]


def test_seeds_do_not_depend_on_order_but_on_seed() -> None:
    kwargs = dict(solver="constant", duration=3.0, noise_pos=0.003, noise_theta=0.01, progress=False)
    a = evaluate(_cases(), seed=1, **kwargs)
    b = evaluate(list(reversed(_cases())), seed=1, **kwargs)
    c = evaluate(_cases(), seed=2, **kwargs)
    by_name = {x["name"]: x for x in _without_timing(b)}
    assert _without_timing(a) == [by_name[x["name"]] for x in _without_timing(a)]
    assert _without_timing(a) != _without_timing(c)
    assert case_seed(1, "near") != case_seed(1, "spin") != case_seed(2, "spin")


def test_config_defaults_to_the_set_config() -> None:
    cases = tuple(_cases()[:1])
    own = ScenarioSet(cases, MPCConfig(T=0.05, N=3), "mine")
    assert evaluate(own, solver="constant", duration=1.0, progress=False).config.T == 0.05
    forced = evaluate(own, MPCConfig(v_max=0.4), solver="constant", duration=1.0, progress=False)
    assert forced.config.T == 0.1 and forced.config.v_max == 0.4
    zoh = evaluate(own, solver="constant", mode="zoh", duration=1.0, progress=False)
    assert zoh.mode == "zoh" and zoh.to_dict()["mode"] == "zoh"


def test_accepts_a_builtin_name() -> None:
    result = evaluate("rotations", solver="constant", duration=2.0, progress=False)
    assert result.source == "rotations"
    assert result.summary["n"] == len(load_scenarios("rotations")) == result.summary["converged"]


def test_progress_callable_and_bar(capsys: pytest.CaptureFixture[str]) -> None:
    calls: list[tuple[int, int]] = []
    evaluate(_cases(), solver="constant", duration=0.5, progress=lambda d, n: calls.append((d, n)))
    assert calls == [(1, 3), (2, 3), (3, 3)]
    evaluate(_cases(), solver="constant", duration=0.5, progress=False)
    evaluate(_cases(), solver="constant", duration=0.5)  # stderr is not a terminal here
    assert capsys.readouterr().err == ""
    evaluate(_cases(), solver="constant", duration=0.5, progress=True)
    err = capsys.readouterr().err
    assert "3/3" in err and err.endswith("\n")


@pytest.mark.parametrize(
    "kwargs, match",
    [
        ({"solver": "fast"}, "solver must be one of"),
        ({"mode": "analog"}, "mode must be one of"),
        ({"duration": 0.0}, "duration"),
        ({"duration": math.inf}, "duration"),
        ({"noise_pos": -1.0}, "noise_pos"),
        ({"noise_theta": math.nan}, "noise_theta"),
        ({"seed": -1}, "seed"),
        ({"seed": 1.5}, "seed"),
        ({"workers": -1}, "workers"),
        ({"config": {"T": 0.1}}, "config must be an MPCConfig"),
    ],
)
def test_invalid_arguments(kwargs: dict, match: str) -> None:
    with pytest.raises(ValueError, match=match):
        evaluate(_cases(), progress=False, **kwargs)


def test_invalid_scenarios() -> None:
    with pytest.raises(ValueError, match="at least one case"):
        evaluate([], progress=False)
    with pytest.raises(ValueError, match="unique"):
        evaluate([_cases()[0], _cases()[0]], progress=False)
    with pytest.raises(ValueError, match=r"scenarios\[0\] must be a Scenario"):
        evaluate([{"name": "a"}], progress=False)  # type: ignore[list-item]
    with pytest.raises(ValueError, match="cannot read scenario file"):
        evaluate("no/such/file.json", progress=False)


def test_parallel_without_fork(monkeypatch: pytest.MonkeyPatch) -> None:
    # What a multi-threaded caller (the app) gets: workers that import the package afresh.
    import importlib

    # The package re-exports the function `evaluate`, which shadows the module attribute.
    ev = importlib.import_module("polarmpc_core.evaluate")

    monkeypatch.setattr(ev, "_start_method", lambda: "spawn")
    kwargs = dict(solver="constant", duration=2.0, noise_pos=0.002, seed=11, progress=False)
    assert _without_timing(evaluate(_cases(), workers=2, **kwargs)) == _without_timing(evaluate(_cases(), **kwargs))
