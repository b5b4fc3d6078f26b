"""``dinoreg-edge bench icp-rules``: the two ICP refinement rules on the same LGR poses (bench/icp_rules.py)."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated

import typer

from dinoreg_edge.cli.options import BundleDir, JsonOut, PairsRoot, Threads


def command(
    pairs: Annotated[list[Path], typer.Argument(help="Pairs files (JSON, see `pairs`).")],
    bundle: BundleDir,
    root: PairsRoot = None,
    per_file: Annotated[int, typer.Option("--per-file", min=1, help="Binned pairs per file, spread evenly.")] = 40,
    threads: Threads = 2,
    json_out: JsonOut = None,
) -> None:
    """Which ICP rule gives the sharper pose: the first rule or the runtime's, per scene and bin."""
    from dinoreg_edge.bench.icp_rules import compare_icp_rules

    compare_icp_rules(pairs, bundle, root, per_file, threads, json_out)
