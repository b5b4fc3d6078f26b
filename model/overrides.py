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
# The range of each override (inclusive; voxel in metres, the others integers). Beyond them an export
# or a training run only runs away: sinkhorn=1e9 unrolls 1e9 iterations into the graph (the export
# still ran at 120 s).
OVERRIDE_RANGES: dict[str, tuple[float, float]] = {
    "angle_k": (1, 32),  # angle neighbours of the geometric embedding (default 3); each adds an N x N x k tensor
    "sinkhorn": (1, 1000),  # Sinkhorn iterations (default 100), unrolled in the exported graph
    "voxel": (0.005, 5.0),  # input voxel, metres (indoor 0.025, outdoor 0.3); finer needs ~8x points per halving
    "kernel": (1, 64),  # KPConv kernel points (default 15); the disposition optimisation is K^2 per restart
}


def parse_overrides(spec: str | Iterable[str]) -> list[tuple[str, str]]:
    """'key=value,key=value' (or several such strings) -> [(key, value), ...]; 'base' or '' -> [].

    Raises InputError naming the item for an unknown key, a missing '=' or a value outside the key's
    :data:`OVERRIDE_RANGES`, so a bad override fails before any work.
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
        _override_number(key, value)
        out.append((key, value))
    return out


def _override_number(key: str, value: str) -> float:
    """``value`` as the number of override ``key``, within its :data:`OVERRIDE_RANGES`."""
    try:
        number = float(value)
    except ValueError:
        raise InputError(f"override {key}={value!r}: {key} needs a number") from None
    low, high = OVERRIDE_RANGES[key]
    integer = key != "voxel"
    if not (math.isfinite(number) and low <= number <= high and (not integer or number == int(number))):
        kind = "integer" if integer else "number (metres)"
        raise InputError(f"override {key}={value!r}: expected a positive {kind} in {low:g}..{high:g}")
    return number


def apply_overrides(config: DINORegConfig, spec: str | Iterable[str]) -> DINORegConfig:
    """``config`` with the overrides of ``spec`` (see :func:`parse_overrides`) applied in order."""
    cfg = config
    for key, value in parse_overrides(spec):
        number = _override_number(key, value)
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
