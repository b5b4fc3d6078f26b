"""``dinoreg-edge export``: checkpoint (or a random-init preset) -> verified bundle."""

from __future__ import annotations

import dataclasses
import json
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np

from dinoreg_edge.data.locations import REDKITCHEN
from dinoreg_edge.data.scans import read_scan_rgbd, read_scene_intrinsics
from dinoreg_edge.errors import InputError
from dinoreg_edge.export.exporter import export_bundle
from dinoreg_edge.model.checkpoint import load_model, read_checkpoint
from dinoreg_edge.model.config import DINORegConfig, build_preset
from dinoreg_edge.model.dinoreg import DINOReg, build_model
from dinoreg_edge.model.inputs import ModelFrame, frame_from_rgbd
from dinoreg_edge.model.overrides import apply_overrides, check_loadable, parse_overrides
from dinoreg_edge.runtime.bundle import sha256_file

DEFAULT_SCAN = REDKITCHEN


def with_image_size(config: DINORegConfig, image_size: tuple[int, int] | None) -> DINORegConfig:
    """Replace the ViT input size (the position embedding is resampled for it at export)."""
    if image_size is None:
        return config
    if config.vit is None:
        raise InputError("--image-size given but this model has no visual branch")
    return dataclasses.replace(config, vit=dataclasses.replace(config.vit, input_size=tuple(image_size)))


def verification_frames(
    config: DINORegConfig, scan: Path | None, pairs: int = 2
) -> tuple[list[tuple[ModelFrame, ModelFrame]], str]:
    """Real frames from a 3DMatch scan folder (pairs i, i + 20); synthetic frames if no scan is found."""
    if scan is None and DEFAULT_SCAN.is_dir():
        scan = DEFAULT_SCAN
    out = []
    if scan is not None:
        K = read_scene_intrinsics(scan)
        for p in range(pairs):
            ref, src = (frame_from_rgbd(*read_scan_rgbd(scan, j)[:2], K, config) for j in (100 * p, 100 * p + 20))
            out.append((ref, src))
        return out, f"{scan} frames " + ", ".join(f"{100 * p}/{100 * p + 20}" for p in range(pairs))
    from dinoreg_edge.devices.synthetic import SyntheticScene

    for p in range(pairs):
        ref, src, _, _ = SyntheticScene(seed=p).sample_pair(overlap=0.5, rng=np.random.default_rng(p))
        out.append(
            (frame_from_rgbd(ref.color, ref.depth, ref.K, config), frame_from_rgbd(src.color, src.depth, src.K, config))
        )
    return out, "synthetic scenes (no scan folder found)"


def run_export(
    checkpoint: Path | None,
    out: Path,
    preset: str | None,
    image_size: tuple[int, int] | None,
    random_init: bool,
    seed: int,
    scan: Path | None,
    pairs: int,
    progress: Callable[[str], None] | None = None,
    overrides: list[str] | None = None,
) -> dict[str, Any]:
    """Build the model, export and verify the bundle; returns the manifest.

    ``overrides``: architecture overrides (``model.overrides``, e.g. ``["sinkhorn=20"]``) applied to
    the checkpoint's config before export; recorded in the manifest's provenance.
    """
    overrides = list(overrides or [])
    parse_overrides(overrides)  # a bad override fails before any work
    provenance: dict[str, Any] = {}
    if random_init:
        if checkpoint is not None:
            raise InputError("give either a checkpoint or --random-init, not both")
        config = apply_overrides(with_image_size(build_preset(preset or "standard"), image_size), overrides)
        model: DINOReg = build_model(config, seed=seed)
        provenance.update(random_init=True, seed=seed, checkpoint=None)
    else:
        if checkpoint is None:
            raise InputError("a checkpoint is required (or --random-init to export an untrained preset)")
        check_loadable(overrides, checkpoint)
        model, report = load_model(checkpoint, preset=preset, strict=True)
        if image_size is not None or overrides:
            state = model.state_dict()
            model = DINOReg(apply_overrides(with_image_size(model.config, image_size), overrides)).eval()
            model.load_state_dict(state)
        provenance.update(
            random_init=False,
            checkpoint=str(checkpoint),
            checkpoint_sha256=sha256_file(checkpoint),
            checkpoint_extra=json.loads(json.dumps(read_checkpoint(checkpoint).get("extra", {}), default=str)),
        )
    if overrides:
        provenance["overrides"] = overrides
    frames, description = verification_frames(model.config, scan, pairs)
    provenance["verification_data"] = description
    return export_bundle(model, out, frames, provenance, progress=progress)
