"""Per-subgraph quantization policy: what is quantized, to which types, and why the rest stays float.

Only the operators that carry the arithmetic — MatMul (with a weight operand), Gemm, Conv — are
quantized (QDQ, INT8 weights per output channel, symmetric; UINT8 activations with static scales),
and their outputs stay float: ONNX Runtime then runs each one as a single integer GEMM that writes
float (VNNI on x86), with one QuantizeLinear on its input and no DequantizeLinear after it.
Quantizing the cheap elementwise, reshape and gather ops around them would only add
Quantize/Dequantize round trips. LayerNorm, Softmax, GELU, the normalisations, the embedding
lookups and the activation x activation products therefore stay float in every subgraph.

The fine subgraph (the score product + the Sinkhorn iterations) stays float as a whole: Sinkhorn
produces the log-probabilities that the correspondence threshold (0.05) reads directly, and its
iterations are tiny matrix-vector products that integer kernels would not speed up.

A quantizable subgraph that INT8 does not make faster stays float as well (the speed check of
:mod:`quantize.quantizer`, ``--min-speedup``).
"""

from __future__ import annotations

from dataclasses import asdict, dataclass, replace
from typing import Any

from dinoreg_edge.errors import InputError
from dinoreg_edge.runtime.subgraphs import SUBGRAPH_NAMES

QUANTIZED_OP_TYPES = ("MatMul", "Gemm", "Conv")
ACTIVATION_TYPES = ("uint8", "int16")


@dataclass(frozen=True)
class SubgraphPolicy:
    """How one subgraph is quantized.

    Attributes:
        quantize: False keeps the whole subgraph float.
        op_types: operator types that get QDQ (weights INT8 per channel, activations ``activations``).
        activations: 'uint8' (asymmetric, the fast CPU path) or 'int16' (symmetric, for activations
            with large outliers: more accurate, but ONNX Runtime has no 16-bit integer MatMul on
            CPU, so it is not faster than float).
        per_channel: per-output-channel weight scales.
        const_weight_matmuls_only: quantize only MatMuls with a constant (weight) operand, not
            activation x activation products (attention scores, KPConv's per-neighbourhood products):
            those are small batched products that integer kernels do not speed up (tiny preset,
            2 threads: geometric 0.78x -> 0.87x, fusion 1.00x -> 1.08x of FP32 speed with this on).
        quantize_outputs: also quantize the outputs of the quantized ops. Off by default: with float
            outputs ONNX Runtime runs each quantized MatMul / Gemm as one integer GEMM that writes
            float (MatMulIntegerToFloat, QGemm), and the float consumers (GELU, LayerNorm, residual
            adds) need no DequantizeLinear (``--quantize-outputs`` turns it on; the speed check of
            ``dinoreg-edge quantize`` shows the difference on a given machine).
        reason: why this policy (recorded in the manifest).
    """

    quantize: bool
    op_types: tuple[str, ...] = QUANTIZED_OP_TYPES
    activations: str = "uint8"
    per_channel: bool = True
    const_weight_matmuls_only: bool = True
    quantize_outputs: bool = False
    reason: str = ""

    def __post_init__(self) -> None:
        if self.activations not in ACTIVATION_TYPES:
            raise InputError(f"activation type {self.activations!r}: expected one of {list(ACTIVATION_TYPES)}")

    def to_dict(self) -> dict[str, Any]:
        d = asdict(self)
        d["op_types"] = list(self.op_types)
        d["weights"] = "int8 symmetric, per channel" if self.per_channel else "int8 symmetric, per tensor"
        return d


_POLICIES: dict[str, SubgraphPolicy] = {
    "visual": SubgraphPolicy(
        True, reason="ViT linear layers (qkv, proj, MLP) in INT8; attention products, LayerNorm, Softmax and GELU float"
    ),
    "geometric": SubgraphPolicy(
        True,
        reason="KPConv and unary linear layers in INT8; neighbour gathers, kernel "
        "correlations and instance norms float",
    ),
    "fusion": SubgraphPolicy(
        True,
        reason="fusion MLPs and attention projections in INT8; attention products, "
        "tabulated embedding lookups, LayerNorm and Softmax float",
    ),
    "fine": SubgraphPolicy(
        False,
        reason="score product + Sinkhorn kept float (the correspondence threshold reads "
        "its log-probabilities directly)",
    ),
}
_unknown = sorted(set(_POLICIES) - set(SUBGRAPH_NAMES))
if _unknown:
    raise RuntimeError(f"quantization policies for subgraphs {_unknown} that the registry (runtime.subgraphs) lacks")
# keyed by the registry, in its order; a subgraph without a policy of its own stays float
DEFAULT_POLICY: dict[str, SubgraphPolicy] = {
    name: _POLICIES.get(name, SubgraphPolicy(False, reason="no INT8 policy for this subgraph yet: kept float"))
    for name in SUBGRAPH_NAMES
}


def make_policy(
    visual_activations: str = "uint8", float_subgraphs: tuple[str, ...] = (), quantize_outputs: bool = False
) -> dict[str, SubgraphPolicy]:
    """The default policy with the ViT's activation type, the output setting and any subgraphs forced to float."""
    policy = {k: replace(v, quantize_outputs=quantize_outputs) for k, v in DEFAULT_POLICY.items()}
    policy["visual"] = replace(policy["visual"], activations=visual_activations)
    for name in float_subgraphs:
        if name not in policy:
            raise InputError(f"--float {name!r}: expected one of {list(policy)}")
        policy[name] = replace(policy[name], quantize=False, reason="kept float on request (--float)")
    return policy
