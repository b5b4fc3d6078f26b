"""Which quantized nodes hurt most: per-node quantization noise, measured with ONNX Runtime's QDQ
debugging tools (``onnxruntime.quantization.qdq_loss_debug``).

For every node the QDQ model quantizes, the noise its quantized inputs carry is measured on real
feeds as a signal-to-quantization-noise ratio (SQNR, dB): for each activation input, the tensor
before vs after its QuantizeLinear -> DequantizeLinear pair; for each weight, the float weight vs
its dequantized INT8 copy. A node's score is its worst (lowest) input SQNR; the fallback pass in
:mod:`quantize.quantizer` returns the lowest-scoring nodes to float first.
"""

from __future__ import annotations

import tempfile
from collections.abc import Sequence
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

if TYPE_CHECKING:  # onnx is imported where it is used: the edge install (and the CLI's import) has none
    import onnx

DQ_SUFFIX = "_DequantizeLinear_Output"


class FeedReader:
    """The minimal CalibrationDataReader protocol over a list of feed dicts."""

    def __init__(self, feeds: Sequence[dict[str, np.ndarray]]) -> None:
        self._it = iter(list(feeds))

    def get_next(self):
        return next(self._it, None)

    def __iter__(self):
        return self

    def __next__(self):
        item = self.get_next()
        if item is None:
            raise StopIteration
        return item


def quantized_nodes(qdq_model: onnx.ModelProto, op_types: Sequence[str]) -> dict[str, dict[str, list[str]]]:
    """Nodes of ``op_types`` fed by DequantizeLinear: name -> {'activations': [...], 'weights': [...]}.

    Activation / weight names are the float tensor names of the original model.
    """
    init = {i.name for i in qdq_model.graph.initializer}
    dq_input = {n.output[0]: n.input[0] for n in qdq_model.graph.node if n.op_type == "DequantizeLinear"}
    out: dict[str, dict[str, list[str]]] = {}
    for node in qdq_model.graph.node:
        if node.op_type not in op_types:
            continue
        acts, weights = [], []
        for name in node.input:
            if name not in dq_input:
                continue
            source = dq_input[name]
            if source in init:  # a quantized weight initializer: '<weight>_quantized'
                weights.append(source[: -len("_quantized")] if source.endswith("_quantized") else source)
            elif name.endswith(DQ_SUFFIX):
                acts.append(name[: -len(DQ_SUFFIX)])
        if acts or weights:
            out[node.name] = {"activations": acts, "weights": weights}
    return out


def node_sqnr(
    float_path: str | Path, qdq_path: str | Path, feeds: Sequence[dict[str, np.ndarray]], op_types: Sequence[str]
) -> dict[str, float]:
    """Worst input SQNR (dB) of every quantized node on ``feeds`` (lower = more sensitive)."""
    import onnx
    from onnxruntime.quantization import qdq_loss_debug as dbg

    qdq_model = onnx.load(str(qdq_path))
    nodes = quantized_nodes(qdq_model, op_types)
    with tempfile.TemporaryDirectory(prefix="dinoreg-qdq-") as tmp:
        augmented = str(Path(tmp) / "augmented.onnx")
        # save the float tensors around every Q/DQ pair: pre-quantization and dequantized values
        dbg.modify_model_output_intermediate_tensors(
            str(qdq_path), augmented, op_types_for_saving=["QuantizeLinear", "DequantizeLinear"]
        )
        activations = dbg.collect_activations(augmented, FeedReader(feeds))
    sqnr = dbg.compute_signal_to_quantization_noice_ratio
    act_err = {
        name: sqnr(m["pre_qdq"], m["post_qdq"]) for name, m in dbg.create_activation_matching(activations).items()
    }
    weight_err = dbg.compute_weight_error(dbg.create_weight_matching(str(float_path), str(qdq_path)))
    scores: dict[str, float] = {}
    for name, inputs in nodes.items():
        values = [act_err[a] for a in inputs["activations"] if a in act_err]
        values += [weight_err[w] for w in inputs["weights"] if w in weight_err]
        if values:
            scores[name] = float(min(values))
    return scores


def rank_by_sensitivity(scores: dict[str, float]) -> list[str]:
    """Node names, most sensitive (lowest SQNR) first; ties broken by name for determinism."""
    return sorted(scores, key=lambda n: (scores[n], n))
