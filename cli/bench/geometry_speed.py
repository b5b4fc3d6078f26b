"""``dinoreg-edge bench geometry-speed``: geometry preprocessing speed per cloud size (bench/geometry_speed.py)."""

from __future__ import annotations

from dinoreg_edge.cli.options import DataDir, JsonOut, Repeats, Threads
from dinoreg_edge.data.locations import SHARED_DATA


def command(threads: Threads = 2, repeats: Repeats = 5, data: DataDir = SHARED_DATA, json_out: JsonOut = None) -> None:
    """Geometry preprocessing time (back-projection, voxels, pyramid) for 2k, 10k and 30k points."""
    from dinoreg_edge.bench.geometry_speed import geometry_speed

    geometry_speed(threads, repeats, data, json_out)
