"""The DINOReg reference model (PyTorch): visual + geometric backbones, patch fusion, the
visual-geometric transformer, coarse-to-fine matching and LGR.

Data flow for a pair (docs/design.md, steps 3-9): ViT feature maps of both images; KPConv-FPN coarse and
fine features of both clouds; superpoints in the image get a K x K window of visual features, fused
with their geometric feature; the transformer refines the fused features; superpoint matching
(numpy, from ``runtime``) picks patch pairs; per pair, fine features are scored and normalised by
learnable Sinkhorn; correspondences and LGR (numpy, from ``runtime``) give the transform.

Training (``forward(..., transform=T, train=True)``) replaces predicted patch pairs by sampled
ground-truth ones for the fine stage, as GeoTransformer does, and returns the loss inputs.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import torch
import torch.nn.functional as F
from torch import nn

from dinoreg_edge.errors import InputError
from dinoreg_edge.model.backbone import KPConvFPN, pyramid_to_tensors
from dinoreg_edge.model.config import DINORegConfig
from dinoreg_edge.model.fusion import PatchFusion, gather_windows_torch
from dinoreg_edge.model.inputs import ModelFrame
from dinoreg_edge.model.losses import DINORegLoss
from dinoreg_edge.model.sinkhorn import LearnableLogOptimalTransport
from dinoreg_edge.model.targets import (
    get_node_correspondences,
    sample_node_correspondences,
)
from dinoreg_edge.model.transformer import VisualGeometricTransformer
from dinoreg_edge.model.vit import DinoV2ViT
from dinoreg_edge.runtime.geometry.pyramid import stack_pyramids
from dinoreg_edge.runtime.lgr import LGRResult, local_to_global_registration
from dinoreg_edge.runtime.matching import (
    Correspondences,
    extract_correspondences,
    superpoint_matching,
)


def patch_pair_scores(ref_knn_feats: torch.Tensor, src_knn_feats: torch.Tensor) -> torch.Tensor:
    """Scaled dot products of the points of matched patch pairs: (P, K, C) x (P, L, C) -> (P, K, L).

    One batched matrix product with the source transposed; as an ONNX graph that is a MatMul, which
    ONNX Runtime's CPU kernels run ~3x faster than the equivalent ``Einsum`` with the same result.
    """
    return torch.matmul(ref_knn_feats, src_knn_feats.transpose(1, 2)) / ref_knn_feats.shape[-1] ** 0.5


@dataclass
class DINORegOutput:
    """Everything one forward pass produced (tensors on the model's device, numpy for matching).

    Shapes: N / M kept superpoints of ref / src, P selected patch pairs, K = point_limit.
    """

    ref_feats_c: torch.Tensor  # (N, D) L2-normalised
    src_feats_c: torch.Tensor  # (M, D)
    ref_node_corr: np.ndarray  # (P,) superpoint pairs used by the fine stage
    src_node_corr: np.ndarray  # (P,)
    node_corr_scores: np.ndarray | None  # (P,) coarse scores (None when GT pairs were used)
    matching_log_probs: torch.Tensor  # (P, K+1, K+1) Sinkhorn output incl. dustbins
    ref_knn_points: torch.Tensor  # (P, K, 3)
    src_knn_points: torch.Tensor  # (P, K, 3)
    ref_knn_masks: torch.Tensor  # (P, K)
    src_knn_masks: torch.Tensor  # (P, K)
    correspondences: Correspondences | None = None
    registration: LGRResult | None = None
    gt_node_corr_indices: torch.Tensor | None = None  # (C, 2)
    gt_node_corr_overlaps: torch.Tensor | None = None  # (C,)
    timings_ms: dict[str, float] = field(default_factory=dict)

    @property
    def transform(self) -> np.ndarray | None:
        return None if self.registration is None else self.registration.T


class _Timer:
    def __init__(self) -> None:
        self.ms: dict[str, float] = {}
        self._t = time.perf_counter()

    def lap(self, name: str) -> None:
        now = time.perf_counter()
        self.ms[name] = self.ms.get(name, 0.0) + (now - self._t) * 1e3
        self._t = now


class DINOReg(nn.Module):
    """DINOReg built from a :class:`DINORegConfig` (``config.vit is None``: geometry only)."""

    def __init__(self, config: DINORegConfig) -> None:
        super().__init__()
        self.config = config
        self.vit = DinoV2ViT(config.vit) if config.vit is not None else None
        self.backbone = KPConvFPN(config.backbone)
        coarse_dim = self.backbone.coarse_dim
        if self.vit is not None:
            self.fusion = PatchFusion(config.vit.embed_dim, coarse_dim, config.fusion)
            transformer_in = self.fusion.output_dim
        else:
            self.fusion = None
            transformer_in = coarse_dim
        t = config.transformer
        self.transformer = VisualGeometricTransformer(
            transformer_in, t.hidden_dim, t.output_dim, t.num_heads, t.blocks, t.sigma_d, t.sigma_a, t.angle_k, t.pe
        )
        self.optimal_transport = LearnableLogOptimalTransport(config.matching.sinkhorn_iterations)
        lc = config.loss
        self.criterion = DINORegLoss(
            lc.weight_coarse,
            lc.weight_fine,
            lc.positive_margin,
            lc.negative_margin,
            lc.positive_optimal,
            lc.negative_optimal,
            lc.log_scale,
            lc.positive_overlap,
            lc.positive_radius,
        )

    @property
    def device(self) -> torch.device:
        return next(self.parameters()).device

    # ------------------------------------------------------------------ per-frame stages
    def encode_images(self, images: list[np.ndarray]) -> torch.Tensor:
        """(3, H_in, W_in) normalised images -> (B, C, H', W') DINOv2 patch-feature maps."""
        batch = torch.from_numpy(np.stack(images)).to(self.device)
        return self.vit(batch)

    def encode_geometry(self, frames: list[ModelFrame]) -> list[tuple[torch.Tensor, torch.Tensor]]:
        """KPConv-FPN of each frame -> [(coarse (S_b, C_c) over all last-stage points, fine (N_b, C_f))].

        ``norm_mode='frame'`` runs each cloud alone (features independent of the partner);
        ``'pair'`` stacks the clouds so GroupNorm shares statistics, as GeoTransformer does.
        """
        if self.config.backbone.norm_mode == "frame":
            return [self._backbone([f])[0] for f in frames]
        return self._backbone(frames)

    def _backbone(self, frames: list[ModelFrame]) -> list[tuple[torch.Tensor, torch.Tensor]]:
        pyramid = stack_pyramids([f.geometry.pyramid for f in frames])
        tensors = pyramid_to_tensors(pyramid, self.device)
        feats = torch.ones(pyramid.points[0].shape[0], self.config.backbone.input_dim, device=self.device)
        coarse, fine = self.backbone(feats, **tensors)
        coarse_split = torch.split(coarse, pyramid.lengths[-1].tolist())
        fine_split = torch.split(fine, pyramid.lengths[1].tolist())
        return list(zip(coarse_split, fine_split))

    def fuse(self, frame: ModelFrame, coarse_all: torch.Tensor, feature_map: torch.Tensor | None) -> torch.Tensor:
        """Kept superpoints' geometric features (+ visual windows) -> transformer input (M, C)."""
        keep = torch.from_numpy(frame.geometry.superpoint_index).to(self.device)
        coarse = coarse_all.index_select(0, keep)
        if self.fusion is None:
            return coarse
        windows = gather_windows_torch(
            feature_map, torch.from_numpy(frame.geometry.mapping.window_index).to(self.device)
        )
        return self.fusion(coarse, windows)

    # ------------------------------------------------------------------ pair
    def forward(
        self,
        ref: ModelFrame,
        src: ModelFrame,
        transform: np.ndarray | None = None,
        train: bool = False,
        estimate: bool = True,
        generator: torch.Generator | None = None,
    ) -> DINORegOutput:
        """Register ``src`` to ``ref``.

        Args:
            ref, src: prepared frames (see :mod:`model.inputs`).
            transform: (4, 4) ground truth src -> ref; needed for ``train`` (targets), optional otherwise.
            train: supervise the fine stage with sampled GT patch pairs (no LGR).
            estimate: run correspondence extraction and LGR (inference).
            generator: RNG for the GT pair sampling.
        """
        if train and transform is None:
            raise InputError("training forward needs the ground-truth transform")
        timer = _Timer()
        dev = self.device
        feature_maps: list[torch.Tensor | None] = [None, None]
        if self.vit is not None:
            if ref.image is None or src.image is None:
                raise InputError("this model has a visual branch: both frames need an image")
            maps = self.encode_images([ref.image, src.image])
            feature_maps = [maps[0], maps[1]]
            timer.lap("visual")
        (ref_coarse, ref_fine), (src_coarse, src_fine) = self.encode_geometry([ref, src])
        timer.lap("geometric")

        ref_in = self.fuse(ref, ref_coarse, feature_maps[0])
        src_in = self.fuse(src, src_coarse, feature_maps[1])
        timer.lap("fusion")
        rg, sg = ref.geometry, src.geometry
        ref_pts = torch.from_numpy(rg.superpoints).to(dev)
        src_pts = torch.from_numpy(sg.superpoints).to(dev)
        ref_uv = None if rg.mapping is None else torch.from_numpy(rg.mapping.uv_norm).to(dev)
        src_uv = None if sg.mapping is None else torch.from_numpy(sg.mapping.uv_norm).to(dev)
        ref_c, src_c = self.transformer(ref_pts, src_pts, ref_in, src_in, ref_uv, src_uv)
        ref_c = F.normalize(ref_c, p=2, dim=1)
        src_c = F.normalize(src_c, p=2, dim=1)
        timer.lap("transformer")

        gt_idx = gt_ovl = None
        ref_knn_pts = torch.from_numpy(_padded(rg.fine_points)[rg.node_knn_indices]).to(dev)
        src_knn_pts = torch.from_numpy(_padded(sg.fine_points)[sg.node_knn_indices]).to(dev)
        ref_knn_masks = torch.from_numpy(rg.node_knn_masks).to(dev)
        src_knn_masks = torch.from_numpy(sg.node_knn_masks).to(dev)
        ref_node_masks = torch.from_numpy(rg.node_masks).to(dev)
        src_node_masks = torch.from_numpy(sg.node_masks).to(dev)
        if transform is not None:
            T = torch.as_tensor(transform, dtype=torch.float32, device=dev)
            gt_idx, gt_ovl = get_node_correspondences(
                ref_pts,
                src_pts,
                ref_knn_pts,
                src_knn_pts,
                T,
                self.config.loss.matching_radius,
                ref_node_masks,
                src_node_masks,
                ref_knn_masks,
                src_knn_masks,
            )
        if train:
            ref_sel, src_sel, _ = sample_node_correspondences(
                gt_idx, gt_ovl, self.config.loss.num_targets, self.config.loss.overlap_threshold, generator
            )
            ref_sel, src_sel, node_scores = ref_sel.cpu().numpy(), src_sel.cpu().numpy(), None
        else:
            with torch.no_grad():
                ref_sel, src_sel, node_scores = superpoint_matching(
                    ref_c.detach().cpu().numpy(),
                    src_c.detach().cpu().numpy(),
                    self.config.matching.num_correspondences,
                    self.config.matching.dual_normalization,
                    rg.node_masks,
                    sg.node_masks,
                )
        timer.lap("coarse_matching")

        log_probs, sel = self.fine_matching(ref_fine, src_fine, rg, sg, ref_sel, src_sel)
        timer.lap("fine_matching")
        out = DINORegOutput(
            ref_c,
            src_c,
            ref_sel,
            src_sel,
            node_scores,
            log_probs,
            ref_knn_pts[sel[0]],
            src_knn_pts[sel[1]],
            ref_knn_masks[sel[0]],
            src_knn_masks[sel[1]],
            gt_node_corr_indices=gt_idx,
            gt_node_corr_overlaps=gt_ovl,
        )
        if estimate and not train and len(ref_sel) > 0:
            m = self.config.matching
            out.correspondences = extract_correspondences(
                log_probs.detach().cpu().numpy(),
                out.ref_knn_points.cpu().numpy(),
                out.src_knn_points.cpu().numpy(),
                out.ref_knn_masks.cpu().numpy(),
                out.src_knn_masks.cpu().numpy(),
                topk=m.topk,
                threshold=m.confidence_threshold,
                mutual=m.mutual,
            )
            out.registration = local_to_global_registration(
                out.correspondences,
                m.acceptance_radius,
                m.correspondence_threshold,
                m.refinement_steps,
                raise_on_failure=False,
            )
            timer.lap("registration")
        out.timings_ms = timer.ms
        return out

    def fine_matching(self, ref_fine, src_fine, rg, sg, ref_sel: np.ndarray, src_sel: np.ndarray):
        """Point-feature scores of the selected patch pairs -> Sinkhorn log-probs (P, K+1, K+1)."""
        dev = self.device
        ref_sel_t = torch.from_numpy(np.asarray(ref_sel, dtype=np.int64)).to(dev)
        src_sel_t = torch.from_numpy(np.asarray(src_sel, dtype=np.int64)).to(dev)
        ref_knn_idx = torch.from_numpy(rg.node_knn_indices).to(dev)[ref_sel_t]
        src_knn_idx = torch.from_numpy(sg.node_knn_indices).to(dev)[src_sel_t]
        ref_feats = torch.cat([ref_fine, ref_fine.new_zeros(1, ref_fine.shape[1])])[ref_knn_idx]  # (P, K, C)
        src_feats = torch.cat([src_fine, src_fine.new_zeros(1, src_fine.shape[1])])[src_knn_idx]
        scores = patch_pair_scores(ref_feats, src_feats)
        ref_masks = torch.from_numpy(rg.node_knn_masks).to(dev)[ref_sel_t]
        src_masks = torch.from_numpy(sg.node_knn_masks).to(dev)[src_sel_t]
        return self.optimal_transport(scores, ref_masks, src_masks), (ref_sel_t, src_sel_t)

    def loss(self, out: DINORegOutput, transform: np.ndarray) -> dict[str, torch.Tensor]:
        """Coarse circle loss + fine NLL of a training forward pass."""
        T = torch.as_tensor(transform, dtype=torch.float32, device=self.device)
        return self.criterion(
            out.ref_feats_c,
            out.src_feats_c,
            out.gt_node_corr_indices,
            out.gt_node_corr_overlaps,
            out.matching_log_probs,
            out.ref_knn_points,
            out.src_knn_points,
            out.ref_knn_masks,
            out.src_knn_masks,
            T,
        )


def _padded(points: np.ndarray) -> np.ndarray:
    """Append the shadow row (zeros) so shadow indices gather a harmless point."""
    return np.concatenate([points, np.zeros((1, 3), points.dtype)], axis=0)


def build_model(config: DINORegConfig, seed: int | None = 0) -> DINOReg:
    """Construct a model with deterministic random weights (``seed``)."""
    if seed is not None:
        torch.manual_seed(seed)
    return DINOReg(config).eval()


def describe(model: DINOReg) -> dict[str, Any]:
    """Parameter counts per component."""
    parts = {
        "vit": model.vit,
        "backbone": model.backbone,
        "fusion": model.fusion,
        "transformer": model.transformer,
        "optimal_transport": model.optimal_transport,
    }
    return {k: (0 if m is None else sum(p.numel() for p in m.parameters())) for k, m in parts.items()}
