"""``dinoreg-edge pairs``: a pairs file (RGBD-3DMatch / RGBD-3DLoMatch construction) from scan folders."""

from __future__ import annotations

import sys
from pathlib import Path
from typing import Annotated

import typer

from dinoreg_edge.cli.progress import progress
from dinoreg_edge.core.paths import check_output_file


def _names(text: str | None) -> list[str] | None:
    return None if text is None else [n.strip() for n in text.split(",") if n.strip()]


def command(
    scan: Annotated[
        list[Path],
        typer.Argument(
            help="Scene folders: 3DMatch / 7-Scenes scans (recorder folders too), TUM RGB-D "
            "sequences, or folders of them; one pairs file over all."
        ),
    ],
    out: Annotated[Path, typer.Option("--out", help="Pairs file (JSON) to write.")],
    every: Annotated[int, typer.Option("--every", help="Frame step between samples (3DMatch: 50).")] = 50,
    group_size: Annotated[
        int, typer.Option("--group-size", help="Samples per group; all pairs in a group are traversed.")
    ] = 60,
    max_samples: Annotated[int, typer.Option("--max-samples", help="Cap on samples per scene (test set: 100).")] = 100,
    frames: Annotated[
        str | None, typer.Option("--frames", help="Frame index range A:B (B exclusive) before sampling.")
    ] = None,
    min_overlap: Annotated[float, typer.Option("--min-overlap", help="Keep pairs with at least this overlap.")] = 0.05,
    voxel: Annotated[
        float, typer.Option("--voxel", help="Voxel size (m) of the clouds the overlap is computed on.")
    ] = 0.025,
    overlap_radius: Annotated[float, typer.Option("--overlap-radius", help="Overlap neighbour radius (m).")] = 0.0375,
    overlap_mode: Annotated[
        str, typer.Option("--overlap-mode", help="Overlap direction: src, ref, max or mean.")
    ] = "src",
    bins: Annotated[
        str | None, typer.Option("--bins", help="NAME=LO:HI,... (default 3DMatch=0.3:0.7,3DLoMatch=0.1:0.3).")
    ] = None,
    scenes: Annotated[
        str | None, typer.Option("--scenes", help="Only these scenes (folder names, comma separated).")
    ] = None,
    exclude_scenes: Annotated[
        str | None, typer.Option("--exclude-scenes", help="Leave out these scenes (held back for validation).")
    ] = None,
    root: Annotated[
        Path | None,
        typer.Option("--root", help="Write image paths relative to this folder (default: the pairs file's folder)."),
    ] = None,
) -> None:
    """Build a pairs file (RGBD-3DMatch / RGBD-3DLoMatch construction) from scenes with ground-truth poses.

    Each scene keeps its own intrinsics and depth units (TUM: 5000 per metre, the published
    freiburg1/2/3 calibration when the folder name says which and no calibration file is in it).
    --frames counts frames of each scene (TUM: associated frames in time order).
    """
    from rich.console import Console
    from rich.table import Table

    from dinoreg_edge.data.pair_builder import build_pairs, parse_frame_range
    from dinoreg_edge.data.pairs import parse_bins, write_pairs

    check_output_file(out, "--out", ".json")  # before the overlaps are computed
    bins_ = parse_bins(bins)
    frame_range = parse_frame_range(frames)
    err = Console(stderr=True)
    with progress("pair overlaps", "pairs", console=err) as report:
        doc = build_pairs(
            scan,
            every,
            group_size,
            max_samples,
            min_overlap,
            bins_,
            voxel,
            overlap_radius,
            frame_range,
            report,
            overlap_mode=overlap_mode,
            scenes=_names(scenes),
            exclude_scenes=_names(exclude_scenes),
        )
    write_pairs(doc, out, root)
    table = Table(title=f"pairs written to {out}")
    for col in ("traversed", "kept (>= min overlap)", *doc["params"]["bins"], "no bin"):
        table.add_column(col)
    c = doc["counts"]
    table.add_row(str(c["traversed"]), str(c["total"]), *[str(c[b]) for b in doc["params"]["bins"]], str(c["none"]))
    Console(width=None if sys.stdout.isatty() else 120).print(table)
