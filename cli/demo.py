"""``dinoreg-edge demo``: the main job on the embedded default bundle."""

from __future__ import annotations

import json
import sys
from pathlib import Path
from typing import Annotated, Any

import typer

from dinoreg_edge.cli.errors import EXIT_FAILED
from dinoreg_edge.cli.options import Acceptance, JsonStdout, PairsRoot, Refine, Threads
from dinoreg_edge.cli.progress import progress
from dinoreg_edge.errors import InputError


def command(
    json_out: JsonStdout = False,
    bundle: Annotated[
        str | None,
        typer.Option(
            help="Bundle folder, or untrained:<preset> (default: the trained INT8 bundle in models/default-int8)."
        ),
    ] = None,
    count: Annotated[int | None, typer.Option(min=1, help="Number of synthetic pairs (default 3).")] = None,
    seed: Annotated[
        int, typer.Option(min=0, help="Scene seed of the first synthetic pair (pair i uses seed + i).")
    ] = 0,
    pairs: Annotated[
        Path | None, typer.Option("--pairs", help="Pairs file (dinoreg-edge pairs) to run on instead.")
    ] = None,
    root: PairsRoot = None,
    limit: Annotated[int | None, typer.Option(min=1, help="Only the first N pairs of --pairs.")] = None,
    figure: Annotated[Path, typer.Option(help="PNG to write (correspondences, clouds before/after).")] = Path(
        "dinoreg-demo.png"
    ),
    threads: Threads = 2,
    refine: Refine = "icp",
    acceptance: Acceptance = "bundle",
) -> None:
    """Register RGB-D pairs with the torch-free runtime; report errors against ground truth, timings and a figure.

    Exit code 0 when every pair passes (RRE < 2 deg and RTE < 0.05 m), 1 otherwise, 2 for bad input.
    """
    from rich.console import Console

    from dinoreg_edge.app.demo import DEFAULT_COUNT, run_demo

    if pairs is None and (root is not None or limit is not None):
        raise InputError("--root and --limit apply to --pairs PAIRS.json (synthetic pairs take --count)")
    if pairs is not None and (count is not None or seed != 0):
        raise InputError("--count and --seed choose synthetic pairs; with --pairs use --limit")
    console = Console(stderr=json_out, width=None if sys.stdout.isatty() else 120)
    err = Console(stderr=True, soft_wrap=True)
    with progress("registering pairs", "pairs", console=err) as report:
        summary = run_demo(
            bundle,
            count or DEFAULT_COUNT,
            pairs,
            root,
            limit,
            figure,
            threads,
            seed,
            say=lambda m: err.print(m, markup=False, highlight=False),
            progress=report,
            refine=refine,
            acceptance=acceptance,
        )
    if json_out:
        sys.stdout.write(json.dumps(summary) + "\n")
    else:
        print_summary(summary, console)
    rows = summary["pairs"]
    failed = [r for r in rows if not r["passed"]]
    if summary["figure"] is not None:
        (err if json_out else console).print(f"wrote figure: {summary['figure']}", highlight=False)
    if failed:
        (err if json_out else console).print(
            f"{len(failed)} of {len(rows)} pair(s) did not pass ({summary['pass_definition']}): "
            + "; ".join(
                f"{r['name']} (RRE {r['RRE']:.2f} deg, RTE {r['RTE']:.3f} m, {r['status']}"
                + (f": {r['reason']}" if r["reason"] else "")
                + ")"
                for r in failed
            ),
            highlight=False,
            markup=False,
        )
        raise typer.Exit(code=EXIT_FAILED)


def print_summary(summary: dict[str, Any], console) -> None:
    """The demo's tables: one row per pair, median stage times, each estimated T, and the totals."""
    import numpy as np
    from rich.table import Table

    from dinoreg_edge.app.demo import stage_medians

    rows = summary["pairs"]
    if summary["random_weights"]:
        console.print(
            f"[bold yellow]random-weight bundle: estimates are not meaningful[/] ({summary['bundle']}: "
            f"{summary['model']})",
            highlight=False,
        )
    else:
        console.print(f"bundle {summary['bundle']}: {summary['model']}", highlight=False)
    table = Table(title=f"{len(rows)} pair(s) from {summary['data']}")
    for col in (
        "pair",
        "overlap",
        "status",
        "corr",
        "inliers",
        "GT rot (deg)",
        "GT trans (m)",
        "LGR RRE / RTE",
        "ICP",
        "RRE (deg)",
        "RTE (m)",
        "RMSE (m)",
        "pass",
        "ms",
    ):
        table.add_column(col)
    for r in rows:
        ref = r["refinement"]
        icp = "off" if ref is None else ("kept" if ref["accepted"] else "rejected")
        table.add_row(
            r["name"],
            "-" if r["overlap"] is None else f"{r['overlap']:.2f}",
            r["status"],
            str(r["num_correspondences"]),
            str(r["inliers"]),
            f"{r['gt_rotation_deg']:.1f}",
            f"{r['gt_translation_m']:.3f}",
            f"{r['RRE_lgr']:.2f} / {r['RTE_lgr']:.3f}",
            icp,
            f"{r['RRE']:.2f}",
            f"{r['RTE']:.3f}",
            f"{r['RMSE']:.3f}",
            "[green]pass[/]" if r["passed"] else "[red]FAIL[/]",
            f"{r['timings_ms']['total']:.0f}",
        )
    console.print(table)
    stages = Table(title="median per-stage time (ms)")
    stages.add_column("stage")
    stages.add_column("ms", justify="right")
    for k, v in stage_medians(rows).items():
        stages.add_row(k, f"{v:.1f}")
    console.print(stages)
    for r in rows:
        T = np.array2string(np.array(r["T"]), precision=4, suppress_small=True)
        console.print(f"{r['name']}: estimated T (src -> ref) =\n{T}", highlight=False)
    console.print(
        "GT rot / GT trans: the true motion, i.e. the error an identity estimate would have. "
        "LGR RRE / RTE: the learned estimate's errors before ICP; ICP kept: the learned "
        "correspondences verified the ICP pose (runtime/icp.py)."
    )
    console.print(
        f"registered {summary['RR']:.0%} (RR: {summary['RR_definition']}), "
        f"passed {summary['passed']:.0%} ({summary['pass_definition']}), "
        f"median RRE {summary['RRE']:.2f} deg, median RTE {summary['RTE']:.3f} m, "
        f"{summary['ms_per_pair']:.0f} ms per pair",
        highlight=False,
    )
