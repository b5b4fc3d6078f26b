"""``dinoreg-edge bench site-poses``: the poses adapt gives a recording, against its ground truth (bench/site_poses.py)."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated

import typer

from dinoreg_edge.cli.options import BundleDir, JsonOut, Threads
from dinoreg_edge.data.locations import MODELS_DIR


def command(
    recording: Annotated[Path, typer.Argument(help="A recording folder (3DMatch / 7-Scenes, TUM, Redwood layout).")],
    frames: Annotated[str | None, typer.Option("--frames", help="Frame index range A:B (B exclusive).")] = None,
    bundle: BundleDir = MODELS_DIR / "default-int8",
    threads: Threads = 2,
    trajectory_out: Annotated[
        Path | None, typer.Option("--trajectory-out", help="Write the optimised trajectory (TUM format).")
    ] = None,
    json_out: JsonOut = None,
) -> None:
    """ATE / RPE of the tracked and the loop-closed trajectory of a recording, its poses hidden from the chain."""
    from dinoreg_edge.bench.site_poses import site_poses_report
    from dinoreg_edge.data.pair_builder import parse_frame_range

    site_poses_report(recording, parse_frame_range(frames), bundle, threads, trajectory_out, json_out)
