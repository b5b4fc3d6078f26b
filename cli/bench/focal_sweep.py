"""``dinoreg-edge bench focal-sweep``: do a scan's intrinsics agree with its poses (bench/focal_sweep.py)."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated

import typer

from dinoreg_edge.cli.options import JsonOut, PairsRoot


def command(
    pairs: Annotated[Path, typer.Argument(help="Pairs file (JSON, see `pairs`) with ground-truth poses.")],
    root: PairsRoot = None,
    scales: Annotated[
        list[float] | None,
        typer.Option("--scale", help="A focal scale to score (repeatable; default 0.90, 0.92, ... 1.10)."),
    ] = None,
    bins: Annotated[
        list[str] | None, typer.Option("--bin", help="Only pairs of this overlap bin (repeatable).")
    ] = None,
    limit: Annotated[int, typer.Option("--limit", help="Pairs per bin, evenly spaced through the file.")] = 12,
    json_out: JsonOut = None,
) -> None:
    """The ground truth's free space under scaled focal lengths: the scale a scan's depth and poses agree on."""
    from dinoreg_edge.bench.focal_sweep import DEFAULT_SCALES, focal_sweep

    focal_sweep(pairs, root, tuple(scales or DEFAULT_SCALES), tuple(bins or ()), limit, json_out)
