"""``dinoreg-edge demo``: register a few RGB-D pairs with the torch-free ONNX runtime on a bundle.

The bundle is the trained default, INT8-quantized, in ``models/default-int8`` (``--bundle`` points
anywhere else: ``models/default-fp32``, ``untrained:<preset>``, ...). The pairs are deterministic synthetic scenes
(:func:`synthetic_pairs`) or the pairs of a pairs file (``--pairs PAIRS.json``). Each estimate is
compared with the ground truth with the package's two recall definitions (:mod:`core.metrics`):
a demo pair *passes* when RRE < 2 deg and RTE < 0.05 m (``metrics.passes``), and the summary's
``RR`` is the 3DMatch registration recall, RMSE < 0.2 m over the source cloud (``metrics.is_registered``).
One PNG (:mod:`demo_figure`) shows the correspondences and the clouds before and
after alignment.
"""

from __future__ import annotations

import time
from collections.abc import Callable, Iterator
from pathlib import Path
from types import SimpleNamespace
from typing import Any

import numpy as np

from dinoreg_edge.core import metrics as M
from dinoreg_edge.core.paths import check_output_file
from dinoreg_edge.core.transforms import (
    relative_rotation_error_deg,
    relative_translation_error,
)
from dinoreg_edge.data.locations import MODELS_DIR
from dinoreg_edge.data.pairs import RGBDPair
from dinoreg_edge.errors import InputError

DEFAULT_BUNDLE = MODELS_DIR / "default-int8"
DEFAULT_FIGURE = Path("dinoreg-demo.png")
DEFAULT_COUNT = 3


# a demo pair is an RGB-D pair with its ground truth (T is always set)
DemoPair = RGBDPair


def synthetic_pairs(count: int, seed: int = 0) -> list[DemoPair]:
    """Deterministic synthetic pairs at overlaps spread over 0.3-0.7."""
    from dinoreg_edge.devices.synthetic import SyntheticScene

    pairs = []
    for i in range(count):
        scene = SyntheticScene(seed=seed + i)
        rng = np.random.default_rng(seed + 1000 + i)
        overlap = 0.3 + 0.4 * (i / max(1, count - 1))
        ref, src, T, measured = scene.sample_pair(overlap=overlap, rng=rng)
        pairs.append(DemoPair(f"synthetic-{i}", ref.color, ref.depth, src.color, src.depth, ref.K, T, measured))
    return pairs


def file_pairs(pairs_path: Path, root: Path | None = None, limit: int | None = None) -> tuple[int, Iterator[DemoPair]]:
    """The first ``limit`` pairs (all by default) of a pairs file: (count, lazy iterator of loaded pairs)."""
    from dinoreg_edge.data.pairs import load_pairs, read_pair

    doc = load_pairs(pairs_path, root)
    specs = doc.pairs if limit is None else doc.pairs[:limit]

    def load() -> Iterator[DemoPair]:
        for s in specs:
            yield read_pair(s)

    return len(specs), load()


def default_bundle() -> Path:
    """The trained default bundle (``models/default-int8``); InputError saying how to get it when absent."""
    if not (DEFAULT_BUNDLE / "manifest.json").is_file():
        fp32 = DEFAULT_BUNDLE.parent / "default-fp32"
        raise InputError(
            f"the default bundle is missing: {DEFAULT_BUNDLE} has no manifest.json; quantize the FP32 bundle with "
            f"`dinoreg-edge quantize {fp32} --calib SCAN_DIR --out {DEFAULT_BUNDLE}` (models/README.md has the "
            "exact command), or pass --bundle DIR (--bundle untrained:tiny runs a random-weight stand-in)"
        )
    return DEFAULT_BUNDLE


def resolve_demo_bundle(spec: str | Path | None, say: Callable[[str], None]) -> Path:
    """``None`` -> the default bundle; a folder or ``untrained:<preset>`` via :func:`run.resolve_bundle`."""
    if spec is None:
        return default_bundle()
    from dinoreg_edge.app.run import resolve_bundle

    # resolve_bundle reads a deploy config's 'bundle' field; a --bundle path is relative to the cwd
    return resolve_bundle(SimpleNamespace(bundle=str(spec), resolve=Path), say)


def describe_model(manifest) -> tuple[str, bool]:
    """(one-line description of the bundle's model from its manifest, whether it is random-weight)."""
    prov = manifest.provenance
    preset = manifest.model.get("preset", "?")
    precisions = sorted({s.precision for s in manifest.subgraphs})
    base = f"'{preset}' preset, {'/'.join(precisions)}"
    if prov.get("random_init"):
        return f"{base}, random weights (seed {prov.get('seed')}) - NOT a trained model", True
    ckpt = prov.get("checkpoint")
    sha = prov.get("checkpoint_sha256")
    origin = f"exported from checkpoint {ckpt}" if ckpt else "checkpoint not recorded in the manifest"
    if sha:
        origin += f" (sha256 {sha[:12]})"
    return f"{base}, {origin}", False


def _register_pairs(
    registrar: Any, pairs: Any, total: int, with_figure: bool, progress: Callable[[int, int], None] | None
) -> tuple[list[dict[str, Any]], list[Any]]:
    """Each pair registered end to end: its row (errors, timings) and, for the figure, its panel."""
    from dinoreg_edge.app.demo_figure import MAX_FIGURE_ROWS, figure_panel

    if progress is not None:
        progress(0, total)
    rows: list[dict[str, Any]] = []
    panels = []
    for pair in pairs:
        t0 = time.perf_counter()
        result = registrar.register_rgbd(pair.ref_color, pair.ref_depth, pair.src_color, pair.src_depth, pair.K)
        rows.append(_pair_row(pair, result, (time.perf_counter() - t0) * 1e3))
        if with_figure and len(panels) < MAX_FIGURE_ROWS:
            panels.append(figure_panel(pair, result, rows[-1]))
        if progress is not None:
            progress(len(rows), total)
    return rows, panels


def _median(values: list[float]) -> float:
    return float(np.median(values)) if values else float("nan")


def run_demo(
    bundle: str | Path | None = None,
    count: int = DEFAULT_COUNT,
    pairs_file: Path | None = None,
    root: Path | None = None,
    limit: int | None = None,
    figure: Path | None = DEFAULT_FIGURE,
    threads: int = 2,
    seed: int = 0,
    say: Callable[[str], None] = lambda m: None,
    progress: Callable[[int, int], None] | None = None,
    refine: str = "icp",
    acceptance: str = "bundle",
) -> dict[str, Any]:
    """Register the demo pairs with the bundle; returns the JSON-ready summary.

    Args:
        bundle: bundle folder, ``untrained:<preset>``, or None for :data:`DEFAULT_BUNDLE`.
        count: number of synthetic pairs (ignored with ``pairs_file``).
        pairs_file, root, limit: real pairs from a pairs file (root: image folder; limit: first N).
        figure: PNG to write (None: none).
        say: sink for progress messages (stderr in the CLI).
        progress: called with (pairs done, pairs in all) before the first pair and after each one.
        refine: 'icp' (verified ICP after LGR, :mod:`runtime.icp`) or 'off' (LGR only). Each row also
            gives the LGR estimate's own errors (``RRE_lgr``, ``RTE_lgr``).
        acceptance: 'bundle' (the bundle's calibrated acceptance rule, :mod:`runtime.acceptance`) or 'off'.
    """
    from dinoreg_edge.app.demo_figure import write_figure
    from dinoreg_edge.runtime.pipeline import Registrar

    if figure is not None:  # checked before any pair is computed
        figure = check_output_file(figure, "--figure", ".png", create_folder=False)
    path = resolve_demo_bundle(bundle, say)
    registrar = Registrar(path, threads=threads, refine=refine, acceptance=acceptance)
    model, random_weights = describe_model(registrar.bundle.manifest)
    total, pairs, data = _demo_pairs(count, pairs_file, root, limit, seed, say)
    rows, panels = _register_pairs(registrar, pairs, total, figure is not None, progress)
    written = None
    if figure is not None:
        written = write_figure(panels, figure, title=f"{model} on {data}", total=len(rows), say=say)
    return {
        "bundle": str(path),
        "model": model,
        "refine": str(registrar.settings.refine),
        "acceptance": acceptance if registrar.acceptance is not None else "off",
        "random_weights": random_weights,
        "data": data,
        "pairs": rows,
        **_summary_fields(rows),
        "figure": None if written is None else str(written),
    }


def _demo_pairs(
    count: int, pairs_file: Path | None, root: Path | None, limit: int | None, seed: int, say: Callable[[str], None]
) -> tuple[int, Iterator[DemoPair], str]:
    """(number of pairs, the pairs, what the data is) for the demo: a pairs file's, or synthetic ones."""
    if pairs_file is not None:
        total, pairs = file_pairs(pairs_file, root, limit)
        return total, pairs, str(pairs_file)
    say(f"rendering {count} synthetic pair(s)...")
    listed = synthetic_pairs(count, seed)
    return len(listed), iter(listed), f"synthetic (devices.synthetic, scene seeds {seed}..{seed + count - 1})"


def _pair_row(pair: DemoPair, result: Any, total_ms: float) -> dict[str, Any]:
    """The summary row of one registered pair: the estimate, its errors against the ground truth, timings."""
    rre = float(relative_rotation_error_deg(result.T[:3, :3], pair.T[:3, :3]))
    rte = float(relative_translation_error(result.T[:3, 3], pair.T[:3, 3]))
    T_lgr = result.T if result.T_lgr is None else result.T_lgr
    rmse = M.registration_rmse(M.rmse_source_cloud(pair.src_depth, pair.K), result.T, pair.T)
    return {
        "name": pair.name,
        "overlap": pair.overlap,
        "status": result.status,
        "reason": result.reason,
        "T": result.T.tolist(),
        "T_gt": pair.T.tolist(),
        "gt_rotation_deg": float(relative_rotation_error_deg(np.eye(3), pair.T[:3, :3])),
        "gt_translation_m": float(np.linalg.norm(pair.T[:3, 3])),
        "RRE": rre,
        "RTE": rte,
        "RRE_lgr": float(relative_rotation_error_deg(T_lgr[:3, :3], pair.T[:3, :3])),
        "RTE_lgr": float(relative_translation_error(T_lgr[:3, 3], pair.T[:3, 3])),
        "refinement": result.refinement,
        "RMSE": rmse,
        "registered": result.ok and M.is_registered(rmse),  # a refused pair is not an answer
        "passed": result.ok and M.passes(rre, rte),
        "inliers": int(result.inliers),
        "num_correspondences": int(result.num_correspondences),
        "confidence": float(result.confidence),
        "timings_ms": {**{k: float(v) for k, v in result.timings_ms.items()}, "total": total_ms},
    }


def _summary_fields(rows: list[dict[str, Any]]) -> dict[str, Any]:
    """The summary's aggregate fields over the pair rows (RR, pass rate, median errors and time, thresholds)."""
    return {
        "RR": float(np.mean([r["registered"] for r in rows])) if rows else 0.0,
        "passed": float(np.mean([r["passed"] for r in rows])) if rows else 0.0,
        "RRE": _median([r["RRE"] for r in rows]),
        "RTE": _median([r["RTE"] for r in rows]),
        "ms_per_pair": _median([r["timings_ms"]["total"] for r in rows]),
        "RR_definition": M.RR_DEFINITION,
        "pass_definition": M.PASS_DEFINITION,
        "thresholds": {
            "pass": {"RRE_deg": M.PASS_RRE_DEG, "RTE_m": M.PASS_RTE_M},
            "RR": {"RMSE_m": M.RMSE_THRESHOLD, "voxel_m": M.RMSE_VOXEL},
        },
    }


def stage_medians(rows: list[dict[str, Any]]) -> dict[str, float]:
    """Median ms of each stage over the pairs that reached it (stage order of first appearance)."""
    stages: list[str] = []
    for r in rows:
        stages += [k for k in r["timings_ms"] if k not in stages]
    return {k: _median([r["timings_ms"][k] for r in rows if k in r["timings_ms"]]) for k in stages}
