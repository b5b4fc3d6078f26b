"""Ground-truth overlap of two rendered depth maps, on the core geometry (float64, exact depth)."""

from __future__ import annotations

import numpy as np

from dinoreg_edge.core.depth import depth_to_points
from dinoreg_edge.core.overlap import pair_overlap
from dinoreg_edge.core.voxel import voxel_subsample
from dinoreg_edge.devices.synthetic.validation import SyntheticError, check_K
from dinoreg_edge.errors import GeometryError

# Every finite depth > 0 is a point: rendered depth is exact, there is no sensor range to apply.
_ANY_DEPTH = (float(np.nextafter(0.0, 1.0)), float("inf"))


def _voxel_cloud(depth: np.ndarray, K: np.ndarray, voxel: float) -> np.ndarray | None:
    """float64 voxel barycentres of a depth map's points, None when it has no valid pixel."""
    depth = np.asarray(depth)
    if depth.ndim != 2:
        raise SyntheticError(f"depth: expected an (H, W) map, got shape {depth.shape}")
    K = check_K(K)
    if not voxel > 0:
        raise SyntheticError(f"voxel must be > 0 metres, got {voxel}")
    try:
        points = depth_to_points(depth, K, *_ANY_DEPTH, dtype=np.float64)
    except GeometryError:  # no valid pixel (or an empty map)
        return None
    try:
        return voxel_subsample(points, voxel, dtype=np.float64)
    except GeometryError as exc:  # the voxel is too small for the cloud's extent
        raise SyntheticError(str(exc)) from None


def compute_overlap(
    ref_depth: np.ndarray,
    src_depth: np.ndarray,
    K: np.ndarray,
    T_src_to_ref: np.ndarray,
    voxel: float = 0.025,
    radius: float = 0.0375,
) -> float:
    """Fraction of src points with a ref point within ``radius`` metres after the GT transform.

    Both depth maps ((H, W) metres, 0 = invalid) are back-projected with ``K`` (3, 3), voxel-
    subsampled (barycentre per ``voxel``-metre cell, as the 2.5 cm / 3.75 cm 3DMatch overlap of
    Predator / GeoTransformer), the src cloud is mapped by ``T_src_to_ref`` (4, 4) into the ref frame
    and the fraction of its points that have a ref neighbour within ``radius`` is returned
    (0.0 when either map has no valid pixel). One direction only: src -> ref
    (:func:`dinoreg_edge.core.overlap.pair_overlap`, mode ``"src"``).
    """
    T = np.asarray(T_src_to_ref, dtype=np.float64)
    if T.shape != (4, 4) or not np.all(np.isfinite(T)):
        raise SyntheticError(f"T_src_to_ref: expected a finite 4x4 matrix, got shape {T.shape}")
    if not (radius > 0):
        raise SyntheticError(f"radius must be > 0 metres, got {radius}")
    ref = _voxel_cloud(ref_depth, K, voxel)
    src = _voxel_cloud(src_depth, K, voxel)
    if ref is None or src is None:
        return 0.0
    return pair_overlap(ref, src, T, radius, mode="src")
