"""``dinoreg-edge bench calibrate-neighbors``: KPConv neighbour limits on real frames (bench/calibrate_neighbors.py)."""

from __future__ import annotations

from dinoreg_edge.cli.options import DataDir
from dinoreg_edge.data.locations import SHARED_DATA


def command(data: DataDir = SHARED_DATA) -> None:
    """KPConv neighbour limits of the indoor and outdoor pyramids, calibrated on real frames."""
    from dinoreg_edge.bench.calibrate_neighbors import calibrate_neighbors

    calibrate_neighbors(data)
