"""Architecture overrides of a model configuration: ``key=value`` changes that keep the weights usable.

``angle_k`` (angle neighbours of the geometric embedding), ``sinkhorn`` (Sinkhorn iterations of the
fine matching) and ``voxel`` (input voxel, metres; the pyramid's radii and the KPConv kernel sigma
scale with it) change no weight's shape, so a trained checkpoint loads into the overridden model
unchanged (whether it still works is for a benchmark to say). ``kernel`` (KPConv kernel points)
changes the kernel weights' shape: it is for latency studies with random weights only.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Iterable

from dinoreg_edge.errors import InputError
from dinoreg_edge.model.config import DINORegConfig

OVERRIDE_KEYS = ("angle_k", "sinkhorn", "voxel", "kernel")
WEIGHT_SHAPE_KEYS = ("kernel",)  # overrides a trained checkpoint cannot load into


def parse_overrides(spec: str | Iterable[str]) -> list[tuple[str, str]]:
    """'key=value,key=value' (or several such strings) -> [(key, value), ...]; 'base' or '' -> [].

    Raises InputError naming the item for an unknown key or a missing '='.
    """
    items = [spec] if isinstance(spec, str) else list(spec)
    out: list[tuple[str, str]] = []
    for part in ",".join(items).split(","):
        part = part.strip()
        if part in ("", "base"):
            continue
        key, eq, value = part.partition("=")
        if key not in OVERRIDE_KEYS or not eq or not value:
            raise InputError(f"override {part!r}: expected key=value with key one of {', '.join(OVERRIDE_KEYS)}")
        out.append((key, value))
    return out


def apply_overrides(config: DINORegConfig, spec: str | Iterable[str]) -> DINORegConfig:
    """``config`` with the overrides of ``spec`` (see :func:`parse_overrides`) applied in order."""
    cfg = config
    for key, value in parse_overrides(spec):
        try:
            number = float(value)
        except ValueError:
            raise InputError(f"override {key}={value!r}: {key} needs a number") from None
        if not math.isfinite(number) or number <= 0 or (key != "voxel" and number != int(number)):
            raise InputError(
                f"override {key}={value!r}: expected a positive {'number' if key == 'voxel' else 'integer'}"
            )
        if key == "angle_k":
            cfg = dataclasses.replace(cfg, transformer=dataclasses.replace(cfg.transformer, angle_k=int(number)))
        elif key == "sinkhorn":
            cfg = dataclasses.replace(cfg, matching=dataclasses.replace(cfg.matching, sinkhorn_iterations=int(number)))
        elif key == "kernel":
            cfg = dataclasses.replace(cfg, backbone=dataclasses.replace(cfg.backbone, kernel_size=int(number)))
        elif key == "voxel":
            scale = number / cfg.pyramid.voxel_size
            pyramid = dataclasses.replace(cfg.pyramid, voxel_size=number, init_radius=cfg.pyramid.init_radius * scale)
            backbone = dataclasses.replace(
                cfg.backbone, init_radius=cfg.backbone.init_radius * scale, init_sigma=cfg.backbone.init_sigma * scale
            )
            cfg = dataclasses.replace(cfg, pyramid=pyramid, backbone=backbone)
    return cfg


def changes_weight_shapes(spec: str | Iterable[str]) -> list[str]:
    """The keys of ``spec`` that change a weight's shape (a checkpoint will not load with them)."""
    return [k for k, _ in parse_overrides(spec) if k in WEIGHT_SHAPE_KEYS]


def check_loadable(spec: str | Iterable[str], checkpoint: object) -> None:
    """Raise InputError when ``spec`` changes a weight's shape, so ``checkpoint``'s weights cannot load."""
    shaped = changes_weight_shapes(spec)
    if shaped:
        raise InputError(
            f"override {', '.join(shaped)} changes weight shapes, so the checkpoint {checkpoint} cannot "
            "load into it (use it with random weights only)"
        )
