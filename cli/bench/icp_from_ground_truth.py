"""``dinoreg-edge bench icp-from-ground-truth``: how far ICP moves from the ground truth (bench/icp_from_ground_truth.py)."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated

import typer

from dinoreg_edge.cli.options import JsonOut, PairsRoot, Threads


def command(
    pairs: Annotated[Path, typer.Argument(help="Pairs file (JSON, see `pairs`).")],
    root: PairsRoot = None,
    threads: Threads = 2,
    json_out: JsonOut = None,
) -> None:
    """How far ICP started at the ground truth moves: whether a dataset's depth agrees with its poses."""
    from dinoreg_edge.bench.icp_from_ground_truth import icp_from_ground_truth

    icp_from_ground_truth(pairs, root, threads, json_out)
