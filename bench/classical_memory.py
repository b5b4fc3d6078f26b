"""What the classical second opinion adds to the edge process: resident memory and time of its first run.

    dinoreg-edge bench classical-memory [--bundle models/default-int8] [--data ../shared/data]

A learned pair never loads Open3D (:mod:`runtime.classical` imports it on the fallback path only).
This registers one real RGB-D pair (redkitchen frames 0 and 40) with the fallback off, reads the
process's resident memory (``/proc/self/statm``), then runs the classical candidate on the same
prepared frames three times (FPFH + RANSAC + the runtime's ICP): the first run pays for importing
Open3D and its OpenMP pool, the later ones are the steady cost. Prints JSON and a table.
"""

from __future__ import annotations

import sys
import time
from pathlib import Path
from typing import Any

from dinoreg_edge.bench.common import emit
from dinoreg_edge.core.memory import current_rss_mb, peak_rss_mb
from dinoreg_edge.core.threads import pin_threads
from dinoreg_edge.data.locations import MODELS_DIR, SHARED_DATA


def classical_memory(
    bundle: Path = MODELS_DIR / "default-int8", data: Path = SHARED_DATA, threads: int = 2, json_out: Path | None = None
) -> dict[str, Any]:
    pin_threads(threads)
    from dinoreg_edge.data.pairs import read_rgbd
    from dinoreg_edge.data.scenes import find_scenes
    from dinoreg_edge.runtime.pipeline import Registrar

    (scene,) = find_scenes(data / "redkitchen")
    frames = [scene.frames[0], scene.frames[40]]
    images = [read_rgbd(f.color, f.depth, scene.depth_scale) for f in frames]
    registrar = Registrar(bundle, threads=threads, fallback="off")
    ref, src = (registrar.prepare_rgbd(c, d, scene.K) for c, d in images)
    learned = registrar.register(ref, src)
    loaded_before = "open3d" in sys.modules
    before = current_rss_mb()
    runs = []
    for _ in range(3):
        t0 = time.perf_counter()
        registrar._classical_step(ref, src, learned)
        runs.append({"ms": round((time.perf_counter() - t0) * 1e3, 1), "rss_mb": current_rss_mb()})
    result = {
        "pair": f"redkitchen:{frames[0].index}-{frames[1].index}",
        "threads": threads,
        "open3d_loaded_before": loaded_before,
        "rss_before_mb": before,
        "rss_after_first_mb": runs[0]["rss_mb"],
        "added_by_first_mb": None if before is None else round(runs[0]["rss_mb"] - before, 1),
        "added_after_three_mb": None if before is None else round(runs[-1]["rss_mb"] - before, 1),
        "peak_rss_mb": round(peak_rss_mb(), 1),
        "runs": runs,
    }
    rows = [(str(k + 1), f"{r['ms']:.0f}", f"{r['rss_mb']:.0f}") for k, r in enumerate(runs)]
    print(f"resident before the classical path: {before:.0f} MiB (open3d loaded: {loaded_before})")
    emit(result, rows, ("classical run", "ms", "resident MiB after"), json_out)
    return result
