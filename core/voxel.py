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
    if np.isfinite(points).all():  # one pass over the array; the rows are looked at only on failure
        return points
    bad = ~np.isfinite(points).all(axis=1)
    if bad.any():
        raise GeometryError(
            f"{name}: {int(bad.sum())} of {points.shape[0]} points contain NaN or inf "
            f"(first at index {int(np.argmax(bad))})"
        )
    return points


def _voxel_keys(points: np.ndarray, voxel_size: float) -> np.ndarray:
    """(N,) int64 key of each point's voxel (N, 3 metres) in a grid of ``voxel_size`` anchored at the origin."""
    if not voxel_size > 0:
        raise GeometryError(f"voxel_size must be > 0 metres, got {voxel_size}")
    # one coordinate at a time: reductions over an (N, 3) array's rows are strided and several
    # times slower than over its columns taken one by one (20 -> 3 ms for a 640x480 depth image)
    cells = [np.floor(points[:, axis] / voxel_size) for axis in range(3)]
    low = [float(c.min()) for c in cells]
    span = [int(float(c.max()) - lo) + 1 for c, lo in zip(cells, low)]
    cells_spanned = float(np.prod(np.asarray(span, dtype=np.float64)))
    if cells_spanned >= 2.0**62:
        raise GeometryError(f"points span too large a volume for voxel size {voxel_size} m")
    # shifted to non-negative and packed into one key, so that np.unique works on a 1-D array; int32
    # when the keys fit (any indoor frame at 1.5 cm): np.unique sorts them about twice as fast
    dtype = np.int32 if cells_spanned < 2.0**31 else np.int64
    keys = [(c - lo).astype(dtype) for c, lo in zip(cells, low)]
    return (keys[0] * dtype(span[1]) + keys[1]) * dtype(span[2]) + keys[2]


def occupied_voxels(points: np.ndarray, voxel_size: float) -> int:
    """How many voxels of the grid :func:`voxel_subsample` uses hold at least one of ``points`` (N, 3) m.

    For points that are barycentres of a grid nested in this one, it equals the number of points
    :func:`voxel_subsample` (and every coarser nested stage of a pyramid built from it) would keep.
    """
    return int(np.unique(_voxel_keys(check_points(points), voxel_size)).shape[0])


def voxel_subsample(
    points: np.ndarray,
    voxel_size: float,
    dtype: type = np.float32,
    weights: np.ndarray | None = None,
    return_weights: bool = False,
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
    _, inverse, counts = np.unique(_voxel_keys(points, voxel_size), return_inverse=True, return_counts=True)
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
