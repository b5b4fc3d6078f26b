"""``dinoreg-edge bench verifier``: fit, rate and store the pose verifier (bench/verifier.py)."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated

import typer

from dinoreg_edge.cli.options import BundleDir, DataDir, JsonOut, Threads
from dinoreg_edge.data.locations import MODELS_DIR, SHARED_DATA


def command(
    bundle: BundleDir = MODELS_DIR / "default-int8",
    data: DataDir = SHARED_DATA,
    per_bin: Annotated[int, typer.Option("--per-bin", min=1, help="True pairs per scene, overlap bin and split.")] = 15,
    unrelated: Annotated[
        int, typer.Option("--unrelated", min=1, help="Pairs of each kind of different places per split.")
    ] = 12,
    threads: Threads = 2,
    seed: Annotated[int, typer.Option("--seed", help="Seed of the pair sample and the misregistered poses.")] = 0,
    max_false_accept: Annotated[
        float,
        typer.Option(
            "--max-false-accept",
            min=0.0,
            max=0.5,
            help="Share of the calibration split's wrong runtime candidates allowed through.",
        ),
    ] = 0.02,
    rows_out: Annotated[
        Path | None, typer.Option("--rows-out", help="Also write every candidate pose's evidence (JSON).")
    ] = None,
    rows_in: Annotated[
        Path | None,
        typer.Option("--rows-in", help="Fit on rows measured before (a --rows-out file) instead of registering again."),
    ] = None,
    json_out: JsonOut = None,
    write_bundle: Annotated[
        bool,
        typer.Option(
            "--write-bundle",
            help="Store the verifier in the bundle's manifest (acceptance.verifier), where the runtime applies it.",
        ),
    ] = False,
    leave_out: Annotated[
        str | None,
        typer.Option(
            "--leave-out",
            help="A scene the verifier never sees (redkitchen, tum, apc, icl): for a leave-one-scene-out "
            "fold's bundle, rated on that scene's test pairs.",
        ),
    ] = None,
    rule_from: Annotated[
        Path | None,
        typer.Option(
            "--rule-from",
            help="With --write-bundle into a bundle that has no acceptance rule: take this bundle's thresholds "
            "(the verifier decides every RGB-D candidate; the rule judges tracked poses and LiDAR pairs).",
        ),
    ] = None,
    evidence: Annotated[
        str,
        typer.Option(
            "--evidence",
            help="What the verifier reads: 'frames' (the view check and the dense fit under the pose: the same "
            "for any model and candidate) or 'frames+matches' (also the learned correspondences' support).",
        ),
    ] = "frames+matches",
    weights: Annotated[
        str,
        typer.Option(
            "--weights",
            help="How the weights are fitted: 'free' (unconstrained) or 'monotone' (each feature may only speak "
            "for a pose in its own direction: more free space never raises p(right)).",
        ),
    ] = "free",
) -> None:
    """Fit the pose verifier on candidate poses of real pairs; its right-refused and wrong-accepted rates."""
    from dinoreg_edge.bench.verifier import calibrate_verifier

    calibrate_verifier(
        bundle,
        data,
        per_bin,
        unrelated,
        threads,
        seed,
        max_false_accept,
        rows_out,
        rows_in,
        json_out,
        write_bundle,
        leave_out,
        rule_from,
        evidence,
        weights,
    )
