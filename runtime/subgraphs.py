"""The registry of a bundle's subgraphs (docs/design.md, "Bundle"): names, input and output names (no torch).

One entry per ONNX subgraph, in pipeline order. The runtime validates manifests against it
(:func:`runtime.bundle.read_manifest`), builds its feeds in its input order (:mod:`runtime.feeds`),
the exporter names the torch wrappers' inputs and outputs from it (``export/subgraphs.py``) and the
quantizer keys its policy by it. Adding a subgraph is one :class:`Subgraph` entry here plus its
torch wrapper in ``export/subgraphs.py`` (and its feed builder in :mod:`runtime.feeds`).

What the interface depends on is a :class:`Layout`: the number of KPConv pyramid stages (the
geometric subgraph takes one tensor per stage and index kind) and whether the model has a visual
branch (without one, ``visual`` is absent and ``fusion`` takes no windows or pixel positions).
"""

from __future__ import annotations

from collections.abc import Callable, Mapping
from dataclasses import dataclass
from typing import Any

from dinoreg_edge.errors import InputError


@dataclass(frozen=True)
class Layout:
    """What a model's subgraph interface depends on.

    Attributes:
        num_stages: KPConv pyramid stages (``config.pyramid.num_stages``).
        has_visual: the model has a ViT (``config.vit`` is set).
    """

    num_stages: int
    has_visual: bool

    @classmethod
    def from_config(cls, config: Mapping[str, Any]) -> Layout:
        """From a model config dict (a manifest's ``model.config``); InputError naming a missing or bad field."""
        if not isinstance(config, Mapping):
            raise InputError(f"field 'model.config' must be an object, got {config!r:.80}")
        pyramid = config.get("pyramid")
        if not isinstance(pyramid, Mapping) or "num_stages" not in pyramid:
            raise InputError("field 'model.config.pyramid.num_stages' is missing (it sets the subgraph layout)")
        stages = pyramid["num_stages"]
        if isinstance(stages, bool) or not isinstance(stages, int) or stages < 2:
            raise InputError(f"field 'model.config.pyramid.num_stages' must be an integer >= 2, got {stages!r:.80}")
        return cls(stages, bool(config.get("vit")))


def geometric_inputs(num_stages: int) -> tuple[str, ...]:
    """Input names of the geometric subgraph for an ``num_stages``-stage pyramid, in feed order.

    ``points_i`` and ``neighbors_i`` for every stage, ``subsampling_i`` for every stage but the
    last, ``upsampling_i`` for stages 1 .. S - 2 (the decoder stops at stage 1, where the fine
    features live, so ``upsampling_0`` is not an input).
    """
    S = int(num_stages)
    return (
        *(f"points_{i}" for i in range(S)),
        *(f"neighbors_{i}" for i in range(S)),
        *(f"subsampling_{i}" for i in range(S - 1)),
        *(f"upsampling_{i}" for i in range(1, S - 1)),
    )


FUSION_GEOMETRIC_INPUTS = ("ref_coarse", "src_coarse", "ref_points", "src_points")
FUSION_VISUAL_INPUTS = ("ref_windows", "src_windows", "ref_uv", "src_uv")


def fusion_inputs(has_visual: bool) -> tuple[str, ...]:
    """Input names of the fusion subgraph: coarse features and superpoints, then (visual models) windows and uv."""
    return FUSION_GEOMETRIC_INPUTS + (FUSION_VISUAL_INPUTS if has_visual else ())


@dataclass(frozen=True)
class Subgraph:
    """One subgraph of a bundle.

    Attributes:
        name: the manifest name (file ``<name>.onnx``).
        inputs: input names in the order the torch wrapper takes them, or a function of the
            :class:`Layout` giving them (geometric: the stage count; fusion: the visual branch).
        outputs: output names, in the order the graph returns them.
        optional: present only in models with a visual branch (``visual``: absent for geometry-only models).
        summary: one line for documentation and error messages.
    """

    name: str
    inputs: tuple[str, ...] | Callable[[Layout], tuple[str, ...]]
    outputs: tuple[str, ...]
    optional: bool = False
    summary: str = ""

    @property
    def file(self) -> str:
        return f"{self.name}.onnx"

    def input_names(self, layout: Layout | None = None) -> tuple[str, ...]:
        """The input names for a model with ``layout`` (may be left out where they do not depend on it)."""
        if not callable(self.inputs):
            return tuple(self.inputs)
        if layout is None:
            raise InputError(f"the {self.name} subgraph's inputs depend on the model's layout; pass one")
        return tuple(self.inputs(layout))

    def present(self, layout: Layout) -> bool:
        """Whether a bundle of a model with this layout has the subgraph."""
        return layout.has_visual or not self.optional


SUBGRAPHS: dict[str, Subgraph] = {
    s.name: s
    for s in (
        Subgraph(
            "visual",
            ("image",),
            ("feature_map",),
            optional=True,
            summary="image (1, 3, H, W) -> DINOv2 feature map (1, C, H', W')",
        ),
        Subgraph(
            "geometric",
            lambda layout: geometric_inputs(layout.num_stages),
            ("coarse_feats", "fine_feats"),
            summary="KPConv pyramid of one cloud (or a stacked pair) -> coarse and fine features",
        ),
        Subgraph(
            "fusion",
            lambda layout: fusion_inputs(layout.has_visual),
            ("ref_feats", "src_feats"),
            summary="coarse features, superpoints (+ visual windows, uv) of a pair -> superpoint features",
        ),
        Subgraph(
            "fine",
            ("ref_knn_feats", "src_knn_feats", "ref_knn_masks", "src_knn_masks"),
            ("log_probs",),
            summary="fine features + masks of the selected patch pairs -> Sinkhorn log-probs",
        ),
    )
}
SUBGRAPH_NAMES: tuple[str, ...] = tuple(SUBGRAPHS)


def get_subgraph(name: str) -> Subgraph:
    """The registry entry ``name``; :class:`InputError` naming the known ones otherwise."""
    try:
        return SUBGRAPHS[name]
    except KeyError:
        raise InputError(f"unknown subgraph {name!r}; expected one of {list(SUBGRAPH_NAMES)}") from None


def subgraphs_for(layout: Layout) -> list[Subgraph]:
    """The subgraphs a bundle of a model with ``layout`` has, in pipeline order."""
    return [s for s in SUBGRAPHS.values() if s.present(layout)]
