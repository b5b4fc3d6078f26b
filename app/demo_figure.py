"""The demo's picture: one PNG, one row per pair (matplotlib, Agg backend).

Each row shows (a) the ref and src colour images side by side with lines joining correspondences
(each 3D point projected with K into its own image; up to :data:`MAX_INLIER_LINES` random inliers
in green, up to :data:`MAX_OUTLIER_LINES` outliers in red), (b) both clouds before alignment and
(c) after the estimated T, as top-down x/z scatter plots of subsampled points (ref blue, src orange;
camera frame: x right, z forward).
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from dinoreg_edge.core.transforms import transform_points
from dinoreg_edge.errors import GeometryError, InputError

MAX_FIGURE_ROWS = 8  # a figure of hundreds of rows is unreadable: the first pairs only
MAX_INLIER_LINES = 60
MAX_OUTLIER_LINES = 8
CLOUD_POINTS = 3000  # per cloud in the scatter plots
REF_COLOR, SRC_COLOR = "tab:blue", "tab:orange"


@dataclass
class FigurePanel:
    """What one row of the figure needs (small: images + subsampled clouds + drawn correspondences)."""

    title: str
    ref_rgb: np.ndarray  # (H, W, 3) uint8 RGB
    src_rgb: np.ndarray
    ref_uv: np.ndarray  # (L, 2) pixels of the drawn correspondences in the ref image
    src_uv: np.ndarray  # (L, 2) in the src image
    line_inlier: np.ndarray  # (L,) bool
    ref_cloud: np.ndarray  # (P, 3) ref camera frame
    src_cloud: np.ndarray  # (Q, 3) src camera frame
    T: np.ndarray  # (4, 4) estimate, src -> ref


def _project(points: np.ndarray, K: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(N, 3) camera-frame points -> (N, 2) pixels and an in-front mask."""
    z = points[:, 2]
    front = z > 1e-6
    uv = np.full((len(points), 2), np.nan)
    uv[front] = (points[front] @ K.T)[:, :2] / z[front, None]
    return uv, front


def _cloud(depth: np.ndarray, K: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    from dinoreg_edge.core.depth import depth_to_points

    try:
        pts = depth_to_points(depth, K)
    except GeometryError:
        return np.zeros((0, 3), np.float32)
    if len(pts) > CLOUD_POINTS:
        pts = pts[rng.choice(len(pts), CLOUD_POINTS, replace=False)]
    return pts


def figure_panel(pair, result, row: dict[str, Any], seed: int = 0) -> FigurePanel:
    """Collect one row from a demo pair (:class:`demo.DemoPair`), its RegistrationResult and its JSON row."""
    rng = np.random.default_rng(seed)
    K = np.asarray(pair.K, np.float64)
    inl = np.asarray(result.inlier_mask, bool)
    if inl.shape[0] != result.ref_points.shape[0]:  # failed results carry no mask
        inl = np.zeros(result.ref_points.shape[0], bool)
    ref_uv, ref_front = _project(np.asarray(result.ref_points, np.float64), K)
    src_uv, src_front = _project(np.asarray(result.src_points, np.float64), K)
    visible = ref_front & src_front
    pick_in = np.flatnonzero(inl & visible)
    pick_out = np.flatnonzero(~inl & visible)
    pick_in = rng.choice(pick_in, min(MAX_INLIER_LINES, len(pick_in)), replace=False) if len(pick_in) else pick_in
    pick_out = rng.choice(pick_out, min(MAX_OUTLIER_LINES, len(pick_out)), replace=False) if len(pick_out) else pick_out
    idx = np.concatenate([pick_out, pick_in]).astype(np.int64)  # inliers drawn on top
    verdict = "pass" if row["passed"] else "FAIL"
    reason = f" ({row['reason']})" if row["reason"] else ""
    refined = row.get("refinement")
    icp = (
        "" if not refined else (f" (LGR {row['RRE_lgr']:.2f} deg, ICP {'kept' if refined['accepted'] else 'rejected'})")
    )
    title = (
        f"{row['name']}: {row['status']}{reason}, {row['inliers']}/{row['num_correspondences']} inliers, "
        f"RRE {row['RRE']:.2f} deg{icp}, RTE {row['RTE']:.3f} m -> {verdict}"
    )
    return FigurePanel(
        title,
        pair.ref_color[..., ::-1].copy(),
        pair.src_color[..., ::-1].copy(),
        ref_uv[idx],
        src_uv[idx],
        inl[idx],
        _cloud(pair.ref_depth, K, rng),
        _cloud(pair.src_depth, K, rng),
        np.asarray(result.T, np.float64),
    )


def _side_by_side(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    h = max(a.shape[0], b.shape[0])
    pad = lambda im: np.pad(im, ((0, h - im.shape[0]), (0, 0), (0, 0)), constant_values=255)  # noqa: E731
    return np.concatenate([pad(a), pad(b)], axis=1)


def _scatter(ax, ref: np.ndarray, src: np.ndarray, title: str) -> None:
    ax.scatter(ref[:, 0], ref[:, 2], s=0.5, c=REF_COLOR, label="ref", linewidths=0)
    ax.scatter(src[:, 0], src[:, 2], s=0.5, c=SRC_COLOR, label="src", linewidths=0)
    ax.set_aspect("equal", adjustable="datalim")
    ax.set_xlabel("x (m)")
    ax.set_ylabel("z (m)")
    ax.set_title(title, fontsize=9)
    ax.legend(loc="upper right", fontsize=7, markerscale=8)


def write_figure(
    panels: list[FigurePanel],
    path: str | Path,
    title: str = "",
    total: int | None = None,
    say: Callable[[str], None] = lambda m: None,
) -> Path | None:
    """Write the PNG; returns its path, or None (said through ``say``) when matplotlib is not installed."""
    from dinoreg_edge.core.plotting import headless_pyplot

    try:
        plt = headless_pyplot()
    except ImportError:
        say("figure skipped: it needs matplotlib (pip install matplotlib)")
        return None
    path = Path(path)
    if not path.parent.is_dir():
        raise InputError(f"--figure {path}: folder {path.parent} does not exist")
    rows = max(1, len(panels))
    fig = plt.figure(figsize=(17, 4.2 * rows))
    grid = fig.add_gridspec(rows, 3, width_ratios=[2.2, 1, 1])
    for i, p in enumerate(panels):
        ax = fig.add_subplot(grid[i, 0])
        ax.imshow(_side_by_side(p.ref_rgb, p.src_rgb))
        off = p.ref_rgb.shape[1]
        for (u0, v0), (u1, v1), good in zip(p.ref_uv, p.src_uv, p.line_inlier):
            ax.plot([u0, u1 + off], [v0, v1], "-", color="lime" if good else "red", lw=0.7, alpha=0.85)
        ax.set_xlim(0, off + p.src_rgb.shape[1])
        ax.set_ylim(max(p.ref_rgb.shape[0], p.src_rgb.shape[0]), 0)
        ax.set_axis_off()
        ax.set_title(p.title, fontsize=9, loc="left")
        src_after = transform_points(p.T, p.src_cloud)
        _scatter(fig.add_subplot(grid[i, 1]), p.ref_cloud, p.src_cloud, "before alignment (each in its own frame)")
        _scatter(fig.add_subplot(grid[i, 2]), p.ref_cloud, src_after, "after alignment (src moved by estimated T)")
    heading = title
    if total is not None and total > len(panels):
        heading += f" (first {len(panels)} of {total} pairs shown)"
    if heading:
        fig.suptitle(heading, fontsize=11)
    fig.tight_layout(rect=(0, 0, 1, 0.985 if heading else 1))
    fig.savefig(path, dpi=80)
    plt.close(fig)
    return path
