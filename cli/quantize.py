"""``dinoreg-edge quantize BUNDLE --calib SCAN_DIR|PAIRS.json --out INT8_DIR``: static INT8 (QDQ)."""

from __future__ import annotations

import json
import sys
from pathlib import Path
from typing import Annotated

import typer

from dinoreg_edge.cli.options import JsonOut, PairsRoot, Threads
from dinoreg_edge.errors import InputError
from dinoreg_edge.quantize.bundle_quantizer import DEFAULT_SAMPLES
from dinoreg_edge.quantize.quantizer import CALIBRATION_METHODS, DEFAULT_MIN_SPEEDUP, DEFAULT_TOLERANCE


def command(
    bundle: Annotated[Path, typer.Argument(help="FP32 bundle folder.")],
    calib: Annotated[
        Path, typer.Option("--calib", help="Calibration frames: a 3DMatch-layout scan folder or a pairs file.")
    ],
    out: Annotated[Path, typer.Option("--out", help="INT8 bundle folder to write.")],
    samples: Annotated[
        int, typer.Option("--samples", min=2, help="Calibration pairs (a quarter are held back to measure errors).")
    ] = DEFAULT_SAMPLES,
    root: PairsRoot = None,
    held_out: Annotated[
        int | None, typer.Option("--held-out", help="Calibration pairs held back (default: a quarter).")
    ] = None,
    tolerance: Annotated[
        float, typer.Option("--tolerance", help="Worst output cosine per subgraph on held-back frames.")
    ] = DEFAULT_TOLERANCE,
    method: Annotated[
        str, typer.Option("--method", help=f"Calibration method: {', '.join(CALIBRATION_METHODS)}.")
    ] = "minmax",
    visual_activations: Annotated[
        str,
        typer.Option(
            "--visual-activations", help="ViT activation type: uint8, or int16 (outliers; accurate, not faster)."
        ),
    ] = "uint8",
    min_speedup: Annotated[
        float,
        typer.Option(
            "--min-speedup",
            help="Keep a subgraph float unless INT8 is at least this much faster here (0: keep every INT8 subgraph).",
        ),
    ] = DEFAULT_MIN_SPEEDUP,
    quantize_outputs: Annotated[
        bool,
        typer.Option(
            "--quantize-outputs",
            help="Also quantize the outputs of quantized ops (off: integer GEMMs write float, usually faster on CPU).",
        ),
    ] = False,
    keep_float: Annotated[
        list[str] | None, typer.Option("--float", help="Keep this subgraph float (repeatable).")
    ] = None,
    report: JsonOut = None,
    eval_pairs: Annotated[
        Path | None,
        typer.Option(
            "--eval-pairs", help="Pairs file (with ground truth) for the report's end-to-end metrics and latency."
        ),
    ] = None,
    bins: Annotated[
        list[str] | None, typer.Option("--bin", help="Overlap bins of the report (default 3DMatch and 3DLoMatch).")
    ] = None,
    limit: Annotated[
        int | None, typer.Option("--limit", help="Report on a fixed-seed sample of N pairs per bin.")
    ] = None,
    threads: Threads = 2,
) -> None:
    """Static INT8 quantization (QDQ) of a bundle, calibrated on real frames, with an automatic sensitivity fallback.

    --json-out writes the FP32-vs-INT8 accuracy and latency report (with --eval-pairs: end-to-end metrics too).
    """
    from rich.console import Console
    from rich.progress import (
        BarColumn,
        MofNCompleteColumn,
        Progress,
        TextColumn,
        TimeElapsedColumn,
    )

    from dinoreg_edge.bench.quantization_report import build_report, render_report
    from dinoreg_edge.core.threads import pin_threads
    from dinoreg_edge.quantize.bundle_quantizer import quantize_bundle
    from dinoreg_edge.quantize.policy import make_policy

    try:
        import onnx  # noqa: F401  (onnxruntime.quantization needs it; the edge runtime alone does not)
    except ImportError:
        raise InputError(
            "dinoreg-edge quantize needs the onnx package: pip install 'dinoreg-edge[quantize]' "
            "(or bash scripts/setup.sh --model)"
        ) from None
    if method not in CALIBRATION_METHODS:
        raise InputError(f"--method {method!r}: expected one of {list(CALIBRATION_METHODS)}")
    if eval_pairs is not None and report is None:
        raise InputError("--eval-pairs is for the report: add --json-out REPORT.json")
    policy = make_policy(visual_activations, tuple(keep_float or ()), quantize_outputs)
    pin_threads(threads)
    err = Console(stderr=True)
    with Progress(
        TextColumn("{task.description}"),
        BarColumn(),
        MofNCompleteColumn(),
        TimeElapsedColumn(),
        console=err,
        transient=True,
    ) as bar:
        task = bar.add_task("calibration pairs", total=None)
        doc = quantize_bundle(
            bundle,
            out,
            calib,
            samples,
            root,
            held_out,
            policy,
            tolerance,
            method,
            threads,
            min_speedup,
            say=lambda m: err.print(m, highlight=False, markup=False),
            progress=lambda d, n: bar.update(task, completed=d, total=n),
        )
    console = Console(width=None if sys.stdout.isatty() else 160)
    q = doc["quantization"]
    for name, r in q["subgraphs"].items():
        if r["precision"] == "fp32":
            console.print(f"{name:10s} float ({r.get('kept_float') or r['policy']['reason']})", highlight=False)
            continue
        flag = "" if r["tolerance_met"] else f"  [red]below tolerance {tolerance}[/]"
        console.print(
            f"{name:10s} int8: {r['quantized_nodes']} nodes quantized, {len(r['excluded_nodes'])} kept float, "
            f"worst cosine {r['errors']['worst_cosine']:.5f}{flag}",
            highlight=False,
        )
    console.print(
        f"INT8 bundle written to {out} (calibration: {sum(q['calibration']['samples'].values())} samples from "
        f"{len(q['calibration']['pairs'])} pairs, {len(q['calibration']['held_back_pairs'])} pairs held back)",
        highlight=False,
    )
    if report is not None:
        with Progress(TextColumn("{task.description}"), TimeElapsedColumn(), console=err, transient=True) as bar:
            task = bar.add_task("report", total=None)
            rep = build_report(
                bundle,
                out,
                eval_pairs,
                root,
                bins or ["3DMatch", "3DLoMatch"],
                limit,
                threads,
                progress=lambda m: bar.update(task, description=m),
            )
        report.parent.mkdir(parents=True, exist_ok=True)
        report.write_text(json.dumps(rep, indent=2) + "\n")
        console.print(render_report(rep))
        console.print(f"report written to {report}", highlight=False)
