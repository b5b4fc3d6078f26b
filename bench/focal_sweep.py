"""Whether a scan's intrinsics agree with its poses: the ground truth's free space under scaled focal lengths.

    dinoreg-edge bench focal-sweep PAIRS.json [--scale 0.96 --scale 1.0 ...] [--bin 3DLoMatch] [--limit 12]

Under a pair's ground-truth pose and the right intrinsics, hardly any pixel of one frame lands in
space the other camera saw empty (the dense view check's *free space*, :mod:`runtime.view_check`):
0.1 % on the rendered living room. A focal length that is off scales every point sideways by the
same factor while its depth stays, a distortion no rigid pose undoes, so the free space under the
ground truth grows on either side of the focal the poses were made with. For up to ``--limit``
pairs of each bin (evenly spaced through the file), each focal scale ``s`` (fx and fy times s, the
principal point kept) is scored by the median and mean free space under the ground truth; the scale
with the lowest median is the one the scan's depth and poses agree on. The depth images alone are
read (no model). Prints JSON and a table.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np

from dinoreg_edge.bench.common import emit
from dinoreg_edge.bench.evaluate import binned_pairs
from dinoreg_edge.errors import InputError

DEFAULT_SCALES = tuple(round(0.9 + 0.02 * k, 2) for k in range(11))  # 0.90 ... 1.10


def focal_sweep(
    pairs_path: Path,
    root: Path | None = None,
    scales: tuple[float, ...] = DEFAULT_SCALES,
    bins: tuple[str, ...] = (),
    limit: int = 12,
    json_out: Path | None = None,
) -> dict[str, Any]:
    """Per bin and focal scale: median / mean free space under the ground truth (module docstring)."""
    if not scales or any(not (0.5 <= s <= 2.0) for s in scales):
        raise InputError(f"--scale: expected focal scales in [0.5, 2], got {list(scales)}")
    if limit < 1:
        raise InputError(f"--limit: expected at least 1 pair per bin, got {limit}")
    from dinoreg_edge.calib.perturb import scale_focal
    from dinoreg_edge.data.pairs import load_pairs, read_pair
    from dinoreg_edge.runtime.view_check import DepthView, view_agreement

    pf = load_pairs(pairs_path, root)
    by_bin: dict[str, list[Any]] = {}
    for spec in binned_pairs(pf.pairs, bins, pairs_path):
        by_bin.setdefault(spec.bin, []).append(spec)
    summary = []
    for bin_, specs in sorted(by_bin.items()):
        chosen = [specs[int(k)] for k in np.linspace(0, len(specs) - 1, min(limit, len(specs)))]
        pairs = [read_pair(s) for s in chosen]
        for s in scales:
            free = []
            for pair in pairs:
                K = scale_focal(pair.K, s)
                ref, src = DepthView.from_rgbd(None, pair.ref_depth, K), DepthView.from_rgbd(None, pair.src_depth, K)
                if ref is not None and src is not None:
                    free.append(view_agreement(ref, src, pair.T).free_space)
            summary.append(
                {
                    "bin": bin_,
                    "scale": float(s),
                    "pairs": len(free),
                    "free_space_median": float(np.median(free)) if free else None,
                    "free_space_mean": float(np.mean(free)) if free else None,
                }
            )
    best = {}
    for bin_ in by_bin:
        rows = [r for r in summary if r["bin"] == bin_ and r["free_space_median"] is not None]
        if rows:
            best[bin_] = min(rows, key=lambda r: r["free_space_median"])["scale"]
    result = {"pairs_file": str(pairs_path), "K": pf.K.tolist(), "summary": summary, "best_scale": best}
    table = [
        (
            r["bin"],
            f"{r['scale']:.2f}" + (" *" if best.get(r["bin"]) == r["scale"] else ""),
            str(r["pairs"]),
            "-" if r["free_space_median"] is None else f"{100 * r['free_space_median']:.1f}",
            "-" if r["free_space_mean"] is None else f"{100 * r['free_space_mean']:.1f}",
        )
        for r in summary
    ]
    emit(result, table, ("bin", "focal scale (* lowest)", "pairs", "free space % median", "mean"), json_out)
    return result
