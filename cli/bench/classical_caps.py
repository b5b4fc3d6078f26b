"""``dinoreg-edge bench classical-caps``: the classical second opinion's point cap, its time and recall (bench/classical_caps.py)."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated

import typer

from dinoreg_edge.cli.options import BundleDir, JsonOut, PairsRoot, Threads
from dinoreg_edge.data.locations import MODELS_DIR


def command(
    pairs: Annotated[Path, typer.Argument(help="Pairs file (JSON, see `pairs`) with ground-truth poses.")],
    root: PairsRoot = None,
    max_points: Annotated[
        list[int] | None,
        typer.Option(
            "--max-points", help="A point cap of the classical clouds to compare (repeatable; default 6000 and 4000)."
        ),
    ] = None,
    max_iterations: Annotated[
        list[int] | None,
        typer.Option(
            "--max-iterations", help="A RANSAC iteration cap to compare (repeatable; default the runtime's, 50000)."
        ),
    ] = None,
    bins: Annotated[
        list[str] | None, typer.Option("--bin", help="Only pairs of this overlap bin (repeatable).")
    ] = None,
    bundle: BundleDir = MODELS_DIR / "default-int8",
    threads: Threads = 2,
    json_out: JsonOut = None,
    seed: Annotated[int, typer.Option("--seed", help="RANSAC's seed (compare caps over several).")] = 0,
) -> None:
    """Time and recall of the classical candidate (FPFH + RANSAC + ICP) at each point and iteration cap, on the same pairs."""
    from dinoreg_edge.bench.classical_caps import classical_caps

    classical_caps(
        pairs,
        root,
        tuple(max_points or (6000, 4000)),
        tuple(max_iterations or ()),
        tuple(bins or ()),
        bundle,
        threads,
        json_out,
        seed,
    )
