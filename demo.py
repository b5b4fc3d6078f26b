"""``dinoreg-edge demo``: the main job on what the project has today.

Until the trained default model lands (issue M5) there is no trained model to run, so the demo
says so plainly and runs the real pipeline with a fixed-seed *random-weight* reference model:
synthetic RGB-D pairs (or real pairs from a 3DMatch-format scan folder with ``--scan``) go through
preprocessing, the KPConv pyramid, DINOv2 + KPConv-FPN, patch fusion, the visual-geometric
transformer, coarse/fine matching and LGR; the result is compared with the ground truth. With random
weights the transforms are not expected to be right: the demo shows the pipeline runs end to end,
what each stage costs, and how far the untrained estimate is from the truth.
"""
from __future__ import annotations

import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from .runtime.lgr import relative_rotation_error_deg, relative_translation_error

RR_RRE_DEG = 15.0   # 3DMatch registration-recall style thresholds used for the demo summary
RR_RTE_M = 0.3


@dataclass
class DemoPair:
    name: str
    ref_color: np.ndarray
    ref_depth: np.ndarray
    src_color: np.ndarray
    src_depth: np.ndarray
    K: np.ndarray
    T: np.ndarray
    overlap: float | None


def synthetic_pairs(count: int, seed: int = 0) -> list[DemoPair]:
    """Deterministic synthetic pairs at overlaps spread over 0.3-0.7."""
    from .devices.synthetic import SyntheticScene

    pairs = []
    for i in range(count):
        scene = SyntheticScene(seed=seed + i)
        rng = np.random.default_rng(seed + 1000 + i)
        overlap = 0.3 + 0.4 * (i / max(1, count - 1))
        ref, src, T, measured = scene.sample_pair(overlap=overlap, rng=rng)
        pairs.append(DemoPair(f"synthetic-{i}", ref.color, ref.depth, src.color, src.depth, ref.K, T, measured))
    return pairs


def scan_pairs(scan: Path, count: int, gap: int = 20) -> list[DemoPair]:
    """Pairs (i, i + gap) from a 3DMatch / 7-Scenes scan folder."""
    from .image_io import read_color, read_depth
    from .runtime.errors import InputError

    intr = scan / "camera-intrinsics.txt"
    if not intr.is_file():
        raise InputError(f"{scan}: not a 3DMatch scan folder (no camera-intrinsics.txt)")
    K = np.loadtxt(intr)
    frames = sorted(scan.glob("frame-*.depth.png"))
    pairs = []
    for p in range(count):
        i = p * 2 * gap
        j = i + gap
        if j >= len(frames):
            break

        def load(k: int):
            stem = scan / f"frame-{k:06d}"
            return (read_color(f"{stem}.color.jpg"), read_depth(f"{stem}.depth.png"),
                    np.loadtxt(f"{stem}.pose.txt"))

        (c0, d0, p0), (c1, d1, p1) = load(i), load(j)
        pairs.append(DemoPair(f"{scan.name}:{i}-{j}", c0, d0, c1, d1, K, np.linalg.inv(p0) @ p1, None))
    return pairs


def run_demo(preset: str = "tiny", num_pairs: int = 3, scan: Path | None = None, threads: int = 2,
             seed: int = 0, progress: Any = None) -> dict[str, Any]:
    """Run the pipeline on the demo pairs; returns the JSON-ready summary."""
    import torch

    torch.set_num_threads(threads)
    from .model.config import build_preset
    from .model.dinoreg import build_model
    from .model.inputs import frame_from_rgbd

    config = build_preset(preset)
    model = build_model(config, seed=seed)
    pairs = scan_pairs(scan, num_pairs) if scan is not None else synthetic_pairs(num_pairs, seed)
    results = []
    for pair in pairs:
        t0 = time.perf_counter()
        ref = frame_from_rgbd(pair.ref_color, pair.ref_depth, pair.K, config)
        src = frame_from_rgbd(pair.src_color, pair.src_depth, pair.K, config)
        prep_ms = (time.perf_counter() - t0) * 1e3
        with torch.inference_mode():
            out = model(ref, src, transform=pair.T)
        total_ms = (time.perf_counter() - t0) * 1e3
        reg = out.registration
        T_est = reg.T if reg is not None else np.eye(4)
        rre = float(relative_rotation_error_deg(T_est[:3, :3], pair.T[:3, :3]))
        rte = float(relative_translation_error(T_est[:3, 3], pair.T[:3, 3]))
        results.append({
            "pair": pair.name,
            "overlap": pair.overlap,
            "points": [int(ref.geometry.pyramid.points[0].shape[0]), int(src.geometry.pyramid.points[0].shape[0])],
            "superpoints": [ref.geometry.num_superpoints, src.geometry.num_superpoints],
            "gt_patch_pairs": int(out.gt_node_corr_indices.shape[0]),
            "correspondences": 0 if out.correspondences is None else len(out.correspondences),
            "inliers": 0 if reg is None else int(reg.inlier_count),
            "status": "ok" if reg is not None and reg.success else "failed",
            "reason": "" if reg is None else reg.message,
            "T": T_est.tolist(),
            "T_gt": pair.T.tolist(),
            "gt_rotation_deg": float(relative_rotation_error_deg(np.eye(3), pair.T[:3, :3])),
            "gt_translation_m": float(np.linalg.norm(pair.T[:3, 3])),
            "RRE": rre,
            "RTE": rte,
            "registered": bool(rre < RR_RRE_DEG and rte < RR_RTE_M),
            "timings_ms": {"preprocess": prep_ms, **out.timings_ms, "total": total_ms},
        })
        if progress is not None:
            progress()
    return {
        "model": f"{preset} preset, random weights (seed {seed}) - NOT a trained model",
        "data": str(scan) if scan is not None else "synthetic (devices.synthetic, deterministic)",
        "pairs": results,
        "RR": float(np.mean([r["registered"] for r in results])) if results else 0.0,
        "RRE": float(np.median([r["RRE"] for r in results])) if results else float("nan"),
        "RTE": float(np.median([r["RTE"] for r in results])) if results else float("nan"),
        "ms_per_pair": float(np.median([r["timings_ms"]["total"] for r in results])) if results else float("nan"),
    }
