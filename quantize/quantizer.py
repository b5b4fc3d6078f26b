"""Static INT8 quantization of one subgraph with ONNX Runtime's tools, accuracy-aware.

1. ``quant_pre_process`` (shape inference + graph optimisation), as ONNX Runtime recommends.
2. ``quantize_static`` in QDQ format with the subgraph's :class:`~quantize.policy.SubgraphPolicy`,
   calibrated on the calibration feeds (MinMax by default; the tensor ranges are cached, so the
   fallback rounds below do not re-run calibration).
3. Sensitivity pass: the output error against FP32 is measured on *held-back* feeds
   (:mod:`quantize.compare`). While the worst cosine is under the tolerance, the most sensitive
   quantized nodes (:mod:`quantize.sensitivity`) go back to float — 1, 1, 2, 4, ... more each
   round — and the subgraph is quantized again. Every round is recorded.
"""

from __future__ import annotations

import logging
import shutil
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from dinoreg_edge.errors import ConfigError
from dinoreg_edge.quantize.compare import subgraph_errors
from dinoreg_edge.quantize.policy import SubgraphPolicy
from dinoreg_edge.quantize.sensitivity import FeedReader, node_sqnr, rank_by_sensitivity
from dinoreg_edge.runtime.bundle import make_session

log = logging.getLogger(__name__)

CALIBRATION_METHODS = ("minmax", "percentile", "entropy")
DEFAULT_TOLERANCE = 0.995  # worst per-output cosine (whole tensor and feature vectors) on held-back feeds
DEFAULT_MIN_SPEEDUP = 1.05  # an INT8 subgraph must beat FP32 by this much to be kept (5 %: above timing noise)


@dataclass
class SubgraphResult:
    """What happened to one subgraph (recorded in the INT8 manifest)."""

    name: str
    precision: str  # 'int8' (QDQ) or 'fp32'
    policy: dict[str, Any]
    excluded_nodes: list[str] = field(default_factory=list)
    quantized_nodes: int = 0
    errors: dict[str, Any] | None = None  # final held-back errors (compare.subgraph_errors)
    rounds: list[dict[str, Any]] = field(default_factory=list)
    tolerance_met: bool = True
    timing: dict[str, Any] | None = None  # speed check: FP32 / INT8 medians (ms) and speedup
    kept_float: str = ""  # why a quantizable subgraph stayed float

    def to_dict(self) -> dict[str, Any]:
        return {
            "precision": self.precision,
            "policy": self.policy,
            "quantized_nodes": self.quantized_nodes,
            "excluded_nodes": self.excluded_nodes,
            "errors": self.errors,
            "rounds": self.rounds,
            "tolerance_met": self.tolerance_met,
            "timing": self.timing,
            "kept_float": self.kept_float,
        }


def _calibration_method(name: str):
    from onnxruntime.quantization import CalibrationMethod

    return {
        "minmax": CalibrationMethod.MinMax,
        "percentile": CalibrationMethod.Percentile,
        "entropy": CalibrationMethod.Entropy,
    }[name]


def preprocess(float_path: Path, out_path: Path) -> Path:
    """ONNX Runtime's pre-quantization pass; falls back to the model as exported if it fails."""
    from onnxruntime.quantization.shape_inference import quant_pre_process

    try:
        quant_pre_process(str(float_path), str(out_path))
        return out_path
    except Exception as exc:  # symbolic shape inference rejects some dynamic graphs; quantization still works
        log.warning("quant_pre_process failed on %s (%s); quantizing the exported graph as is", float_path.name, exc)
        try:
            quant_pre_process(str(float_path), str(out_path), skip_symbolic_shape=True)
            return out_path
        except Exception:
            return float_path


COORDINATE_INNER_DIM = 8  # a weight MatMul with an inner dimension this small is a coordinate product


def coordinate_matmuls(model_path: Path) -> list[str]:
    """Names of the MatMul nodes whose constant operand has an inner dimension <= COORDINATE_INNER_DIM.

    Such a product is geometry, not a learned layer: KPConv's squared distances to its kernel
    points, ``[p, |p|^2, 1] @ (5, K)`` (model/kpconv.py), expand ``|p - x|^2`` into terms that
    cancel, which 8-bit activations cannot carry (the tiny geometric subgraph fell to cosine 0.75
    with them quantized), and a 5-deep integer GEMM saves nothing. They stay float.
    """
    import onnx

    model = onnx.load(str(model_path), load_external_data=False)
    shapes = {init.name: tuple(init.dims) for init in model.graph.initializer}
    names = []
    for node in model.graph.node:
        if node.op_type == "MatMul" and len(node.input) == 2 and node.input[1] in shapes:
            dims = shapes[node.input[1]]
            if len(dims) >= 2 and dims[-2] <= COORDINATE_INNER_DIM:
                names.append(node.name)
    return names


def quantize_qdq(
    model_path: Path,
    out_path: Path,
    policy: SubgraphPolicy,
    calib_feeds: Sequence[dict[str, np.ndarray]],
    excluded: Sequence[str],
    cache: Path,
    method: str = "minmax",
) -> None:
    """One ``quantize_static`` call (QDQ, INT8 per-channel symmetric weights)."""
    from onnxruntime.quantization import QuantFormat, QuantType, quantize_static

    int16 = policy.activations == "int16"
    quantize_static(
        str(model_path),
        str(out_path),
        FeedReader(calib_feeds),
        quant_format=QuantFormat.QDQ,
        op_types_to_quantize=list(policy.op_types),
        per_channel=policy.per_channel,
        reduce_range=False,
        activation_type=QuantType.QInt16 if int16 else QuantType.QUInt8,
        weight_type=QuantType.QInt8,
        nodes_to_exclude=list(excluded),
        calibrate_method=_calibration_method(method),
        extra_options={
            "WeightSymmetric": True,
            "ActivationSymmetric": int16,
            "UseQDQContribOps": int16,
            "MatMulConstBOnly": policy.const_weight_matmuls_only,
            "OpTypesToExcludeOutputQuantization": [] if policy.quantize_outputs else list(policy.op_types),
        },
        calibration_cache_path=str(cache),
    )


def time_alternately(
    sessions: Sequence[Any], feeds: dict[str, np.ndarray], runs: int = 9, warmup: int = 2
) -> list[float]:
    """Median wall time (ms) of each session on ``feeds``, run A, B, A, B, ... so noise hits all alike."""
    import time

    for s in sessions:
        for _ in range(warmup):
            s.run(None, feeds)
    samples: list[list[float]] = [[] for _ in sessions]
    for _ in range(runs):
        for s, acc in zip(sessions, samples):
            t0 = time.perf_counter()
            s.run(None, feeds)
            acc.append((time.perf_counter() - t0) * 1e3)
    return [float(np.median(a)) for a in samples]


def count_quantized(path: Path, op_types: Sequence[str]) -> int:
    import onnx

    from dinoreg_edge.quantize.sensitivity import quantized_nodes

    return len(quantized_nodes(onnx.load(str(path)), op_types))


def quantize_subgraph(
    name: str,
    float_path: Path,
    out_path: Path,
    policy: SubgraphPolicy,
    calib_feeds: Sequence[dict[str, np.ndarray]],
    held_feeds: Sequence[dict[str, np.ndarray]],
    output_names: Sequence[str],
    workdir: Path,
    tolerance: float = DEFAULT_TOLERANCE,
    method: str = "minmax",
    threads: int = 2,
    max_rounds: int = 8,
    min_speedup: float = DEFAULT_MIN_SPEEDUP,
    say: Callable[[str], None] | None = None,
) -> SubgraphResult:
    """Quantize ``float_path`` into ``out_path`` per ``policy``; see the module docstring."""
    say = say or (lambda _m: None)
    if method not in CALIBRATION_METHODS:
        raise ConfigError(f"calibration method {method!r}: expected one of {CALIBRATION_METHODS}")
    result = SubgraphResult(name, "fp32", policy.to_dict())
    if not policy.quantize:
        shutil.copyfile(float_path, out_path)
        return result
    if not calib_feeds or not held_feeds:
        raise ConfigError(
            f"{name}: quantization needs calibration and held-back feeds ({len(calib_feeds)} / {len(held_feeds)} given)"
        )
    pre = preprocess(float_path, workdir / f"{name}.pre.onnx")
    reference = make_session(float_path, threads)
    reference_outputs = [reference.run(None, f) for f in held_feeds]  # the same in every round
    cache = workdir / f"{name}.calibration.json"
    excluded: list[str] = []
    ranking: list[str] | None = None
    always_float = coordinate_matmuls(pre)
    for round_no in range(max_rounds + 1):
        say(f"{name}: quantizing ({len(excluded)} node(s) kept float)")
        quantize_qdq(pre, out_path, policy, calib_feeds, always_float + excluded, cache, method)
        quantized = make_session(out_path, threads)
        errors = subgraph_errors(reference_outputs, lambda f: quantized.run(None, f), held_feeds, output_names)  # noqa: B023 (called within this iteration)
        result.rounds.append(
            {"excluded": len(excluded), "worst_cosine": errors["worst_cosine"], "outputs": errors["outputs"]}
        )
        say(f"{name}: worst cosine {errors['worst_cosine']:.5f} on {len(held_feeds)} held-back sample(s)")
        if errors["worst_cosine"] >= tolerance or round_no == max_rounds:
            break
        if ranking is None:
            say(f"{name}: below tolerance {tolerance}; measuring per-node quantization noise")
            scores = node_sqnr(pre, out_path, held_feeds[:2], policy.op_types)
            ranking = rank_by_sensitivity(scores)
            result.rounds[-1]["node_sqnr_db"] = {n: round(scores[n], 2) for n in ranking}
        remaining = [n for n in ranking if n not in excluded]
        if not remaining:
            break
        excluded += remaining[: max(1, len(excluded))]
    result.precision = "int8"
    result.excluded_nodes = excluded
    result.errors = errors
    result.quantized_nodes = count_quantized(out_path, policy.op_types)
    result.tolerance_met = bool(errors["worst_cosine"] >= tolerance)
    if min_speedup > 0:
        # timed on the largest recorded sample (calibration or held back: timing is no accuracy test):
        # a frame-sized input is where the time goes; a small close-range sample is dominated by
        # per-node overheads and decided for float where real frames run faster in INT8
        sample = max([*calib_feeds, *held_feeds], key=lambda f: sum(np.asarray(v).size for v in f.values()))
        fp32_ms, int8_ms = time_alternately([reference, quantized], sample)
        speedup = fp32_ms / max(int8_ms, 1e-9)
        result.timing = {
            "fp32_ms": round(fp32_ms, 3),
            "int8_ms": round(int8_ms, 3),
            "speedup": round(speedup, 3),
            "threads": threads,
            "min_speedup": min_speedup,
            "sample_elements": int(sum(np.asarray(v).size for v in sample.values())),
        }
        say(f"{name}: INT8 {int8_ms:.1f} ms vs FP32 {fp32_ms:.1f} ms ({speedup:.2f}x)")
        if speedup < min_speedup:
            del quantized
            shutil.copyfile(float_path, out_path)
            result.precision = "fp32"
            result.timing["int8_worst_cosine"] = errors["worst_cosine"]
            result.errors, result.quantized_nodes, result.excluded_nodes = None, 0, []
            result.kept_float = (
                f"INT8 measured {speedup:.2f}x FP32 ({int8_ms:.1f} vs {fp32_ms:.1f} ms, {threads} "
                f"thread(s)), under the {min_speedup:g}x minimum: the Quantize/Dequantize overhead "
                "outweighs the integer GEMMs here"
            )
            say(f"{name}: kept float ({speedup:.2f}x < {min_speedup:g}x)")
    return result
