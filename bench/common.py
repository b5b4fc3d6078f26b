"""Shared helpers for benchmark scripts: thread pinning, peak memory, JSON + table output."""

from __future__ import annotations

import argparse
import json
import statistics
import sys
from collections.abc import Callable
from pathlib import Path
from typing import Any, NoReturn

from dinoreg_edge.core.threads import pin_threads
from dinoreg_edge.data.locations import SHARED_DATA

DEFAULT_DATA = SHARED_DATA


def pairs_benchmark_args(
    doc: str, argv: list[str] | None, extra: Callable[[argparse.ArgumentParser], None] | None = None
):
    """Parse the options shared by the PyTorch-side pair benchmarks (--preset, --threads, --pairs,
    --repeats, --data, --json), pin the threads (PyTorch included) and return ``(args, scan_dir)``."""
    parser = argparse.ArgumentParser(description=doc.splitlines()[0])
    parser.add_argument("--preset", default="standard")
    parser.add_argument("--threads", type=int, default=2)
    parser.add_argument("--pairs", type=int, default=3)
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--data", type=Path, default=DEFAULT_DATA)
    parser.add_argument("--json-out", type=Path, default=None)
    if extra is not None:
        extra(parser)
    args = parser.parse_args(argv)
    import torch  # noqa: F401  (imported first so pin_threads pins it too)

    pin_threads(args.threads)
    scan = args.data / "redkitchen"
    if not scan.is_dir():
        raise SystemExit(f"{parser.prog}: real data not found at {scan}")
    return args, scan


def summarize(samples: list[float]) -> dict[str, float]:
    """Median, min and max of a list of timings."""
    return {"median": statistics.median(samples), "min": min(samples), "max": max(samples)}


def emit(result: dict[str, Any], rows: list[tuple[str, ...]], header: tuple[str, ...], json_path: Path | None) -> None:
    """Print the JSON result (one line), then an aligned table; optionally write the JSON to a file."""
    text = json.dumps(result)
    print(text)
    if json_path is not None:
        json_path.parent.mkdir(parents=True, exist_ok=True)
        json_path.write_text(json.dumps(result, indent=2) + "\n")
    widths = [max(len(str(r[i])) for r in [header, *rows]) for i in range(len(header))]
    print("  ".join(h.ljust(w) for h, w in zip(header, widths)))
    for r in rows:
        print("  ".join(str(c).ljust(w) for c, w in zip(r, widths)))


def exit_bad_input(prog: str, exc: Exception) -> NoReturn:
    """End a bench script on bad input the project's way: one line on stderr, exit code 2."""
    print(f"{prog}: error: {exc}", file=sys.stderr)
    raise SystemExit(2)
