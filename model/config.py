"""DINOReg model configuration and the presets ``standard``, ``super``, ``tiny`` (+ ``kitti``,
``geometric``).

Numbers come from the paper's appendix ("Details of Model Architecture") and GeoTransformer's
3DMatch / KITTI configurations; where neither states a value, the choice is marked here.
A config round-trips through plain dicts (``to_dict`` / ``from_dict``) so it can live in a
checkpoint read with ``weights_only=True`` and in a bundle manifest.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field
from typing import Any

from dinoreg_edge.errors import InputError
from dinoreg_edge.model.backbone import BackboneConfig
from dinoreg_edge.model.fusion import FusionConfig
from dinoreg_edge.model.vit import VIT_BASE, VIT_SMALL, VIT_TINY_CPU, ViTConfig
from dinoreg_edge.runtime.geometry.config import (
    INDOOR_PYRAMID,
    OUTDOOR_PYRAMID,
    TINY_INDOOR_PYRAMID,
    PyramidConfig,
)


@dataclass(frozen=True)
class TransformerConfig:
    """Visual-geometric transformer (L = 3 interlaced self/cross pairs)."""

    hidden_dim: int = 256
    output_dim: int = 256
    num_heads: int = 4
    blocks: tuple[str, ...] = ("self", "cross") * 3
    sigma_d: float = 0.2  # metres (GeoTransformer 3DMatch: 0.2, KITTI: 4.8)
    sigma_a: float = 15.0  # degrees
    angle_k: int = 3
    pe: str = "mixed"  # 'mixed' (DINOReg) | 'geometric' (GeoTransformer) | 'none'

    def __post_init__(self) -> None:
        object.__setattr__(self, "blocks", tuple(self.blocks))


@dataclass(frozen=True)
class MatchingConfig:
    """Coarse-to-fine matching and LGR (GeoTransformer 3DMatch values)."""

    num_correspondences: int = 256  # superpoint pairs kept by global top-k
    dual_normalization: bool = True
    point_limit: int = 64  # points per patch (KITTI: 128)
    sinkhorn_iterations: int = 100
    topk: int = 3  # fine mutual top-k
    confidence_threshold: float = 0.05
    mutual: bool = True
    acceptance_radius: float = 0.1  # LGR inlier radius, metres (KITTI: 1.0)
    correspondence_threshold: int = 3  # correspondences a patch needs to give a hypothesis
    refinement_steps: int = 5
    min_superpoints: int = 8  # a cloud leaving fewer superpoints cannot be registered


@dataclass(frozen=True)
class LossConfig:
    """Training targets and losses (GeoTransformer 3DMatch values)."""

    matching_radius: float = 0.05  # GT point-pair radius for patch overlaps, metres (KITTI 0.6)
    num_targets: int = 128  # GT patch pairs supervising fine matching
    overlap_threshold: float = 0.1
    positive_margin: float = 0.1
    negative_margin: float = 1.4
    positive_optimal: float = 0.1
    negative_optimal: float = 1.4
    log_scale: float = 24.0
    positive_overlap: float = 0.1
    positive_radius: float = 0.05  # fine NLL positive radius, metres (KITTI 0.6)
    weight_coarse: float = 1.0
    weight_fine: float = 1.0


@dataclass(frozen=True)
class DINORegConfig:
    """Everything needed to build a DINOReg model (``vit=None``: geometry-only, GeoTransformer-like)."""

    name: str
    vit: ViTConfig | None
    pyramid: PyramidConfig
    backbone: BackboneConfig
    fusion: FusionConfig = field(default_factory=FusionConfig)
    transformer: TransformerConfig = field(default_factory=TransformerConfig)
    matching: MatchingConfig = field(default_factory=MatchingConfig)
    loss: LossConfig = field(default_factory=LossConfig)

    def __post_init__(self) -> None:
        if self.backbone.num_stages != self.pyramid.num_stages:
            raise InputError(
                f"config {self.name!r}: backbone has {self.backbone.num_stages} stages but the pyramid has "
                f"{self.pyramid.num_stages}"
            )
        if abs(self.backbone.init_radius - self.pyramid.init_radius) > 1e-9:
            raise InputError(
                f"config {self.name!r}: backbone init_radius {self.backbone.init_radius} m differs from the "
                f"pyramid's {self.pyramid.init_radius} m (KPConv radius must equal the neighbour radius)"
            )
        if self.vit is None and self.transformer.pe == "mixed":
            raise InputError(f"config {self.name!r}: pe='mixed' needs pixel positions, i.e. a visual branch (vit)")

    @property
    def has_visual(self) -> bool:
        return self.vit is not None

    @property
    def grid_hw(self) -> tuple[int, int] | None:
        """(H', W') of the visual feature map, None without a visual branch."""
        return None if self.vit is None else self.vit.grid_size

    def to_dict(self) -> dict[str, Any]:
        d = dataclasses.asdict(self)
        return _lists(d)

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> DINORegConfig:
        try:
            vit = None if d.get("vit") is None else ViTConfig(**_tuples(d["vit"], ("input_size",)))
            return cls(
                name=str(d["name"]),
                vit=vit,
                pyramid=PyramidConfig.from_dict(d["pyramid"]),
                backbone=BackboneConfig.from_dict(d["backbone"]),
                fusion=FusionConfig(**d.get("fusion", {})),
                transformer=TransformerConfig(**_tuples(d.get("transformer", {}), ("blocks",))),
                matching=MatchingConfig(**d.get("matching", {})),
                loss=LossConfig(**d.get("loss", {})),
            )
        except (KeyError, TypeError) as exc:
            raise InputError(f"model config is incomplete or has unknown fields: {exc}") from None


def _lists(x: Any) -> Any:
    if isinstance(x, dict):
        return {k: _lists(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [_lists(v) for v in x]
    return x


def _tuples(d: dict[str, Any], keys: tuple[str, ...]) -> dict[str, Any]:
    return {k: (tuple(v) if k in keys and v is not None else v) for k, v in d.items()}


def _indoor_backbone(
    init_dim: int = 64, group_norm: int = 32, output_dim: int = 256, pyramid: PyramidConfig = INDOOR_PYRAMID
) -> BackboneConfig:
    return BackboneConfig(
        num_stages=4,
        input_dim=1,
        init_dim=init_dim,
        output_dim=output_dim,
        kernel_size=15,
        init_radius=pyramid.init_radius,
        init_sigma=2.0 * pyramid.voxel_size,
        group_norm=group_norm,
        norm_mode="frame",
    )


def build_preset(name: str, **overrides: Any) -> DINORegConfig:
    """A named preset, with top-level fields replaced by ``overrides`` (e.g. ``vit=...``).

    All presets normalise each cloud on its own (``norm_mode='frame'``) so a stream can cache per-frame
    work; pass ``backbone=dataclasses.replace(cfg.backbone, norm_mode='pair')`` for GeoTransformer's
    shared statistics.
    """
    # Model input 336 x 448 keeps the 4:3 aspect of 640 x 480 RGB-D frames (24 x 32 patches).
    if name == "standard":
        cfg = DINORegConfig(
            name,
            dataclasses.replace(VIT_SMALL, input_size=(336, 448)),
            INDOOR_PYRAMID,
            _indoor_backbone(),
            FusionConfig(window=3, reduced_dim=256, ffn_hidden=1024, output_dim=512),
            TransformerConfig(hidden_dim=256, output_dim=256, num_heads=4),
        )
    elif name == "super":
        cfg = DINORegConfig(
            name,
            dataclasses.replace(VIT_BASE, input_size=(336, 448)),
            INDOOR_PYRAMID,
            _indoor_backbone(),
            FusionConfig(window=3, reduced_dim=512, ffn_hidden=2048, output_dim=1024),
            TransformerConfig(hidden_dim=512, output_dim=512, num_heads=8),
        )
    elif name == "tiny":
        # Not from the paper: a CPU-trainable model (3-block ViT trained from scratch, half-width KPConv,
        # 3 cm voxels instead of 2.5 cm: a training step costs ~2.4 s instead of ~4.5 s on 2 cores; the
        # 3-block ViT keeps checkpoint + bundle under the 30 MB the repo can carry).
        cfg = DINORegConfig(
            name,
            dataclasses.replace(VIT_TINY_CPU, input_size=(168, 224), depth=3),
            TINY_INDOOR_PYRAMID,
            _indoor_backbone(init_dim=32, group_norm=8, output_dim=128, pyramid=TINY_INDOOR_PYRAMID),
            FusionConfig(window=3, reduced_dim=128, ffn_hidden=256, output_dim=256),
            TransformerConfig(hidden_dim=128, output_dim=128, num_heads=4),
        )
    elif name == "kitti":
        # 5-stage KPConv-FPN (2048-d patches) and GeoTransformer's KITTI matching radii.
        # KITTI colour images are 1242 x 375; 224 x 742 keeps the aspect (16 x 53 patches).
        backbone = BackboneConfig(
            num_stages=5,
            input_dim=1,
            init_dim=64,
            output_dim=256,
            kernel_size=15,
            init_radius=OUTDOOR_PYRAMID.init_radius,
            init_sigma=2.0 * OUTDOOR_PYRAMID.voxel_size,
            group_norm=32,
            norm_mode="frame",
        )
        cfg = DINORegConfig(
            name,
            dataclasses.replace(VIT_SMALL, input_size=(224, 742)),
            OUTDOOR_PYRAMID,
            backbone,
            FusionConfig(window=3, reduced_dim=256, ffn_hidden=1024, output_dim=512),
            TransformerConfig(hidden_dim=256, output_dim=256, num_heads=4, sigma_d=4.8),
            MatchingConfig(point_limit=128, acceptance_radius=1.0),
            LossConfig(matching_radius=0.6, positive_radius=0.6),
        )
    elif name == "geometric":
        # Geometry only (GeoTransformer-style: no visual branch, geometric structure embedding only).
        cfg = DINORegConfig(
            name,
            None,
            INDOOR_PYRAMID,
            _indoor_backbone(),
            transformer=TransformerConfig(hidden_dim=256, output_dim=256, num_heads=4, pe="geometric"),
        )
    else:
        raise InputError(f"unknown preset {name!r}; expected one of {sorted(PRESET_NAMES)}")
    return dataclasses.replace(cfg, **overrides) if overrides else cfg


PRESET_NAMES = ("standard", "super", "tiny", "kitti", "geometric")
