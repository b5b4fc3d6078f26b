"""Output error of a quantized subgraph against its FP32 original on the same feeds.

Per output tensor:

* ``cosine``: cosine similarity of the whole output tensor (flattened), the worst sample;
* ``row_cosine``: mean cosine similarity of the feature vectors (rows: points, superpoints or
  pixels, along the channel axis), the worst sample;
* ``max_abs_error`` and ``max_rel_error`` (max |int8 - fp32| / max |fp32|), over all samples.

Entries the fine subgraph masks (log-probability -1e12) are left out.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from typing import Any

import numpy as np

from dinoreg_edge.errors import ConfigError
from dinoreg_edge.runtime.matching import MASKED_LOG_PROB

RunFn = Callable[[dict[str, np.ndarray]], list[np.ndarray]]  # one feed dict -> the outputs


def _channel_axis(arr: np.ndarray) -> int:
    # (B, C, h, w) feature maps keep channels on axis 1; (N, C) / (B, N, C) features on the last axis
    return 1 if arr.ndim == 4 else -1


def _cosine(a: np.ndarray, b: np.ndarray) -> float:
    na, nb = np.linalg.norm(a), np.linalg.norm(b)
    if na == 0 and nb == 0:
        return 1.0
    return float(np.dot(a, b) / max(na * nb, 1e-30))


def _row_cosine(ref: np.ndarray, got: np.ndarray) -> float:
    axis = _channel_axis(ref)
    r, g = np.moveaxis(ref, axis, -1), np.moveaxis(got, axis, -1)
    r, g = r.reshape(-1, r.shape[-1]).astype(np.float64), g.reshape(-1, g.shape[-1]).astype(np.float64)
    nr, ng = np.linalg.norm(r, axis=1), np.linalg.norm(g, axis=1)
    keep = (nr > 0) | (ng > 0)
    if not keep.any():
        return 1.0
    cos = (r[keep] * g[keep]).sum(axis=1) / np.maximum(nr[keep] * ng[keep], 1e-30)
    return float(cos.mean())


def output_errors(
    reference: Sequence[Sequence[np.ndarray]], quantized: Sequence[Sequence[np.ndarray]], names: Sequence[str]
) -> dict[str, dict[str, float]]:
    """Error metrics per output name over samples: ``reference[s][k]`` vs ``quantized[s][k]``."""
    out: dict[str, dict[str, float]] = {}
    for k, name in enumerate(names):
        cos, row, max_abs, max_ref = [], [], 0.0, 0.0
        for ref_s, got_s in zip(reference, quantized):
            r, g = np.asarray(ref_s[k], np.float64), np.asarray(got_s[k], np.float64)
            if r.shape != g.shape:
                raise ConfigError(f"output {name}: shapes differ, {r.shape} vs {g.shape}")
            valid = r > MASKED_LOG_PROB
            if valid.all():
                cos.append(_cosine(r.ravel(), g.ravel()))
                row.append(_row_cosine(r, g))
            else:  # masked log-probabilities: compare the valid cells only
                cos.append(_cosine(r[valid], g[valid]))
                row.append(cos[-1])
            if valid.any():
                max_abs = max(max_abs, float(np.abs(r[valid] - g[valid]).max()))
                max_ref = max(max_ref, float(np.abs(r[valid]).max()))
        out[name] = {
            "cosine": min(cos),
            "row_cosine": min(row),
            "max_abs_error": max_abs,
            "max_rel_error": max_abs / max(max_ref, 1e-12),
        }
    return out


def worst_cosine(errors: dict[str, dict[str, float]]) -> float:
    """The lowest per-output cosine (whole-tensor and feature-vector) of an :func:`output_errors` result."""
    return min(min(e["cosine"], e["row_cosine"]) for e in errors.values())


def subgraph_errors(
    reference_outputs: Sequence[Sequence[np.ndarray]],
    run_quantized: RunFn,
    feeds: Sequence[dict[str, np.ndarray]],
    names: Sequence[str],
) -> dict[str, Any]:
    """Run the quantized subgraph on ``feeds`` and compare every output with the FP32 outputs on the
    same feeds (``reference_outputs[s]``, computed once by the caller; see the module docstring)."""
    got = [run_quantized(f) for f in feeds]
    errors = output_errors(reference_outputs, got, names)
    return {"outputs": errors, "worst_cosine": worst_cosine(errors), "samples": len(feeds)}
