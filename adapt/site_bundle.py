"""The adapted bundle, ready to deploy (step 3): export, quantize like the base, provenance.

The fine-tuned checkpoint is exported with the base bundle's export overrides (e.g. its Sinkhorn
iterations) and verified against PyTorch on frames of the recording; when the base bundle is INT8
the export is quantized by ``dinoreg-edge quantize``'s own path with calibration pairs of the
recording (:func:`quantize.bundle_quantizer.quantize_bundle`). The base bundle's acceptance rule and
pose verifier are carried over and the verifier's threshold recalibrated on the site
(:mod:`adapt.recalibrate`). The manifest's ``adaptation`` field records where the bundle came from:
the recording and its hash, the pose source, the steps, the base bundle and its manifest's hash.
"""

from __future__ import annotations

import dataclasses
import hashlib
from collections.abc import Callable
from pathlib import Path
from typing import Any

from dinoreg_edge.data.locations import MODELS_DIR
from dinoreg_edge.data.scenes import Scene
from dinoreg_edge.errors import InputError
from dinoreg_edge.runtime.bundle import Manifest, sha256_file, update_manifest, verify_bundle


def base_checkpoint(bundle: Path, manifest: Manifest, given: Path | None = None) -> Path:
    """The checkpoint the base bundle was exported from: ``given``, the bundle's own ``checkpoint.pt``,
    or its provenance's ``checkpoint`` (as written, or under the package root) when its sha256 matches."""
    if given is not None:
        if not given.is_file():
            raise InputError(f"--checkpoint {given}: no such file")
        return given
    if (bundle / "checkpoint.pt").is_file():
        return bundle / "checkpoint.pt"
    recorded, digest = manifest.provenance.get("checkpoint"), manifest.provenance.get("checkpoint_sha256")
    if recorded:
        for path in (Path(recorded), MODELS_DIR.parent / recorded, bundle.parent.parent / recorded):
            if path.is_file() and sha256_file(path) == digest:
                return path
    raise InputError(
        f"{bundle}: adapt fine-tunes the checkpoint a bundle was exported from, and this bundle's "
        f"({recorded or 'none recorded'}) is not here with its recorded sha256; pass --checkpoint"
    )


def recording_sha256(scene: Scene, keys: Any) -> str:
    """sha256 over the colour and depth files of the frames ``keys`` of ``scene``, in frame order."""
    wanted = {int(k) for k in keys}
    h = hashlib.sha256()
    for frame in scene.frames:
        if frame.index in wanted:
            for path in (frame.color, frame.depth):
                h.update(path.name.encode())
                h.update(bytes.fromhex(sha256_file(path)))
    return h.hexdigest()


def export_adapted(
    checkpoint: Path, base: Manifest, pairs_file: Path, out: Path, say: Callable[[str], None] = print
) -> Path:
    """The FP32 bundle of ``checkpoint`` in ``out``, with the base bundle's export overrides, verified
    against PyTorch on the first two pairs of ``pairs_file`` (frames of the recording)."""
    import json

    from dinoreg_edge.core.image_io import read_color, read_depth
    from dinoreg_edge.data.pairs import load_pairs
    from dinoreg_edge.export.exporter import export_bundle
    from dinoreg_edge.model.checkpoint import load_model, read_checkpoint
    from dinoreg_edge.model.dinoreg import DINOReg
    from dinoreg_edge.model.inputs import frame_from_rgbd
    from dinoreg_edge.model.overrides import apply_overrides

    overrides = list(base.provenance.get("overrides") or [])
    model, _ = load_model(checkpoint, strict=True)
    if overrides:
        state = model.state_dict()
        model = DINOReg(apply_overrides(model.config, overrides)).eval()
        model.load_state_dict(state)

    def frame(color: Path, depth: Path, K: Any, scale: float) -> Any:
        return frame_from_rgbd(read_color(color), read_depth(depth, scale), K, model.config)

    pairs = load_pairs(pairs_file).pairs[:2]
    frames = [
        (frame(p.ref_color, p.ref_depth, p.K, p.depth_scale), frame(p.src_color, p.src_depth, p.K, p.depth_scale))
        for p in pairs
    ]
    provenance = {
        "random_init": False,
        "checkpoint": str(checkpoint),
        "checkpoint_sha256": sha256_file(checkpoint),
        "checkpoint_extra": json.loads(json.dumps(read_checkpoint(checkpoint).get("extra", {}), default=str)),
        "verification_data": f"{pairs_file}: pairs {', '.join(p.name for p in pairs)}",
        **({"overrides": overrides} if overrides else {}),
    }
    export_bundle(model, out, frames, provenance, progress=say)
    return out


def quantize_like_base(
    base: Manifest, fp32: Path, out: Path, pairs_file: Path, threads: int, say: Callable[[str], None] = print
) -> Path:
    """``fp32`` quantized into ``out`` like the base bundle, or ``fp32`` itself when the base is float.

    Each subgraph gets the base's precision: the ones the base runs in INT8 are quantized (the
    default policy, calibration pairs of the recording, the base's tolerance) and kept INT8 without
    a new speed check - timed on one site's frames the check could flip what was decided on the
    base's - and the ones the base keeps float stay float.
    """
    from dinoreg_edge.quantize.bundle_quantizer import quantize_bundle
    from dinoreg_edge.quantize.policy import make_policy

    q = base.quantization
    if not q:
        return fp32
    policy = make_policy(float_subgraphs=tuple(s.name for s in base.subgraphs if s.precision == "fp32"))
    for s in base.subgraphs:
        if s.precision == "fp32":
            policy[s.name] = dataclasses.replace(policy[s.name], reason="float in the base bundle")
    quantize_bundle(
        fp32,
        out,
        pairs_file,
        policy=policy,
        tolerance=float(q.get("tolerance_cosine", 0.99)),
        method=str(q.get("calibration", {}).get("method", "minmax")),
        min_speedup=0.0,
        threads=threads,
        say=say,
    )
    return out


def write_adaptation(bundle: Path, record: dict[str, Any]) -> None:
    """Store ``record`` as the manifest's ``adaptation`` field (and check the bundle still verifies)."""
    update_manifest(bundle, "adaptation", lambda _current: record)
    verify_bundle(bundle)
