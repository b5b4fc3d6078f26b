"""Checkpoint -> bundle: ONNX export of the four subgraphs, ``onnx.checker``, parity verification
against PyTorch with ONNX Runtime on real inputs, and ``manifest.json``.
"""

from __future__ import annotations

import datetime as _dt
import json
import platform
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import onnx
import torch

from dinoreg_edge.export.subgraphs import WRAPPERS, FineGraph, FusionGraph, GeometricGraph, TensorSpec, model_layout
from dinoreg_edge.export.tabulate import tabulated_transformer
from dinoreg_edge.model.dinoreg import DINOReg
from dinoreg_edge.model.inputs import ModelFrame
from dinoreg_edge.runtime.bundle import BUNDLE_FORMAT, BUNDLE_FORMAT_VERSION, Bundle, sha256_file
from dinoreg_edge.runtime.feeds import (
    Feeds,
    fine_feeds,
    frame_windows,
    fusion_feeds,
    geometric_feeds,
    split_geometric,
    visual_feeds,
)
from dinoreg_edge.runtime.matching import MASKED_LOG_PROB, superpoint_matching
from dinoreg_edge.runtime.subgraphs import SUBGRAPHS, subgraphs_for
from dinoreg_edge.version import __version__

OPSET = 17


class ExportError(RuntimeError):
    """The exported graph failed a check (onnx.checker or parity with PyTorch)."""


@dataclass
class PairInputs:
    """Every subgraph's inputs for one verification pair, as the runtime builds them.

    ``feeds``: subgraph name -> its feed dicts (:mod:`runtime.feeds`: input name -> numpy array, in
    input order), in registry order: two visual and two geometric samples per pair (one per frame;
    one stacked geometric sample for 'pair' normalisation), one fusion and one fine sample.
    """

    feeds: dict[str, list[Feeds]]

    def args(self, name: str, sample: int = 0) -> list[torch.Tensor]:
        """The torch wrapper's positional arguments for one sample of subgraph ``name``."""
        return as_tensors(self.feeds[name][sample])


def as_tensors(feeds: Feeds) -> list[torch.Tensor]:
    """A feed dict -> the torch wrapper's positional arguments (same memory, same order)."""
    return [torch.from_numpy(a) for a in feeds.values()]


def _numpy(outputs) -> list[np.ndarray]:
    return [o.numpy() for o in ((outputs,) if isinstance(outputs, torch.Tensor) else outputs)]


def collect_inputs(model: DINOReg, ref: ModelFrame, src: ModelFrame) -> PairInputs:
    """Run the PyTorch graphs once on the runtime's feeds to build every subgraph's real inputs for this pair."""
    rg, sg = ref.geometry, src.geometry
    feeds: dict[str, list[Feeds]] = {s.name: [] for s in subgraphs_for(model_layout(model))}

    def run(name: str, module: torch.nn.Module, sample: Feeds) -> list[np.ndarray]:
        feeds[name].append(sample)
        return _numpy(module(*as_tensors(sample)))

    with torch.no_grad():
        windows = None
        if model.vit is not None:
            vis = WRAPPERS["visual"](model)
            windows = tuple(
                frame_windows(run("visual", vis, visual_feeds(f.image[None]))[0], f.geometry) for f in (ref, src)
            )
        geo = GeometricGraph(model)
        if model.config.backbone.norm_mode == "frame":
            ((rc, rf),) = split_geometric(*run("geometric", geo, geometric_feeds([rg])), [rg])
            ((sc, sf),) = split_geometric(*run("geometric", geo, geometric_feeds([sg])), [sg])
        else:
            (rc, rf), (sc, sf) = split_geometric(*run("geometric", geo, geometric_feeds([rg, sg])), [rg, sg])
        ref_c, src_c = run("fusion", FusionGraph(model), fusion_feeds(rc, sc, rg, sg, windows))
        m = model.config.matching
        ri, si, _ = superpoint_matching(
            ref_c, src_c, m.num_correspondences, m.dual_normalization, rg.node_masks, sg.node_masks
        )
        feeds["fine"].append(fine_feeds(rf, sf, rg, sg, ri, si))
    return PairInputs(feeds)


def _dynamic_axes(specs: list[TensorSpec]) -> dict[str, dict[int, str]]:
    return {
        s.name: {i: d for i, d in enumerate(s.shape) if isinstance(d, str)}
        for s in specs
        if any(isinstance(d, str) for d in s.shape)
    }


def export_subgraph(
    module: torch.nn.Module,
    args: list[torch.Tensor],
    specs: tuple[list[TensorSpec], list[TensorSpec]],
    path: Path,
    opset: int = OPSET,
) -> None:
    """Trace-export one subgraph with dynamic axes and check it with ``onnx.checker``."""
    ins, outs = specs
    module.eval()
    import warnings

    with torch.no_grad(), warnings.catch_warnings():
        warnings.simplefilter("ignore")  # tracer warnings about shape asserts are expected and harmless
        torch.onnx.export(
            module,
            tuple(args),
            str(path),
            input_names=[s.name for s in ins],
            output_names=[s.name for s in outs],
            dynamic_axes=_dynamic_axes(ins + outs),
            opset_version=opset,
            dynamo=False,
            do_constant_folding=True,
        )
    try:
        onnx.checker.check_model(str(path), full_check=True)
    except onnx.checker.ValidationError as exc:
        raise ExportError(f"onnx.checker rejected {path.name}: {exc}") from None


def relative_error(ours: np.ndarray, ref: np.ndarray, valid: np.ndarray | None = None) -> float:
    """max |ours - ref| / max |ref| over ``valid`` entries (all by default)."""
    if valid is not None:
        ours, ref = ours[valid], ref[valid]
    if ref.size == 0:
        return 0.0
    return float(np.abs(ours.astype(np.float64) - ref).max() / max(np.abs(ref).max(), 1e-12))


def export_bundle(
    model: DINOReg,
    out_dir: str | Path,
    verify_pairs: list[tuple[ModelFrame, ModelFrame]],
    provenance: dict[str, Any] | None = None,
    tolerance: float = 1e-3,
    opset: int = OPSET,
    progress: Callable[[str], None] | None = None,
    tabulate: bool = True,
    max_distance_m: float | None = None,
) -> dict[str, Any]:
    """Export ``model`` to a bundle folder and verify it; returns the manifest dict.

    Args:
        model: the reference model (eval mode is set here).
        out_dir: bundle folder (created).
        verify_pairs: real (ref, src) frames; the first traces the export, all verify parity.
        provenance: extra provenance fields (checkpoint sha256, seed, ...).
        tolerance: maximum relative error per output; larger raises :class:`ExportError`.
        tabulate: replace the geometric structure embedding's scalar maps by lookup tables
            (:mod:`export.tabulate`; about 2x faster fusion in ONNX Runtime, parity measured).
            The fine subgraph always uses the exp-domain Sinkhorn (``FineGraph(scaling=True)``).
        max_distance_m: largest superpoint distance the tables cover (default: 16 m for indoor voxel
            sizes, 200 m outdoors); the runtime refuses clouds that span more.
    """
    say = progress or (lambda _msg: None)
    if not verify_pairs:
        raise ExportError("export needs at least one verification pair of real frames")
    model = model.eval()
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    reference = {s.name: WRAPPERS[s.name](model) for s in subgraphs_for(model_layout(model))}
    graphs = dict(reference)
    table_info: dict[str, Any] = {}
    if max_distance_m is None:
        max_distance_m = 16.0 if model.config.pyramid.voxel_size < 0.1 else 200.0
    if tabulate and model.transformer.embedding is not None:
        tab, table_info = tabulated_transformer(model.transformer, max_distance_m)
        graphs["fusion"] = FusionGraph(model, tab)
    # the bundle's Sinkhorn runs in the stabilised exp domain (default model, 2 threads: fine matching
    # 682 -> 102 ms in `dinoreg-edge profile`); parity is
    # checked against the model's log-domain form below
    graphs["fine"] = FineGraph(model, scaling=True)
    inputs = [collect_inputs(model, r, s) for r, s in verify_pairs]
    entries = []
    for name, module in graphs.items():
        say(f"exporting {name}")
        specs = type(module).specs(model)
        path = out / SUBGRAPHS[name].file
        export_subgraph(module, inputs[0].args(name), specs, path, opset)
        entries.append(
            {
                "name": name,
                "file": path.name,
                "inputs": [s.to_dict() for s in specs[0]],
                "outputs": [s.to_dict() for s in specs[1]],
                "precision": "fp32",
                "sha256": sha256_file(path),
            }
        )
    manifest = {
        "format": BUNDLE_FORMAT,
        "format_version": BUNDLE_FORMAT_VERSION,
        "model": {
            "preset": model.config.name,
            "config": model.config.to_dict(),
            "max_superpoint_distance_m": float(max_distance_m),
            "tabulated_embedding": table_info or None,
        },
        "subgraphs": entries,
        "provenance": {
            "exporter": f"dinoreg-edge {__version__}",
            "torch": torch.__version__,
            "onnx": onnx.__version__,
            "opset": opset,
            "python": platform.python_version(),
            "created": _dt.datetime.now(_dt.timezone.utc).isoformat(timespec="seconds"),
            **(provenance or {}),
        },
        "quantization": None,
    }
    (out / "manifest.json").write_text(json.dumps(manifest, indent=2) + "\n")

    say("verifying against PyTorch with ONNX Runtime")
    # parity is measured against the exact reference graphs, so it includes the tables' effect
    errors = verify_parity(model, Bundle(out, threads=2), reference, inputs)
    for entry in entries:
        entry["verification"] = {
            "max_relative_error": errors[entry["name"]],
            "pairs": len(verify_pairs),
            "tolerance": tolerance,
            "inputs": "real frames (see provenance.verification_data)",
        }
    (out / "manifest.json").write_text(json.dumps(manifest, indent=2) + "\n")
    worst = {k: max(v.values()) for k, v in errors.items()}
    bad = {k: v for k, v in worst.items() if not v <= tolerance}
    if bad:
        raise ExportError(f"ONNX Runtime disagrees with PyTorch beyond {tolerance}: {bad}")
    return manifest


def verify_parity(
    model: DINOReg, bundle: Bundle, graphs: dict[str, torch.nn.Module], inputs: list[PairInputs]
) -> dict[str, dict[str, float]]:
    """Max relative error of every output of every subgraph over all pairs, FP32 ORT vs PyTorch."""
    errors: dict[str, dict[str, float]] = {}

    # outputs with masked entries: only the valid ones are compared
    valid_fns: dict[str, Callable[[np.ndarray], np.ndarray]] = {"fine": lambda w: w > MASKED_LOG_PROB}

    def compare(name: str, feeds: Feeds) -> None:
        sub = bundle.manifest.subgraph(name)
        got = bundle.run(name, feeds)  # the runtime's feed dict, as the deployed runtime passes it
        with torch.no_grad():
            want = _numpy(graphs[name](*as_tensors(feeds)))
        valid_fn = valid_fns.get(name)
        for spec, g, w in zip(sub.outputs, got, want):
            valid = None if valid_fn is None else valid_fn(w)
            err = relative_error(g, w, valid)
            errors.setdefault(name, {})[spec.name] = max(errors.get(name, {}).get(spec.name, 0.0), err)

    for pair in inputs:
        for name, samples in pair.feeds.items():
            for feeds in samples:
                compare(name, feeds)
    return errors
