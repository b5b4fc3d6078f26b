"""M8 hardening of the commands' own inputs and messages (items 8, 15, 16, 18 of the issue)."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from realdata import REDKITCHEN, load_rgbd, require
from typer.testing import CliRunner

from dinoreg_edge.cli import app
from dinoreg_edge.data.locations import MODELS_DIR


def _invoke(*args: str):
    return CliRunner().invoke(app, [str(a) for a in args])


def test_item8_pairs_out_naming_a_folder_is_refused_before_any_overlap(tmp_path: Path) -> None:
    scan = require(REDKITCHEN)
    result = _invoke("pairs", scan, "--out", tmp_path, "--frames", "0:20", "--every", "10")
    assert result.exit_code == 2 and "is a folder; expected a file path ending in .json" in result.stderr
    assert "Traceback" not in result.output


def test_item8_demo_figure_is_checked_before_the_pairs_are_computed(tmp_path: Path, monkeypatch) -> None:
    import dinoreg_edge.app.demo as demo

    def must_not_run(*_a, **_k):
        raise AssertionError("pairs were rendered before the bad --figure was refused")

    monkeypatch.setattr(demo, "synthetic_pairs", must_not_run)
    result = _invoke("demo", "--figure", tmp_path / "x.txt", "--count", "1")
    assert result.exit_code == 2 and "expected a .png file, got '.txt'" in result.stderr


def test_item15_demo_figure_naming_a_folder_is_refused(tmp_path: Path) -> None:
    """It used to write DIR.png and report DIR."""
    result = _invoke("demo", "--figure", tmp_path, "--count", "1")
    assert result.exit_code == 2 and "is a folder" in result.stderr
    assert not Path(f"{tmp_path}.png").exists()


def test_item18_a_failure_names_the_frame_it_came_from() -> None:
    from dinoreg_edge.runtime.pipeline import Registrar

    color, depth, K, _ = load_rgbd(require(REDKITCHEN), 0)
    registrar = Registrar(MODELS_DIR / "default-int8", threads=1)
    result = registrar.register_rgbd(color, depth, color, np.zeros_like(depth), K)
    assert result.status == "failed" and result.reason.startswith("source frame: depth: no valid pixel")
    result = registrar.register_rgbd(color, np.zeros_like(depth), color, depth, K)
    assert result.reason.startswith("reference frame: ")


@pytest.mark.parametrize("command", ["bench", "stress"])
def test_item8_json_out_naming_a_folder_is_refused_before_the_work(tmp_path: Path, command: str) -> None:
    pairs = tmp_path / "p.json"
    pairs.write_text("{}")
    extra = ["--baseline", "sift"] if command == "bench" else ["--bundle", MODELS_DIR / "default-int8"]
    result = _invoke(command, pairs, *extra, "--json-out", tmp_path)
    assert result.exit_code == 2 and "is a folder" in result.stderr
