"""Time and peak memory of one PyTorch reference forward pass on real RGB-D pairs.

    dinoreg-edge bench forward-pass [--preset standard] [--threads 2] [--pairs 3]
        [--repeats 3] [--data ../shared/data] [--json-out OUT]

Random weights (fixed seed): this measures cost, not accuracy. Pairs are redkitchen frames
(i, i + 20). Prints one JSON object and a table of per-stage medians (ms).
"""

from __future__ import annotations

import time
from pathlib import Path
from typing import Any

from dinoreg_edge.bench.common import DEFAULT_DATA, emit, moved_to_cli, pairs_benchmark_setup, summarize
from dinoreg_edge.core.memory import peak_rss_mb


def forward_pass(
    preset: str = "standard",
    threads: int = 2,
    pairs: int = 3,
    repeats: int = 3,
    data: Path = DEFAULT_DATA,
    json_out: Path | None = None,
) -> dict[str, Any]:
    """Time ``repeats`` forward passes (after a warm-up) on each of ``pairs`` pairs; print JSON and a table."""
    scan = pairs_benchmark_setup(threads, data)
    import numpy as np
    import torch

    from dinoreg_edge.data.scans import read_scan_rgbd, read_scene_intrinsics
    from dinoreg_edge.model.config import build_preset
    from dinoreg_edge.model.dinoreg import build_model, describe
    from dinoreg_edge.model.inputs import frame_from_rgbd

    K = read_scene_intrinsics(scan)

    def load(i: int):
        return read_scan_rgbd(scan, i)

    cfg = build_preset(preset)
    model = build_model(cfg, seed=0)
    rss_model = peak_rss_mb()
    stage_samples: dict[str, list[float]] = {}
    totals, prep, points, superpoints = [], [], [], []
    for p in range(pairs):
        i = 40 * p
        (c0, d0, _), (c1, d1, _) = load(i), load(i + 20)
        t0 = time.perf_counter()
        ref, src = frame_from_rgbd(c0, d0, K, cfg), frame_from_rgbd(c1, d1, K, cfg)
        prep.append((time.perf_counter() - t0) * 1e3 / 2)
        points.append(int(ref.geometry.pyramid.points[0].shape[0]))
        superpoints.append(ref.geometry.num_superpoints)
        for r in range(repeats + 1):  # first run is a warm-up
            with torch.inference_mode():
                t0 = time.perf_counter()
                out = model(ref, src, transform=None)
                total = (time.perf_counter() - t0) * 1e3
            if r == 0:
                continue
            totals.append(total)
            for k, v in out.timings_ms.items():
                stage_samples.setdefault(k, []).append(v)
    stages = {k: summarize(v) for k, v in stage_samples.items()}
    result = {
        "preset": preset,
        "threads": threads,
        "pairs": pairs,
        "repeats": repeats,
        "params": describe(model),
        "points_per_cloud_median": float(np.median(points)),
        "superpoints_per_cloud_median": float(np.median(superpoints)),
        "preprocess_ms_per_frame": summarize(prep),
        "forward_ms": summarize(totals),
        "stages_ms": stages,
        "peak_rss_mb": peak_rss_mb(),
        "rss_after_model_build_mb": rss_model,
    }
    rows = [(k, f"{v['median']:.1f}", f"{v['min']:.1f}", f"{v['max']:.1f}") for k, v in stages.items()]
    rows.append(
        (
            "forward (total)",
            f"{result['forward_ms']['median']:.1f}",
            f"{result['forward_ms']['min']:.1f}",
            f"{result['forward_ms']['max']:.1f}",
        )
    )
    rows.append(("preprocess / frame", f"{result['preprocess_ms_per_frame']['median']:.1f}", "", ""))
    rows.append(("peak RSS (MiB)", f"{result['peak_rss_mb']:.0f}", "", ""))
    emit(result, rows, ("stage", "median ms", "min", "max"), json_out)
    return result


if __name__ == "__main__":
    moved_to_cli("forward-pass")
