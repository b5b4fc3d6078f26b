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
    assert {"Gather", "MatMul"} & ops          # KPConv: neighbour gathers and kernel correlations
    assert sum(row["ms"] for row in report["ops"]) == pytest.approx(report["total_ms"], rel=0.02)
    assert sum(row["share"] for row in report["ops"]) == pytest.approx(1.0, abs=0.01)
    with pytest.raises(InputError, match="has no 'decoder' subgraph"):
        profile_ops(bundle, "decoder", runs=1)
