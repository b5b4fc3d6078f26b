"""Training losses of DINOReg (identical to GeoTransformer's).

* Coarse: overlap-aware circle loss on L2-normalised superpoint features. Positive pairs are
  patch pairs with overlap > ``positive_overlap``, weighted by sqrt(overlap); negatives have zero
  overlap; pairs in between are ignored.
* Fine: negative log-likelihood of the Sinkhorn matching probabilities at the ground-truth point
  correspondences of each supervised patch pair, with unmatched valid points labelled to the
  dustbin ("slack") row/column.

Hyper-parameter defaults are GeoTransformer's 3DMatch configuration (coarse margins 0.1 / 1.4,
optima 0.1 / 1.4, log scale 24, positive overlap 0.1; fine positive radius 0.05 m; weights 1 / 1).
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import nn

from dinoreg_edge.errors import ConfigError, InputError
from dinoreg_edge.model.targets import apply_transform, pairwise_sq_distance


class LossInputError(InputError):
    """Raised when a loss receives inputs of inconsistent shape or dtype."""


def _safe_sqrt(x: torch.Tensor) -> torch.Tensor:
    """sqrt(x) for x >= 0 with a zero gradient at x == 0 (identical features).

    Identical values to ``torch.sqrt``. The derivative of sqrt is infinite at 0; GeoTransformer's
    ``sqrt(clamp(., min=0))`` relies on the clamp's backward to drop it, this makes it explicit.
    """
    positive = x > 0
    return torch.where(positive, torch.sqrt(torch.where(positive, x, torch.ones_like(x))), torch.zeros_like(x))


def _masked_mean(values: torch.Tensor, mask: torch.Tensor) -> torch.Tensor | None:
    if not bool(mask.any()):
        return None
    return values[mask].mean()


def overlap_aware_circle_loss(
    pos_masks: torch.Tensor,
    neg_masks: torch.Tensor,
    feat_dists: torch.Tensor,
    pos_scales: torch.Tensor,
    positive_margin: float,
    negative_margin: float,
    positive_optimal: float,
    negative_optimal: float,
    log_scale: float,
    pair_masks: torch.Tensor | None = None,
) -> torch.Tensor:
    """Weighted circle loss over a dense (N, M) pair matrix (GeoTransformer's weighted_circle_loss).

    Args:
        pos_masks: (N, M) bool positive pairs.
        neg_masks: (N, M) bool negative pairs.
        feat_dists: (N, M) feature distances in [0, 2].
        pos_scales: (N, M) extra weights of the positive pairs (sqrt(overlap)), 0 elsewhere.
        pair_masks: optional (N, M) bool; False entries are removed from the problem entirely
            (as if the node did not exist). None keeps GeoTransformer's behaviour, where every
            non-member entry still adds exp(0) = 1 to each logsumexp.

    Returns:
        Scalar loss: mean over the anchors (rows, then columns) that have at least one positive
        and one negative, averaged over the two directions. A direction without such anchors is
        left out (the original would return NaN); with none at all the loss is 0 (still
        connected to ``feat_dists`` so ``backward`` works).
    """
    if pair_masks is not None:
        pos_masks = pos_masks & pair_masks
        neg_masks = neg_masks & pair_masks
    # Anchors: rows / columns with at least one positive and one negative.
    row_masks = (pos_masks.any(dim=-1) & neg_masks.any(dim=-1)).detach()
    col_masks = (pos_masks.any(dim=-2) & neg_masks.any(dim=-2)).detach()

    zero = torch.zeros_like(feat_dists)
    # Circle-loss self-paced weights, as constants: positives farther than the optimum and
    # negatives nearer than the optimum are pushed; everything else (and non-members) weighs 0.
    pos_weights = torch.where(pos_masks, torch.clamp(feat_dists - positive_optimal, min=0.0), zero)
    pos_weights = (pos_weights * pos_scales).detach()
    neg_weights = torch.where(neg_masks, torch.clamp(negative_optimal - feat_dists, min=0.0), zero).detach()

    # Zero-weight entries contribute exp(0) = 1 to each logsumexp, exactly as in GeoTransformer.
    pos_logits = log_scale * (feat_dists - positive_margin) * pos_weights
    neg_logits = log_scale * (negative_margin - feat_dists) * neg_weights
    if pair_masks is not None:
        # Removed entries must not even add that exp(0); a large finite negative (not -inf)
        # keeps the logsumexp gradient finite on rows that are removed entirely.
        removed = torch.full_like(pos_logits, -1e9)
        pos_logits = torch.where(pair_masks, pos_logits, removed)
        neg_logits = torch.where(pair_masks, neg_logits, removed)
    loss_row = F.softplus(torch.logsumexp(pos_logits, dim=-1) + torch.logsumexp(neg_logits, dim=-1)) / log_scale
    loss_col = F.softplus(torch.logsumexp(pos_logits, dim=-2) + torch.logsumexp(neg_logits, dim=-2)) / log_scale

    terms = [t for t in (_masked_mean(loss_row, row_masks), _masked_mean(loss_col, col_masks)) if t is not None]
    if not terms:
        return (feat_dists * 0.0).sum()
    # Original: (row_mean + col_mean) / 2.
    return torch.stack(terms).mean()


class OverlapAwareCircleLoss(nn.Module):
    """Coarse (superpoint) matching loss: GeoTransformer's overlap-aware circle loss.

    Args:
        positive_margin: margin for positives (feature distance units, GeoTransformer 0.1).
        negative_margin: margin for negatives (1.4).
        positive_optimal: optimum for positives (0.1).
        negative_optimal: optimum for negatives (1.4).
        log_scale: the circle-loss scale gamma (24).
        positive_overlap: minimum (exclusive) patch overlap of a positive pair (0.1).
    """

    def __init__(
        self,
        positive_margin: float = 0.1,
        negative_margin: float = 1.4,
        positive_optimal: float = 0.1,
        negative_optimal: float = 1.4,
        log_scale: float = 24.0,
        positive_overlap: float = 0.1,
    ) -> None:
        super().__init__()
        if not log_scale > 0:
            raise ConfigError(f"log_scale must be positive, got {log_scale!r}")
        self.positive_margin = float(positive_margin)
        self.negative_margin = float(negative_margin)
        self.positive_optimal = float(positive_optimal)
        self.negative_optimal = float(negative_optimal)
        self.log_scale = float(log_scale)
        self.positive_overlap = float(positive_overlap)

    def forward(
        self,
        ref_feats: torch.Tensor,
        src_feats: torch.Tensor,
        gt_corr_indices: torch.Tensor,
        gt_corr_overlaps: torch.Tensor,
        ref_masks: torch.Tensor | None = None,
        src_masks: torch.Tensor | None = None,
    ) -> torch.Tensor:
        """Coarse loss for one pair.

        Args:
            ref_feats: (N, C) ref superpoint features (normalised here; a no-op, value and
                gradient alike, when the model already L2-normalised them).
            src_feats: (M, C) src superpoint features.
            gt_corr_indices: (P, 2) int64 (ref node, src node) ground-truth patch pairs.
            gt_corr_overlaps: (P,) their overlaps in (0, 1].
            ref_masks: optional (N,) bool; invalid (empty) superpoints are removed from the loss
                entirely (same value as deleting them). None (GeoTransformer's behaviour) treats
                every node as valid.
            src_masks: optional (M,) bool, same for src.

        Returns:
            Scalar loss.
        """
        if ref_feats.dim() != 2 or src_feats.dim() != 2 or ref_feats.shape[1] != src_feats.shape[1]:
            raise LossInputError(
                f"ref_feats and src_feats must be (N, C) and (M, C) with the same C, got "
                f"{tuple(ref_feats.shape)} and {tuple(src_feats.shape)}"
            )
        if gt_corr_indices.dim() != 2 or gt_corr_indices.shape[1] != 2:
            raise LossInputError(f"gt_corr_indices must be (P, 2), got {tuple(gt_corr_indices.shape)}")
        if tuple(gt_corr_overlaps.shape) != (gt_corr_indices.shape[0],):
            raise LossInputError(
                f"gt_corr_overlaps must be (P,) = ({gt_corr_indices.shape[0]},), got {tuple(gt_corr_overlaps.shape)}"
            )
        n, m = ref_feats.shape[0], src_feats.shape[0]
        ref_feats = F.normalize(ref_feats, p=2, dim=1)
        src_feats = F.normalize(src_feats, p=2, dim=1)
        # Unit vectors: |a - b|^2 = 2 - 2 a.b.
        feat_dists = _safe_sqrt(torch.clamp(2.0 - 2.0 * ref_feats @ src_feats.transpose(0, 1), min=0.0))

        overlaps = torch.zeros((n, m), dtype=feat_dists.dtype, device=feat_dists.device)
        overlaps[gt_corr_indices[:, 0], gt_corr_indices[:, 1]] = gt_corr_overlaps.to(overlaps.dtype)
        pos_masks = overlaps > self.positive_overlap
        neg_masks = overlaps == 0
        if ref_masks is not None or src_masks is not None:
            valid = torch.ones((n, m), dtype=torch.bool, device=feat_dists.device)
            if ref_masks is not None:
                if tuple(ref_masks.shape) != (n,):
                    raise LossInputError(f"ref_masks must be ({n},), got {tuple(ref_masks.shape)}")
                valid = valid & ref_masks.to(torch.bool).unsqueeze(1)
            if src_masks is not None:
                if tuple(src_masks.shape) != (m,):
                    raise LossInputError(f"src_masks must be ({m},), got {tuple(src_masks.shape)}")
                valid = valid & src_masks.to(torch.bool).unsqueeze(0)
            pos_masks = pos_masks & valid
            neg_masks = neg_masks & valid
        else:
            valid = None
        pos_scales = torch.sqrt(overlaps * pos_masks.to(overlaps.dtype))

        return overlap_aware_circle_loss(
            pos_masks,
            neg_masks,
            feat_dists,
            pos_scales,
            self.positive_margin,
            self.negative_margin,
            self.positive_optimal,
            self.negative_optimal,
            self.log_scale,
            pair_masks=valid,
        )


def point_matching_labels(
    ref_knn_points: torch.Tensor,
    src_knn_points: torch.Tensor,
    ref_knn_masks: torch.Tensor,
    src_knn_masks: torch.Tensor,
    transform: torch.Tensor,
    positive_radius: float,
) -> torch.Tensor:
    """Ground-truth labels of the (B, K+1, L+1) fine matching matrix.

    Args:
        ref_knn_points: (B, K, 3) ref patch points (metres, ref frame).
        src_knn_points: (B, L, 3) src patch points (metres, src frame).
        ref_knn_masks: (B, K) bool valid ref points.
        src_knn_masks: (B, L) bool valid src points.
        transform: (4, 4) ground truth, src -> ref.
        positive_radius: metres under which two points correspond (0.05).

    Returns:
        (B, K+1, L+1) bool: True at valid point pairs closer than ``positive_radius``, at
        (i, L) for valid ref points without any partner, at (K, j) for valid src points without
        one; the dustbin-dustbin entry is never a label.
    """
    src_in_ref = apply_transform(src_knn_points, transform)
    gt_map = pairwise_sq_distance(ref_knn_points, src_in_ref) < positive_radius**2  # (B, K, L)
    gt_map = gt_map & ref_knn_masks.unsqueeze(2) & src_knn_masks.unsqueeze(1)
    slack_rows = (~gt_map.any(dim=2)) & ref_knn_masks  # (B, K)
    slack_cols = (~gt_map.any(dim=1)) & src_knn_masks  # (B, L)
    top = torch.cat([gt_map, slack_rows.unsqueeze(2)], dim=2)  # (B, K, L+1)
    bottom = torch.cat([slack_cols, torch.zeros_like(slack_cols[:, :1])], dim=1).unsqueeze(1)  # (B, 1, L+1)
    return torch.cat([top, bottom], dim=1)


class PointMatchingLoss(nn.Module):
    """Fine matching loss: NLL of the Sinkhorn log-probabilities at the ground-truth labels.

    Args:
        positive_radius: metres under which two points correspond (GeoTransformer 0.05).
    """

    def __init__(self, positive_radius: float = 0.05) -> None:
        super().__init__()
        if not positive_radius > 0:
            raise ConfigError(f"positive_radius must be positive (metres), got {positive_radius!r}")
        self.positive_radius = float(positive_radius)

    def forward(
        self,
        log_probs: torch.Tensor,
        ref_knn_points: torch.Tensor,
        src_knn_points: torch.Tensor,
        ref_knn_masks: torch.Tensor,
        src_knn_masks: torch.Tensor,
        transform: torch.Tensor,
    ) -> torch.Tensor:
        """Fine loss for the supervised patch pairs of one point-cloud pair.

        Args:
            log_probs: (B, K+1, L+1) log matching probabilities (Sinkhorn output).
            ref_knn_points: (B, K, 3) ref patch points (metres).
            src_knn_points: (B, L, 3) src patch points (metres, src frame).
            ref_knn_masks: (B, K) bool valid ref points.
            src_knn_masks: (B, L) bool valid src points.
            transform: (4, 4) ground truth, src -> ref.

        Returns:
            Scalar: -mean of ``log_probs`` over all labels (0, still differentiable, when there
            are no labels at all, where the original would return NaN).
        """
        if log_probs.dim() != 3:
            raise LossInputError(f"log_probs must be (B, K+1, L+1), got {tuple(log_probs.shape)}")
        b, k1, l1 = log_probs.shape
        expected = {
            "ref_knn_points": (ref_knn_points, (b, k1 - 1, 3)),
            "src_knn_points": (src_knn_points, (b, l1 - 1, 3)),
            "ref_knn_masks": (ref_knn_masks, (b, k1 - 1)),
            "src_knn_masks": (src_knn_masks, (b, l1 - 1)),
        }
        for name, (tensor, shape) in expected.items():
            if tuple(tensor.shape) != shape:
                raise LossInputError(
                    f"{name} must be {shape} to match log_probs {tuple(log_probs.shape)}, got {tuple(tensor.shape)}"
                )
        if ref_knn_masks.dtype != torch.bool or src_knn_masks.dtype != torch.bool:
            raise LossInputError(
                f"ref_knn_masks/src_knn_masks must be bool, got {ref_knn_masks.dtype}/{src_knn_masks.dtype}"
            )
        labels = point_matching_labels(
            ref_knn_points, src_knn_points, ref_knn_masks, src_knn_masks, transform, self.positive_radius
        )
        if not bool(labels.any()):
            return (log_probs * 0.0).sum()
        return -log_probs[labels].mean()


class DINORegLoss(nn.Module):
    """Total training loss: weight_coarse * coarse circle loss + weight_fine * fine NLL.

    Args:
        weight_coarse: weight of the coarse term (1.0).
        weight_fine: weight of the fine term (1.0).
        positive_margin, negative_margin, positive_optimal, negative_optimal, log_scale,
        positive_overlap: see :class:`OverlapAwareCircleLoss`.
        positive_radius: see :class:`PointMatchingLoss`.
    """

    def __init__(
        self,
        weight_coarse: float = 1.0,
        weight_fine: float = 1.0,
        positive_margin: float = 0.1,
        negative_margin: float = 1.4,
        positive_optimal: float = 0.1,
        negative_optimal: float = 1.4,
        log_scale: float = 24.0,
        positive_overlap: float = 0.1,
        positive_radius: float = 0.05,
    ) -> None:
        super().__init__()
        self.weight_coarse = float(weight_coarse)
        self.weight_fine = float(weight_fine)
        self.coarse_loss = OverlapAwareCircleLoss(
            positive_margin, negative_margin, positive_optimal, negative_optimal, log_scale, positive_overlap
        )
        self.fine_loss = PointMatchingLoss(positive_radius)

    def forward(
        self,
        ref_feats_c: torch.Tensor,
        src_feats_c: torch.Tensor,
        gt_node_corr_indices: torch.Tensor,
        gt_node_corr_overlaps: torch.Tensor,
        matching_log_probs: torch.Tensor,
        ref_node_corr_knn_points: torch.Tensor,
        src_node_corr_knn_points: torch.Tensor,
        ref_node_corr_knn_masks: torch.Tensor,
        src_node_corr_knn_masks: torch.Tensor,
        transform: torch.Tensor,
        ref_node_masks: torch.Tensor | None = None,
        src_node_masks: torch.Tensor | None = None,
    ) -> dict[str, torch.Tensor]:
        """All loss terms for one point-cloud pair.

        Args:
            ref_feats_c: (N, C) ref superpoint features; src_feats_c: (M, C).
            gt_node_corr_indices: (P, 2) int64; gt_node_corr_overlaps: (P,).
            matching_log_probs: (B, K+1, L+1) Sinkhorn output of the supervised patch pairs.
            ref_node_corr_knn_points: (B, K, 3); src_node_corr_knn_points: (B, L, 3) metres.
            ref_node_corr_knn_masks: (B, K) bool; src_node_corr_knn_masks: (B, L) bool.
            transform: (4, 4) ground truth src -> ref.
            ref_node_masks, src_node_masks: optional (N,), (M,) bool valid superpoints.

        Returns:
            {"loss": weighted total, "coarse_loss": circle loss, "fine_loss": point NLL}, scalars.
        """
        coarse = self.coarse_loss(
            ref_feats_c, src_feats_c, gt_node_corr_indices, gt_node_corr_overlaps, ref_node_masks, src_node_masks
        )
        fine = self.fine_loss(
            matching_log_probs,
            ref_node_corr_knn_points,
            src_node_corr_knn_points,
            ref_node_corr_knn_masks,
            src_node_corr_knn_masks,
            transform,
        )
        total = self.weight_coarse * coarse + self.weight_fine * fine
        return {"loss": total, "coarse_loss": coarse, "fine_loss": fine}
