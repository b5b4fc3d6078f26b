"""``dinoreg-edge stress``: registration metrics under calibration, mapping and depth noise."""

from __future__ import annotations

from pathlib import Path

import typer

from dinoreg_edge.cli.options import JsonOut, PairsRoot
from dinoreg_edge.cli.progress import progress
from dinoreg_edge.core.paths import check_output_file


def command(
    pairs: Path = typer.Argument(..., help="Pairs file (dinoreg-edge pairs)."),
    bundle: Path = typer.Option(..., help="Bundle folder."),
    pixel_noise: str | None = typer.Option("0,5,10", help="Sigmas (px) of Gaussian noise on mapped pixel positions."),
    focal_error: str | None = typer.Option(None, help="Relative focal-length errors, e.g. 0.01,0.03."),
    principal_point_error: str | None = typer.Option(None, help="Principal-point errors (px)."),
    extrinsic_rotation: str | None = typer.Option(None, help="Depth->colour extrinsic rotation errors (deg)."),
    extrinsic_translation: str | None = typer.Option(None, help="Depth->colour extrinsic translation errors (m)."),
    depth_noise: str | None = typer.Option(None, help="Sigmas (m) of Gaussian depth noise."),
    root: PairsRoot = None,
    bin: str | None = typer.Option(None, help="Only this overlap bin (3DMatch / 3DLoMatch)."),
    limit: int | None = typer.Option(None, min=1, help="Fixed-seed sample of this many pairs."),
    workers: int = typer.Option(2, min=1, help="Local worker processes (1 ONNX Runtime thread each)."),
    ray: str | None = typer.Option(None, help="Ray cluster address ('local' starts one here)."),
    json_out: JsonOut = None,
    plot: Path | None = typer.Option(None, help="Write a PNG of each metric against noise level."),
) -> None:
    """Registration metrics under calibration / mapping / depth noise (the paper's Table 4, extended)."""
    from rich.console import Console

    from dinoreg_edge.bench.stress import format_table, parse_sweeps, plot_stress, run_stress, write_json

    for path, what, suffix in ((json_out, "--json-out", ".json"), (plot, "--plot", ".png")):
        if path is not None:  # before the sweep runs
            check_output_file(path, what, suffix)
    sweeps = parse_sweeps(
        pixel_noise=pixel_noise,
        focal_error=focal_error,
        principal_point_error=principal_point_error,
        extrinsic_rotation=extrinsic_rotation,
        extrinsic_translation=extrinsic_translation,
        depth_noise=depth_noise,
    )
    console = Console(stderr=True)
    with progress("stress (level x pair)", "runs", console=console) as report:
        result = run_stress(
            pairs,
            bundle,
            sweeps,
            root,
            bin,
            limit,
            seed=0,
            workers=workers,
            threads_per_worker=1,
            ray_address=ray,
            progress=report,
        )
    Console(width=120).print(format_table(result))
    if json_out is not None:
        console.print(f"JSON: {write_json(result, json_out)}")
    if plot is not None:
        console.print(f"plot: {plot_stress(result, plot)}")
