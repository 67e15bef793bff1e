"""Fuzzing of every input surface, bounded in count and time.

Surfaces: the CLI arguments (``polarmpc_core.cli.main`` in-process, a few via the
installed ``polarmpc`` executable), scenario files, configuration files (``--config``,
``MPCConfig.from_json``), and the app's presets and ``--config`` (``app/presets.py``,
``python -m app --config``). Inputs: malformed JSON, wrong types, missing and extra
fields, NaN/inf spelled as strings and as JSON literals, huge integers, files above the
16 MiB cap, and deep nesting (100000 nested lists).

Pass criteria: the CLI returns 2 with exactly one line ``polarmpc: error: ...`` on stderr
(never a traceback); the library raises ``ValueError`` (never RecursionError, TypeError,
OverflowError ...); nothing hangs (every loop has a case count and a time budget).

Expensive valid runs are bounded: inside the in-process CLI fuzz, ``simulate``,
``evaluate`` and ``convergence_map`` are wrapped so that a *valid* duration is cut to
0.3 s, the worker count to 1 and the map resolution to 2 (invalid values pass through
unchanged, so the validation under test is the real one).

``POLARMPC_FUZZ_CASES`` (default 400) sets the number of random CLI argument vectors;
``POLARMPC_FUZZ_SECONDS`` (default 8) the time budget of each random loop.
"""

from __future__ import annotations

import json
import math
import os
import random
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

import pytest

import polarmpc_core.cli as cli
from polarmpc_core import MPCConfig
from polarmpc_core.scenarios import MAX_FILE_BYTES, load_scenarios, parse_scenarios

REPO = Path(__file__).resolve().parent.parent
CASES = int(os.environ.get("POLARMPC_FUZZ_CASES", "400"))
SECONDS = float(os.environ.get("POLARMPC_FUZZ_SECONDS", "8"))
DEEP = "[" * 100_000 + "]" * 100_000
DEEP_OBJ = '{"a":' * 50_000 + "1" + "}" * 50_000

#: Counts of fuzz cases actually run, printed at the end of the module (-s shows it).
COUNTS: dict[str, int] = {}


def _count(name: str, n: int = 1) -> None:
    COUNTS[name] = COUNTS.get(name, 0) + n


@pytest.fixture(scope="module", autouse=True)
def _report():
    yield
    print("\nfuzz cases:", ", ".join(f"{k} {v}" for k, v in sorted(COUNTS.items())),
          f"(total {sum(COUNTS.values())})")


# -- helpers -------------------------------------------------------------------------------
@pytest.fixture
def bounded_cli(monkeypatch: pytest.MonkeyPatch, tmp_path: Path):
    """The in-process CLI with valid runs cut short (see the module docstring)."""
    monkeypatch.chdir(tmp_path)
    real_sim, real_eval, real_map = cli.simulate, cli.evaluate, cli.convergence_map

    def short(d: Any, cap: float) -> Any:
        return min(d, cap) if isinstance(d, float) and math.isfinite(d) and 0 < d <= 1e5 else d

    def sim(*a: Any, duration: Any = 30.0, **k: Any):
        return real_sim(*a, duration=short(duration, 0.3), **k)

    def ev(*a: Any, duration: Any = 30.0, workers: Any = 1, **k: Any):
        w = 1 if isinstance(workers, int) and 0 <= workers <= 1024 else workers
        return real_eval(*a, duration=short(duration, 0.3), workers=w, **k)

    def mp(target, extent, resolution, heading, solver, cfg, *, duration, workers, **k):
        r = min(resolution, 2) if isinstance(resolution, int) and resolution >= 1 else resolution
        return real_map(target, extent, r, heading, solver, cfg, duration=short(duration, 0.3), workers=1, **k)

    monkeypatch.setattr(cli, "simulate", sim)
    monkeypatch.setattr(cli, "evaluate", ev)
    monkeypatch.setattr(cli, "convergence_map", mp)
    return tmp_path


def _run_cli(argv: list[str], capsys: pytest.CaptureFixture[str]) -> tuple[int, str, str]:
    try:
        rc = cli.main(argv)
    except BaseException as exc:  # noqa: BLE001 - anything escaping main() is the bug
        out, err = capsys.readouterr()
        raise AssertionError(f"cli.main({argv!r}) raised {type(exc).__name__}: {exc}") from exc
    out, err = capsys.readouterr()
    return rc, out, err


def _assert_usage_error(argv: list[str], rc: int, err: str) -> None:
    lines = err.strip().splitlines()
    assert rc == 2, (argv, rc, err)
    assert len(lines) == 1 and lines[0].startswith("polarmpc: error: "), (argv, err)
    assert "Traceback" not in err


def _assert_ok_or_usage_error(argv: list[str], rc: int, err: str) -> None:
    assert "Traceback" not in err, (argv, err)
    if rc != 0:
        _assert_usage_error(argv, rc, err)


# -- CLI arguments -----------------------------------------------------------------------------
_NUMBERS = ["0", "1", "-1", "0.1", "-0.5", "1e-3", "-1e-3", "nan", "NaN", "-nan", "inf", "-inf", "Infinity",
            "1e300", "-1e300", "1e309", "99999999999999999999999999999", "0x10", "1_000", "", " ", "abc",
            "١", "½", "--", "-", "1e", ".", "3.", "-.5", "\x00", "1" * 5000]
_FLAGS = ["--start", "--target", "--T", "--N", "--Q", "--R", "--vmax", "--wmax", "--mode", "--duration",
          "--noise-pos", "--noise-theta", "--seed", "--config", "--json", "--solver", "--csv", "--workers",
          "--extent", "--resolution", "--heading", "--early-stop", "--out", "--no-png", "--bogus", "-x", "--"]
_WORDS = ["simulate", "evaluate", "map", "ring64", "sequence3", "near_target", "missing.json", "exact", "qp",
          "constant", "reference", "nmpc", "zoh", "continuous", "bad.json", "deep.json", "nan.json", "out.csv",
          "m.npz", "m.json", "m.png", "m.txt", "nodir/x.csv", "huge.json", "cases.json"]


def _write_files(d: Path) -> None:
    (d / "bad.json").write_text("{not json")
    (d / "deep.json").write_text(DEEP)
    (d / "nan.json").write_text('{"T": NaN, "cases": [{"start": [NaN, 0, 0], "targets": [[0, 0, 0]]}]}')
    (d / "cases.json").write_text(json.dumps({"cases": [{"name": "a", "start": [0.3, 0.1, 0], "targets": [[0, 0, 0]]}]}))


def _random_argv(rng: random.Random) -> list[str]:
    argv: list[str] = [rng.choice(["simulate", "evaluate", "map", "simulate", rng.choice(_WORDS + _NUMBERS)])]
    if argv[0] == "evaluate" and rng.random() < 0.8:
        argv.append(rng.choice(["ring64", "cases.json", "nan.json", "deep.json", "bad.json", "missing.json",
                                "sequence3", rng.choice(_NUMBERS)]))
    if argv[0] == "simulate" and rng.random() < 0.7:
        argv += ["--start", *(rng.choice(_NUMBERS[:8]) for _ in range(3)),
                 "--target", *(rng.choice(_NUMBERS[:8]) for _ in range(3))]
    for _ in range(rng.randint(0, 6)):
        flag = rng.choice(_FLAGS)
        argv.append(flag)
        for _ in range(rng.choice([0, 1, 1, 1, 2, 3, 3])):
            argv.append(rng.choice(_NUMBERS + _WORDS))
    if rng.random() < 0.3:
        rng.shuffle(argv)
    return argv


def test_cli_random_arguments_never_traceback(bounded_cli: Path, capsys: pytest.CaptureFixture[str]) -> None:
    _write_files(bounded_cli)
    rng = random.Random(20261212)
    deadline = time.monotonic() + SECONDS
    outcomes = {0: 0, 2: 0}
    n = 0
    while n < CASES and time.monotonic() < deadline:
        argv = _random_argv(rng)
        rc, _, err = _run_cli(argv, capsys)
        _assert_ok_or_usage_error(argv, rc, err)
        outcomes[rc] = outcomes.get(rc, 0) + 1
        n += 1
    _count("cli-random", n)
    assert n >= min(CASES, 50), f"only {n} cases in {SECONDS} s"
    assert outcomes[2] > 0


_BAD_ARGVS = [
    [], ["bogus"], ["simulate"], ["simulate", "--start", "0", "0"], ["simulate", "--start", "0", "0", "0"],
    ["simulate", "--start", "nan", "0", "0", "--target", "0", "0", "0"],
    ["simulate", "--start", "1e300", "0", "0", "--target", "0", "0", "0"],
    ["simulate", "--start", "0", "0", "0", "--target", "inf", "0", "0"],
    ["simulate", "--start", "1", "0", "0", "--target", "0", "0", "0", "--T", "0"],
    ["simulate", "--start", "1", "0", "0", "--target", "0", "0", "0", "--T", "-inf"],
    ["simulate", "--start", "1", "0", "0", "--target", "0", "0", "0", "--N", "0"],
    ["simulate", "--start", "1", "0", "0", "--target", "0", "0", "0", "--N", "9" * 5000],
    ["simulate", "--start", "1", "0", "0", "--target", "0", "0", "0", "--N", "1.5"],
    ["simulate", "--start", "1", "0", "0", "--target", "0", "0", "0", "--Q", "1", "nan", "1"],
    ["simulate", "--start", "1", "0", "0", "--target", "0", "0", "0", "--R", "0", "0"],
    ["simulate", "--start", "1", "0", "0", "--target", "0", "0", "0", "--vmax", "1e300"],
    ["simulate", "--start", "1", "0", "0", "--target", "0", "0", "0", "--duration", "1e300"],
    ["simulate", "--start", "1", "0", "0", "--target", "0", "0", "0", "--duration", "0"],
    ["simulate", "--start", "1", "0", "0", "--target", "0", "0", "0", "--noise-pos", "-1"],
    ["simulate", "--start", "1", "0", "0", "--target", "0", "0", "0", "--seed", "-1"],
    ["simulate", "--start", "1", "0", "0", "--target", "0", "0", "0", "--seed", "1" * 30],
    ["simulate", "--start", "1", "0", "0", "--target", "0", "0", "0", "--mode", "ZOH"],
    ["simulate", "--start", "1", "0", "0", "--target", "0", "0", "0", "--solver", "rm -rf /"],
    ["simulate", "--start", "1", "0", "0", "--target", "0", "0", "0", "--config", "deep.json"],
    ["simulate", "--start", "1", "0", "0", "--target", "0", "0", "0", "--config", "huge.json"],
    ["simulate", "--start", "1", "0", "0", "--target", "0", "0", "0", "--config", "bigint.json"],
    ["simulate", "--start", "1", "0", "0", "--target", "0", "0", "0", "--config", "."],
    ["simulate", "--start", "1", "0", "0", "--target", "0", "0", "0", "--csv", "nodir/x.csv"],
    ["evaluate", "deep.json"], ["evaluate", "huge.json"], ["evaluate", "bad.json"], ["evaluate", "nan.json"],
    ["evaluate", "missing.json"], ["evaluate", "notaset"], ["evaluate", "ring64", "--workers", "-1"],
    ["evaluate", "ring64", "--workers", "100000"], ["evaluate", "bigint.json"],
    ["map", "--resolution", "0"], ["map", "--resolution", "100000"], ["map", "--extent", "nan"],
    ["map", "--out", "m.txt"], ["map", "--out", "nodir/m.npz"], ["map", "--target", "0", "0"],
]


def test_cli_known_bad_arguments_exit_2_with_one_line(bounded_cli: Path, capsys: pytest.CaptureFixture[str]) -> None:
    _write_files(bounded_cli)
    with open(bounded_cli / "huge.json", "wb") as fh:  # sparse: above the cap without writing 16 MiB
        fh.truncate(MAX_FILE_BYTES + 1)
    (bounded_cli / "bigint.json").write_text('{"T": ' + "9" * 400 + ', "cases": [{"start": [' + "9" * 400
                                             + ', 0, 0], "targets": [[0, 0, 0]]}]}')
    for argv in _BAD_ARGVS:
        rc, _, err = _run_cli(argv, capsys)
        _assert_usage_error(argv, rc, err)
    _count("cli-known-bad", len(_BAD_ARGVS))


def test_cli_subprocess_errors_are_one_line(tmp_path: Path) -> None:
    exe = Path(sys.executable).parent / "polarmpc"
    cmd = [str(exe)] if exe.exists() else [sys.executable, "-m", "polarmpc_core.cli"]
    (tmp_path / "deep.json").write_text(DEEP)
    cases = [
        ["simulate", "--start", "nan", "0", "0", "--target", "0", "0", "0"],
        ["evaluate", str(tmp_path / "deep.json")],
        ["simulate", "--start", "1", "0", "0", "--target", "0", "0", "0", "--config", str(tmp_path / "deep.json")],
        ["map", "--resolution", "-3"],
        ["frobnicate"],
    ]
    for argv in cases:
        proc = subprocess.run(cmd + argv, capture_output=True, text=True, timeout=60, cwd=tmp_path)
        lines = proc.stderr.strip().splitlines()
        assert proc.returncode == 2, (argv, proc.stderr)
        assert len(lines) == 1 and lines[0].startswith("polarmpc: error: "), (argv, proc.stderr)
    _count("cli-subprocess", len(cases))


# -- JSON documents ----------------------------------------------------------------------------
_SCALARS: list[Any] = [None, True, False, 0, 1, -1, 0.5, -1e300, 1e300, 10**400, "", "x", "nan", "NaN", "inf",
                       "-Infinity", "1e999", "0.1", [], {}]


def _random_json(rng: random.Random, depth: int = 0) -> Any:
    r = rng.random()
    if depth > 4 or r < 0.45:
        return rng.choice(_SCALARS + [rng.uniform(-5, 5)])
    if r < 0.75:
        return [_random_json(rng, depth + 1) for _ in range(rng.randint(0, 4))]
    keys = ["cases", "config", "name", "start", "targets", "T", "N", "Q", "R", "mode", "solver", "extra",
            "description", "default_gains", "v_max", "", "0"]
    return {rng.choice(keys): _random_json(rng, depth + 1) for _ in range(rng.randint(0, 4))}


def _mutate(text: str, rng: random.Random) -> str:
    chars = list(text)
    for _ in range(rng.randint(1, 4)):
        i = rng.randrange(len(chars) + 1)
        op = rng.random()
        piece = rng.choice(list('{}[],:"0-.eE ') + ["NaN", "Infinity", "-Infinity", "1e400", "null", "true",
                                                    "\\u0000", "9" * 400, '"x"'])
        if op < 0.4 and chars:
            del chars[min(i, len(chars) - 1)]
        elif op < 0.7:
            chars.insert(i, piece)
        elif chars:
            chars[min(i, len(chars) - 1)] = piece
    return "".join(chars)


def _valid_scenario_doc(rng: random.Random) -> dict[str, Any]:
    doc: dict[str, Any] = {"cases": [
        {"name": f"c{i}", "start": [rng.uniform(-2, 2), rng.uniform(-2, 2), rng.uniform(-3, 3)],
         "targets": [[rng.uniform(-2, 2), rng.uniform(-2, 2), rng.uniform(-3, 3)] for _ in range(rng.randint(1, 3))]}
        for i in range(rng.randint(1, 3))]}
    if rng.random() < 0.5:
        doc["config"] = {"T": 0.1, "N": 4, "Q": [1, 7, 7], "mode": "zoh"}
    return doc


def _doc_variants(rng: random.Random) -> list[Any]:
    """Structured corruptions of a valid scenario document: fields removed, added, retyped."""
    doc = _valid_scenario_doc(rng)
    out: list[Any] = [_random_json(rng)]
    bad = rng.choice(_SCALARS + [[1, 2], [[1, 2, 3]], {"x": 1}])
    case = doc["cases"][0]
    variant = rng.randrange(9)
    if variant == 0:
        case.pop(rng.choice(["start", "targets", "name"]))
    elif variant == 1:
        case[rng.choice(["start", "targets", "name", "extra"])] = bad
    elif variant == 2:
        doc[rng.choice(["cases", "config", "extra", "name", "description"])] = bad
    elif variant == 3:
        case["start"][rng.randrange(3)] = bad
    elif variant == 4:
        case["targets"][0][rng.randrange(3)] = bad
    elif variant == 5:
        doc["config"] = {rng.choice(["T", "N", "Q", "R", "mode", "eps", "k_max", "default_gains", "bogus"]): bad}
    elif variant == 6:
        doc["cases"].append(dict(case))  # duplicate name
    elif variant == 7:
        case["targets"] = [case["targets"][0]] * 1001
    out.append(doc)
    return out


def _check_scenarios(data: Any) -> None:
    try:
        parse_scenarios(data, "fuzz")
    except ValueError:
        pass


def test_scenario_documents_raise_value_error_only() -> None:
    rng = random.Random(7)
    deadline = time.monotonic() + SECONDS / 2
    n = 0
    while n < 3000 and time.monotonic() < deadline:
        for data in _doc_variants(rng):
            _check_scenarios(data)
            n += 1
    _count("scenario-docs", n)
    assert n >= 200


def test_mutated_json_files_raise_value_error_only(tmp_path: Path) -> None:
    """Byte-level mutations of valid scenario and config files, through the file loaders."""
    from app.presets import load_config_file

    rng = random.Random(11)
    deadline = time.monotonic() + SECONDS / 2
    path = tmp_path / "f.json"
    n = 0
    while n < 1500 and time.monotonic() < deadline:
        base = json.dumps(_valid_scenario_doc(rng)) if n % 2 else MPCConfig().to_json()
        text = _mutate(base, rng)
        path.write_text(text, encoding="utf-8")
        for loader in (load_scenarios, lambda p: MPCConfig.from_json(Path(p).read_text()), load_config_file):
            try:
                loader(path)
            except ValueError:
                pass
            n += 1
    _count("mutated-files", n)
    assert n >= 200


@pytest.mark.parametrize("text", [
    DEEP, DEEP_OBJ, "{", "", "null", "[]", '"str"', "1", '{"T": NaN}', '{"T": Infinity}', '{"T": -Infinity}',
    '{"T": "NaN"}', '{"T": "inf"}', '{"T": 1e400}', '{"T": ' + "9" * 400 + "}", '{"N": ' + "9" * 5000 + "}",
    '{"N": 4.5}', '{"N": "4"}', '{"N": true}', '{"Q": [1, 7]}', '{"Q": [[1, 2, 3], [4, 5, 6], [7, 8, 9]]}',
    '{"Q": "diag"}', '{"Q": [1, "7", 7]}', '{"R": [0, 0]}', '{"mode": "ZOH"}', '{"mode": null}',
    '{"default_gains": [1, 0, 1]}', '{"k_max": 5}', '{"bogus": 1}', '{"T": 0.1, "T": "x"}', '\ufeff{"T": 0.1}',
    '{"Q": ' + "[" * 5000 + "1" + "]" * 5000 + "}",
])
def test_config_text_raises_value_error(text: str, tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    with pytest.raises(ValueError):
        MPCConfig.from_json(text)
    path = tmp_path / "c.json"
    path.write_text(text, encoding="utf-8")
    rc, _, err = _run_cli(["simulate", "--start", "1", "0", "0", "--target", "0", "0", "0", "--duration", "0.2",
                           "--solver", "constant", "--config", str(path)], capsys)
    _assert_usage_error([str(path)], rc, err)
    _count("config-texts", 2)


@pytest.mark.parametrize("text", [
    DEEP, DEEP_OBJ, "{", '{"cases": NaN}', '{"cases": [{"start": [NaN, 0, 0], "targets": [[0, 0, 0]]}]}',
    '{"cases": [{"start": ["nan", 0, 0], "targets": [[0, 0, 0]]}]}',
    '{"cases": [{"start": [0, 0, 0], "targets": [[Infinity, 0, 0]]}]}',
    '{"cases": [{"start": [1e400, 0, 0], "targets": [[0, 0, 0]]}]}',
    '{"cases": [{"start": [' + "9" * 400 + ', 0, 0], "targets": [[0, 0, 0]]}]}',
    '{"cases": []}', '{"cases": {}}', '{"cases": [1]}', '{"cases": [{"start": [0, 0, 0]}]}',
    '{"cases": [{"targets": [[0, 0, 0]]}]}', '{"cases": [{"start": [0, 0], "targets": [[0, 0, 0]]}]}',
    '{"cases": [{"start": [0, 0, 0], "targets": []}]}', '{"cases": [{"start": [0, 0, 0], "targets": [0, 0, 0]}]}',
    '{"cases": [{"start": [true, 0, 0], "targets": [[0, 0, 0]]}]}',
    '{"cases": [{"name": 5, "start": [0, 0, 0], "targets": [[0, 0, 0]]}]}',
    '{"cases": [{"start": [0, 0, 0], "targets": [[0, 0, 0]], "extra": 1}]}', '{"extra": 1, "cases": []}',
    '{"config": {"T": -1}, "cases": [{"start": [0, 0, 0], "targets": [[0, 0, 0]]}]}',
    '{"config": [], "cases": [{"start": [0, 0, 0], "targets": [[0, 0, 0]]}]}',
    '{"cases": [{"start": ' + "[" * 100000 + "]" * 100000 + ', "targets": [[0, 0, 0]]}]}',
])
def test_scenario_files_raise_value_error(text: str, tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    path = tmp_path / "s.json"
    path.write_text(text, encoding="utf-8")
    with pytest.raises(ValueError):
        load_scenarios(path)
    rc, _, err = _run_cli(["evaluate", str(path), "--solver", "constant", "--duration", "0.2"], capsys)
    _assert_usage_error([text[:40]], rc, err)
    _count("scenario-files", 2)


def test_huge_files_are_refused_before_reading(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    huge = tmp_path / "huge.json"
    with open(huge, "wb") as fh:
        fh.write(b'{"cases": [')
        fh.truncate(MAX_FILE_BYTES + 1)  # sparse file: no 16 MiB write
    t0 = time.perf_counter()
    with pytest.raises(ValueError, match="larger than 16 MiB"):
        load_scenarios(huge)
    rc, _, err = _run_cli(["evaluate", str(huge)], capsys)
    _assert_usage_error(["huge"], rc, err)
    rc, _, err = _run_cli(["simulate", "--start", "1", "0", "0", "--target", "0", "0", "0", "--config", str(huge)], capsys)
    _assert_usage_error(["huge config"], rc, err)
    assert time.perf_counter() - t0 < 5.0
    _count("huge-files", 3)


# -- app presets and --config ---------------------------------------------------------------
_PRESET_TEXTS = [
    "{", "[]", "null", '{"config": {"T": NaN}}', '{"config": {"T": "nan"}}', '{"config": {"N": 50}}',
    '{"config": {"Q": [[1, 1, 0], [1, 1, 0], [0, 0, 1]]}}', '{"config": {}, "solver": "nmpc"}',
    '{"config": {}, "solver": 5}', '{"config": {}, "name": ""}', '{"config": {}, "name": 5}',
    '{"config": {}, "extra": 1}', '{"config": {"bogus": 1}}', '{"T": Infinity}', '{"config": {"T": 1e400}}',
    '{"config": {"N": ' + "9" * 400 + "}}", '{"config": {"k_max": 2}}', '{"config": {"v_max": 50}}',
]


@pytest.mark.parametrize("text", _PRESET_TEXTS)
def test_app_presets_and_config_raise_value_error(text: str, tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    from app.presets import load_config_file, load_preset
    from app.server import main as app_main

    path = tmp_path / "p.json"
    path.write_text(text, encoding="utf-8")
    with pytest.raises(ValueError):
        load_preset(path)
    with pytest.raises(ValueError):
        load_config_file(path)
    assert app_main(["--config", str(path), "--port", "0"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("polarmpc app: error: "), err
    _count("app-presets", 3)


def test_app_main_survives_deep_and_huge_config(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    """``python -m app --config`` with 100000 nested lists or a > 16 MiB file: exit 2, one line."""
    from app.server import main as app_main

    deep = tmp_path / "deep.json"
    deep.write_text(DEEP)
    huge = tmp_path / "huge.json"
    with open(huge, "wb") as fh:
        fh.write(b'{"config": {')
        fh.truncate(MAX_FILE_BYTES + 1)
    for path in (deep, huge):
        t0 = time.perf_counter()
        assert app_main(["--config", str(path), "--port", "0"]) == 2
        err = capsys.readouterr().err.strip().splitlines()
        assert len(err) == 1 and err[0].startswith("polarmpc app: error: "), err
        assert time.perf_counter() - t0 < 5.0
    _count("app-config-deep-huge", 2)


def test_app_load_preset_deep_nesting_raises_value_error(tmp_path: Path) -> None:
    from app.presets import load_preset

    deep = tmp_path / "deep.json"
    deep.write_text(DEEP)
    with pytest.raises(ValueError):
        load_preset(deep)


def test_app_preset_directory_with_a_deep_file_still_loads(tmp_path: Path) -> None:
    from app.presets import load_presets

    (tmp_path / "a_deep.json").write_text(DEEP)
    (tmp_path / "b.json").write_text(json.dumps({"name": "ok", "config": {}}))
    assert [p.name for p in load_presets(tmp_path)] == ["ok"]
