"""``dinoreg-edge bench adapt-table``: an adaptation beside its baselines (bench/adapt_table.py)."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated

import typer

from dinoreg_edge.cli.options import JsonOut


def command(
    out: Annotated[Path, typer.Argument(help="The OUT folder of scripts/adapt_recipe.sh.")],
    json_out: JsonOut = None,
    plot: Annotated[Path | None, typer.Option("--plot", help="Write a PNG: RR and fine RR per bin.")] = None,
) -> None:
    """An adaptation beside the base bundle, FPFH + RANSAC + ICP and the true-pose upper bound."""
    from dinoreg_edge.bench.adapt_table import adapt_table

    adapt_table(out, json_out, plot)
