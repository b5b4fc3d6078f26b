"""``dinoreg-edge run DEPLOY.yaml``: stream from a device or a replay through the runtime."""

from __future__ import annotations

import json
import sys
from pathlib import Path

import typer

from dinoreg_edge.cli.errors import EXIT_FAILED, fail
from dinoreg_edge.cli.options import JsonStdout

EXIT_INTERRUPTED = 130  # 128 + SIGINT: Ctrl-C before the stream started (nothing was written)


def command(
    deploy: Path = typer.Argument(..., help="deploy.yaml"),
    max_frames: int | None = typer.Option(None, min=1, help="Stop after this many frames."),
    out: Path | None = typer.Option(None, help="Output folder (overrides outputs.dir); must be empty or absent."),
    overwrite: bool = typer.Option(
        False,
        "--overwrite",
        help=(
            "Replace the earlier run in the output folder (its trajectory, frames, summary and recording; "
            "other files stay). Without it a non-empty output folder is refused."
        ),
    ),
    json_out: JsonStdout = False,
) -> None:
    """Stream from the configured source, register each frame against the current keyframe, write a trajectory.

    Writes trajectory.txt (TUM), frames.jsonl and summary.json into outputs.dir (or --out). A run never
    replaces an earlier one: the folder must be empty or absent unless --overwrite is given, and nothing
    in it is touched before the source has opened. Exit codes: 0 the stream ran; 1 it failed (no frame
    processed, the source lost for good, or an output not writable, e.g. a full disk: the summary says
    why); 2 bad input (deploy.yaml, source options, output folder), refused before the stream starts;
    130 interrupted (Ctrl-C) during start-up.
    """
    try:
        summary, config = _run(deploy, max_frames, out, overwrite)
    except KeyboardInterrupt:
        raise fail("interrupted (Ctrl-C) before the stream started; no output was written", EXIT_INTERRUPTED) from None
    if json_out:
        sys.stdout.write(json.dumps(summary) + "\n")
    else:
        dropped = ", ".join(f"{n} {cause.replace('_', ' ')}" for cause, n in summary["dropped"].items() if n)
        typer.echo(
            f"{summary['processed']} frames processed ({summary['registered']} registered, "
            f"{summary.get('tracked', 0)} of them by tracking, {summary['failed']} failed), {summary['dropped_total']} dropped ({dropped or 'none'}), "
            f"{summary['keyframes']} keyframes, {summary['fps']:.2f} frames/s; stopped by {summary['stopped_by']}"
        )
        typer.echo(f"trajectory: {Path(summary['out']) / config.outputs.trajectory}")
    if not summary["ok"]:
        raise fail(f"the stream failed: {summary['failure']}", EXIT_FAILED)


def _run(deploy: Path, max_frames: int | None, out: Path | None, overwrite: bool):
    """Load the deployment and run it under a progress bar: (summary, config)."""
    import logging

    from rich.console import Console
    from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn

    from dinoreg_edge.app.deploy_config import load_deploy_config
    from dinoreg_edge.app.run import run_stream

    config = load_deploy_config(deploy)
    logging.basicConfig(level=logging.WARNING, format="%(levelname)s %(name)s: %(message)s")
    console = Console(stderr=True)
    num_frames = config.source.options.get("num_frames")
    total = max_frames or (num_frames if isinstance(num_frames, int) else None)
    with Progress(
        TextColumn("streaming"), BarColumn(), MofNCompleteColumn(), TimeElapsedColumn(), console=console, transient=True
    ) as bar:
        task = bar.add_task("frames", total=total)
        summary = run_stream(
            config,
            max_frames,
            out,
            say=lambda m: console.print(m),
            on_frame=lambda n: bar.update(task, completed=n),
            overwrite=overwrite,
        )
    return summary, config
