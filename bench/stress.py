"""Calibration-noise stress test: registration metrics against mapping / calibration / depth errors.

Reproduces the paper's mapping-noise protocol (Table 4: Gaussian noise of standard deviation sigma
pixels added to the superpoints' mapped pixel positions) and extends it, one error source at a time
(every other source at zero), to:

- ``focal_error``: relative error of fx and fy (0.02 = +2 %), used for the whole pipeline (depth
  back-projection and mapping), as a user with that calibration would run it;
- ``principal_point_error``: pixels, in a random direction per pair (seeded);
- ``extrinsic_rotation`` / ``extrinsic_translation``: degrees / metres of depth->colour extrinsic
  error about / along a random axis per pair: the superpoints are mapped into the colour image through
  the wrong extrinsics (the camera-LiDAR case for RGB-D rigs);
- ``depth_noise``: metres of Gaussian noise added to every valid depth pixel.

Each (level, pair) is an independent task: they run in parallel local processes (one ONNX Runtime
thread each) or on a Ray cluster (``ray_address``). Metrics are those of :mod:`core.metrics`.
"""

from __future__ import annotations

import json
import os
from collections.abc import Callable, Sequence
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path
from typing import Any

import numpy as np

from dinoreg_edge.bench.evaluate import _json_safe, select_pairs
from dinoreg_edge.core import metrics as M
from dinoreg_edge.data.pairs import load_pairs
from dinoreg_edge.errors import GeometryError, InputError

AXES = {
    "pixel_noise": "px",
    "focal_error": "rel",
    "principal_point_error": "px",
    "extrinsic_rotation": "deg",
    "extrinsic_translation": "m",
    "depth_noise": "m",
}
METRICS = ("PIR", "FMR", "IR", "RR", "RRE", "RTE")


def parse_levels(text: str | None, axis: str) -> list[float]:
    """'0,5,10' -> [0.0, 5.0, 10.0] (errors name the option)."""
    if text is None or text == "":
        return []
    try:
        values = [float(v) for v in str(text).split(",") if v.strip() != ""]
    except ValueError:
        raise InputError(f"--{axis.replace('_', '-')}: expected comma-separated numbers, got {text!r}") from None
    if any(not np.isfinite(v) or v < 0 for v in values):
        raise InputError(f"--{axis.replace('_', '-')}: levels must be finite and >= 0, got {text!r}")
    return values


def build_levels(sweeps: dict[str, Sequence[float]]) -> list[dict[str, float]]:
    """The clean level first, then every non-zero value of every axis alone."""
    unknown = sorted(set(sweeps) - set(AXES))
    if unknown:
        raise InputError(f"unknown noise axes {unknown}; expected {sorted(AXES)}")
    levels = [{}]
    for axis in AXES:
        for v in sweeps.get(axis, []):
            if v > 0:
                levels.append({axis: float(v)})
    return levels


_REGISTRARS: dict[tuple[str, int], Any] = {}


def _registrar(bundle: str, threads: int):
    key = (bundle, threads)
    if key not in _REGISTRARS:
        from dinoreg_edge.runtime.pipeline import Registrar

        _REGISTRARS[key] = Registrar(bundle, threads=threads)
    return _REGISTRARS[key]


def evaluate_task(
    bundle: str, pair: dict[str, Any], level: dict[str, float], seed: int, threads: int
) -> dict[str, Any]:
    """Register one pair under one noise level; returns the metrics row (plain data, picklable)."""
    import time

    from dinoreg_edge.calib.camera import Camera
    from dinoreg_edge.calib.perturb import (
        perturb_focal,
        perturb_principal_point,
        perturb_rotation,
        perturb_translation,
    )
    from dinoreg_edge.core.image_io import read_color, read_depth

    rng = np.random.default_rng([seed, pair["index"]])
    K_true = np.asarray(pair["K"], np.float64)
    T_gt = np.asarray(pair["T"], np.float64)
    rc, sc = read_color(pair["ref_color"]), read_color(pair["src_color"])
    rd, sd = read_depth(pair["ref_depth"], pair["depth_scale"]), read_depth(pair["src_depth"], pair["depth_scale"])
    src_cloud = M.rmse_source_cloud(sd, K_true)

    camera = Camera(K=K_true, image_size=(rc.shape[1], rc.shape[0]))
    if level.get("focal_error"):
        camera = perturb_focal(camera, level["focal_error"])
    if level.get("principal_point_error"):
        camera = perturb_principal_point(camera, level["principal_point_error"], rng)
    T_cd = None
    if level.get("extrinsic_rotation") or level.get("extrinsic_translation"):
        T_cd = np.eye(4)
        if level.get("extrinsic_rotation"):
            T_cd = perturb_rotation(T_cd, level["extrinsic_rotation"], rng)
        if level.get("extrinsic_translation"):
            T_cd = perturb_translation(T_cd, level["extrinsic_translation"], rng)
    if level.get("depth_noise"):
        for d in (rd, sd):
            valid = d > 0
            d[valid] += rng.normal(0.0, level["depth_noise"], size=int(valid.sum())).astype(np.float32)
            np.clip(d, 0.0, None, out=d)
    sigma = level.get("pixel_noise", 0.0)

    registrar = _registrar(bundle, threads)
    t0 = time.perf_counter()
    try:
        frames = []
        for color, depth in ((rc, rd), (sc, sd)):
            noise = rng.normal(0.0, sigma, size=(registrar.max_points or 30000, 2)) if sigma > 0 else None
            frames.append(registrar.prepare_rgbd(color, depth, camera.K, pixel_noise=noise, T_color_depth=T_cd))
        result = registrar.register(frames[0], frames[1])
        T, corr, status, reason = result.T, (result.ref_points, result.src_points), result.status, result.reason
        pir = (
            M.patch_inlier_ratio_from_geometry(frames[0].geometry, frames[1].geometry, result.superpoint_pairs, T_gt)
            if len(result.superpoint_pairs)
            else None
        )
    except GeometryError as exc:
        T, corr, pir, status, reason = np.eye(4), None, None, "failed", str(exc)
    ms = (time.perf_counter() - t0) * 1e3
    m = M.pair_metrics(
        T, T_gt, src_cloud, corr, pir, ms, pair["name"], pair["scene"], pair["overlap"], pair["bin"], status, reason
    )
    return {"level": level, **m.to_row()}


def _tasks(pairs_path, root, bin, limit, seed) -> list[dict[str, Any]]:
    pf = load_pairs(pairs_path, root)
    chosen = select_pairs(pf.pairs, bin, limit, seed)
    return [
        {
            "index": i,
            "name": p.name,
            "scene": p.scene,
            "overlap": p.overlap,
            "bin": p.bin,
            "K": p.K.tolist(),
            "T": p.T.tolist(),
            "ref_color": str(p.ref_color),
            "ref_depth": str(p.ref_depth),
            "src_color": str(p.src_color),
            "src_depth": str(p.src_depth),
            "depth_scale": p.depth_scale,
        }
        for i, p in enumerate(chosen)
    ]


def run_stress(
    pairs_path: str | Path,
    bundle: str | Path,
    sweeps: dict[str, Sequence[float]],
    root: str | Path | None = None,
    bin: str | None = None,
    limit: int | None = None,
    seed: int = 0,
    workers: int = 2,
    threads_per_worker: int = 1,
    ray_address: str | None = None,
    progress: Callable[[int, int], None] | None = None,
) -> dict[str, Any]:
    """Run every (level, pair) and aggregate per level. Returns ``{"levels": [...], ...}``."""
    bundle = str(Path(bundle))
    if not (Path(bundle) / "manifest.json").is_file():
        raise InputError(f"bundle folder not found or not a bundle: {bundle}")
    levels = build_levels(sweeps)
    pairs = _tasks(pairs_path, root, bin, limit, seed)
    jobs = [(bundle, p, lv, seed, threads_per_worker) for lv in levels for p in pairs]
    rows: list[dict[str, Any]] = []
    if ray_address is not None:
        import ray

        if not ray.is_initialized():
            ray.init(
                address=None if ray_address == "local" else ray_address,
                ignore_reinit_error=True,
                include_dashboard=False,
                log_to_driver=False,
            )
        remote = ray.remote(num_cpus=threads_per_worker)(evaluate_task)
        pending = [remote.remote(*j) for j in jobs]
        while pending:
            done, pending = ray.wait(pending, num_returns=1)
            rows.extend(ray.get(done))
            if progress:
                progress(len(rows), len(jobs))
        backend = f"ray:{ray_address}"
    elif workers <= 1:
        for j in jobs:
            rows.append(evaluate_task(*j))
            if progress:
                progress(len(rows), len(jobs))
        backend = "serial"
    else:
        env = {v: str(threads_per_worker) for v in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS")}
        os.environ.update(env)  # inherited by the worker processes
        with ProcessPoolExecutor(max_workers=workers) as pool:
            futures = [pool.submit(evaluate_task, *j) for j in jobs]
            for f in futures:
                rows.append(f.result())
                if progress:
                    progress(len(rows), len(jobs))
        backend = f"local processes x{workers}"
    out_levels = []
    for lv in levels:
        mine = [r for r in rows if r["level"] == lv]
        pm = [M.PairMetrics(**{k: v for k, v in r.items() if k != "level"}) for r in mine]
        agg = M.summarize(pm, by_scene=True)["scene_mean"]
        out_levels.append(
            {
                "noise": {a: lv.get(a, 0.0) for a in AXES},
                "varied": next(iter(lv), None),
                "n": len(pm),
                **{k: agg.get(k) for k in (*METRICS, "ms_per_pair")},
            }
        )
    return {
        "bundle": bundle,
        "pairs_file": str(pairs_path),
        "bin": bin,
        "n_pairs": len(pairs),
        "seed": seed,
        "backend": backend,
        "units": AXES,
        "levels": out_levels,
        "rows": rows,
    }


def format_table(result: dict[str, Any]):
    from rich.table import Table

    table = Table(title=f"stress: {result['bundle']} on {result['n_pairs']} pairs ({result['bin'] or 'all bins'})")
    for col in ("noise", "PIR", "FMR", "IR", "RR", "RRE (deg)", "RTE (m)", "ms/pair"):
        table.add_column(col)
    pct = lambda v: "-" if v is None else f"{100 * v:.1f}"  # noqa: E731
    num = lambda v, f: "-" if v is None else format(v, f)  # noqa: E731
    for lv in result["levels"]:
        axis = lv["varied"]
        name = "clean" if axis is None else f"{axis}={lv['noise'][axis]:g} {AXES[axis]}"
        table.add_row(
            name,
            pct(lv["PIR"]),
            pct(lv["FMR"]),
            pct(lv["IR"]),
            pct(lv["RR"]),
            num(lv["RRE"], ".2f"),
            num(lv["RTE"], ".3f"),
            num(lv["ms_per_pair"], ".0f"),
        )
    return table


def plot_stress(result: dict[str, Any], path: str | Path) -> Path:
    """One panel per varied error source: PIR / FMR / IR / RR (%) against the error level."""
    from dinoreg_edge.core.plotting import headless_pyplot

    try:
        plt = headless_pyplot()
    except ImportError:
        raise InputError("--plot needs matplotlib (pip install matplotlib)") from None
    clean = result["levels"][0]
    axes_used = [a for a in AXES if any(lv["varied"] == a for lv in result["levels"])]
    if not axes_used:
        raise InputError("--plot: no noise level was swept (give e.g. --pixel-noise 0,5,10)")
    fig, axs = plt.subplots(1, len(axes_used), figsize=(4.2 * len(axes_used), 3.6), squeeze=False)
    for ax, axis in zip(axs[0], axes_used):
        pts = [clean] + [lv for lv in result["levels"] if lv["varied"] == axis]
        x = [lv["noise"][axis] for lv in pts]
        for metric, style in (("PIR", "o-"), ("FMR", "s-"), ("IR", "^-"), ("RR", "d-")):
            y = [np.nan if lv[metric] is None else 100 * lv[metric] for lv in pts]
            ax.plot(x, y, style, label=metric)
        ax.set_xlabel(f"{axis.replace('_', ' ')} ({AXES[axis]})")
        ax.set_ylabel("%")
        ax.set_ylim(-2, 102)
        ax.grid(alpha=0.3)
        ax.set_title(axis.replace("_", " "))
    axs[0][0].legend(loc="lower left", fontsize=8)
    fig.suptitle(f"calibration-noise stress: {Path(result['bundle']).name}, {result['n_pairs']} pairs", fontsize=10)
    fig.tight_layout()
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=120)
    plt.close(fig)
    return path


def write_json(result: dict[str, Any], path: str | Path) -> Path:
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(_json_safe(result), indent=2, default=str) + "\n")
    return path


def parse_sweeps(**levels: str | None) -> dict[str, list[float]]:
    """``axis="0,5,10"`` strings (one per axis of :data:`AXES`, None = not swept) -> the sweeps of :func:`run_stress`."""
    unknown = sorted(set(levels) - set(AXES))
    if unknown:
        raise InputError(f"unknown stress axes {unknown}; expected some of {list(AXES)}")
    return {axis: parse_levels(levels.get(axis), axis) for axis in AXES}
