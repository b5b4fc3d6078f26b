"""bench/subgraph_ops.py: ONNX Runtime's profiler per operator on a real pair's feeds (tiny random bundle)."""

from __future__ import annotations

import pytest

from dinoreg_edge.bench.subgraph_ops import profile_ops
from dinoreg_edge.errors import InputError


def test_operator_times_add_up_and_name_the_subgraph(tiny_bundle):
    bundle, _ = tiny_bundle
    report = profile_ops(bundle, "geometric", runs=1)
    assert report["subgraph"] == "geometric" and report["total_ms"] > 0
    ops = {row["op"] for row in report["ops"]}
    assert {"Gather", "MatMul"} & ops  # KPConv: neighbour gathers and kernel correlations
    assert sum(row["ms"] for row in report["ops"]) == pytest.approx(report["total_ms"], rel=0.02)
    assert sum(row["share"] for row in report["ops"]) == pytest.approx(1.0, abs=0.01)
    with pytest.raises(InputError, match="has no 'decoder' subgraph"):
        profile_ops(bundle, "decoder", runs=1)


def test_fine_scores_are_one_matmul_equal_to_the_einsum(tiny_bundle):
    # the exported score product is a batched MatMul (ONNX Runtime runs Einsum ~3x slower on CPU)
    import numpy as np
    import onnx
    import torch

    from dinoreg_edge.model.dinoreg import patch_pair_scores

    bundle, _ = tiny_bundle
    ops = {node.op_type for node in onnx.load(str(bundle / "fine.onnx")).graph.node}
    assert "Einsum" not in ops and "MatMul" in ops
    rng = np.random.default_rng(0)
    ref, src = rng.normal(size=(5, 7, 16)).astype(np.float32), rng.normal(size=(5, 9, 16)).astype(np.float32)
    expected = np.einsum("pkc,plc->pkl", ref.astype(np.float64), src.astype(np.float64)) / 4.0
    got = patch_pair_scores(torch.from_numpy(ref), torch.from_numpy(src)).numpy()
    assert got.shape == (5, 7, 9)
    np.testing.assert_allclose(got, expected, rtol=1e-5, atol=1e-5)
