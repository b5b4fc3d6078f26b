"""Shared helpers of the benchmarks: thread pinning, timing summaries, JSON + table output, the old entry points."""

from __future__ import annotations

import json
import statistics
import sys
from pathlib import Path
from typing import Any, NoReturn

from dinoreg_edge.core.threads import pin_threads
from dinoreg_edge.data.locations import SHARED_DATA
from dinoreg_edge.errors import InputError

DEFAULT_DATA = SHARED_DATA


def pairs_benchmark_setup(threads: int, data: Path) -> Path:
    """Set up a PyTorch-side pair benchmark: pin the threads (PyTorch's included) and return the
    redkitchen scan folder of ``data``."""
    import torch  # noqa: F401  (imported first so pin_threads pins it too)

    pin_threads(threads)
    scan = Path(data) / "redkitchen"
    if not scan.is_dir():
        raise InputError(f"real data not found at {scan}")
    return scan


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


def moved_to_cli(name: str) -> NoReturn:
    """``python -m dinoreg_edge.bench.<module>``, the older form: say which command it is now and exit 2
    (the bench layer sits below the command line, so it does not start the command itself)."""
    print(f"error: this benchmark is now a command: dinoreg-edge bench {name} (the same options)", file=sys.stderr)
    raise SystemExit(2)
