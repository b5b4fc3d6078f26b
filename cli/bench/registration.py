"""``dinoreg-edge bench registration`` (also ``dinoreg-edge bench PAIRS.json ...``): registration metrics of
bundles, checkpoints and baselines on a pairs file."""

from __future__ import annotations

import sys
from pathlib import Path
from typing import Annotated, Any

import typer

from dinoreg_edge.cli.options import MODEL_SCALE_HELP, FallbackModes, JsonOut, PairsRoot, RefineModes, Threads
from dinoreg_edge.cli.progress import progress
from dinoreg_edge.core.paths import check_output_file
from dinoreg_edge.errors import InputError


def command(
    pairs: Annotated[Path, typer.Argument(help="Pairs file (JSON, see `pairs`).")],
    root: PairsRoot = None,
    bundle: Annotated[
        list[Path] | None, typer.Option("--bundle", help="Evaluate an exported bundle folder (repeatable).")
    ] = None,
    checkpoint: Annotated[
        list[Path] | None, typer.Option("--checkpoint", help="Evaluate a PyTorch checkpoint (needs torch; repeatable).")
    ] = None,
    baseline: Annotated[
        list[str] | None,
        typer.Option("--baseline", help="Evaluate a classical baseline: fpfh, fpfh_icp or sift (repeatable)."),
    ] = None,
    refine: RefineModes = None,
    acceptance: Annotated[
        str,
        typer.Option(
            "--acceptance",
            help="off (default): every estimate counts, the "
            "registration itself; bundle: apply each bundle's acceptance rule as register / run do, "
            "a refused pair counting as not registered; view-rule: its thresholds without its verifier.",
        ),
    ] = "off",
    model_scale: Annotated[
        list[str] | None,
        typer.Option(
            "--model-scale", help=MODEL_SCALE_HELP + " Repeatable: one row per scale (bundles only; default auto)."
        ),
    ] = None,
    fallback: FallbackModes = None,
    bin: Annotated[
        list[str] | None,
        typer.Option("--bin", help="Only pairs of this overlap bin (3DMatch, 3DLoMatch); repeat for a row per bin."),
    ] = None,
    limit: Annotated[
        int | None, typer.Option("--limit", help="Evaluate a fixed-seed random sample of N pairs.")
    ] = None,
    json_out: JsonOut = None,
    threads: Threads = 2,
    seed: Annotated[int, typer.Option("--seed", help="Seed of the --limit sample.")] = 0,
    focal_scale: Annotated[
        float,
        typer.Option(
            "--focal-scale",
            help="Every pair's fx and fy times this (what a camera whose focal length is that far off reports; "
            "`bench focal-sweep` finds the one a scan's depth and poses agree on).",
        ),
    ] = 1.0,
) -> None:
    """Registration metrics of bundles, checkpoints and baselines on a pairs file (3DMatch protocol).

    Several methods and bins are compared in one run, on the same pairs, and printed in one table.
    The JSON holds ``{"runs": [summary, ...]}`` (one run too) and each run's per-pair rows go to
    ``<stem>.<method>.<bin>.csv`` (one run: ``<stem>.csv``) beside --json-out.
    """
    from rich.console import Console
    from rich.markup import escape

    from dinoreg_edge.bench.evaluate import format_table, run_benchmark, select_pairs, write_outputs
    from dinoreg_edge.data.pairs import load_pairs
    from dinoreg_edge.runtime.model_scale import ModelScaleRule
    from dinoreg_edge.runtime.settings import parse_mode

    def as_list(v: Any) -> list:  # typer passes lists; Python callers may pass a single value
        return [] if v is None else (list(v) if isinstance(v, (list, tuple)) else [v])

    if json_out is not None:
        check_output_file(json_out, "--json-out", ".json")  # before the pairs are registered
    modes = [parse_mode("refine", m).value for m in as_list(refine)] or ["icp"]
    acceptance = parse_mode("acceptance", acceptance).value  # checked before any pair is registered
    scales = [ModelScaleRule.parse(x).label for x in as_list(model_scale)] or ["auto"]
    fallbacks = [parse_mode("fallback", f).value for f in as_list(fallback)] or ["off"]
    chosen = (
        [("bundle", v, m, acceptance, x, f) for v in as_list(bundle) for m in modes for x in scales for f in fallbacks]
        + [("checkpoint", v) for v in as_list(checkpoint)]
        + [("baseline", v) for v in as_list(baseline)]
    )
    if not chosen:
        raise InputError("bench: give at least one of --bundle, --checkpoint, --baseline")
    bins = as_list(bin) or [None]
    listed = load_pairs(pairs, root).pairs
    for b in bins:  # every bin checked before any pair is registered, not after the first runs
        select_pairs(listed, b)
    runs: list[tuple[dict[str, Any], list[dict[str, Any]]]] = []
    for method in chosen:
        for b in bins:
            label = " ".join(str(x) for x in method) + (f" [{b}]" if b else "")
            with progress(label, "pairs") as report:
                runs.append(
                    run_benchmark(
                        pairs, root, method, b, limit, seed, threads, progress=report, focal_scale=focal_scale
                    )
                )
    console = Console(width=None if sys.stdout.isatty() else 200)
    title = runs[0][0]["method"] if len(runs) == 1 else f"{len(chosen)} method(s) x {len(bins)} bin(s)"
    console.print(format_table([r[0] for r in runs], title=escape(f"{title} on {pairs}")))
    if json_out is not None:
        j, csvs = write_outputs(runs, json_out)
        where = csvs[0] if len(csvs) == 1 else f"beside it ({len(csvs)} csv files)"
        console.print(f"{'summary' if len(runs) == 1 else 'summaries'} written to {j}, per-pair rows {where}")
