"""Torch-free coarse and fine matching (numpy / scipy).

Three steps of the pipeline live here, shared by the PyTorch reference model (at inference) and the
ONNX runtime, so both produce the same correspondences:

* :func:`point_to_node_partition` - each fine point goes to its nearest superpoint ("node"); each
  node keeps its ``point_limit`` nearest assigned points (its patch), padded with a shadow index.
* :func:`superpoint_matching` - dual-normalised feature similarity, global top-k superpoint pairs.
* :func:`extract_correspondences` - mutual top-k over the Sinkhorn matching probabilities of each
  selected patch pair, with a confidence threshold (GeoTransformer's ``compute_correspondence_matrix``).

Conventions follow GeoTransformer (point sets are batch-free ``(N, C)`` arrays).
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass

import numpy as np
from scipy.spatial import cKDTree

from dinoreg_edge.errors import InputError

# The fine subgraph gives masked (padding) cells a log-probability of about -1e12; anything below
# this is such a cell (used wherever fine outputs are compared).
MASKED_LOG_PROB = -1e6

__all__ = [
    "MatchingError",
    "Correspondences",
    "point_to_node_partition",
    "superpoint_matching",
    "extract_correspondences",
]


class MatchingError(InputError):
    """Inputs to a matching step with the wrong shape, dtype or non-finite values."""


# --------------------------------------------------------------------------------------------------
# validation helpers


def _finite_array(arr: np.ndarray, name: str, ndim: int, last: int | None = None) -> np.ndarray:
    """``arr`` as a float ndarray with ``ndim`` dims (and last dim ``last``), all finite."""
    arr = np.asarray(arr)
    if arr.ndim != ndim or (last is not None and arr.shape[-1] != last):
        want = f"a {ndim}-D array" + (f" with last dimension {last}" if last is not None else "")
        raise MatchingError(f"{name}: expected {want}, got shape {arr.shape}")
    if not np.issubdtype(arr.dtype, np.floating):
        if not np.issubdtype(arr.dtype, np.number) or np.issubdtype(arr.dtype, np.complexfloating):
            raise MatchingError(f"{name}: expected a real numeric array, got dtype {arr.dtype}")
        arr = arr.astype(np.float64)
    if not np.isfinite(arr).all():
        bad = int((~np.isfinite(arr)).sum())
        raise MatchingError(f"{name}: {bad} of {arr.size} values are NaN or inf")
    return arr


def _bool_mask(mask: np.ndarray | None, name: str, shape: tuple[int, ...]) -> np.ndarray:
    """``mask`` as a bool array of exactly ``shape`` (all True when None)."""
    if mask is None:
        return np.ones(shape, dtype=bool)
    mask = np.asarray(mask)
    if mask.shape != tuple(shape):
        raise MatchingError(f"{name}: expected a boolean mask of shape {tuple(shape)}, got {mask.shape}")
    if mask.dtype != bool:
        if not np.issubdtype(mask.dtype, np.integer) or not np.isin(mask, (0, 1)).all():
            raise MatchingError(f"{name}: expected a boolean (or 0/1) mask, got dtype {mask.dtype}")
        mask = mask.astype(bool)
    return mask


def _positive_int(value: int, name: str) -> int:
    if isinstance(value, (bool, np.bool_)) or not isinstance(value, (int, np.integer)) or value < 1:
        raise MatchingError(f"{name}: expected a positive integer, got {value!r}")
    return int(value)


# --------------------------------------------------------------------------------------------------
# point-to-node partition


def point_to_node_partition(
    points: np.ndarray, nodes: np.ndarray, point_limit: int = 64
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Partition a cloud into patches around its superpoints (GeoTransformer's point-to-node).

    Every point is assigned to its nearest node (Euclidean). Each node's patch is its assigned points
    sorted by distance to the node (ties by point index), truncated to ``point_limit``.

    Args:
        points: (N, 3) fine points, metres.
        nodes: (M, 3) superpoints (nodes), metres, same frame as ``points``.
        point_limit: maximum patch size K (GeoTransformer: 64).

    Returns:
        point_to_node: (N,) int64, index of each point's node.
        node_masks: (M,) bool, False for nodes that received no point (empty patch).
        node_knn_indices: (M, K) int64 point indices of each patch, nearest first, padded with the
            shadow index N.
        node_knn_masks: (M, K) bool, True where ``node_knn_indices`` is a real point.
    """
    points = _finite_array(points, "points", 2, 3)
    nodes = _finite_array(nodes, "nodes", 2, 3)
    point_limit = _positive_int(point_limit, "point_limit")
    n, m = points.shape[0], nodes.shape[0]
    if n == 0:
        raise MatchingError("points: the point cloud is empty")
    if m == 0:
        raise MatchingError("nodes: there are no nodes to partition the points into")

    _, point_to_node = cKDTree(nodes).query(points, k=1)
    point_to_node = np.asarray(point_to_node, dtype=np.int64)
    # Recompute squared distances explicitly (same arithmetic as a brute-force reference) so the
    # in-patch order does not depend on the KD-tree's rounding.
    diff = points.astype(np.float64) - nodes.astype(np.float64)[point_to_node]
    sq_dist = np.einsum("ij,ij->i", diff, diff)

    # Sort by (node, distance, point index); then a point's rank inside its node's run is its
    # position minus the run start. This avoids a Python loop over nodes.
    point_idx = np.arange(n, dtype=np.int64)
    order = np.lexsort((point_idx, sq_dist, point_to_node))
    sorted_node = point_to_node[order]
    counts = np.bincount(point_to_node, minlength=m)
    run_start = np.concatenate(([0], np.cumsum(counts)[:-1]))
    rank = np.arange(n, dtype=np.int64) - run_start[sorted_node]
    keep = rank < point_limit

    node_knn_indices = np.full((m, point_limit), n, dtype=np.int64)
    node_knn_indices[sorted_node[keep], rank[keep]] = order[keep]
    node_knn_masks = node_knn_indices < n
    node_masks = counts > 0
    return point_to_node, node_masks, node_knn_indices, node_knn_masks


# --------------------------------------------------------------------------------------------------
# coarse (superpoint) matching


def _topk_flat_desc(values: np.ndarray, k: int) -> np.ndarray:
    """Flat indices of the k largest entries, descending; ties broken by the lower flat index.

    argpartition finds the k-th value in O(n); every entry >= it (ties included) is a candidate, and
    a lexsort over the few candidates makes the result independent of argpartition's tie handling.
    """
    flat = values.ravel()
    k = min(k, flat.size)
    if k == flat.size:
        candidates = np.arange(flat.size)
    else:
        kth = flat[np.argpartition(-flat, k - 1)[k - 1]]
        candidates = np.flatnonzero(flat >= kth)
    order = np.lexsort((candidates, -flat[candidates]))
    return candidates[order[:k]]


def superpoint_matching(
    ref_feats: np.ndarray,
    src_feats: np.ndarray,
    num_correspondences: int = 256,
    dual_normalization: bool = True,
    ref_masks: np.ndarray | None = None,
    src_masks: np.ndarray | None = None,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Select superpoint correspondences by global top-k of the (dual-normalised) similarity.

    Features are L2-normalised here (idempotent for the model's already-normalised output), so the
    squared feature distance is ``2 - 2 f_ref . f_src`` and the score ``exp(-(2 - 2 f_ref . f_src))``.
    Dual normalisation multiplies the row-normalised and the column-normalised score matrices.
    Masked-out (empty) superpoints take no part, in the normalisation either.

    Args:
        ref_feats: (N, D) reference superpoint features.
        src_feats: (M, D) source superpoint features.
        num_correspondences: k, number of pairs kept (fewer if fewer valid pairs exist).
        dual_normalization: apply the dual (row x column) normalisation.
        ref_masks: (N,) bool, False for superpoints to ignore (empty patches); None = all valid.
        src_masks: (M,) bool, same for the source.

    Returns:
        ref_idx: (P,) int64 indices into ``ref_feats``.
        src_idx: (P,) int64 indices into ``src_feats``.
        scores: (P,) float64 matching scores, descending (ties: lower ref index, then lower src index).
        P = min(k, valid_ref * valid_src); 0 when either side has no valid superpoint.
    """
    ref_feats = _finite_array(ref_feats, "ref_feats", 2)
    src_feats = _finite_array(src_feats, "src_feats", 2)
    if ref_feats.shape[1] != src_feats.shape[1]:
        raise MatchingError(
            f"ref_feats and src_feats must have the same feature dimension, got "
            f"{ref_feats.shape[1]} and {src_feats.shape[1]}"
        )
    num_correspondences = _positive_int(num_correspondences, "num_correspondences")
    ref_masks = _bool_mask(ref_masks, "ref_masks", (ref_feats.shape[0],))
    src_masks = _bool_mask(src_masks, "src_masks", (src_feats.shape[0],))

    ref_valid = np.flatnonzero(ref_masks)
    src_valid = np.flatnonzero(src_masks)
    if ref_valid.size == 0 or src_valid.size == 0:
        empty = np.zeros(0, dtype=np.int64)
        return empty, empty.copy(), np.zeros(0, dtype=np.float64)

    ref = _l2_normalise(ref_feats[ref_valid].astype(np.float64))
    src = _l2_normalise(src_feats[src_valid].astype(np.float64))
    sq_dist = np.clip(2.0 - 2.0 * (ref @ src.T), 0.0, None)
    scores = np.exp(-sq_dist)
    if dual_normalization:
        # Scores are in [exp(-4), 1], so the sums are never zero.
        scores = (scores / scores.sum(axis=1, keepdims=True)) * (scores / scores.sum(axis=0, keepdims=True))

    flat = _topk_flat_desc(scores, num_correspondences)
    rows, cols = np.divmod(flat, scores.shape[1])
    return ref_valid[rows].astype(np.int64), src_valid[cols].astype(np.int64), scores.ravel()[flat]


def _l2_normalise(x: np.ndarray) -> np.ndarray:
    norm = np.linalg.norm(x, axis=1, keepdims=True)
    # A zero feature vector stays zero (similarity 0 with everything) rather than becoming NaN.
    return x / np.maximum(norm, 1e-12)


# --------------------------------------------------------------------------------------------------
# fine matching: correspondences from the Sinkhorn output


@dataclass(frozen=True)
class Correspondences:
    """Dense point correspondences extracted from the selected patch pairs.

    Attributes:
        ref_points: (C, 3) reference points, metres.
        src_points: (C, 3) source points, metres (source frame).
        scores: (C,) matching probabilities (exp of the Sinkhorn log-scores), > threshold.
        patch_index: (C,) int64 index of the patch pair (row of the Sinkhorn batch) each came from;
            non-decreasing, so the correspondences of one patch pair are contiguous.
        ref_indices: (C,) int64 point indices in the reference cloud, when knn indices were given.
        src_indices: (C,) int64 point indices in the source cloud, when knn indices were given.
    """

    ref_points: np.ndarray
    src_points: np.ndarray
    scores: np.ndarray
    patch_index: np.ndarray
    ref_indices: np.ndarray | None = None
    src_indices: np.ndarray | None = None

    def __len__(self) -> int:
        return int(self.scores.shape[0])

    def scaled(self, factor: float) -> Correspondences:
        """The same correspondences with both point sets multiplied by ``factor`` (a change of unit)."""
        if factor == 1.0:
            return self
        return dataclasses.replace(self, ref_points=self.ref_points * factor, src_points=self.src_points * factor)


def _in_group_topk(group: np.ndarray, value: np.ndarray, tiebreak: np.ndarray, k: int) -> np.ndarray:
    """Whether each entry is among the ``k`` largest values of its group (ties: lower ``tiebreak`` wins).

    Args:
        group, value, tiebreak: (C,) group ids, values and tie-break indices of C entries.

    Returns:
        (C,) bool, in the entries' order.
    """
    order = np.lexsort((tiebreak, -value, group))  # by group, then value descending, then tie-break
    g = group[order]
    starts = np.flatnonzero(np.r_[True, g[1:] != g[:-1]])
    rank = np.arange(len(g)) - np.repeat(starts, np.diff(np.r_[starts, len(g)]))
    out = np.empty(len(g), dtype=bool)
    out[order] = rank < k
    return out


def extract_correspondences(
    log_scores: np.ndarray,
    ref_knn_points: np.ndarray,
    src_knn_points: np.ndarray,
    ref_knn_masks: np.ndarray | None = None,
    src_knn_masks: np.ndarray | None = None,
    topk: int = 3,
    threshold: float = 0.05,
    mutual: bool = True,
    has_dustbin: bool = True,
    ref_knn_indices: np.ndarray | None = None,
    src_knn_indices: np.ndarray | None = None,
) -> Correspondences:
    """Point correspondences from the Sinkhorn log-probabilities of each patch pair.

    For each patch pair: probabilities = exp(log_scores) without the dustbin row/column; padded
    points are masked out; an entry is a candidate from the ref side if it is in the top-k of its
    row, from the src side if in the top-k of its column; kept if both (``mutual``) or either holds
    and its probability is > ``threshold``.

    Masked entries are zeroed *before* the top-k (GeoTransformer masks after it, trusting the Sinkhorn
    to push padding to -inf): a fine subgraph that does not mask padding cannot steal top-k slots.

    Args:
        log_scores: (P, K+1, L+1) Sinkhorn log-probabilities incl. dustbin (or (P, K, L) with
            ``has_dustbin=False``).
        ref_knn_points: (P, K, 3) reference patch points, metres.
        src_knn_points: (P, L, 3) source patch points, metres.
        ref_knn_masks, src_knn_masks: (P, K), (P, L) bool, True for real points; None = all real.
        topk, threshold: k of the row / column top-k and the minimum probability (strict);
            GeoTransformer: 3 and 0.05. mutual: AND (True) or OR (False) of the row and column candidates.
        has_dustbin: whether ``log_scores`` carries the dustbin row and column.
        ref_knn_indices, src_knn_indices: optional (P, K), (P, L) int point indices, to report
            ``ref_indices`` / ``src_indices``.

    Returns:
        :class:`Correspondences` in row-major (patch, ref, src) order.
    """
    log_scores, topk = _check_log_scores(log_scores), _positive_int(topk, "topk")
    if not np.isfinite(threshold) or threshold < 0:
        raise MatchingError(f"threshold: expected a finite probability >= 0, got {threshold!r}")
    ref_knn_points, src_knn_points = _check_patch_points(ref_knn_points, src_knn_points, log_scores, has_dustbin)
    p, k_ref, k_src = ref_knn_points.shape[0], ref_knn_points.shape[1], src_knn_points.shape[1]
    ref_knn_masks = _bool_mask(ref_knn_masks, "ref_knn_masks", (p, k_ref))
    src_knn_masks = _bool_mask(src_knn_masks, "src_knn_masks", (p, k_src))
    log_p = log_scores[:, :k_ref, :k_src] if has_dustbin else log_scores
    b, i, j, values = _kept_entries(log_p, ref_knn_masks, src_knn_masks, topk, threshold, mutual)
    ref_idx = src_idx = None
    if ref_knn_indices is not None:
        ref_idx = _index_array(ref_knn_indices, "ref_knn_indices", (p, k_ref))[b, i]
    if src_knn_indices is not None:
        src_idx = _index_array(src_knn_indices, "src_knn_indices", (p, k_src))[b, j]
    return Correspondences(
        ref_points=ref_knn_points[b, i],
        src_points=src_knn_points[b, j],
        scores=values,
        patch_index=b.astype(np.int64),
        ref_indices=ref_idx,
        src_indices=src_idx,
    )


def _check_log_scores(log_scores: np.ndarray) -> np.ndarray:
    """``log_scores`` as a (P, K', L') float array with only finite values or -inf."""
    log_scores = np.asarray(log_scores)
    if log_scores.ndim != 3:
        raise MatchingError(f"log_scores: expected a (P, K+1, L+1) array, got shape {log_scores.shape}")
    if not np.issubdtype(log_scores.dtype, np.floating):
        raise MatchingError(f"log_scores: expected a float array, got dtype {log_scores.dtype}")
    top = float(log_scores.max()) if log_scores.size else 0.0  # max propagates NaN: one pass checks both
    if np.isnan(top) or top == np.inf:
        # -inf is legitimate (log of a zero probability, e.g. masked padding); NaN and +inf are not.
        raise MatchingError("log_scores: contains NaN or +inf (only finite values or -inf are allowed)")
    return log_scores


def _check_patch_points(
    ref_knn_points: np.ndarray, src_knn_points: np.ndarray, log_scores: np.ndarray, has_dustbin: bool
) -> tuple[np.ndarray, np.ndarray]:
    """The (P, K, 3) and (P, L, 3) patch points, checked finite and against ``log_scores``' shape."""
    ref_knn_points = _finite_array(ref_knn_points, "ref_knn_points", 3, 3)
    src_knn_points = _finite_array(src_knn_points, "src_knn_points", 3, 3)
    p, k_ref, k_src = ref_knn_points.shape[0], ref_knn_points.shape[1], src_knn_points.shape[1]
    if src_knn_points.shape[0] != p:
        raise MatchingError(
            f"ref_knn_points and src_knn_points must have the same number of patch pairs, got "
            f"{p} and {src_knn_points.shape[0]}"
        )
    want = (p, k_ref + 1, k_src + 1) if has_dustbin else (p, k_ref, k_src)
    if log_scores.shape != want:
        raise MatchingError(
            f"log_scores: expected shape {want} for {p} patch pairs of {k_ref} x {k_src} points"
            f"{' plus the dustbin row/column' if has_dustbin else ''}, got {log_scores.shape}"
        )
    return ref_knn_points, src_knn_points


def _kept_entries(
    log_p: np.ndarray, ref_masks: np.ndarray, src_masks: np.ndarray, topk: int, threshold: float, mutual: bool
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """(patch, ref row, src column, probability) of the entries kept, each (C,), row-major order."""
    k_ref, k_src = log_p.shape[1], log_p.shape[2]
    # Only real entries above the threshold can be kept, and whether such an entry is in the top-k of
    # its row (column) depends only on the entries at least as large, which are above the threshold
    # too: the top-k tests run on the candidates alone (a few per row) instead of the (P, K, L)
    # tensor. Candidates are found in the log domain with a margin, then tested exactly on exp.
    floor = np.log(threshold) - 1e-3 if threshold > 0 else -np.inf
    candidate = log_p > floor
    candidate &= ref_masks[:, :, None]
    candidate &= src_masks[:, None, :]
    b, i, j = np.nonzero(candidate)
    values = np.exp(log_p[b, i, j])
    above = values > threshold
    b, i, j, values = b[above], i[above], j[above], values[above]
    if len(b):
        from_ref = _in_group_topk(b * k_ref + i, values, j, topk)  # best src points of each ref point
        from_src = _in_group_topk(b * k_src + j, values, i, topk)  # best ref points of each src point
        keep = (from_ref & from_src) if mutual else (from_ref | from_src)
        b, i, j, values = b[keep], i[keep], j[keep], values[keep]
    return b, i, j, values


def _index_array(arr: np.ndarray, name: str, shape: tuple[int, ...]) -> np.ndarray:
    arr = np.asarray(arr)
    if arr.shape != tuple(shape) or not np.issubdtype(arr.dtype, np.integer):
        raise MatchingError(f"{name}: expected an integer array of shape {tuple(shape)}, got {arr.dtype} {arr.shape}")
    return arr.astype(np.int64, copy=False)
