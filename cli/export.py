"""``dinoreg-edge export``: a checkpoint (or an untrained preset) -> a bundle verified against PyTorch."""

from __future__ import annotations

from pathlib import Path

import typer

from dinoreg_edge.cli.errors import EXIT_FAILED, fail
from dinoreg_edge.cli.options import Threads


def command(
    checkpoint: Path | None = typer.Argument(None, help="Checkpoint (.pt); omit with --random-init."),
    out: Path = typer.Option(..., "--out", help="Bundle folder to write."),
    preset: str | None = typer.Option(None, help="Preset (for --random-init or a bare state dict)."),
    image_size: tuple[int, int] | None = typer.Option(None, help="ViT input size H W (multiples of 14)."),
    random_init: bool = typer.Option(False, "--random-init", help="Export an untrained model of --preset."),
    seed: int = typer.Option(0, help="Seed of --random-init weights."),
    verify_scan: Path | None = typer.Option(
        None, help="3DMatch scan folder for parity checks (default: shared redkitchen, else synthetic)."
    ),
    verify_pairs: int = typer.Option(2, min=1, help="Pairs used for the parity check."),
    override: list[str] | None = typer.Option(
        None,
        "--override",
        help="Architecture override key=value (angle_k, sinkhorn, voxel; kernel with "
        "--random-init only), repeatable; e.g. --override sinkhorn=20. Recorded in the manifest.",
    ),
    threads: Threads = 2,
) -> None:
    """Export a checkpoint to a bundle of ONNX subgraphs, verified against PyTorch."""
    import torch

    torch.set_num_threads(threads)
    from dinoreg_edge.export.command import run_export
    from dinoreg_edge.export.exporter import ExportError

    try:
        manifest = run_export(
            checkpoint,
            out,
            preset,
            image_size,
            random_init,
            seed,
            verify_scan,
            verify_pairs,
            progress=lambda msg: typer.echo(msg, err=True),
            overrides=override,
        )
    except ExportError as exc:  # the graph was written but failed a check: a failed result, not bad input
        raise fail(str(exc), EXIT_FAILED) from None
    for sub in manifest["subgraphs"]:
        errs = ", ".join(f"{k} {v:.2e}" for k, v in sub["verification"]["max_relative_error"].items())
        typer.echo(f"{sub['name']:10s} {sub['file']:15s} max relative error vs PyTorch: {errs}")
    typer.echo(f"bundle written to {out} (manifest.json, {len(manifest['subgraphs'])} subgraphs)")
