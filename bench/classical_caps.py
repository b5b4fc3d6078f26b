"""What the classical second opinion's caps cost and buy: its time and how often it is right.

    dinoreg-edge bench classical-caps PAIRS.json [--max-points 6000 --max-points 4000]
        [--max-iterations 100000 --max-iterations 20000] [--bin 3DLoMatch] [--seed 0]

FPFH + RANSAC's cost grows with the points of the voxelised clouds (:mod:`runtime.classical`: the
voxel grows by 1.25 until neither cloud keeps more than ``max_points``) and, where few matches are
right (low overlap), with RANSAC's iteration cap, which it then runs to. For every pair of the file
(or of its ``--bin``), each combination of the caps in turn on the same prepared frames - the runtime's dense clouds,
its FPFH + RANSAC, its ICP from the RANSAC pose (:meth:`runtime.pipeline.Registrar.refine_classical`)
- is timed and scored against the pair's ground truth: right (RMSE < 0.2 m) and fine (RRE < 2 deg,
RTE < 5 cm), whatever the verifier would say. The caps alternate in order from pair to pair, so
that a slow spell of a shared machine does not fall on one of them. RANSAC is seeded (``--seed``): a
few pairs of a bin change outcome from one seed to the next, so compare caps over several seeds. Prints JSON and a table per bin
and cap: pairs right, fine, p50 / p90 of the classical stage and of the ICP after it.
"""

from __future__ import annotations

import dataclasses
import time
from pathlib import Path
from typing import Any

import numpy as np

from dinoreg_edge.bench.common import emit
from dinoreg_edge.bench.evaluate import binned_pairs
from dinoreg_edge.core import metrics as M
from dinoreg_edge.core.threads import pin_threads
from dinoreg_edge.data.locations import MODELS_DIR
from dinoreg_edge.errors import InputError


def _score(T: np.ndarray, spec: Any, eval_cloud: np.ndarray) -> tuple[bool, bool]:
    rre, rte = M.rotation_translation_error(T, spec.T)
    return bool(M.is_registered(M.registration_rmse(eval_cloud, T, spec.T))), bool(M.passes(rre, rte))


def classical_caps(
    pairs_path: Path,
    root: Path | None = None,
    caps: tuple[int, ...] = (6000, 4000),
    iterations: tuple[int, ...] = (),
    bins: tuple[str, ...] = (),
    bundle: Path = MODELS_DIR / "default-int8",
    threads: int = 2,
    json_out: Path | None = None,
    seed: int = 0,
) -> dict[str, Any]:
    """Per bin and caps (points, iterations): pairs right / fine, and the classical candidate's time."""
    if not caps or any(c < 100 for c in caps):
        raise InputError(f"--max-points: expected caps of at least 100 points, got {list(caps)}")
    from dinoreg_edge.runtime.classical import ClassicalSettings

    iterations = iterations or (ClassicalSettings().max_iterations,)  # the runtime's
    if any(i < 1 for i in iterations):
        raise InputError(f"--max-iterations: expected caps of at least 1 iteration, got {list(iterations)}")
    variants = [(int(c), int(i)) for c in caps for i in iterations]
    pin_threads(threads)
    from dinoreg_edge.data.pairs import load_pairs, read_pair
    from dinoreg_edge.runtime.classical import classical_estimate
    from dinoreg_edge.runtime.pipeline import Registrar

    pf = load_pairs(pairs_path, root)
    specs = binned_pairs(pf.pairs, bins, pairs_path)
    registrar = Registrar(bundle, threads=threads, fallback="off")
    rows: list[dict[str, Any]] = []
    t0 = time.perf_counter()
    for n, spec in enumerate(specs, 1):
        pair = read_pair(spec)
        ref, src = (
            registrar.prepare_rgbd(c, d, spec.K, lazy=True)
            for c, d in ((pair.ref_color, pair.ref_depth), (pair.src_color, pair.src_depth))
        )
        registrar.icp_target(ref)  # built once, outside the timed stages (a stream has it already)
        eval_cloud = M.rmse_source_cloud(pair.src_depth, spec.K)
        for cap, its in variants if n % 2 else variants[::-1]:
            settings = dataclasses.replace(registrar.classical, max_points=cap, max_iterations=its, seed=seed)
            t1 = time.perf_counter()
            estimate = classical_estimate(registrar.dense_points(ref), registrar.dense_points(src), settings)
            t2 = time.perf_counter()
            T, _ = registrar.refine_classical(ref, src, estimate.T)
            t3 = time.perf_counter()
            right, fine = _score(T, spec, eval_cloud)
            rows.append(
                {
                    "pair": n - 1,
                    "bin": spec.bin,
                    "cap": cap,
                    "iterations": its,
                    "right": right,
                    "fine": fine,
                    "points": list(estimate.points),
                    "classical_ms": (t2 - t1) * 1e3,
                    "icp_ms": (t3 - t2) * 1e3,
                }
            )
        if n % 10 == 0 or n == len(specs):
            rate = n / (time.perf_counter() - t0)
            print(f"{n}/{len(specs)} pairs, ETA {(len(specs) - n) / rate:.0f} s", flush=True)
    summary = []
    for bin_ in sorted({r["bin"] for r in rows}):
        for cap, its in variants:
            sel = [r for r in rows if r["bin"] == bin_ and (r["cap"], r["iterations"]) == (cap, its)]
            ms, icp = np.array([r["classical_ms"] for r in sel]), np.array([r["icp_ms"] for r in sel])
            summary.append(
                {
                    "bin": bin_,
                    "cap": cap,
                    "iterations": its,
                    "pairs": len(sel),
                    "right": sum(r["right"] for r in sel),
                    "fine": sum(r["fine"] for r in sel),
                    "classical_ms_p50": float(np.median(ms)),
                    "classical_ms_p90": float(np.percentile(ms, 90)),
                    "icp_ms_p50": float(np.median(icp)),
                }
            )
    result = {
        "pairs_file": str(pairs_path),
        "bundle": str(bundle),
        "threads": threads,
        "caps": list(caps),
        "iterations": list(iterations),
        "seed": seed,
        "summary": summary,
        "rows": rows,
    }
    table = [
        (
            s["bin"],
            str(s["cap"]),
            str(s["iterations"]),
            str(s["pairs"]),
            str(s["right"]),
            str(s["fine"]),
            f"{s['classical_ms_p50']:.0f} / {s['classical_ms_p90']:.0f}",
            f"{s['icp_ms_p50']:.0f}",
        )
        for s in summary
    ]
    emit(
        result,
        table,
        ("bin", "max points", "max iterations", "pairs", "right", "fine", "FPFH + RANSAC ms p50 / p90", "ICP ms p50"),
        json_out,
    )
    return result
