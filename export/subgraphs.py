"""The torch wrappers of the exportable subgraphs of a DINOReg model (docs/design.md, "Bundle").

The subgraphs, their input and output names and their order are the runtime's registry
(:mod:`runtime.subgraphs`); each wrapper here takes its inputs positionally in that order, and its
``specs`` adds the dtypes and shapes to the registry's names (:data:`WRAPPERS`: name -> wrapper).
Each wrapper is a thin ``nn.Module`` over the reference model's own modules, with flat tensor
inputs and outputs so it exports to ONNX with dynamic point / superpoint / patch-pair counts:

- ``visual``: image (1, 3, H, W) -> feature_map (1, C, H', W')           (fixed image size)
- ``geometric``: the KPConv pyramid of one cloud (or a stacked pair for 'pair' normalisation)
  -> coarse (N_S, C_c), fine (N_1, C_f)
- ``fusion``: per cloud coarse features of the kept superpoints, gathered K x K visual windows,
  superpoint coordinates and normalised pixel positions -> L2-normalised superpoint features
- ``fine``: per selected patch pair, fine features of both patches + masks -> Sinkhorn log-probs
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import torch
import torch.nn.functional as F
from torch import nn

from dinoreg_edge.model.dinoreg import DINOReg, patch_pair_scores
from dinoreg_edge.runtime.subgraphs import SUBGRAPHS, Layout


@dataclass(frozen=True)
class TensorSpec:
    """Name, dtype and shape (ints or symbolic names) of one subgraph input or output."""

    name: str
    dtype: str
    shape: tuple[int | str, ...]

    def to_dict(self) -> dict:
        return {"name": self.name, "dtype": self.dtype, "shape": list(self.shape)}


Shape = tuple[str, tuple[int | str, ...]]  # (dtype, shape) of one input or output, named by the registry


def model_layout(model: DINOReg) -> Layout:
    """The registry :class:`Layout` of a model: its pyramid stage count and whether it has a ViT."""
    return Layout(model.config.pyramid.num_stages, model.vit is not None)


def named_specs(
    name: str, model: DINOReg, inputs: Sequence[Shape], outputs: Sequence[Shape]
) -> tuple[list[TensorSpec], list[TensorSpec]]:
    """The registry's input / output names of subgraph ``name`` with the wrapper's dtypes and shapes, in order."""
    entry = SUBGRAPHS[name]
    in_names, out_names = entry.input_names(model_layout(model)), entry.outputs
    if len(in_names) != len(inputs) or len(out_names) != len(outputs):
        raise ValueError(
            f"{name}: the wrapper describes {len(inputs)} inputs / {len(outputs)} outputs, the registry "
            f"names {len(in_names)} / {len(out_names)}"
        )
    return (
        [TensorSpec(n, d, tuple(sh)) for n, (d, sh) in zip(in_names, inputs)],
        [TensorSpec(n, d, tuple(sh)) for n, (d, sh) in zip(out_names, outputs)],
    )


class VisualGraph(nn.Module):
    subgraph = "visual"

    def __init__(self, model: DINOReg) -> None:
        super().__init__()
        self.vit = model.vit
        self.vit.freeze_pos_embed_for_export()

    def forward(self, image: torch.Tensor) -> torch.Tensor:
        return self.vit(image)

    @staticmethod
    def specs(model: DINOReg) -> tuple[list[TensorSpec], list[TensorSpec]]:
        H, W = model.config.vit.input_size
        Hg, Wg = model.config.vit.grid_size
        return named_specs(
            "visual", model, [("float32", (1, 3, H, W))], [("float32", (1, model.config.vit.embed_dim, Hg, Wg))]
        )


class GeometricGraph(nn.Module):
    """KPConv-FPN over flat pyramid tensors: points_i, neighbors_i, subsampling_i, upsampling_i.

    ``upsampling_0`` is not an input: the decoder stops at stage 1, where the fine features live.
    """

    subgraph = "geometric"

    def __init__(self, model: DINOReg) -> None:
        super().__init__()
        self.backbone = model.backbone
        self.num_stages = model.config.pyramid.num_stages

    def forward(self, *tensors: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        S = self.num_stages
        points = list(tensors[:S])
        neighbors = list(tensors[S : 2 * S])
        subsampling = list(tensors[2 * S : 3 * S - 1])
        upsampling = [points[0].new_zeros((0, 1), dtype=torch.long)] + list(tensors[3 * S - 1 : 4 * S - 3])
        feats = torch.ones_like(points[0][:, :1])  # GeoTransformer feeds a constant 1 per point
        return self.backbone(feats, points, neighbors, subsampling, upsampling, None)

    @staticmethod
    def specs(model: DINOReg) -> tuple[list[TensorSpec], list[TensorSpec]]:
        S = model.config.pyramid.num_stages
        lim = model.config.pyramid.neighbor_limits
        ins = [("float32", (f"n{i}", 3)) for i in range(S)]
        ins += [("int64", (f"n{i}", lim[i])) for i in range(S)]
        ins += [("int64", (f"n{i + 1}", lim[i])) for i in range(S - 1)]
        ins += [("int64", (f"n{i}", lim[i + 1])) for i in range(1, S - 1)]
        outs = [("float32", (f"n{S - 1}", model.backbone.coarse_dim)), ("float32", ("n1", model.backbone.fine_dim))]
        return named_specs("geometric", model, ins, outs)


class FusionGraph(nn.Module):
    """Window fusion (if visual) + visual-geometric transformer + L2 normalisation, for a pair."""

    subgraph = "fusion"

    def __init__(self, model: DINOReg, transformer: nn.Module | None = None) -> None:
        super().__init__()
        self.fusion = model.fusion
        # the export may substitute a tabulated copy of the transformer (export.tabulate)
        self.transformer = model.transformer if transformer is None else transformer
        self.visual = model.fusion is not None

    def forward(self, ref_coarse, src_coarse, ref_points, src_points, *visual):
        if self.visual:
            ref_windows, src_windows, ref_uv, src_uv = visual
            ref_in = self.fusion(ref_coarse, ref_windows)
            src_in = self.fusion(src_coarse, src_windows)
        else:
            ref_in, src_in, ref_uv, src_uv = ref_coarse, src_coarse, None, None
        ref, src = self.transformer(ref_points, src_points, ref_in, src_in, ref_uv, src_uv)
        return F.normalize(ref, p=2, dim=1), F.normalize(src, p=2, dim=1)

    @staticmethod
    def specs(model: DINOReg) -> tuple[list[TensorSpec], list[TensorSpec]]:
        cc = model.backbone.coarse_dim
        ins = [("float32", ("n", cc)), ("float32", ("m", cc)), ("float32", ("n", 3)), ("float32", ("m", 3))]
        if model.fusion is not None:
            w = model.config.fusion.window**2 * model.config.vit.embed_dim
            ins += [("float32", ("n", w)), ("float32", ("m", w)), ("float32", ("n", 2)), ("float32", ("m", 2))]
        d = model.config.transformer.output_dim
        return named_specs("fusion", model, ins, [("float32", ("n", d)), ("float32", ("m", d))])


class FineGraph(nn.Module):
    """Point-feature scores of patch pairs -> learnable Sinkhorn log matching probabilities.

    ``scaling=True`` runs the Sinkhorn iterations in the exp domain
    (:meth:`~dinoreg_edge.model.sinkhorn.LearnableLogOptimalTransport.forward_scaling`): the same
    iterates, but two batched matrix-vector products per iteration instead of two ``logsumexp``
    passes. The exporter uses it for the bundle and verifies it against the log-domain model.
    """

    subgraph = "fine"

    def __init__(self, model: DINOReg, scaling: bool = False) -> None:
        super().__init__()
        self.optimal_transport = model.optimal_transport
        self.scaling = bool(scaling)

    def forward(self, ref_knn_feats, src_knn_feats, ref_knn_masks, src_knn_masks):
        scores = patch_pair_scores(ref_knn_feats, src_knn_feats)
        if self.scaling:
            return self.optimal_transport.forward_scaling(scores, ref_knn_masks, src_knn_masks)
        return self.optimal_transport(scores, ref_knn_masks, src_knn_masks)

    @staticmethod
    def specs(model: DINOReg) -> tuple[list[TensorSpec], list[TensorSpec]]:
        k, c = model.config.matching.point_limit, model.backbone.fine_dim
        return named_specs(
            "fine",
            model,
            [("float32", ("p", k, c)), ("float32", ("p", k, c)), ("bool", ("p", k)), ("bool", ("p", k))],
            [("float32", ("p", k + 1, k + 1))],
        )


# registry name -> torch wrapper (one per entry of runtime.subgraphs.SUBGRAPHS)
WRAPPERS: dict[str, type[nn.Module]] = {
    cls.subgraph: cls for cls in (VisualGraph, GeometricGraph, FusionGraph, FineGraph)
}
