"""Benchmark runner: a method over a pairs file -> 3DMatch-protocol metrics, JSON + per-pair CSV + table.

Methods: an exported bundle (the torch-free runtime), a PyTorch checkpoint (the reference model;
torch is imported only for this), or a classical baseline (:mod:`bench.baselines`).

Per pair: the images are read, the method registers src to ref and is timed (wall clock, images in
memory -> T, on ``threads`` pinned threads; disk reads and metric computation excluded; for the
baselines their own registration time, see :class:`~bench.baselines.BaselineResult`), then
:func:`core.metrics.pair_metrics` scores it against the pair's ground truth. PIR is computed only
where the method selects superpoint pairs (bundle, checkpoint); baselines report it as null.

Summary keys (``scene_mean`` values, the 3DMatch protocol's mean of per-scene means; see
:mod:`core.metrics`): ``n``, ``PIR``, ``IR``, ``FMR``, ``RR``, ``pass`` (fractions 0-1), ``RRE`` (deg) and
``RTE`` (m) as means over *registered* pairs (GeoTransformer), ``RRE_median_all`` /
``RTE_median_all`` (medians over all pairs), ``KITTI_RR``, ``ms_per_pair`` (mean), ``failed``,
plus ``bin``, ``method``, ``scenes``, ``pair_mean`` and ``per_scene`` blocks and the run settings.
"""

from __future__ import annotations

import csv
import dataclasses
import json
import math
import time
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from dinoreg_edge.core import metrics as M
from dinoreg_edge.core.threads import pin_threads
from dinoreg_edge.data.pairs import PairSpec, load_pairs
from dinoreg_edge.errors import GeometryError, InputError
from dinoreg_edge.runtime.model_scale import ModelScaleRule, pose_to_model_units
from dinoreg_edge.runtime.settings import parse_mode

ProgressFn = Callable[[int, int], None]
# --------------------------------------------------------------------------------------------------
# methods: each returns (T, correspondences | None, superpoint PIR | None, status, reason, ms)

MethodFn = Callable[[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray], dict[str, Any]]


def _baseline_method(name: str) -> MethodFn:
    from dinoreg_edge.bench.baselines import get_baseline

    fn = get_baseline(name)

    def run(rc, rd, sc, sd, K, T_gt):
        r = fn(rc, rd, sc, sd, K)
        return {"T": r.T, "corr": r.correspondences, "PIR": None, "status": r.status, "reason": r.reason, "ms": r.ms}

    return run


def _bundle_method(
    bundle_dir: Path,
    threads: int,
    refine: str = "icp",
    acceptance: str = "off",
    model_scale: str | float = "auto",
    fallback: str = "off",
) -> MethodFn:
    from dinoreg_edge.runtime.pipeline import Registrar

    # by default the registration itself, every estimate kept: RR counts how often the pose is
    # right (the acceptance rule's own false-accept / false-reject rates are bench/acceptance.py's
    # job); acceptance 'bundle' measures what register / run return, a refused pair counting as missed
    registrar = Registrar(
        bundle_dir, threads=threads, refine=refine, acceptance=acceptance, model_scale=model_scale, fallback=fallback
    )

    def run(rc, rd, sc, sd, K, T_gt):
        t0 = time.perf_counter()
        try:
            ref, src = registrar.prepare_rgbd_pair(rc, rd, sc, sd, K)
        except GeometryError as exc:
            return {
                "T": np.eye(4),
                "corr": None,
                "PIR": None,
                "status": "failed",
                "reason": str(exc),
                "ms": (time.perf_counter() - t0) * 1e3,
            }
        result = registrar.register(ref, src)
        ms = (time.perf_counter() - t0) * 1e3
        # the geometry is in the model's units (runtime.model_scale): the ground truth too
        pir = (
            M.patch_inlier_ratio_from_geometry(
                ref.geometry,
                src.geometry,
                result.superpoint_pairs,
                pose_to_model_units(T_gt, ref.scale),
                M.PATCH_RADIUS / ref.scale,
            )
            if len(result.superpoint_pairs)
            else None
        )
        return {
            "T": result.T,
            "corr": (result.ref_points, result.src_points),
            "PIR": pir,
            "status": result.status,
            "reason": result.reason,
            "ms": ms,
        }

    return run


def _checkpoint_method(path: Path, threads: int) -> MethodFn:
    import torch  # only this method needs PyTorch

    from dinoreg_edge.model.checkpoint import load_model
    from dinoreg_edge.model.inputs import frame_from_rgbd
    from dinoreg_edge.model.outcome import model_outcome

    torch.set_num_threads(int(threads))
    model, _ = load_model(path)

    def run(rc, rd, sc, sd, K, T_gt):
        t0 = time.perf_counter()
        try:
            ref = frame_from_rgbd(rc, rd, K, model.config)
            src = frame_from_rgbd(sc, sd, K, model.config)
        except GeometryError as exc:
            return {
                "T": np.eye(4),
                "corr": None,
                "PIR": None,
                "status": "failed",
                "reason": str(exc),
                "ms": (time.perf_counter() - t0) * 1e3,
            }
        with torch.no_grad():
            out = model(ref, src)
        return {**model_outcome(out, ref, src, T_gt), "ms": (time.perf_counter() - t0) * 1e3}

    return run


def _make_method(method: tuple[str, Any] | tuple[str, Any, str], threads: int) -> tuple[str, MethodFn]:
    if not isinstance(method, (tuple, list)) or not (
        len(method) == 2 or (len(method) in (3, 4, 5, 6) and method[0] == "bundle")
    ):
        raise InputError(
            "method must be ('bundle', dir[, refine[, acceptance[, model_scale[, fallback]]]]), ('checkpoint', path) "
            f"or ('baseline', name), got {method!r}"
        )
    kind, arg = method[0], method[1]
    if kind == "baseline":
        return f"baseline:{arg}", _baseline_method(str(arg))
    if kind == "bundle":
        if not Path(arg).is_dir():
            raise InputError(f"bundle folder not found: {arg}")
        refine = parse_mode("refine", method[2] if len(method) >= 3 else "icp").value
        acceptance = method[3] if len(method) >= 4 else "off"
        scale = ModelScaleRule.parse(method[4] if len(method) >= 5 else "auto")
        fallback = parse_mode("fallback", method[5] if len(method) == 6 else "off").value
        label = (
            f"bundle:{arg} refine={refine}"
            + ("" if acceptance == "off" else f" acceptance={acceptance}")
            + ("" if scale.fixed is None else f" model_scale={scale.label}")
            + ("" if fallback == "off" else f" fallback={fallback}")
        )
        return label, _bundle_method(Path(arg), threads, refine, acceptance, scale, fallback)
    if kind == "checkpoint":
        if not Path(arg).is_file():
            raise InputError(f"checkpoint not found: {arg}")
        return f"checkpoint:{arg}", _checkpoint_method(Path(arg), threads)
    raise InputError(f"unknown method kind {kind!r}: use 'bundle', 'checkpoint' or 'baseline'")


# --------------------------------------------------------------------------------------------------
# running


def select_pairs(
    pairs: Sequence[PairSpec], bin: str | None = None, limit: int | None = None, seed: int = 0
) -> list[PairSpec]:
    """Pairs of ``bin`` (None = all), then a fixed-seed sample of ``limit`` of them kept in file order."""
    pairs = list(pairs)
    if bin is not None:
        names = sorted({p.bin for p in pairs if p.bin is not None})
        chosen = [p for p in pairs if p.bin == bin]
        if not chosen:
            raise InputError(f"no pair in bin {bin!r}; the file's bins are: {', '.join(names) or 'none'}")
        pairs = chosen
    if limit is not None:
        if isinstance(limit, bool) or not isinstance(limit, (int, np.integer)) or limit < 1:
            raise InputError(f"--limit must be a positive integer, got {limit!r}")
        if limit < len(pairs):
            keep = np.sort(np.random.default_rng(seed).choice(len(pairs), size=int(limit), replace=False))
            pairs = [pairs[i] for i in keep]
    return pairs


def binned_pairs(pairs: Sequence[PairSpec], bins: Sequence[str], where: str | Path) -> list[PairSpec]:
    """The pairs of a bin among ``bins`` (every binned pair when empty); InputError naming ``where``
    (the pairs file) when none is."""
    chosen = [p for p in pairs if p.bin is not None and (not bins or p.bin in bins)]
    if not chosen:
        raise InputError(f"{where}: no pair in the bins {', '.join(bins) or 'of the file'}")
    return chosen


def with_focal_scale(pairs: Sequence[PairSpec], scale: float) -> list[PairSpec]:
    """The pairs with fx and fy of each K (3, 3) times ``scale`` (:func:`calib.perturb.scale_focal`): what a camera whose
    focal length is off by that factor reports. Everything downstream - the clouds, the images' mapping,
    the metric's source cloud - then uses it (``bench focal-sweep`` finds the scale a scan agrees on)."""
    if isinstance(scale, bool) or not isinstance(scale, (int, float)) or not 0.5 <= float(scale) <= 2.0:
        raise InputError(f"--focal-scale: expected a factor in [0.5, 2], got {scale!r}")
    if float(scale) == 1.0:
        return list(pairs)
    from dinoreg_edge.calib.perturb import scale_focal

    return [dataclasses.replace(p, K=scale_focal(p.K, float(scale))) for p in pairs]


def run_benchmark(
    pairs_path: str | Path,
    root: str | Path | None = None,
    method: tuple[str, Any] = ("baseline", "sift"),
    bin: str | None = None,
    limit: int | None = None,
    seed: int = 0,
    threads: int = 2,
    progress: ProgressFn | None = None,
    focal_scale: float = 1.0,
) -> tuple[dict[str, Any], list[dict[str, Any]]]:
    """Run ``method`` on the pairs of a pairs file.

    Args:
        pairs_path: pairs file (:func:`dinoreg_edge.data.pairs.load_pairs`); root: its image root.
        method: ``("bundle", dir[, refine[, acceptance]])`` (refine 'icp', the default, or 'none':
            :mod:`runtime.icp`; acceptance 'off', the default, or 'bundle': the bundle's acceptance
            rule, a refused pair then counts as not registered),
            ``("checkpoint", path)`` or ``("baseline", "fpfh" | "fpfh_icp" | "sift")``.
        bin: only pairs of this overlap bin (e.g. "3DMatch", "3DLoMatch"); None = all pairs.
        limit: evaluate a fixed-seed random sample of this many pairs (``seed``).
        threads: CPU threads the method runs on.
        progress: ``progress(done, total)`` after each pair.
        focal_scale: every pair's fx and fy times this (:func:`with_focal_scale`; 1: the file's intrinsics).

    Returns:
        (summary dict, per-pair rows). See the module docstring for the keys.
    """
    from dinoreg_edge.core.image_io import read_color, read_depth

    if isinstance(threads, bool) or not isinstance(threads, (int, np.integer)) or threads < 1:
        raise InputError(f"--threads must be a positive integer, got {threads!r}")
    pin_threads(int(threads))
    pf = load_pairs(pairs_path, root)
    chosen = with_focal_scale(select_pairs(pf.pairs, bin, limit, seed), focal_scale)
    label, fn = _make_method(method, int(threads))

    results: list[M.PairMetrics] = []
    rows: list[dict[str, Any]] = []
    for i, p in enumerate(chosen):
        rc, sc = read_color(p.ref_color), read_color(p.src_color)
        rd, sd = read_depth(p.ref_depth, p.depth_scale), read_depth(p.src_depth, p.depth_scale)
        for c, d, cp in ((rc, rd, p.ref_color), (sc, sd, p.src_color)):
            if c.shape[:2] != d.shape:
                raise InputError(
                    f"{cp}: colour is {c.shape[1]}x{c.shape[0]} but its depth is {d.shape[1]}x{d.shape[0]}"
                    " (depth must be registered to the colour image)"
                )
        src_cloud = M.rmse_source_cloud(sd, p.K)
        out = fn(rc, rd, sc, sd, p.K, p.T)
        m = M.pair_metrics(
            out["T"],
            p.T,
            src_cloud,
            out["corr"],
            out["PIR"],
            out["ms"],
            p.name,
            p.scene,
            p.overlap,
            p.bin,
            out["status"],
            out["reason"],
        )
        results.append(m)
        row = m.to_row()
        row.update(ref_index=p.ref_index, src_index=p.src_index, T_est=json.dumps(np.round(out["T"], 6).tolist()))
        rows.append(row)
        if progress is not None:
            progress(i + 1, len(chosen))

    agg = M.summarize(results, by_scene=True)
    head = agg["scene_mean"]
    summary: dict[str, Any] = {
        "method": label,
        "bin": bin,
        "n": len(results),
        **{
            k: head[k]
            for k in (
                "PIR",
                "IR",
                "FMR",
                "RR",
                "pass",
                "RRE",
                "RTE",
                "RRE_median_registered",
                "RTE_median_registered",
                "RRE_median_all",
                "RTE_median_all",
                "KITTI_RR",
                "ms_per_pair",
                "failed",
                "ok_wrong",
            )
        },
        "scenes": sorted(agg["per_scene"]),
        "scene_mean": head,
        "pair_mean": agg["pair_mean"],
        "per_scene": agg["per_scene"],
        "settings": {
            "pairs_file": str(Path(pairs_path)),
            "root": str(pf.root),
            "limit": limit,
            "seed": seed,
            "focal_scale": float(focal_scale),
            "threads": int(threads),
            "pairs_in_file": len(pf.pairs),
        },
        "definitions": {
            "PIR": "fraction of selected superpoint pairs with GT patch overlap > 0 (0.05 m point radius); null "
            "for methods without superpoints",
            "IR": f"fraction of correspondences with ||T_gt src - ref|| < {M.IR_RADIUS} m",
            "FMR": f"fraction of pairs with IR >= {M.FMR_THRESHOLD}",
            "RR": f"fraction of pairs with {M.RR_DEFINITION}",
            "pass": f"fraction of pairs with {M.PASS_DEFINITION} (a fine registration)",
            "RRE/RTE": "mean over registered pairs (deg / m); *_median_registered / *_median_all: median "
            "over registered / all pairs",
            "averaging": "mean of per-scene means (3DMatch protocol); pair_mean: mean over pairs",
            "ms_per_pair": "mean wall time per pair, images in memory -> T, pinned threads",
        },
    }
    return _json_safe(summary), [_json_safe(r) for r in rows]


def _json_safe(x: Any) -> Any:
    if isinstance(x, dict):
        return {k: _json_safe(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [_json_safe(v) for v in x]
    if isinstance(x, (np.floating, float)):
        return float(x) if math.isfinite(float(x)) else None
    if isinstance(x, (np.integer,)):
        return int(x)
    if isinstance(x, np.bool_):
        return bool(x)
    return x


# --------------------------------------------------------------------------------------------------
# output


CSV_COLUMNS = (
    "name",
    "scene",
    "ref_index",
    "src_index",
    "overlap",
    "bin",
    "status",
    "PIR",
    "IR",
    "FMR",
    "num_correspondences",
    "RMSE",
    "RR",
    "passed",
    "RRE",
    "RTE",
    "KITTI_RR",
    "ms",
    "reason",
    "T_est",
)


def _run_tag(summary: dict[str, Any]) -> str:
    """``<method>.<bin>`` of a run, safe in a file name (the per-pair CSV of one of several runs)."""
    tag = f"{summary['method']}.{summary['bin'] or 'all'}"
    return tag.replace("/", "_").replace(" ", "_").replace(":", "-")


def write_outputs(
    runs: Sequence[tuple[dict[str, Any], Sequence[dict[str, Any]]]], json_out: str | Path
) -> tuple[Path, list[Path]]:
    """Write ``{"runs": [summary, ...]}`` to ``json_out`` (one run too) and each run's per-pair rows to a
    CSV beside it: ``<json stem>.csv`` for one run, ``<json stem>.<method>.<bin>.csv`` for several
    (each summary names its file, ``per_pair_csv``). Returns the JSON path and the CSV paths."""
    json_out = Path(json_out)
    json_out.parent.mkdir(parents=True, exist_ok=True)
    docs, csvs = [], []
    for summary, rows in runs:
        stem = json_out.stem if len(runs) == 1 else f"{json_out.stem}.{_run_tag(summary)}"
        csv_out = json_out.with_name(stem + ".csv")
        with csv_out.open("w", newline="") as fh:
            w = csv.DictWriter(fh, fieldnames=list(CSV_COLUMNS), extrasaction="ignore")
            w.writeheader()
            for r in rows:
                w.writerow({k: ("" if r.get(k) is None else r.get(k)) for k in CSV_COLUMNS})
        docs.append(dict(summary, per_pair_csv=csv_out.name))
        csvs.append(csv_out)
    json_out.write_text(json.dumps({"runs": docs}, indent=2) + "\n")
    return json_out, csvs


def read_runs(path: str | Path) -> list[dict[str, Any]]:
    """The run summaries of a ``bench registration`` JSON file: ``{"runs": [...]}``, or one flat summary
    (the single-run files written before every file held ``runs``)."""
    path = Path(path)
    try:
        doc = json.loads(path.read_text())
    except (OSError, json.JSONDecodeError) as exc:
        raise InputError(f"{path}: not a readable bench result ({exc})") from None
    runs = doc.get("runs", [doc]) if isinstance(doc, dict) else None
    if not isinstance(runs, list) or not all(isinstance(r, dict) and "method" in r for r in runs):
        raise InputError(f"{path}: not a bench result (no run summaries with a 'method')")
    return runs


def _pct(v: Any) -> str:
    return "-" if v is None else f"{100 * v:.1f}"


def format_table(summaries: dict[str, Any] | Sequence[dict[str, Any]], title: str = "benchmark"):
    """A rich Table of one or more summaries (PIR / IR / FMR / RR in %, RRE deg, RTE m, ms)."""
    from rich.markup import escape
    from rich.table import Table

    if isinstance(summaries, dict):
        summaries = [summaries]
    table = Table(title=title)
    for col in (
        "method",
        "bin",
        "n",
        "PIR %",
        "IR %",
        "FMR %",
        "RR %",
        "pass %",
        "RRE (deg)",
        "RTE (m)",
        "RRE med reg",
        "RTE med reg",
        "RRE med all",
        "RTE med all",
        "ms/pair",
    ):
        table.add_column(col, justify="left" if col in ("method", "bin") else "right")
    for s in summaries:
        f = lambda v, fmt: "-" if v is None else format(v, fmt)  # noqa: E731
        table.add_row(
            escape(str(s["method"])),
            escape(str(s["bin"] or "all")),
            str(s["n"]),
            _pct(s["PIR"]),
            _pct(s["IR"]),
            _pct(s["FMR"]),
            _pct(s["RR"]),
            _pct(s.get("pass")),
            f(s["RRE"], ".2f"),
            f(s["RTE"], ".3f"),
            f(s.get("RRE_median_registered"), ".2f"),
            f(s.get("RTE_median_registered"), ".3f"),
            f(s["RRE_median_all"], ".2f"),
            f(s["RTE_median_all"], ".3f"),
            f(s["ms_per_pair"], ".0f"),
        )
    return table
