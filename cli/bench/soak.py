"""``dinoreg-edge bench soak``: ``run`` on a long real-time synthetic stream (bench/run_soak.py)."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated

import typer

from dinoreg_edge.cli.options import JsonOut, Threads


def command(
    frames: Annotated[int, typer.Option("--frames", min=1, help="Frames the synthetic camera delivers.")] = 10000,
    fps: Annotated[float, typer.Option("--fps", help="Frames per second it delivers them at (real time).")] = 30.0,
    size: Annotated[str, typer.Option("--size", help="Frame size WIDTHxHEIGHT.")] = "160x120",
    threads: Threads = 2,
    bundle: Annotated[
        str, typer.Option("--bundle", help="Bundle folder, or untrained:PRESET (random weights).")
    ] = "untrained:tiny",
    out: Annotated[Path, typer.Option("--out", help="The run's output folder (trajectory, frames).")] = Path(
        "out/soak"
    ),
    json_out: JsonOut = None,
) -> None:
    """Soak test of `run` on the synthetic source: frames/s, skipped frames, memory growth."""
    from dinoreg_edge.bench.run_soak import soak

    soak(frames, fps, size, threads, bundle, out, json_out)
