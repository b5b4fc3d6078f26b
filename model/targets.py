"""Ground-truth supervision targets: superpoint (patch) correspondences and their overlaps.

A patch is a superpoint plus its (at most K) assigned points. Two patches correspond when, under
the ground-truth transform, some of their points lie within ``pos_radius`` of each other; their
overlap (GeoTransformer's definition) is the mean of the two fractions

    ref side: (# valid ref patch points with a valid src patch point within pos_radius) / (# valid ref points)
    src side: (# valid src patch points with a valid ref patch point within pos_radius) / (# valid src points)

Only pairs with overlap > 0 are returned. Transforms follow the project convention: T is (4, 4)
and maps src points into the ref frame, p_ref = R @ p_src + t.
"""

from __future__ import annotations

import torch

from dinoreg_edge.errors import InputError


class TargetInputError(InputError):
    """Raised when the inputs to a target generator have inconsistent shapes or values."""


def pairwise_sq_distance(x: torch.Tensor, y: torch.Tensor) -> torch.Tensor:
    """Squared Euclidean distances between two (batched) point sets.

    Args:
        x: (*, N, C) points.
        y: (*, M, C) points.

    Returns:
        (*, N, M) squared distances (same units as the inputs, squared), clamped at 0.
    """
    # |x|^2 - 2 x.y + |y|^2 keeps memory at (*, N, M) instead of (*, N, M, C).
    xy = torch.matmul(x, y.transpose(-1, -2))
    x2 = (x * x).sum(dim=-1, keepdim=True)
    y2 = (y * y).sum(dim=-1).unsqueeze(-2)
    return (x2 - 2.0 * xy + y2).clamp(min=0.0)


def apply_transform(points: torch.Tensor, transform: torch.Tensor) -> torch.Tensor:
    """Apply a rigid transform to points.

    Args:
        points: (..., 3) points (metres).
        transform: (4, 4) rigid transform, p' = R @ p + t.

    Returns:
        (..., 3) transformed points, same dtype as ``points``.
    """
    if tuple(transform.shape) != (4, 4):
        raise TargetInputError(f"transform must be (4, 4), got {tuple(transform.shape)}")
    if points.shape[-1] != 3:
        raise TargetInputError(f"points must have a last dimension of 3, got {tuple(points.shape)}")
    transform = transform.to(dtype=points.dtype, device=points.device)
    rotation = transform[:3, :3]
    translation = transform[:3, 3]
    return torch.matmul(points, rotation.transpose(0, 1)) + translation


def _default_mask(mask: torch.Tensor | None, shape: tuple[int, ...], like: torch.Tensor, name: str) -> torch.Tensor:
    if mask is None:
        return torch.ones(shape, dtype=torch.bool, device=like.device)
    if tuple(mask.shape) != shape:
        raise TargetInputError(f"{name} must have shape {shape}, got {tuple(mask.shape)}")
    if mask.dtype != torch.bool:
        raise TargetInputError(f"{name} must be a bool tensor, got {mask.dtype}")
    return mask


@torch.no_grad()
def get_node_correspondences(
    ref_nodes: torch.Tensor,
    src_nodes: torch.Tensor,
    ref_knn_points: torch.Tensor,
    src_knn_points: torch.Tensor,
    transform: torch.Tensor,
    pos_radius: float,
    ref_masks: torch.Tensor | None = None,
    src_masks: torch.Tensor | None = None,
    ref_knn_masks: torch.Tensor | None = None,
    src_knn_masks: torch.Tensor | None = None,
) -> tuple[torch.Tensor, torch.Tensor]:
    """Ground-truth patch correspondences and overlaps (GeoTransformer's definition).

    Args:
        ref_nodes: (N, 3) ref superpoints (metres, ref frame).
        src_nodes: (M, 3) src superpoints (metres, src frame).
        ref_knn_points: (N, K, 3) points of each ref patch (padding rows allowed, see masks).
        src_knn_points: (M, K', 3) points of each src patch.
        transform: (4, 4) ground truth, maps src into the ref frame.
        pos_radius: distance (metres) under which two points count as overlapping (0.05 on 3DMatch).
        ref_masks: (N,) bool, valid ref superpoints; None = all valid.
        src_masks: (M,) bool, valid src superpoints; None = all valid.
        ref_knn_masks: (N, K) bool, valid entries of ``ref_knn_points``; None = all valid.
        src_knn_masks: (M, K') bool, valid entries of ``src_knn_points``; None = all valid.

    Returns:
        corr_indices: (C, 2) int64, columns (ref node index, src node index), row-major order.
        corr_overlaps: (C,) overlaps in (0, 1], dtype of the points.
    """
    if ref_nodes.dim() != 2 or ref_nodes.shape[1] != 3:
        raise TargetInputError(f"ref_nodes must be (N, 3), got {tuple(ref_nodes.shape)}")
    if src_nodes.dim() != 2 or src_nodes.shape[1] != 3:
        raise TargetInputError(f"src_nodes must be (M, 3), got {tuple(src_nodes.shape)}")
    n, m = ref_nodes.shape[0], src_nodes.shape[0]
    if ref_knn_points.dim() != 3 or ref_knn_points.shape[0] != n or ref_knn_points.shape[2] != 3:
        raise TargetInputError(f"ref_knn_points must be (N={n}, K, 3), got {tuple(ref_knn_points.shape)}")
    if src_knn_points.dim() != 3 or src_knn_points.shape[0] != m or src_knn_points.shape[2] != 3:
        raise TargetInputError(f"src_knn_points must be (M={m}, K, 3), got {tuple(src_knn_points.shape)}")
    if not pos_radius > 0:
        raise TargetInputError(f"pos_radius must be positive (metres), got {pos_radius!r}")
    ref_masks = _default_mask(ref_masks, (n,), ref_nodes, "ref_masks")
    src_masks = _default_mask(src_masks, (m,), src_nodes, "src_masks")
    ref_knn_masks = _default_mask(ref_knn_masks, tuple(ref_knn_points.shape[:2]), ref_nodes, "ref_knn_masks")
    src_knn_masks = _default_mask(src_knn_masks, tuple(src_knn_points.shape[:2]), src_nodes, "src_knn_masks")

    src_nodes = apply_transform(src_nodes, transform)
    src_knn_points = apply_transform(src_knn_points, transform)

    # A patch without any valid point has an undefined (0/0) overlap; GeoTransformer drops such
    # pairs through the NaN > 0 test, we drop them explicitly.
    ref_valid = ref_masks & ref_knn_masks.any(dim=1)
    src_valid = src_masks & src_knn_masks.any(dim=1)

    # Bounding-sphere pre-filter: points of two patches can only be within pos_radius of each
    # other if |c_ref - c_src| < r_ref + r_src + pos_radius (triangle inequality).
    zero = torch.zeros((), dtype=ref_knn_points.dtype, device=ref_knn_points.device)
    ref_radii = torch.where(ref_knn_masks, torch.linalg.norm(ref_knn_points - ref_nodes.unsqueeze(1), dim=-1), zero)
    src_radii = torch.where(src_knn_masks, torch.linalg.norm(src_knn_points - src_nodes.unsqueeze(1), dim=-1), zero)
    node_dists = torch.sqrt(pairwise_sq_distance(ref_nodes, src_nodes))  # (N, M)
    intersect = (
        ref_radii.max(dim=1).values.unsqueeze(1) + src_radii.max(dim=1).values.unsqueeze(0) + pos_radius - node_dists
    ) > 0
    intersect &= ref_valid.unsqueeze(1) & src_valid.unsqueeze(0)
    sel_ref, sel_src = torch.nonzero(intersect, as_tuple=True)

    sel_ref_masks = ref_knn_masks[sel_ref]  # (P, K)
    sel_src_masks = src_knn_masks[sel_src]  # (P, K')
    # Centre each candidate pair on its ref node before the |x|^2 - 2xy + |y|^2 expansion, so the
    # cancellation error scales with the patch size rather than the distance from the origin.
    centre = ref_nodes[sel_ref].unsqueeze(1)  # (P, 1, 3)
    sel_ref_points = ref_knn_points[sel_ref] - centre
    sel_src_points = src_knn_points[sel_src] - centre

    close = pairwise_sq_distance(sel_ref_points, sel_src_points) < pos_radius**2  # (P, K, K')
    close &= sel_ref_masks.unsqueeze(2) & sel_src_masks.unsqueeze(1)
    ref_fraction = close.any(dim=2).sum(dim=1).to(ref_nodes.dtype) / sel_ref_masks.sum(dim=1).to(ref_nodes.dtype)
    src_fraction = close.any(dim=1).sum(dim=1).to(ref_nodes.dtype) / sel_src_masks.sum(dim=1).to(ref_nodes.dtype)
    overlaps = 0.5 * (ref_fraction + src_fraction)

    keep = overlaps > 0
    corr_indices = torch.stack([sel_ref[keep], sel_src[keep]], dim=1)
    return corr_indices, overlaps[keep]


@torch.no_grad()
def sample_node_correspondences(
    corr_indices: torch.Tensor,
    corr_overlaps: torch.Tensor,
    num_targets: int = 128,
    overlap_threshold: float = 0.1,
    generator: torch.Generator | None = None,
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Pick the patch pairs that supervise fine matching during training.

    Keeps the correspondences with overlap > ``overlap_threshold`` and, if more than
    ``num_targets`` remain, draws ``num_targets`` of them uniformly without replacement
    (GeoTransformer's SuperPointTargetGenerator; 3DMatch: 128 targets, threshold 0.1).

    Args:
        corr_indices: (C, 2) int64 (ref node, src node) from :func:`get_node_correspondences`.
        corr_overlaps: (C,) overlaps.
        num_targets: maximum number of pairs returned.
        overlap_threshold: minimum (exclusive) overlap of a kept pair.
        generator: torch generator for a reproducible draw; None uses the global RNG.

    Returns:
        ref_indices: (P,) int64, P <= num_targets.
        src_indices: (P,) int64.
        overlaps: (P,) overlaps of the selected pairs.
    """
    if corr_indices.dim() != 2 or corr_indices.shape[1] != 2:
        raise TargetInputError(f"corr_indices must be (C, 2), got {tuple(corr_indices.shape)}")
    if tuple(corr_overlaps.shape) != (corr_indices.shape[0],):
        raise TargetInputError(
            f"corr_overlaps must be (C,) = ({corr_indices.shape[0]},), got {tuple(corr_overlaps.shape)}"
        )
    if int(num_targets) < 1:
        raise TargetInputError(f"num_targets must be a positive integer, got {num_targets!r}")
    keep = corr_overlaps > overlap_threshold
    corr_indices = corr_indices[keep]
    corr_overlaps = corr_overlaps[keep]
    if corr_indices.shape[0] > num_targets:
        gen_device = generator.device if generator is not None else torch.device("cpu")
        order = torch.randperm(corr_indices.shape[0], generator=generator, device=gen_device)
        chosen = order[: int(num_targets)].to(corr_indices.device)
        corr_indices = corr_indices[chosen]
        corr_overlaps = corr_overlaps[chosen]
    return corr_indices[:, 0], corr_indices[:, 1], corr_overlaps
