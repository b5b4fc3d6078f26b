"""``dinoreg-edge bench <name>``: every benchmark a typer subcommand, the older forms routed to them, one JSON shape.

Runs through typer's ``CliRunner`` (the same click command the console script runs), as tests/test_cli.py does.
"""

from __future__ import annotations

import json
import os
import re
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import typer
from realdata import REDKITCHEN, require
from typer.testing import CliRunner

from dinoreg_edge.bench import scene_table
from dinoreg_edge.cli import app
from dinoreg_edge.cli.bench import BENCH_COMMANDS, routes_to_registration

BENCH = typer.main.get_command(app).commands["bench"]


def _invoke(*args: str):
    return CliRunner().invoke(app, [str(a) for a in args], env={"COLUMNS": "240"})


def _subcommands(group=BENCH, prefix: str = "") -> list[str]:
    """Every runnable bench subcommand, by its name under ``bench`` (``poses record`` included)."""
    names = []
    for name, cmd in group.commands.items():
        names += _subcommands(cmd, f"{prefix}{name} ") if hasattr(cmd, "commands") else [f"{prefix}{name}"]
    return names


def _one_pair(tmp_path: Path) -> Path:
    """A pairs file of one real redkitchen pair (frames 0 and 10), paths relative to the scan."""
    scan = require(REDKITCHEN)
    pi, pj = (np.loadtxt(scan / f"frame-{k:06d}.pose.txt") for k in (0, 10))

    def side(k: int) -> dict[str, str]:
        return {"color": f"frame-{k:06d}.color.jpg", "depth": f"frame-{k:06d}.depth.png"}

    doc = {
        "K": np.loadtxt(scan / "camera-intrinsics.txt").tolist(),
        "depth_scale": 1000.0,
        "pairs": [{"ref": side(0), "src": side(10), "T": (np.linalg.inv(pi) @ pj).tolist(), "bin": "3DMatch"}],
    }
    path = tmp_path / "pairs.json"
    path.write_text(json.dumps(doc))
    return path


def test_bench_help_lists_every_registered_subcommand_with_its_summary() -> None:
    assert sorted(BENCH.commands) == sorted(BENCH_COMMANDS)
    listed = _invoke("bench", "--help")
    assert listed.exit_code == 0, listed.output
    lines = listed.output.splitlines()
    for name, cmd in BENCH.commands.items():
        summary = (cmd.help or "").strip().splitlines()[0]
        assert summary, f"bench {name}: no help text"
        row = [line for line in lines if re.match(rf"\W*{re.escape(name)}\s", line)]
        assert len(row) == 1 and " ".join(summary.split()[:3]) in row[0], f"bench --help: no one-line help for {name}"


@pytest.mark.parametrize("name", _subcommands())
def test_every_bench_subcommand_has_help(name: str) -> None:
    result = _invoke("bench", *name.split(), "--help")
    assert result.exit_code == 0, result.output
    assert "Usage:" in result.output and "--help" in result.output


@pytest.mark.parametrize("form", [["registration"], []])
def test_a_bad_mode_is_one_line_and_exit_code_2(tmp_path: Path, form: list[str]) -> None:
    """Checked before any pair is read (the files need not exist), in the subcommand and in the older form."""
    result = _invoke("bench", *form, tmp_path / "p.json", "--bundle", tmp_path, "--refine", "fast")
    assert result.exit_code == 2, result.output
    assert result.stderr == "error: refine: expected one of icp, off, got 'fast'\n"


def test_older_form_routes_to_registration_and_writes_runs_for_one_run(tmp_path: Path) -> None:
    pairs = _one_pair(tmp_path)
    out = tmp_path / "b.json"
    result = _invoke("bench", pairs, "--root", REDKITCHEN, "--baseline", "sift", "--json-out", out)
    assert result.exit_code == 0, result.output
    assert "baseline:sift" in result.stdout and "RRE med reg" in result.stdout
    doc = json.loads(out.read_text())
    assert list(doc) == ["runs"]  # one run: the same shape as several
    (run,) = doc["runs"]
    assert run["method"] == "baseline:sift" and run["n"] == 1 and run["per_pair_csv"] == "b.csv"
    assert (tmp_path / "b.csv").is_file()
    # the subcommand's own form writes the same
    again = _invoke("bench", "registration", pairs, "--root", REDKITCHEN, "--baseline", "sift", "--json-out", out)
    assert again.exit_code == 0 and json.loads(out.read_text())["runs"][0]["n"] == 1


def test_a_bin_the_file_lacks_is_refused_before_any_pair_is_registered(tmp_path: Path, monkeypatch) -> None:
    from dinoreg_edge.bench import evaluate

    def registered(*args, **kwargs):
        raise AssertionError("a pair was registered before the bins were checked")

    monkeypatch.setattr(evaluate, "run_benchmark", registered)
    pairs = _one_pair(tmp_path)  # one pair, in bin 3DMatch
    result = _invoke(
        "bench", "registration", pairs, "--root", REDKITCHEN, "--baseline", "sift", "--bin", "3DMatch",
        "--bin", "3DLoMatch", "--json-out", tmp_path / "b.json",
    )  # fmt: skip
    assert result.exit_code == 2, result.output
    assert "no pair in bin '3DLoMatch'; the file's bins are: 3DMatch" in result.stderr
    assert "baseline:sift" not in result.stdout and not (tmp_path / "b.json").exists()


def test_which_first_arguments_route_to_registration(tmp_path: Path) -> None:
    (tmp_path / "pairs").write_text("{}")
    for first in ("p.json", "--bundle", str(tmp_path / "pairs")):
        assert routes_to_registration(first, BENCH.commands), first
    for first in ("acceptance", "registration", "poses", "--help", "acceptence"):
        assert not routes_to_registration(first, BENCH.commands), first
    typo = _invoke("bench", "acceptence")  # a mistyped subcommand is not taken for a pairs file
    assert typo.exit_code == 2 and "No such command" in typo.output


def _flat(path: Path, method: str, bin_: str, n: int, rr: float, fine: float) -> None:
    """A single-run result as `bench` wrote it before every file held ``{"runs": [...]}``."""
    pair_mean = {"RR": rr, "pass": fine, "RRE_median_registered": 1.0, "RTE_median_registered": 0.02}
    path.write_text(json.dumps({"method": method, "bin": bin_, "n": n, "RR": rr + 0.01, "pair_mean": pair_mean}))


def test_scene_table_reads_old_flat_files_and_new_runs_files(tmp_path: Path) -> None:
    run, base = tmp_path / "run", tmp_path / "baselines"
    (run / "eval").mkdir(parents=True)
    base.mkdir()
    (run / "fold.txt").write_text("redkitchen tum\n")
    new = {"method": "bundle:x refine=icp", "bin": "3DMatch", "n": 10, "pair_mean": {"RR": 0.9, "pass": 0.6}}
    (run / "eval" / "apc.json").write_text(
        json.dumps({"runs": [new, dict(new, method="bundle:x refine=off", pair_mean={"RR": 0.7, "pass": 0.3})]})
    )
    _flat(base / "apc.json", "baseline:fpfh_icp", "3DMatch", 10, 0.8, 0.5)
    (row,) = scene_table.scene_rows(run, base)
    assert (row["RR_icp"], row["RR_lgr"], row["fine_lgr"]) == (0.9, 0.7, 0.3)
    assert (row["RR_fpfh_icp"], row["fine_fpfh_icp"]) == (0.8, 0.5) and not row["seen"]
    out = tmp_path / "table.json"
    result = _invoke("bench", "scene-table", "--run", run, "--baselines", base, "--json-out", out)
    assert result.exit_code == 0, result.output
    assert json.loads(out.read_text())["rows"] == [row]
    (base / "apc.json").write_text('{"pairs": []}')
    bad = _invoke("bench", "scene-table", "--run", run, "--baselines", base)
    assert bad.exit_code == 2 and "not a bench result" in bad.stderr


def test_older_module_form_names_the_subcommand(tmp_path: Path) -> None:
    """``python -m dinoreg_edge.bench.scene_table ...`` says it is ``dinoreg-edge bench scene-table`` now."""
    done = subprocess.run(
        [sys.executable, "-m", "dinoreg_edge.bench.scene_table", "--run", str(tmp_path)],
        capture_output=True,
        text=True,
        env=os.environ,
        timeout=120,
    )
    assert done.returncode == 2 and done.stdout == ""
    assert done.stderr == "error: this benchmark is now a command: dinoreg-edge bench scene-table (the same options)\n"


def _record(path: Path, T: list, status: str = "ok") -> Path:
    pair = {"status": status, "reason": None, "T": T, "T_lgr": T, "model_scale": 1.0, "first_model_scale": None}
    path.write_text(json.dumps({"bundle": "b", "threads": 2, "pairs": {"tiny/0-10": pair}}))
    return path


def test_poses_compare_exits_1_when_a_pose_moved(tmp_path: Path) -> None:
    eye = np.eye(4).tolist()
    moved = np.eye(4)
    moved[0, 3] = 1e-3
    a, b = _record(tmp_path / "a.json", eye), _record(tmp_path / "b.json", moved.tolist())
    same = _invoke("bench", "poses", "compare", a, _record(tmp_path / "a2.json", eye))
    assert same.exit_code == 0, same.output
    doc = json.loads(same.stdout)
    assert doc["changed"] is False and doc["pairs"]["pairs"] == 1 and doc["pairs"]["ok"] == 1
    changed = _invoke("bench", "poses", "compare", a, b)
    assert changed.exit_code == 1, changed.output
    doc = json.loads(changed.stdout)
    assert doc["changed"] is True and doc["pairs"]["changed"][0]["pair"] == "tiny/0-10"
    assert doc["pairs"]["max_abs_T"] == pytest.approx(1e-3)
    loose = _invoke("bench", "poses", "compare", a, b, "--tolerance", "0.01")
    assert loose.exit_code == 0 and json.loads(loose.stdout)["changed"] is False
    half = _invoke("bench", "poses", "compare", a, b, "--stream-a", tmp_path / "frames.jsonl")
    assert half.exit_code == 2 and half.stderr.startswith("error: --stream-a and --stream-b go together")
