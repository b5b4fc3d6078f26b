"""``dinoreg-edge profile``: per-stage latency, fps, memory and CPU of a bundle on a pinned thread budget."""

from __future__ import annotations

import os
import sys
from pathlib import Path
from typing import Annotated

import typer

from dinoreg_edge.cli.options import MODEL_SCALE_HELP, JsonOut, PairsRoot, ThreadsFromDeploy
from dinoreg_edge.core.paths import check_output_file


def command(
    bundle: Annotated[Path, typer.Option("--bundle", help="Bundle folder to profile.")],
    pairs: Annotated[
        Path | None, typer.Option("--pairs", help="Pairs file (default: real redkitchen pairs, else synthetic).")
    ] = None,
    root: PairsRoot = None,
    num_pairs: Annotated[
        int | None, typer.Option("--num-pairs", min=1, help="Number of pairs (default: all of --pairs, else 3).")
    ] = None,
    threads: ThreadsFromDeploy = None,
    stream: Annotated[
        bool,
        typer.Option("--stream", help="Also time streaming (each new frame prepared once, registered to a keyframe)."),
    ] = False,
    json_out: JsonOut = None,
    plot: Annotated[
        Path | None, typer.Option("--plot", help="Write a PNG: per-stage p50 breakdown + end-to-end CDF.")
    ] = None,
    vs: Annotated[
        Path | None, typer.Option("--vs", help="Second bundle, run alternately with --bundle; reports ratios.")
    ] = None,
    warmup: Annotated[int, typer.Option("--warmup", min=0, help="Untimed runs per bundle and mode.")] = 2,
    repeats: Annotated[int, typer.Option("--repeats", min=1, help="Timed passes over all pairs.")] = 5,
    deploy: Annotated[
        Path | None, typer.Option("--deploy", help="deploy.yaml with the budgets (default: the repo's).")
    ] = None,
    stream_frames: Annotated[
        int, typer.Option("--stream-frames", min=2, help="Consecutive frames the stream mode replays.")
    ] = 60,
    vs_tracking: Annotated[
        str | None,
        typer.Option(
            "--vs-tracking", help="Stream tracking of the --vs bundle: icp | off (default: the deploy file's)."
        ),
    ] = None,
    model_scale: Annotated[
        str | None, typer.Option("--model-scale", help=MODEL_SCALE_HELP + " Default: the deploy file's.")
    ] = None,
    vs_model_scale: Annotated[
        str | None,
        typer.Option("--vs-model-scale", help="Model scale of the --vs bundle (default: the deploy file's)."),
    ] = None,
) -> None:
    """Per-stage latency, fps, peak memory and CPU time on a thread budget, against the deploy budgets."""
    from dinoreg_edge.core.threads import THREAD_ENV

    for path, what, suffix in ((json_out, "--json-out", ".json"), (plot, "--plot", ".png")):
        if path is not None:  # before the timing runs
            check_output_file(path, what, suffix)
    for var in THREAD_ENV:  # before the heavy imports below (numpy may already be loaded: see pin_process)
        os.environ.setdefault(var, str(threads or 2))
    from rich.console import Console

    from dinoreg_edge.bench.profile import print_report, run_profile
    from dinoreg_edge.cli.progress import progress

    console = Console(stderr=True)
    with progress("profiling", "runs", console=console) as tick:
        done = [0]

        def advance(_msg: str, total: int) -> None:
            done[0] += 1
            tick(done[0], total)

        report = run_profile(
            bundle,
            pairs,
            threads,
            stream,
            vs,
            warmup,
            repeats,
            deploy,
            num_pairs,
            json_out,
            plot,
            pairs_root=root,
            progress=advance,
            stream_frames=stream_frames,
            vs_tracking=vs_tracking,
            model_scale=model_scale,
            vs_model_scale=vs_model_scale,
        )
    print_report(report, Console(width=None if sys.stdout.isatty() else 120))
    if json_out is not None:
        console.print(f"JSON: {json_out}")
    if plot is not None:
        console.print(f"plot: {plot}")
