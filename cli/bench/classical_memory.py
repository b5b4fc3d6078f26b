"""``dinoreg-edge bench classical-memory``: what the classical second opinion adds to the process (bench/classical_memory.py)."""

from __future__ import annotations

from dinoreg_edge.cli.options import BundleDir, DataDir, JsonOut, Threads
from dinoreg_edge.data.locations import MODELS_DIR, SHARED_DATA


def command(
    bundle: BundleDir = MODELS_DIR / "default-int8",
    data: DataDir = SHARED_DATA,
    threads: Threads = 2,
    json_out: JsonOut = None,
) -> None:
    """Resident memory and time the classical second opinion (Open3D) adds to a process that registered a pair."""
    from dinoreg_edge.bench.classical_memory import classical_memory

    classical_memory(bundle, data, threads, json_out)
