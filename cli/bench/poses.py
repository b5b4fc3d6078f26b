"""``dinoreg-edge bench poses record|compare``: pose-by-pose records of the pair pipeline (bench/pose_record.py)."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Annotated, Any

import typer

from dinoreg_edge.cli.errors import EXIT_FAILED, clean_errors
from dinoreg_edge.cli.options import BundleDir, PairsRoot, Threads
from dinoreg_edge.core.paths import check_output_file

app = typer.Typer(
    no_args_is_help=True,
    help="Record every pair's pose, or compare two records: did a change leave every pose where it was?",
)


@app.command("record")
@clean_errors
def record(
    pairs: Annotated[list[Path], typer.Argument(help="Pairs files (JSON, see `pairs`); the binned pairs count.")],
    bundle: BundleDir,
    out: Annotated[Path, typer.Option("--out", help="The record to write (JSON).")],
    root: PairsRoot = None,
    threads: Threads = 2,
) -> None:
    """Register every binned pair as `register` does and write status, reason, T, T_lgr and model scales."""
    from dinoreg_edge.bench.pose_record import record_poses

    check_output_file(out, "--out", ".json")
    doc = record_poses(pairs, root, bundle, threads)
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps(doc, indent=1) + "\n")
    ok = sum(r["status"] == "ok" for r in doc["pairs"].values())
    typer.echo(f"{len(doc['pairs'])} pairs ({ok} ok) recorded in {out}", err=True)


def _table(doc: dict[str, Any]):
    from rich.table import Table

    table = Table(title="poses before -> after")
    for col in ("compared", "items", "ok / tracked", "changed", "largest |dT|"):
        table.add_column(col)
    p = doc["pairs"]
    table.add_row(
        "pairs",
        str(p["pairs"]),
        str(p["ok"]),
        str(len(p["changed"])),
        f"{p['max_abs_T']:.2e} (T_lgr {p['max_abs_T_lgr']:.2e})",
    )
    if "streams" in doc:
        s = doc["streams"]
        table.add_row(
            "stream frames", str(s["frames"]), str(s["tracked"]), str(len(s["changed"])), f"{s['max_abs_T_key']:.2e}"
        )
    return table


@app.command("compare")
@clean_errors
def compare(
    before: Annotated[Path, typer.Argument(help="The record before the change (`bench poses record`).")],
    after: Annotated[Path, typer.Argument(help="The record after it.")],
    stream_a: Annotated[
        Path | None, typer.Option("--stream-a", help="A `run` stream's frames.jsonl before the change.")
    ] = None,
    stream_b: Annotated[
        Path | None, typer.Option("--stream-b", help="The same stream's frames.jsonl after it.")
    ] = None,
    tolerance: Annotated[
        float, typer.Option("--tolerance", min=0.0, help="Largest pose entry difference that counts as unchanged.")
    ] = 1e-6,
) -> None:
    """Compare two records pair by pair (and two streams frame by frame); exit 1 when anything changed."""
    from rich.console import Console

    from dinoreg_edge.bench.pose_record import compare_records

    doc = compare_records(before, after, stream_a, stream_b, tolerance)
    typer.echo(json.dumps(doc))
    Console(stderr=True).print(_table(doc))
    if doc["changed"]:
        raise typer.Exit(EXIT_FAILED)
