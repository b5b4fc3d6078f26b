"""``dinoreg-edge bench forward-pass``: one PyTorch reference forward pass, timed (bench/forward_pass.py)."""

from __future__ import annotations

from dinoreg_edge.cli.options import DataDir, JsonOut, Preset, RedkitchenPairs, Repeats, Threads
from dinoreg_edge.data.locations import SHARED_DATA


def command(
    preset: Preset = "standard",
    threads: Threads = 2,
    pairs: RedkitchenPairs = 3,
    repeats: Repeats = 3,
    data: DataDir = SHARED_DATA,
    json_out: JsonOut = None,
) -> None:
    """Time and peak memory of the PyTorch reference forward pass per stage (needs torch)."""
    from dinoreg_edge.bench.forward_pass import forward_pass

    forward_pass(preset, threads, pairs, repeats, data, json_out)
