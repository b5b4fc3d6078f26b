"""``dinoreg-edge bench architecture-latency``: latency of cheaper variants of a preset (bench/architecture_latency.py)."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated

import typer

from dinoreg_edge.cli.options import JsonOut, Preset, Repeats, Threads


def command(
    preset: Preset = "tiny",
    variant: Annotated[
        list[str] | None,
        typer.Option(
            "--variant",
            help="base, or overrides such as angle_k=1, sinkhorn=20, voxel=0.04, kernel=8 (comma separated; "
            "repeatable: one row each; default base).",
        ),
    ] = None,
    num_pairs: Annotated[int, typer.Option("--num-pairs", min=1, help="Real redkitchen pairs per variant.")] = 3,
    repeats: Repeats = 2,
    threads: Threads = 2,
    json_out: JsonOut = None,
    checkpoint: Annotated[
        Path | None, typer.Option("--checkpoint", help="Trained weights instead of random ones (loaded strictly).")
    ] = None,
    keep: Annotated[
        Path | None, typer.Option("--keep", help="Keep the bundles in this folder (DIR/<variant>).")
    ] = None,
) -> None:
    """Pairwise latency per stage of random-weight variants of a preset (what a cheaper architecture buys)."""
    from dinoreg_edge.bench.architecture_latency import architecture_latency

    architecture_latency(preset, variant, num_pairs, repeats, threads, json_out, checkpoint, keep)
