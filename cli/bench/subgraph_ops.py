"""``dinoreg-edge bench subgraph-ops``: a subgraph's time by ONNX operator (bench/subgraph_ops.py)."""

from __future__ import annotations

from typing import Annotated

import typer

from dinoreg_edge.cli.options import BundleDir, JsonOut, Threads


def command(
    bundle: BundleDir,
    subgraph: Annotated[str, typer.Option("--subgraph", help="The bundle's subgraph to profile.")] = "fusion",
    runs: Annotated[int, typer.Option("--runs", min=1, help="Profiled runs of the subgraph.")] = 5,
    threads: Threads = 2,
    json_out: JsonOut = None,
) -> None:
    """Where a subgraph's time goes, by ONNX operator (ONNX Runtime's profiler on a real pair)."""
    from dinoreg_edge.bench.subgraph_ops import subgraph_ops

    subgraph_ops(bundle, subgraph, runs, threads, json_out)
