"""`bench classical-caps`: the classical candidate at several point and iteration caps, scored against the ground truth.

On two real redkitchen pairs 40 frames apart (30-70 % overlap, which FPFH + RANSAC + ICP registers
at either cap); bad caps and empty bins are one clear error.
"""

from __future__ import annotations

import json

import pytest
from realdata import REDKITCHEN, require, scan_pairs_file

from dinoreg_edge.errors import InputError
from dinoreg_edge.runtime.classical import ClassicalSettings


def _pairs_file(tmp_path, frames=((0, 40), (100, 140))):
    return scan_pairs_file(require(REDKITCHEN), frames, tmp_path / "pairs.json", "redkitchen")


def test_each_cap_is_scored_on_the_same_pairs_against_the_ground_truth(tmp_path, capsys) -> None:
    from dinoreg_edge.bench.classical_caps import classical_caps

    out = tmp_path / "caps.json"
    result = classical_caps(_pairs_file(tmp_path), caps=(6000, 3000), json_out=out)
    written = json.loads(out.read_text())
    assert (
        written["caps"] == [6000, 3000]
        and written["iterations"] == [ClassicalSettings().max_iterations]
        and written["seed"] == 0
    )
    by_cap = {s["cap"]: s for s in result["summary"]}
    assert set(by_cap) == {6000, 3000} and all(s["pairs"] == 2 for s in by_cap.values())
    assert by_cap[6000]["right"] == 2  # these overlapping kitchen pairs register classically
    # the smaller cap voxelises coarser: fewer points in every cloud it ran on
    points = {(r["pair"], r["cap"]): max(r["points"]) for r in result["rows"]}
    assert all(points[(k, 3000)] <= 3000 < points[(k, 6000)] for k in (0, 1))
    assert "max points" in capsys.readouterr().out


def test_bad_caps_and_empty_bins_are_named(tmp_path) -> None:
    from dinoreg_edge.bench.classical_caps import classical_caps

    path = _pairs_file(tmp_path, frames=((0, 40),))
    with pytest.raises(InputError, match="--max-points: expected caps of at least 100 points, got \\[50\\]"):
        classical_caps(path, caps=(50,))
    with pytest.raises(InputError, match="--max-iterations: expected caps of at least 1 iteration, got \\[0\\]"):
        classical_caps(path, iterations=(0,))
    with pytest.raises(InputError, match="no pair in the bins 3DLoMatch"):
        classical_caps(path, bins=("3DLoMatch",))


def test_the_cli_names_the_runtimes_iteration_cap() -> None:
    import inspect

    from dinoreg_edge.cli.bench.classical_caps import command

    help_text = str(inspect.signature(command).parameters["max_iterations"].default) + str(
        inspect.signature(command).parameters["max_iterations"].annotation
    )
    assert f"the runtime's, {ClassicalSettings().max_iterations}" in help_text
