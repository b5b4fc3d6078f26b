"""FP32 ONNX runtime vs PyTorch eager, end to end and per stage, on the same real RGB-D pairs.

    dinoreg-edge bench runtime-vs-torch [--preset standard] [--bundle DIR] [--threads 2]
        [--pairs 3] [--repeats 3] [--data ../shared/data] [--json-out OUT]

Without ``--bundle`` a random-init bundle of ``--preset`` (seed 0) is exported to a temporary folder
and compared with the identical PyTorch model. Both sides get the same frames and preprocessing;
the two run alternately within one process so machine noise hits both. Prints JSON and a table of
medians (ms) with the PyTorch / runtime ratio.
"""

from __future__ import annotations

import tempfile
import time
from pathlib import Path
from typing import Any

from dinoreg_edge.bench.common import DEFAULT_DATA, emit, moved_to_cli, pairs_benchmark_setup
from dinoreg_edge.core.memory import peak_rss_mb
from dinoreg_edge.data.scans import read_scan_rgbd, read_scene_intrinsics

# runtime stage -> comparable PyTorch stage
STAGES = {
    "preprocess+geometry": (("ref_geometry", "src_geometry"), ("preprocess",)),
    "visual": (("ref_visual", "src_visual", "ref_mapping", "src_mapping"), ("visual",)),
    "geometric": (("ref_geometric", "src_geometric", "geometric"), ("geometric",)),
    "fusion+transformer": (("fusion",), ("fusion", "transformer")),
    "coarse_matching": (("coarse_matching",), ("coarse_matching",)),
    "fine_matching": (("fine_matching",), ("fine_matching",)),
    "correspondences+lgr": (("correspondences", "lgr"), ("registration",)),
}


def runtime_vs_torch(
    preset: str = "standard",
    bundle: Path | None = None,
    threads: int = 2,
    pairs: int = 3,
    repeats: int = 3,
    data: Path = DEFAULT_DATA,
    json_out: Path | None = None,
) -> dict[str, Any]:
    """Time both sides alternately on ``pairs`` pairs (``repeats`` rounds after a warm-up); print JSON and a table."""
    scan = pairs_benchmark_setup(threads, data)
    given = bundle
    import numpy as np
    import torch

    from dinoreg_edge.export.command import run_export
    from dinoreg_edge.model.checkpoint import load_model
    from dinoreg_edge.model.config import build_preset
    from dinoreg_edge.model.dinoreg import build_model
    from dinoreg_edge.model.inputs import frame_from_rgbd
    from dinoreg_edge.runtime.pipeline import Registrar

    tmp = None
    if bundle is None:
        tmp = tempfile.TemporaryDirectory()
        bundle = Path(tmp.name) / "bundle"
        run_export(None, bundle, preset, None, True, 0, scan, 1)
        model = build_model(build_preset(preset), seed=0)
    else:
        import json

        manifest = json.loads((bundle / "manifest.json").read_text())
        ckpt = manifest["provenance"].get("checkpoint")
        if manifest["provenance"].get("random_init"):
            model = build_model(build_preset(manifest["model"]["preset"]), seed=manifest["provenance"]["seed"])
        else:
            model, _ = load_model(ckpt)
    # the same stages as the PyTorch model: no ICP, and the network in metres (model scale 1)
    registrar = Registrar(bundle, threads=threads, refine="off", model_scale=1.0)
    cfg = model.config
    K = read_scene_intrinsics(scan)

    def load(i: int):
        return read_scan_rgbd(scan, i)[:2]

    rt_stage: dict[str, list[float]] = {k: [] for k in STAGES}
    pt_stage: dict[str, list[float]] = {k: [] for k in STAGES}
    rt_total, pt_total = [], []
    for p in range(pairs):
        (c0, d0), (c1, d1) = load(60 * p), load(60 * p + 20)
        for r in range(repeats + 1):  # the first round warms up both
            t0 = time.perf_counter()
            with torch.inference_mode():
                ref, src = frame_from_rgbd(c0, d0, K, cfg), frame_from_rgbd(c1, d1, K, cfg)
                prep = (time.perf_counter() - t0) * 1e3
                out = model(ref, src)
            pt = (time.perf_counter() - t0) * 1e3
            t0 = time.perf_counter()
            result = registrar.register(registrar.prepare_rgbd(c0, d0, K), registrar.prepare_rgbd(c1, d1, K))
            rt = (time.perf_counter() - t0) * 1e3
            if r == 0:
                continue
            rt_total.append(rt)
            pt_total.append(pt)
            pt_times = {**out.timings_ms, "preprocess": prep}
            for stage, (rt_keys, pt_keys) in STAGES.items():
                rt_stage[stage].append(sum(result.timings_ms.get(k, 0.0) for k in rt_keys))
                pt_stage[stage].append(sum(pt_times.get(k, 0.0) for k in pt_keys))
    med = lambda v: float(np.median(v))  # noqa: E731
    stages = {
        s: {
            "runtime_ms": med(rt_stage[s]),
            "pytorch_ms": med(pt_stage[s]),
            "ratio": med(pt_stage[s]) / max(med(rt_stage[s]), 1e-9),
        }
        for s in STAGES
    }
    result_json = {
        "preset": cfg.name,
        "threads": threads,
        "pairs": pairs,
        "repeats": repeats,
        "bundle": str(given) if given else "random-init export (seed 0)",
        "end_to_end": {
            "runtime_ms": med(rt_total),
            "pytorch_ms": med(pt_total),
            "speedup": med(pt_total) / med(rt_total),
        },
        "stages": stages,
        "peak_rss_mb": peak_rss_mb(),
    }
    rows = [(s, f"{v['pytorch_ms']:.1f}", f"{v['runtime_ms']:.1f}", f"{v['ratio']:.2f}x") for s, v in stages.items()]
    e = result_json["end_to_end"]
    rows.append(("END TO END", f"{e['pytorch_ms']:.1f}", f"{e['runtime_ms']:.1f}", f"{e['speedup']:.2f}x"))
    emit(result_json, rows, ("stage", "PyTorch ms", "runtime ms", "PyTorch/runtime"), json_out)
    if tmp is not None:
        tmp.cleanup()
    return result_json


if __name__ == "__main__":
    moved_to_cli("runtime-vs-torch")
