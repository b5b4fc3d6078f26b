"""The parts of a bundle's model config the runtime needs, read from the manifest (no torch)."""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

from dinoreg_edge.errors import ConfigError
from dinoreg_edge.runtime.bundle import BundleError
from dinoreg_edge.runtime.geometry.config import PyramidConfig

_MISSING = object()


class _ConfigFields:
    """Typed look-ups in a manifest's ``model.config``: a missing or mistyped field is one
    :class:`BundleError` naming ``source``, the field's path and what was expected."""

    def __init__(self, config: Any, source: str) -> None:
        self.config, self.source = config, source

    def get(self, path: str, kind: type, default: Any = _MISSING) -> Any:
        node = self.config
        for key in path.split("."):
            if not isinstance(node, dict) or key not in node:
                if default is not _MISSING:
                    return default
                raise BundleError(f"{self.source}: field 'model.config.{path}' is missing")
            node = node[key]
        return self.check(path, node, kind)

    def check(self, path: str, value: Any, kind: type) -> Any:
        # bool is an int in Python: refuse it where a number is meant, and numbers where a bool is
        ok = {
            int: lambda v: isinstance(v, int) and not isinstance(v, bool),
            float: lambda v: isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v),
            bool: lambda v: isinstance(v, bool),
            str: lambda v: isinstance(v, str),
            dict: lambda v: isinstance(v, dict),
            list: lambda v: isinstance(v, list),
        }[kind](value)
        if not ok:
            expected = {
                int: "an integer",
                float: "a finite number",
                bool: "true or false",
                str: "a string",
                dict: "an object",
                list: "a list",
            }[kind]
            raise BundleError(f"{self.source}: field 'model.config.{path}' must be {expected}, got {value!r:.80}")
        return kind(value)

    def ints(self, path: str, length: int | None = None) -> tuple[int, ...]:
        values = self.get(path, list)
        if length is not None and len(values) != length:
            raise BundleError(
                f"{self.source}: field 'model.config.{path}' must hold {length} integers, got {values!r:.80}"
            )
        return tuple(self.check(f"{path}.{i}", v, int) for i, v in enumerate(values))


@dataclass(frozen=True)
class RuntimeModelSpec:
    """Preprocessing and matching settings of an exported model.

    Attributes:
        name: preset name.
        pyramid: KPConv pyramid config (voxel, radii, neighbour limits).
        norm_mode: 'frame' (per-frame backbone; cacheable) or 'pair' (stacked pair).
        input_hw: (H_in, W_in) ViT input size or None without a visual branch.
        grid_hw: (H', W') feature grid or None.
        patch_size: ViT patch (14).
        window: K of the K x K window.
        point_limit, num_correspondences, dual_normalization, topk, confidence_threshold, mutual,
        acceptance_radius, correspondence_threshold, refinement_steps, min_superpoints: matching / LGR.
        positive_radius: metres within which a fine correspondence counted as correct in training
            (the loss config's; verifies the ICP refinement, :mod:`runtime.icp`).
    """

    name: str
    pyramid: PyramidConfig
    norm_mode: str
    input_hw: tuple[int, int] | None
    grid_hw: tuple[int, int] | None
    patch_size: int
    window: int
    point_limit: int
    num_correspondences: int
    dual_normalization: bool
    topk: int
    confidence_threshold: float
    mutual: bool
    acceptance_radius: float
    correspondence_threshold: int
    refinement_steps: int
    min_superpoints: int
    positive_radius: float

    @property
    def has_visual(self) -> bool:
        return self.input_hw is not None

    @classmethod
    def from_config(cls, config: dict[str, Any], source: str = "bundle manifest") -> RuntimeModelSpec:
        """From a manifest's ``model.config``; ``source`` (the manifest's path) starts every error message."""
        if not isinstance(config, dict):
            raise BundleError(f"{source}: field 'model.config' must be an object, got {config!r:.80}")
        f = _ConfigFields(config, source)
        for section in ("pyramid", "backbone", "fusion", "matching"):  # a missing section is named as such
            f.get(section, dict)
        vit = config.get("vit")  # absent, null or {}: a geometry-only model (as Layout.from_config reads it)
        if vit:
            f.check("vit", vit, dict)
        patch = f.get("vit.patch_size", int) if vit else 14
        input_hw = f.ints("vit.input_size", 2) if vit else None
        if patch < 1 or (input_hw is not None and min(input_hw) < patch):
            raise BundleError(
                f"{source}: field 'model.config.vit.input_size' {list(input_hw or [])} must hold at "
                f"least one {patch}-pixel patch ('vit.patch_size') each way"
            )
        grid_hw = (input_hw[0] // patch, input_hw[1] // patch) if input_hw else None
        try:
            pyramid = PyramidConfig(
                num_stages=f.get("pyramid.num_stages", int),
                voxel_size=f.get("pyramid.voxel_size", float),
                init_radius=f.get("pyramid.init_radius", float),
                neighbor_limits=f.ints("pyramid.neighbor_limits"),
            )
        except ConfigError as exc:
            raise BundleError(f"{source}: model.config.pyramid: {exc}") from None
        norm_mode = f.get("backbone.norm_mode", str)
        if norm_mode not in ("frame", "pair"):
            raise BundleError(
                f"{source}: field 'model.config.backbone.norm_mode' must be 'frame' or 'pair', got {norm_mode!r:.80}"
            )
        acceptance_radius = f.get("matching.acceptance_radius", float)
        return cls(
            name=str(config.get("name", "?")),
            pyramid=pyramid,
            norm_mode=norm_mode,
            input_hw=input_hw,
            grid_hw=grid_hw,
            patch_size=patch,
            window=f.get("fusion.window", int),
            point_limit=f.get("matching.point_limit", int),
            num_correspondences=f.get("matching.num_correspondences", int),
            dual_normalization=f.get("matching.dual_normalization", bool),
            topk=f.get("matching.topk", int),
            confidence_threshold=f.get("matching.confidence_threshold", float),
            mutual=f.get("matching.mutual", bool),
            acceptance_radius=acceptance_radius,
            correspondence_threshold=f.get("matching.correspondence_threshold", int),
            refinement_steps=f.get("matching.refinement_steps", int),
            min_superpoints=f.get("matching.min_superpoints", int),
            # bundles exported before the loss config was recorded: GeoTransformer's 3DMatch ratio
            positive_radius=f.get("loss.positive_radius", float, 0.5 * acceptance_radius),
        )
