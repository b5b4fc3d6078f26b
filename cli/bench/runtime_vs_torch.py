"""``dinoreg-edge bench runtime-vs-torch``: the FP32 ONNX runtime against PyTorch eager (bench/runtime_vs_torch.py)."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated

import typer

from dinoreg_edge.cli.options import DataDir, JsonOut, Preset, RedkitchenPairs, Repeats, Threads
from dinoreg_edge.data.locations import SHARED_DATA


def command(
    preset: Preset = "standard",
    bundle: Annotated[
        Path | None,
        typer.Option("--bundle", help="Bundle folder (default: a random-init export of --preset, seed 0)."),
    ] = None,
    threads: Threads = 2,
    pairs: RedkitchenPairs = 3,
    repeats: Repeats = 3,
    data: DataDir = SHARED_DATA,
    json_out: JsonOut = None,
) -> None:
    """FP32 ONNX runtime vs PyTorch eager, end to end and per stage, on the same pairs (needs torch)."""
    from dinoreg_edge.bench.runtime_vs_torch import runtime_vs_torch

    runtime_vs_torch(preset, bundle, threads, pairs, repeats, data, json_out)
