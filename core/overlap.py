"""Overlap of two point clouds under a rigid transform (Predator's definition, used by 3DMatch / 3DLoMatch)."""

from __future__ import annotations

import numpy as np

from dinoreg_edge.core.transforms import transform_points
from dinoreg_edge.errors import InputError

OVERLAP_MODES = ("src", "ref", "max", "mean")
OVERLAP_MODE_TEXT = {
    "src": "fraction of the voxelised src points with a ref point within overlap_radius under T",
    "ref": "fraction of the voxelised ref points with a src point (under T) within overlap_radius",
    "max": "max of the src-side and ref-side fractions of points within overlap_radius under T",
    "mean": "mean of the src-side and ref-side fractions of points within overlap_radius under T",
}


def directional_overlap(query: np.ndarray, tree, radius: float) -> float:
    """Fraction of ``query`` points (M, 3) with a point of ``tree``'s cloud within ``radius`` (<=)."""
    dist, _ = tree.query(query, k=1, distance_upper_bound=radius * (1.0 + 1e-12))
    return float(np.count_nonzero(dist <= radius)) / float(query.shape[0])


def pair_overlap(
    ref_points: np.ndarray,
    src_points: np.ndarray,
    T: np.ndarray,
    radius: float = 0.0375,
    mode: str = "src",
    ref_tree=None,
) -> float:
    """Overlap ratio of a pair under its ground-truth transform.

    Predator's definition (``scripts/cal_overlap.py`` of prs-eth/OverlapPredator, used for 3DMatch /
    3DLoMatch and so by GeoTransformer and DINOReg): the fraction of one cloud's points that have a
    point of the other cloud within ``radius`` once both are in one frame. It is one-directional;
    ``mode`` picks the direction:

    * ``"src"`` (default): fraction of source points p with ``min_q ||T p - q|| <= radius`` over
      reference points q (the source cloud is the one being registered);
    * ``"ref"``: the same from the reference side; ``"max"`` / ``"mean"``: of both directions.

    Args:
        ref_points: (N, 3) reference cloud, metres, reference camera frame (already voxelised).
        src_points: (M, 3) source cloud, metres, source camera frame.
        T: (4, 4) ground truth src -> ref.
        radius: metres (default 0.0375 = 1.5 x the 2.5 cm voxel, Predator's ``overlap_radius``).
        ref_tree: optional prebuilt ``scipy.spatial.cKDTree`` of ``ref_points`` (a cache).

    Returns:
        overlap in [0, 1].
    """
    from scipy.spatial import cKDTree

    if mode not in OVERLAP_MODES:
        raise InputError(f"overlap mode must be one of {', '.join(OVERLAP_MODES)}, got {mode!r}")
    # float64 so a brute-force reference doing the same arithmetic gets the same distances
    src_in_ref = transform_points(T, src_points.astype(np.float64))
    values = []
    if mode in ("src", "max", "mean"):
        tree = ref_tree if ref_tree is not None else cKDTree(ref_points.astype(np.float64))
        values.append(directional_overlap(src_in_ref, tree, radius))
    if mode in ("ref", "max", "mean"):
        values.append(directional_overlap(ref_points.astype(np.float64), cKDTree(src_in_ref), radius))
    if mode == "max":
        return max(values)
    if mode == "mean":
        return 0.5 * (values[0] + values[1])
    return values[0]
