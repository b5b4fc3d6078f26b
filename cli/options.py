"""Options shared by several commands, declared once (same flag, type, default and help everywhere).

* ``--threads N``: the CPU thread budget, at most the CPUs (more warns once and uses the CPU count).
* ``--json``: print one JSON object to stdout (progress and messages go to stderr).
* ``--json-out PATH``: write the command's results as JSON to a file.
* ``--root DIR``: the folder a pairs file's image paths are relative to (default: the pairs file's folder).
* ``--refine icp|off``: what runs after LGR.
* ``--acceptance bundle|view-rule|off``: the acceptance rule stored in the bundle (README "Acceptance"), its
  thresholds without its verifier, or none.
* ``--model-scale auto|S``: the network's unit of length (README "Model scale").
* ``--bundle``, ``--data``, ``--preset``, ``--repeats``, ``--pairs N``: the benchmarks' (``bench ...``).
"""

from __future__ import annotations

from pathlib import Path
from typing import Annotated

import typer

from dinoreg_edge.core.threads import bounded_threads


def _bounded_threads(value: int | None) -> int | None:
    """Every command's --threads, bounded by the CPUs in one place (None: the command's own default)."""
    return None if value is None else bounded_threads(value, "--threads")


Threads = Annotated[
    int, typer.Option("--threads", min=1, callback=_bounded_threads, help="CPU thread budget (default: 2).")
]
JsonStdout = Annotated[bool, typer.Option("--json", help="Print one JSON object to stdout (progress goes to stderr).")]
JsonOut = Annotated[Path | None, typer.Option("--json-out", help="Write the results as JSON to this file.")]
PairsRoot = Annotated[
    Path | None,
    typer.Option(
        "--root", help="Folder the pairs file's image paths are relative to (default: the pairs file's folder)."
    ),
]
REFINE_HELP = "After LGR: icp (point-to-plane ICP, kept when the learned correspondences verify it) or off (the LGR estimate; 'none' is a deprecated spelling)."
Refine = Annotated[str, typer.Option("--refine", help=REFINE_HELP)]
ThreadsFromDeploy = Annotated[
    int | None,
    typer.Option(
        "--threads",
        min=1,
        callback=_bounded_threads,
        help="CPU thread budget (default: deploy.yaml runtime.threads, else 2).",
    ),
]
RefineModes = Annotated[
    list[str] | None,
    typer.Option("--refine", help=REFINE_HELP + " Repeatable: one row per mode (bundles only; default icp)."),
]
ACCEPTANCE_HELP = (
    "bundle: return 'failed' for estimates the bundle's calibrated acceptance rule does not trust "
    "(frames of different places; none when the bundle has no rule); view-rule: its thresholds "
    "without its pose verifier (more right answers on unseen scenes, more mirror-like places "
    "accepted); off: accept every estimate."
)
Acceptance = Annotated[str, typer.Option("--acceptance", help=ACCEPTANCE_HELP)]
MODEL_SCALE_HELP = (
    "The network's unit of length: auto (coarser for room-scale frames, chosen per pair from the "
    "depth) or a number >= 1 (the network sees lengths divided by it; 1: metres)."
)
ModelScale = Annotated[str, typer.Option("--model-scale", help=MODEL_SCALE_HELP)]
FALLBACK_HELP = (
    "When the learned estimate is refused: classical (FPFH + RANSAC on the dense clouds, refined by ICP "
    "and judged by the pose verifier; its pose is returned when verified) or off."
)
Fallback = Annotated[str, typer.Option("--fallback", help=FALLBACK_HELP + " Default: classical (runtime.fallback).")]
FallbackModes = Annotated[
    list[str] | None,
    typer.Option(
        "--fallback", help=FALLBACK_HELP + " Repeatable: one row per mode (bundles only; default off: the model alone)."
    ),
]

# the benchmarks' (`dinoreg-edge bench ...`) shared options
BundleDir = Annotated[Path, typer.Option("--bundle", help="Exported bundle folder.")]
DataDir = Annotated[
    Path, typer.Option("--data", help="The shared data folder (redkitchen, apc-shelf, tum-fr1-xyz, kitti-object).")
]
Preset = Annotated[str, typer.Option("--preset", help="Model preset (random weights, seed 0, unless said otherwise).")]
Repeats = Annotated[int, typer.Option("--repeats", min=1, help="Timed repeats (after an untimed warm-up where noted).")]
RedkitchenPairs = Annotated[
    int, typer.Option("--pairs", min=1, help="Number of real redkitchen pairs (frames i, i + 20).")
]
