"""``dinoreg-edge bench scene-table``: a training recipe's runs per scene beside the baseline (bench/scene_table.py)."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated

import typer

from dinoreg_edge.cli.options import JsonOut


def command(
    run: Annotated[list[Path], typer.Option("--run", help="A run folder (repeatable).")],
    baselines: Annotated[Path, typer.Option("--baselines", help="The folder of the baseline bench results.")],
    json_out: JsonOut = None,
) -> None:
    """Per-scene table of training runs beside FPFH + RANSAC + ICP, and the release bar."""
    from dinoreg_edge.bench.scene_table import scene_table

    scene_table(run, baselines, json_out)
