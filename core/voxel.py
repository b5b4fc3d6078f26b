"""Voxel-grid subsampling (one barycentre per occupied voxel)."""
from __future__ import annotations

import numpy as np

from dinoreg_edge.core.depth import check_float_dtype
from dinoreg_edge.errors import GeometryError


def check_points(points: np.ndarray, name: str = "points", dtype: type = np.float32) -> np.ndarray:
    """Validate an (N, 3) finite cloud and return it as ``dtype`` (float32 or float64)."""
    points = np.asarray(points)
    if points.ndim != 2 or points.shape[1] != 3:
        raise GeometryError(f"{name}: expected an (N, 3) array of points, got shape {points.shape}")
    if points.shape[0] == 0:
        raise GeometryError(f"{name}: the point cloud is empty")
    points = points.astype(check_float_dtype(dtype), copy=False)
    bad = ~np.isfinite(points).all(axis=1)
    if bad.any():
        raise GeometryError(
            f"{name}: {int(bad.sum())} of {points.shape[0]} points contain NaN or inf "
            f"(first at index {int(np.argmax(bad))})"
        )
    return points


def voxel_subsample(points: np.ndarray, voxel_size: float, dtype: type = np.float32,
                    weights: np.ndarray | None = None, return_weights: bool = False
                    ) -> np.ndarray | tuple[np.ndarray, np.ndarray]:
    """Barycentres of the points falling in each occupied voxel of a grid anchored at the origin.

    Args:
        points: (N, 3) finite points in metres.
        voxel_size: voxel edge length in metres (> 0).
        dtype: ``np.float32`` (default) or ``np.float64``: the points are binned and averaged in it.
        weights: (N,) positive point weights (default: 1 each). Points that are themselves the
            barycentres of a finer grid nested in this one (``voxel_size`` a whole multiple of the
            finer voxel), weighted by how many points each averaged, give this grid's barycentres
            of the original points (up to rounding) at a fraction of the cost.
        return_weights: also return each voxel's total weight (its point count when unweighted).

    Returns:
        (M, 3) ``dtype`` barycentres, M <= N, ordered by voxel key (deterministic); with
        ``return_weights`` also (M,) float64 total weights.
    """
    points = check_points(points, dtype=dtype)
    if not voxel_size > 0:
        raise GeometryError(f"voxel_size must be > 0 metres, got {voxel_size}")
    keys = np.floor(points / voxel_size).astype(np.int64)
    # Shift to non-negative and pack into one int64 key so np.unique works on a 1-D array.
    keys -= keys.min(axis=0)
    span = keys.max(axis=0) + 1
    if np.prod(span.astype(np.float64)) >= 2.0**62:
        raise GeometryError(f"points span too large a volume for voxel size {voxel_size} m")
    flat = (keys[:, 0] * span[1] + keys[:, 1]) * span[2] + keys[:, 2]
    _, inverse, counts = np.unique(flat, return_inverse=True, return_counts=True)
    inverse = inverse.reshape(-1)
    if weights is None:
        total = counts.astype(np.float64)
        weighted = points
    else:
        weights = np.asarray(weights, dtype=np.float64).reshape(-1)
        if weights.shape[0] != points.shape[0]:
            raise GeometryError(f"weights: expected one per point ({points.shape[0]}), got {weights.shape[0]}")
        total = np.bincount(inverse, weights=weights, minlength=counts.shape[0])
        weighted = points * weights[:, None]
    # np.bincount sums in float64 and is much faster than np.add.at for large clouds.
    sums = np.stack(
        [np.bincount(inverse, weights=weighted[:, axis], minlength=counts.shape[0]) for axis in range(3)],
        axis=1,
    )
    centres = (sums / total[:, None]).astype(points.dtype)
    return (centres, total) if return_weights else centres
