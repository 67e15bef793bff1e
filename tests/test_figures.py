"""``polarmpc figures`` (polarmpc_core/figures.py): a quick subset, real files."""

from __future__ import annotations

import argparse
from pathlib import Path

import pytest

pytest.importorskip("matplotlib", reason="matplotlib is not installed (pip install 'polarmpc[figures]')")

from polarmpc_core.figures import FIGURES, add_figures_parser, cmd_figures, run_figures  # noqa: E402

PNG_MAGIC = b"\x89PNG\r\n\x1a\n"


def test_subset_writes_png_and_svg(tmp_path: Path) -> None:
    files = run_figures(tmp_path, names=["fig07_errors_start3", "fig12_sequence3"], solver="constant",
                        duration=3.0)
    assert {f.name for f in files} == {"fig07_errors_start3.png", "fig07_errors_start3.svg",
                                       "fig12_sequence3.png", "fig12_sequence3.svg"}
    for f in files:
        data = f.read_bytes()
        assert len(data) > 5000, f
        if f.suffix == ".png":
            assert data.startswith(PNG_MAGIC)
        else:
            assert b"<svg" in data[:2000] and data.rstrip().endswith(b"</svg>")
    # The axes carry what the paper's figures show.
    svg = (tmp_path / "fig07_errors_start3.svg").read_text()
    assert "Fig. 7" in svg and "ρ [m]" in svg


def test_parser_and_handler(tmp_path: Path) -> None:
    parser = argparse.ArgumentParser()
    sub = parser.add_subparsers(dest="command")
    add_figures_parser(sub)
    args = parser.parse_args(["figures", "--out", str(tmp_path), "--only", "fig09_gains_start3", "--solver",
                              "constant", "--duration", "2", "--format", "png", "--quiet"])
    assert cmd_figures(args) == 0
    assert [p.name for p in tmp_path.iterdir()] == ["fig09_gains_start3.png"]
    with pytest.raises(SystemExit):
        parser.parse_args(["figures", "--only", "fig99"])


def test_bad_arguments(tmp_path: Path) -> None:
    with pytest.raises(ValueError, match="unknown figure"):
        run_figures(tmp_path, names=["nope"])
    with pytest.raises(ValueError, match="format"):
        run_figures(tmp_path, names=["fig05_trajectories"], formats=["gif"])
    with pytest.raises(ValueError, match="duration"):
        run_figures(tmp_path, names=["fig05_trajectories"], duration=float("nan"))
    assert len(FIGURES) == 10
