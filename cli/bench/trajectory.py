"""``dinoreg-edge bench trajectory``: track a real RGB-D replay, ATE / RPE and latency per tracker (bench/trajectory.py)."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated

import typer

from dinoreg_edge.cli.options import BundleDir, JsonOut, Threads
from dinoreg_edge.data.locations import MODELS_DIR


def command(
    scan: Annotated[Path, typer.Argument(help="3DMatch or TUM replay folder with ground-truth poses.")],
    fmt: Annotated[
        str | None, typer.Option("--format", help="Replay format: 3dmatch or tum (default: detected).")
    ] = None,
    start: Annotated[int, typer.Option("--start", min=0, help="First frame.")] = 0,
    frames: Annotated[int, typer.Option("--frames", min=1, help="Frames to track.")] = 200,
    bundle: BundleDir = MODELS_DIR / "default-int8",
    tracker: Annotated[
        list[str] | None,
        typer.Option(
            "--tracker",
            help="dinoreg, dinoreg-model, open3d-multiscale or open3d-legacy (repeatable; default: all).",
        ),
    ] = None,
    threads: Threads = 2,
    json_out: JsonOut = None,
    plot: Annotated[Path | None, typer.Option("--plot", help="Write a PNG: the trajectories from above.")] = None,
) -> None:
    """Track a real RGB-D replay with ground truth: ATE, RPE and latency per tracker."""
    from dinoreg_edge.bench.trajectory import trajectory_report

    trajectory_report(scan, fmt, start, frames, bundle, tracker, threads, json_out, plot)
