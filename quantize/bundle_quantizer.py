"""FP32 bundle -> INT8 bundle: calibration from real frames, per-subgraph quantization with the
sensitivity fallback, and a manifest that records the policy, the nodes kept float and the errors
measured against FP32 on held-back frames.
"""

from __future__ import annotations

import datetime as _dt
import json
import tempfile
from collections.abc import Callable
from pathlib import Path
from typing import Any

from dinoreg_edge.errors import InputError
from dinoreg_edge.quantize.calibration import CalibrationSet, record_calibration
from dinoreg_edge.quantize.policy import SubgraphPolicy, make_policy
from dinoreg_edge.quantize.quantizer import (
    DEFAULT_MIN_SPEEDUP,
    DEFAULT_TOLERANCE,
    quantize_subgraph,
)
from dinoreg_edge.runtime.bundle import BundleError, sha256_file, verify_bundle
from dinoreg_edge.version import __version__

DEFAULT_SAMPLES = 24


def default_held_out(pairs: int) -> int:
    """Pairs held back from calibration to measure errors: a quarter, at least one."""
    return max(1, pairs // 4)


def quantize_bundle(
    bundle_dir: str | Path,
    out_dir: str | Path,
    calib: str | Path,
    samples: int = DEFAULT_SAMPLES,
    root: str | Path | None = None,
    held_out: int | None = None,
    policy: dict[str, SubgraphPolicy] | None = None,
    tolerance: float = DEFAULT_TOLERANCE,
    method: str = "minmax",
    threads: int = 2,
    min_speedup: float = DEFAULT_MIN_SPEEDUP,
    say: Callable[[str], None] | None = None,
    progress: Callable[[int, int], None] | None = None,
) -> dict[str, Any]:
    """Quantize the bundle in ``bundle_dir`` into ``out_dir``; returns the new manifest dict.

    Args:
        calib: a 3DMatch-layout scan folder or a pairs file (``*.json``) of real frames.
        samples: calibration pairs to register (each gives 2 visual / 2 geometric / 1 fusion / 1 fine sample).
        root: image root of a pairs file.
        held_out: pairs held back from calibration to measure the errors (default: a quarter).
        policy: per-subgraph policy (default :func:`quantize.policy.make_policy`).
        tolerance: worst per-output cosine each quantized subgraph must reach on the held-back frames.
        method: calibration method (minmax, percentile, entropy).
        min_speedup: an INT8 subgraph slower than this times FP32 (measured here) stays float; 0 keeps
            every quantized subgraph.
    """
    say = say or (lambda _m: None)
    src, out = Path(bundle_dir), Path(out_dir)
    manifest = verify_bundle(src)
    if manifest.quantization:
        raise InputError(
            f"{src} is already quantized ({manifest.quantization.get('format', 'int8')}); "
            "quantize the FP32 bundle it came from"
        )
    if out.resolve() == src.resolve():
        raise InputError("--out must differ from the FP32 bundle folder")
    if out.exists() and any(out.iterdir()):
        if not (out / "manifest.json").is_file():
            raise InputError(f"--out {out} exists and is not a bundle folder; choose an empty or new folder")
    if not 0 < tolerance <= 1:
        raise InputError(f"--tolerance must be a cosine in (0, 1], got {tolerance}")
    policy = policy or make_policy()
    say(f"recording calibration inputs from {calib}")
    recorded = record_calibration(src, Path(calib), samples, None if root is None else Path(root), threads, progress)
    held = default_held_out(len(recorded.pairs)) if held_out is None else int(held_out)
    calib_set, held_set = recorded.split(held)
    out.mkdir(parents=True, exist_ok=True)
    results = {}
    with tempfile.TemporaryDirectory(prefix="dinoreg-quantize-") as tmp:
        for sub in manifest.subgraphs:
            pol = policy.get(sub.name)
            if pol is None:
                raise BundleError(f"no quantization policy for subgraph {sub.name!r}")
            results[sub.name] = quantize_subgraph(
                sub.name,
                src / sub.file,
                out / sub.file,
                pol,
                calib_set.feeds.get(sub.name, []),
                held_set.feeds.get(sub.name, []),
                [o.name for o in sub.outputs],
                Path(tmp),
                tolerance,
                method,
                threads,
                min_speedup=min_speedup,
                say=say,
            )
    doc = json.loads((src / "manifest.json").read_text())
    # an acceptance rule is calibrated on one bundle's outputs: the INT8 bundle needs its own
    # (dinoreg-edge bench acceptance --bundle OUT --write-bundle)
    doc.pop("acceptance", None)
    for entry in doc["subgraphs"]:
        r = results[entry["name"]]
        entry["precision"] = r.precision
        entry["sha256"] = sha256_file(out / entry["file"])
        if r.precision != "fp32":
            entry["verification"] = {
                "vs_fp32": r.errors,
                "tolerance_cosine": tolerance,
                "inputs": "held-back calibration frames (see quantization.calibration)",
            }
    import onnxruntime

    doc["quantization"] = {
        "format": "int8-qdq",
        "tool": f"onnxruntime.quantization.quantize_static (onnxruntime {onnxruntime.__version__})",
        "weights": "int8, symmetric, per output channel",
        "calibration": calibration_summary(recorded, calib_set, held_set, method),
        "tolerance_cosine": tolerance,
        "min_speedup": min_speedup,
        "subgraphs": {name: r.to_dict() for name, r in results.items()},
        "fp32_bundle": {"path": str(src), "manifest_sha256": sha256_file(src / "manifest.json")},
        "created": _dt.datetime.now(_dt.timezone.utc).isoformat(timespec="seconds"),
        "quantizer": f"dinoreg-edge {__version__}",
    }
    (out / "manifest.json").write_text(json.dumps(doc, indent=2) + "\n")
    verify_bundle(out)
    return doc


def calibration_summary(
    recorded: CalibrationSet, calib_set: CalibrationSet, held_set: CalibrationSet, method: str
) -> dict[str, Any]:
    """The manifest's calibration record: where the frames came from and how many samples each side had."""
    return {
        "source": recorded.source,
        "method": method,
        "pairs": calib_set.pairs,
        "held_back_pairs": held_set.pairs,
        "samples": calib_set.counts(),
        "held_back_samples": held_set.counts(),
        "skipped": recorded.skipped,
        "preprocessing": "the FP32 bundle's runtime (Registrar): the same inputs the deployed runtime feeds",
    }
