"""Convergence-region maps: shape, axes, exactness against simulate, files, colours, CLI."""

from __future__ import annotations

import json
import math
import threading
from pathlib import Path

import numpy as np
import pytest

from polarmpc_core import MPCConfig, compute_metrics, simulate
from polarmpc_core.cli import main
from polarmpc_core.evaluate import build_controller
from polarmpc_core.maps import ConvergenceMap, MapCancelled, convergence_map, load_map, map_to_rgb
from polarmpc_core.metrics import CONV_RHO, CONV_THETA

TARGET = (0.2, -0.1, 0.7)


def _reference(m: ConvergenceMap, cfg: MPCConfig, atol: float = 1e-12) -> np.ndarray:
    """t_conv of every cell from simulate() + compute_metrics() over the full duration; also
    checks that the map's final poses are simulate's (to rounding: numpy against math)."""
    out = np.full(m.t_conv.shape, np.nan)
    final = np.full(m.final_pose.shape, np.nan)
    for i, y in enumerate(m.y):
        for j, x in enumerate(m.x):
            traj = simulate(build_controller(m.solver, cfg), (x, y, m.heading), m.target, duration=m.duration,
                            mode=m.mode)
            t = compute_metrics(traj).t_conv
            out[i, j] = np.nan if t is None else t
            final[i, j] = traj.poses[-1]
    np.testing.assert_allclose(m.final_pose, final, rtol=0.0, atol=atol)
    return out


def test_tiny_map_shape_axes_and_lower_bound() -> None:
    m = convergence_map(TARGET, 1.2, 4, 2.0, "constant", duration=15.0, workers=1)
    assert m.t_conv.shape == m.lower_bound.shape == (4, 4) and m.x.shape == m.y.shape == (4,)
    # cell centres tiling [t - e, t + e]
    assert m.x == pytest.approx(TARGET[0] + np.array([-0.9, -0.3, 0.3, 0.9]))
    assert m.y == pytest.approx(TARGET[1] + np.array([-0.9, -0.3, 0.3, 0.9]))
    assert m.bounds == pytest.approx((TARGET[0] - 1.2, TARGET[0] + 1.2, TARGET[1] - 1.2, TARGET[1] + 1.2))
    assert m.converged.all() and m.summary()["converged"] == 16
    cfg = MPCConfig()
    for i, y in enumerate(m.y):
        for j, x in enumerate(m.x):
            rho0 = math.hypot(x - TARGET[0], y - TARGET[1])
            dth = abs(math.remainder(2.0 - TARGET[2], 2 * math.pi))
            assert m.lower_bound[i, j] == pytest.approx(max(rho0 / cfg.v_max, dth / cfg.w_max))
            # reaching the convergence region takes at least this long, whatever the controller
            reach = max((rho0 - CONV_RHO) / cfg.v_max, (dth - CONV_THETA) / cfg.w_max)
            assert np.isfinite(m.t_conv[i, j]) and m.t_conv[i, j] >= reach
            assert m.t_conv[i, j] >= m.lower_bound[i, j]  # holds here by a wide margin
            assert m.t_conv[i, j] == pytest.approx(round(m.t_conv[i, j] / cfg.T) * cfg.T)


@pytest.mark.parametrize(
    "cfg",
    [MPCConfig(), MPCConfig(mode="zoh"), MPCConfig(switch_hysteresis=0.4, rho_rot=0.008, rho_stop=0.006),
     MPCConfig(rho_stop=0.03, rho_rot=0.03, theta_stop=0.05)],
    ids=["continuous", "zoh", "hysteresis", "stops-outside-region"],
)
def test_map_equals_simulate_cell_by_cell(cfg: MPCConfig) -> None:
    # Lock-step vectorised integration + early stop give exactly simulate()'s t_conv. The
    # odd grid puts one cell on the target itself (t_conv = 0).
    m = convergence_map(TARGET, 1.0, 3, 0.7, "constant", cfg, duration=12.0, workers=1)
    ref = _reference(m, cfg)
    np.testing.assert_array_equal(m.t_conv, ref)
    assert m.t_conv[1, 1] == 0.0 and math.isnan(m.ratio[1, 1])
    # rotate-in-place / stop thresholds beyond 1 cm stop the robot outside the convergence
    # region (the rotate mode stops on the heading alone): not converged
    assert np.isnan(m.t_conv).sum() == (8 if max(cfg.rho_stop, cfg.rho_rot) > CONV_RHO else 0)
    # without the early stop, the same times, more steps
    full = convergence_map(TARGET, 1.0, 3, 0.7, "constant", cfg, duration=12.0, workers=1, early_stop=None)
    np.testing.assert_array_equal(full.t_conv, ref)
    assert full.steps == 9 * 120 > m.steps


def test_not_converged_cells_are_nan_and_files_round_trip(tmp_path: Path) -> None:
    m = convergence_map((0.0, 0.0, 0.0), 1.5, 5, math.pi / 2, "constant", duration=2.0, workers=1)
    assert np.isnan(m.t_conv).any() and np.isfinite(m.t_conv).any()
    np.testing.assert_array_equal(m.t_conv, _reference(m, MPCConfig()))
    for name in ("m.npz", "m.json"):
        m.save(tmp_path / name)
        back = load_map(tmp_path / name)
        for attr in ("x", "y", "t_conv", "lower_bound", "final_pose"):
            np.testing.assert_array_equal(getattr(back, attr), getattr(m, attr))
        assert back.meta() == m.meta()
    doc = json.loads((tmp_path / "m.json").read_text())
    assert doc["format"] == "polarmpc-convergence-map" and None in sum(doc["t_conv"], [])
    with pytest.raises(ValueError, match=r"\.npz or \.json"):
        m.save(tmp_path / "m.csv")
    (tmp_path / "bad.json").write_text('{"x": []}')
    with pytest.raises(ValueError, match="not a polarmpc convergence map"):
        load_map(tmp_path / "bad.json")
    with pytest.raises(ValueError, match="cannot read"):
        load_map(tmp_path / "missing.npz")


def test_workers_give_the_same_map_and_progress_is_monotonic() -> None:
    seen: list[tuple[int, int]] = []
    kw = dict(duration=10.0, progress=lambda d, n: seen.append((d, n)))
    serial = convergence_map(TARGET, 1.0, 4, -1.0, "constant", workers=1, **kw)
    assert [d for d, _ in seen] == sorted(d for d, _ in seen) and seen[-1] == (16, 16)
    seen.clear()
    par = convergence_map(TARGET, 1.0, 4, -1.0, "constant", workers=2, chunks=4, **kw)
    np.testing.assert_array_equal(par.t_conv, serial.t_conv)
    assert par.steps == serial.steps and par.workers == 2
    assert [d for d, _ in seen] == sorted(d for d, _ in seen) and seen[-1] == (16, 16)


def test_cancel() -> None:
    ev = threading.Event()
    ev.set()
    with pytest.raises(MapCancelled):
        convergence_map(TARGET, 1.0, 3, 0.0, "constant", workers=1, cancel=ev)


@pytest.mark.parametrize(
    "kwargs, message",
    [
        ({"extent": 0.0}, "extent"),
        ({"resolution": 0}, "resolution"),
        ({"resolution": 2.5}, "resolution"),
        ({"heading": math.nan}, "heading"),
        ({"solver": "fast"}, "solver must be one of"),
        ({"duration": -1.0}, "duration"),
        ({"mode": "analog"}, "mode"),
        ({"early_stop": -1.0}, "early_stop"),
        ({"workers": -1}, "workers"),
        ({"target": (0.0, 0.0)}, "target"),
    ],
)
def test_invalid_arguments(kwargs: dict, message: str) -> None:
    args = {"target": TARGET, "extent": 1.0, "resolution": 2, "heading": 0.0, "solver": "constant", "workers": 1}
    args.update(kwargs)
    with pytest.raises(ValueError, match=message):
        convergence_map(**args)


def test_map_to_rgb() -> None:
    t = np.array([[1.0, 2.0], [np.nan, 3.0]])  # row 0 is the smallest y
    img = map_to_rgb(t)
    assert img.dtype == np.uint8 and img.shape == (2, 2, 3)
    # origin "upper": the image's first row is the largest y (t's last row)
    assert tuple(img[0, 0]) == (128, 128, 128)
    assert tuple(img[1, 0]) == (68, 1, 84) and tuple(img[0, 1]) == (253, 231, 37)  # viridis ends
    low = map_to_rgb(t, origin="lower", alpha=True, nan_rgb=(255, 0, 0))
    assert low.shape == (2, 2, 4) and tuple(low[1, 0]) == (255, 0, 0, 0) and low[0, 0, 3] == 255
    assert np.array_equal(map_to_rgb(t, 0.0, 10.0)[1, 0], map_to_rgb(np.array([[1.0]]), 0.0, 10.0)[0, 0])
    with pytest.raises(ValueError):
        map_to_rgb(np.zeros(3))


def test_png(tmp_path: Path) -> None:
    pytest.importorskip("matplotlib")
    m = convergence_map(TARGET, 1.0, 3, 0.0, "constant", duration=2.0, workers=1)
    m.save_png(tmp_path / "m.png")
    assert (tmp_path / "m.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def test_nmpc_map_equals_simulate() -> None:
    pytest.importorskip("casadi")
    m = convergence_map((0.0, 0.0, 0.0), 0.5, 2, 0.3, "nmpc", duration=4.0, workers=1)
    assert m.steps == 4 * 40  # no stop mode: every cell runs the whole duration
    np.testing.assert_array_equal(m.t_conv, _reference(m, MPCConfig()))


@pytest.mark.slow
def test_exact_map_equals_simulate() -> None:
    m = convergence_map(TARGET, 1.0, 2, 2.0, "exact", duration=10.0, workers=1)
    assert m.converged.all() and m.solves > 0
    # SLSQP inside the current exact solver turns rounding differences into ~1e-11 of gain
    np.testing.assert_array_equal(m.t_conv, _reference(m, MPCConfig(), atol=1e-8))


@pytest.mark.parametrize("hysteresis", [0.0, 0.3])
def test_batch_sample_equals_simulate_advance(hysteresis: float) -> None:
    # One sample of the vectorised integrator against simulate's own, on states where the
    # forward/backward case flips inside the sample (|alpha_A| near pi/2) and in every mode.
    from polarmpc_core.controllers import Command, ConstantGain
    from polarmpc_core.maps import _HELD, _LAW, _ROTATE, _Batch
    from polarmpc_core.polar import _polar
    from polarmpc_core.simulate import advance_interval as _advance

    cfg = MPCConfig(switch_hysteresis=hysteresis)
    ctrl = ConstantGain(cfg)
    rng = np.random.default_rng(3)
    target = (0.3, -0.2, 0.9)
    n = 200
    P, kinds, cases, K, U, expected = [], [], [], [], [], []
    for k in range(n):
        rho = rng.uniform(0.02, 0.5)
        bearing = rng.uniform(-np.pi, np.pi)
        p = (target[0] + rho * math.cos(bearing), target[1] + rho * math.sin(bearing), 0.0)
        # heading such that alpha_A is pi/2 + small offset: the case flips within the sample
        heading = bearing + np.pi - (np.pi / 2 + rng.uniform(-0.3, 0.3)) * rng.choice([-1, 1])
        p = (p[0], p[1], heading + 2 * np.pi * rng.integers(-2, 3))
        kind = [_LAW, _LAW, _ROTATE, _HELD][k % 4]
        case = int(rng.choice([-1, 1])) if kind != _LAW else _polar(*p, *target, None, None, 0.0)[4]
        # any gains (also destabilising ones, which drive alpha across pi/2 within the sample)
        gains = np.array([rng.uniform(0.5, 4.0), rng.uniform(-10.0, 10.0), rng.uniform(-5.0, 5.0)])
        v, w = rng.uniform(-0.5, 0.5), rng.uniform(-5.0, 5.0)
        mode = {_LAW: "mpc", _ROTATE: "rotate", _HELD: "mpc"}[kind]
        cmd = Command(v, w, gains, case, mode, "test")
        sim_mode = "zoh" if kind == _HELD else "continuous"
        expected.append(_advance(ctrl, p, target, cmd, (0.0, 0.0, 0.0), sim_mode, cfg.substeps, cfg.T / cfg.substeps))
        P.append(p), kinds.append(kind), cases.append(case), K.append(gains), U.append((v, w))
    got = _Batch(cfg, target).advance(np.array(P), np.array(kinds), np.array(cases), np.array(K), np.array(U))
    np.testing.assert_allclose(got, np.array(expected), rtol=0.0, atol=1e-12)


# -- CLI -----------------------------------------------------------------------------------
def test_cli_map_writes_files(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    out = tmp_path / "m.json"
    code = main(["map", "--target", "0", "0", "0", "--extent", "1", "--resolution", "3", "--heading", "0.5",
                 "--solver", "constant", "--duration", "8", "--workers", "1", "--out", str(out), "--no-png"])
    text, err = capsys.readouterr()
    assert code == 0 and err == "" and "converged 9/9 cells" in text
    back = load_map(out)
    assert back.resolution == 3 and back.heading == 0.5 and back.solver == "constant"
    assert not (tmp_path / "m.png").exists()
    code = main(["map", "--resolution", "2", "--solver", "constant", "--duration", "3", "--workers", "1",
                 "--vmax", "0.3", "--json"])
    doc = json.loads(capsys.readouterr()[0])
    assert code == 0 and doc["config"]["v_max"] == 0.3 and doc["summary"]["cells"] == 4


@pytest.mark.parametrize(
    "extra, part",
    [
        (["--resolution", "0"], "--resolution"),
        (["--resolution", "x"], "--resolution"),
        (["--extent", "0"], "extent"),
        (["--extent", "nan"], "--extent"),
        (["--heading", "inf"], "--heading"),
        (["--target", "1", "2"], "--target"),
        (["--duration", "0"], "duration"),
        (["--workers", "-1"], "--workers"),
        (["--solver", "fast"], "--solver"),
        (["--out", "map.txt"], "--out must end in"),
        (["--out", "/nonexistent-dir/m.npz"], "does not exist"),
        (["--vmax", "-1"], "v_max"),
    ],
)
def test_cli_map_bad_input_exits_2_with_one_line(extra: list[str], part: str,
                                                  capsys: pytest.CaptureFixture[str]) -> None:
    code = main(["map", "--resolution", "2", "--solver", "constant", "--workers", "1", *extra])
    out, err = capsys.readouterr()
    assert code == 2 and out == ""
    assert err.startswith("polarmpc: error: ") and err.count("\n") == 1 and part in err


def test_cli_map_without_matplotlib(tmp_path: Path, capsys: pytest.CaptureFixture[str],
                                    monkeypatch: pytest.MonkeyPatch) -> None:
    import sys

    monkeypatch.setitem(sys.modules, "matplotlib", None)  # makes `import matplotlib` fail
    base = ["map", "--resolution", "2", "--solver", "constant", "--duration", "2", "--workers", "1"]
    assert main([*base, "--out", str(tmp_path / "m.npz")]) == 0
    out, err = capsys.readouterr()
    assert "no PNG: matplotlib is not installed" in out and err == ""
    assert (tmp_path / "m.npz").exists() and not (tmp_path / "m.png").exists()
    assert main([*base, "--out", str(tmp_path / "only.png")]) == 2
    out, err = capsys.readouterr()
    assert out == "" and err.count("\n") == 1 and "matplotlib" in err
