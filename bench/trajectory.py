"""Trajectory benchmark: track a real RGB-D replay with ground truth, ATE / RPE and latency per tracker.

    dinoreg-edge bench trajectory SCAN [--format 3dmatch|tum] [--start 0] [--frames 200]
        [--bundle models/default-int8] [--tracker dinoreg --tracker dinoreg-model --tracker open3d-multiscale
        --tracker open3d-legacy] [--threads 2] [--json-out OUT.json] [--plot OUT.png]

Every tracker sees the same frames (read once, in memory, by the replay source ``run`` uses) and
gives a camera-to-world pose per frame, the first frame at the origin; a frame a tracker cannot
register holds its last pose, as ``run`` does. Trackers (:data:`TRACKERS`, a registry):

* ``dinoreg``: ``run``'s own loop (:class:`~dinoreg_edge.runtime.stream.StreamRegistrar`)
  with tracking on (``runtime.tracking: icp``, :mod:`runtime.tracking`): each frame's predicted
  pose verified by ICP, the model when that fails; the acceptance rule of the bundle.
* ``dinoreg-model``: the same with tracking off: the model registers every frame against its
  keyframe (the stream before tracking existed).
* ``open3d-multiscale``: Open3D's tensor ``rgbd_odometry_multi_scale`` (hybrid photometric +
  geometric, its default 3-level schedule), frame to frame.
* ``open3d-legacy``: Open3D's ``compute_rgbd_odometry`` (hybrid Jacobian, default options), frame to frame.

Latency per frame is wall time from the frame in memory to its pose (the model's and Open3D's
image conversions included), on ``threads`` pinned CPUs. Errors: :mod:`core.trajectory_metrics`
(ATE after rigid alignment, RPE over one frame); a frame without a ground-truth pose (a gap in
TUM's motion capture) is tracked but left out of both. The JSON has every number; the table prints them.
"""

from __future__ import annotations

import json
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from dinoreg_edge.bench.common import moved_to_cli
from dinoreg_edge.core.threads import pin_process
from dinoreg_edge.core.trajectory_metrics import trajectory_error
from dinoreg_edge.errors import InputError

DEFAULT_BUNDLE = Path(__file__).resolve().parents[1] / "models" / "default-int8"
RGBD_FORMATS = ("3dmatch", "tum")  # replay formats with colour, depth and ground-truth poses
O3D_DEPTH_MAX_M = 4.0  # Open3D odometry's depth cut-off (its default is 3 m; the kitchen reaches 4)


@dataclass
class Replay:
    """Frames in memory: colour (H, W, 3) uint8 BGR, depth (H, W) float32 m, K (3, 3), poses (N, 4, 4)."""

    name: str
    colors: list[np.ndarray]
    depths: list[np.ndarray]
    K: np.ndarray
    gt: np.ndarray
    timestamps: np.ndarray


def load_replay(scan: Path, fmt: str | None, start: int, frames: int) -> Replay:
    """``frames`` consecutive frames from ``start`` of a 3DMatch / TUM replay with ground-truth poses."""
    from dinoreg_edge.devices.registry import get_source_type
    from dinoreg_edge.devices.replay import detect_format

    fmt = fmt or detect_format(scan)
    if fmt not in RGBD_FORMATS:
        raise InputError(
            f"{scan} is a {fmt} recording; the trajectory benchmark needs an RGB-D replay with "
            f"ground-truth poses ({' or '.join(RGBD_FORMATS)})"
        )
    source = get_source_type(fmt).create(scan, start=start, stop=start + frames)
    colors, depths, gt, stamps, K = [], [], [], [], None
    with source:
        for frame in source:
            colors.append(frame.color)
            depths.append(frame.depth)
            gt.append(np.full((4, 4), np.nan) if frame.pose is None else frame.pose)  # left out of the errors
            stamps.append(frame.timestamp)
            K = frame.camera.K if K is None else K
    if len(colors) < 3:
        raise InputError(f"{scan}: {len(colors)} frames from {start}; need at least 3")
    if sum(p is not None and np.isfinite(p).all() for p in gt) < 3:
        raise InputError(f"{scan}: fewer than 3 of the frames have a ground-truth pose")
    return Replay(
        f"{scan.name} frames {start}-{start + len(colors) - 1}",
        colors,
        depths,
        np.asarray(K, np.float64),
        np.asarray(gt),
        np.asarray(stamps),
    )


# ---------------------------------------------------------------------------------------------
# Trackers: fn(replay, bundle, threads) -> (poses (N, 4, 4) camera-to-world, latency ms (N,), extra)
# ---------------------------------------------------------------------------------------------


def _dinoreg(replay: Replay, bundle: Path, threads: int, tracking: str) -> tuple[np.ndarray, np.ndarray, dict]:
    from dinoreg_edge.app.deploy_config import KeyframeConfig
    from dinoreg_edge.runtime.frames import RgbdInput
    from dinoreg_edge.runtime.pipeline import Registrar
    from dinoreg_edge.runtime.stream import KeyframePolicy, StreamRegistrar

    registrar = Registrar(bundle, threads=threads, tracking=tracking, bounded_memory=True)
    stream = StreamRegistrar(registrar, KeyframePolicy.from_config(KeyframeConfig()))  # deploy.yaml's defaults
    poses, latency = [], []
    counts = {"tracked": 0, "model": 0, "failed": 0, "keyframes": 0, "rekeyed": 0}
    for i, (color, depth) in enumerate(zip(replay.colors, replay.depths)):
        t0 = time.perf_counter()
        step = stream.register_frame(RgbdInput(color, depth, replay.K), key=i)
        latency.append((time.perf_counter() - t0) * 1e3)
        poses.append(step.T_world)
        counts["keyframes"] += int(step.new_keyframe)
        counts["rekeyed"] += int(step.rekeyed)
        if step.result is not None:
            key = "failed" if not step.result.ok else ("tracked" if step.result.tracked else "model")
            counts[key] += 1
    return np.asarray(poses), np.asarray(latency), counts


def _o3d_rgbd(o3d, color: np.ndarray, depth: np.ndarray, tensor: bool):
    import cv2

    rgb = np.ascontiguousarray(cv2.cvtColor(color, cv2.COLOR_BGR2RGB))
    if tensor:
        return o3d.t.geometry.RGBDImage(o3d.t.geometry.Image(rgb), o3d.t.geometry.Image(np.ascontiguousarray(depth)))
    return o3d.geometry.RGBDImage.create_from_color_and_depth(
        o3d.geometry.Image(rgb),
        o3d.geometry.Image(np.ascontiguousarray(depth)),
        depth_scale=1.0,
        depth_trunc=O3D_DEPTH_MAX_M,
        convert_rgb_to_intensity=True,
    )


def _open3d(replay: Replay, tensor: bool) -> tuple[np.ndarray, np.ndarray, dict]:
    import open3d as o3d

    K = replay.K
    h, w = replay.depths[0].shape
    if tensor:
        intrinsics = o3d.core.Tensor(K, o3d.core.Dtype.Float64)
        method = o3d.t.pipelines.odometry.Method.Hybrid
    else:
        pinhole = o3d.camera.PinholeCameraIntrinsic(w, h, K[0, 0], K[1, 1], K[0, 2], K[1, 2])
        option = o3d.pipelines.odometry.OdometryOption()
        option.depth_max = O3D_DEPTH_MAX_M
        jacobian = o3d.pipelines.odometry.RGBDOdometryJacobianFromHybridTerm()
    poses, latency, failed = [np.eye(4)], [0.0], 0
    t0 = time.perf_counter()
    previous = _o3d_rgbd(o3d, replay.colors[0], replay.depths[0], tensor)
    latency[0] = (time.perf_counter() - t0) * 1e3
    for color, depth in zip(replay.colors[1:], replay.depths[1:]):
        t0 = time.perf_counter()
        current = _o3d_rgbd(o3d, color, depth, tensor)
        if tensor:
            result = o3d.t.pipelines.odometry.rgbd_odometry_multi_scale(
                current, previous, intrinsics, o3d.core.Tensor(np.eye(4)), 1.0, O3D_DEPTH_MAX_M, method=method
            )
            T = result.transformation.numpy()
            ok = result.fitness > 0 and np.isfinite(T).all()
        else:
            ok, T, _ = o3d.pipelines.odometry.compute_rgbd_odometry(
                current, previous, pinhole, np.eye(4), jacobian, option
            )
        latency.append((time.perf_counter() - t0) * 1e3)
        if not ok:  # hold the last pose, as run does
            failed += 1
            T = np.eye(4)
        poses.append(poses[-1] @ np.asarray(T, np.float64))  # T maps the current frame into the previous
        previous = current
    return np.asarray(poses), np.asarray(latency), {"failed": failed}


TRACKERS: dict[str, Callable[[Replay, Path, int], tuple[np.ndarray, np.ndarray, dict]]] = {
    "dinoreg": lambda replay, bundle, threads: _dinoreg(replay, bundle, threads, "icp"),
    "dinoreg-model": lambda replay, bundle, threads: _dinoreg(replay, bundle, threads, "off"),
    "open3d-multiscale": lambda replay, bundle, threads: _open3d(replay, tensor=True),
    "open3d-legacy": lambda replay, bundle, threads: _open3d(replay, tensor=False),
}


def run_trajectory(
    scan: Path,
    trackers: list[str],
    bundle: Path = DEFAULT_BUNDLE,
    threads: int = 2,
    start: int = 0,
    frames: int = 200,
    fmt: str | None = None,
) -> dict[str, Any]:
    """Each tracker over the same replay; returns the JSON report (one row per tracker)."""
    unknown = [t for t in trackers if t not in TRACKERS]
    if unknown:
        raise InputError(f"unknown tracker(s) {', '.join(unknown)}; expected one of {', '.join(TRACKERS)}")
    with pin_process(threads) as pinning:
        replay = load_replay(Path(scan), fmt, start, frames)
        rows = []
        for name in trackers:
            poses, latency, extra = TRACKERS[name](replay, Path(bundle), threads)
            error = trajectory_error(poses, replay.gt)
            timed = latency[1:]  # the first frame only starts the track
            rows.append(
                {
                    "tracker": name,
                    **error.to_json(),
                    "latency_ms": {
                        "p50": round(float(np.median(timed)), 2),
                        "p90": round(float(np.percentile(timed, 90)), 2),
                        "mean": round(float(timed.mean()), 2),
                    },
                    **extra,
                    "poses": np.round(poses, 6).tolist(),
                }
            )
    return {
        "data": replay.name,
        "frames": len(replay.colors),
        "threads": threads,
        "bundle": str(bundle),
        "pinning": pinning,
        "rows": rows,
        "ground_truth": np.round(replay.gt, 6).tolist(),
    }


def print_table(report: dict[str, Any]) -> None:
    from rich.console import Console
    from rich.table import Table

    table = Table(title=f"trajectory: {report['data']}, {report['threads']} threads")
    for col in ("tracker", "ATE cm", "RPE cm", "RPE deg", "ms p50", "ms p90", "model / tracked / failed"):
        table.add_column(col, justify="left" if col == "tracker" else "right")
    for r in report["rows"]:
        counts = f"{r.get('model', '-')} / {r.get('tracked', '-')} / {r.get('failed', 0)}"
        table.add_row(
            r["tracker"],
            f"{100 * r['ate_rmse_m']:.2f}",
            f"{100 * r['rpe_translation_rmse_m']:.2f}",
            f"{r['rpe_rotation_rmse_deg']:.2f}",
            f"{r['latency_ms']['p50']:.0f}",
            f"{r['latency_ms']['p90']:.0f}",
            counts,
        )
    Console().print(table)


def plot_trajectories(report: dict[str, Any], path: Path) -> None:
    """Top view (x, z) of every tracker's aligned positions beside the ground truth."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from dinoreg_edge.core.trajectory_metrics import rigid_alignment

    gt = np.asarray(report["ground_truth"])
    fig, ax = plt.subplots(figsize=(6, 5))
    ax.plot(gt[:, 0, 3], gt[:, 2, 3], "k-", lw=2, label="ground truth")
    for r in report["rows"]:
        p = np.asarray(r["poses"])[:, :3, 3]
        A = rigid_alignment(p, gt[:, :3, 3])
        q = p @ A[:3, :3].T + A[:3, 3]
        ax.plot(q[:, 0], q[:, 2], lw=1, label=f"{r['tracker']} (ATE {100 * r['ate_rmse_m']:.1f} cm)")
    ax.set_xlabel("x (m)")
    ax.set_ylabel("z (m)")
    ax.set_aspect("equal", adjustable="datalim")
    ax.legend(fontsize=8)
    ax.set_title(report["data"])
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


def trajectory_report(
    scan: Path,
    fmt: str | None = None,
    start: int = 0,
    frames: int = 200,
    bundle: Path = DEFAULT_BUNDLE,
    trackers: list[str] | None = None,
    threads: int = 2,
    json_out: Path | None = None,
    plot: Path | None = None,
) -> dict[str, Any]:
    """:func:`run_trajectory` (every tracker when ``trackers`` is empty), printed as a table and JSON
    (without the poses); ``json_out`` gets everything, ``plot`` a top view."""
    report = run_trajectory(scan, trackers or list(TRACKERS), bundle, threads, start, frames, fmt)
    print_table(report)
    slim = {
        **{k: v for k, v in report.items() if k != "ground_truth"},
        "rows": [{k: v for k, v in r.items() if k != "poses"} for r in report["rows"]],
    }
    print(json.dumps(slim, indent=2))
    if json_out is not None:
        json_out.parent.mkdir(parents=True, exist_ok=True)
        json_out.write_text(json.dumps(report, indent=1) + "\n")
    if plot is not None:
        plot_trajectories(report, plot)
    return report


if __name__ == "__main__":
    moved_to_cli("trajectory")
