"""``dinoreg-edge bench acceptance``: calibrate and measure the acceptance rule (bench/acceptance.py)."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated

import typer

from dinoreg_edge.cli.options import BundleDir, DataDir, JsonOut, Threads
from dinoreg_edge.data.locations import MODELS_DIR, SHARED_DATA


def command(
    bundle: BundleDir = MODELS_DIR / "default-int8",
    data: DataDir = SHARED_DATA,
    per_split: Annotated[
        int, typer.Option("--per-split", min=1, help="True pairs (and as many unrelated) per split.")
    ] = 60,
    threads: Threads = 2,
    seed: Annotated[int, typer.Option("--seed", help="Seed of the pair sample.")] = 0,
    rows_out: Annotated[
        Path | None, typer.Option("--rows-out", help="Also write every pair's features (JSON).")
    ] = None,
    rows_in: Annotated[
        Path | None,
        typer.Option(
            "--rows-in",
            help="Choose the rule on features measured before (a --rows-out file) instead of registering the pairs again.",
        ),
    ] = None,
    json_out: JsonOut = None,
    write_bundle: Annotated[
        bool,
        typer.Option(
            "--write-bundle",
            help="Store the chosen rule (and its measured rates) in the bundle's manifest, where "
            "register, run and demo apply it (acceptance: bundle).",
        ),
    ] = False,
) -> None:
    """Calibrate the acceptance rule on overlapping and unrelated real pairs; its false accepts and rejects."""
    from dinoreg_edge.bench.acceptance import calibrate_acceptance

    calibrate_acceptance(bundle, data, per_split, threads, seed, rows_out, rows_in, json_out, write_bundle)
