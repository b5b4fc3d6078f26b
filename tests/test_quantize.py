"""INT8 quantization: metrics, calibration split, sensitivity fallback, bundle quantization on real
frames (the INT8 bundle registers a real pair), the report and the command line."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import onnx
import pytest
from onnx import TensorProto, helper, numpy_helper
from realdata import REDKITCHEN, require
from typer.testing import CliRunner

from dinoreg_edge.cli import app
from dinoreg_edge.errors import InputError
from dinoreg_edge.quantize.calibration import CalibrationSet
from dinoreg_edge.quantize.compare import output_errors
from dinoreg_edge.quantize.policy import SubgraphPolicy, make_policy
from dinoreg_edge.quantize.quantizer import quantize_subgraph
from dinoreg_edge.quantize.sensitivity import node_sqnr, quantized_nodes, rank_by_sensitivity
from dinoreg_edge.runtime.bundle import read_manifest, sha256_file, verify_bundle

# ------------------------------------------------------------------------------------------ metrics


def test_output_errors_closed_form():
    rng = np.random.default_rng(0)
    a = rng.normal(size=(50, 8)).astype(np.float32)
    same = output_errors([[a]], [[a.copy()]], ["f"])["f"]
    assert same == {
        "cosine": pytest.approx(1.0),
        "row_cosine": pytest.approx(1.0),
        "max_abs_error": 0.0,
        "max_rel_error": 0.0,
    }
    # a uniform scale keeps every cosine at 1 but shows up in the max errors: |2a - a| = |a|
    scaled = output_errors([[a]], [[2 * a]], ["f"])["f"]
    assert scaled["cosine"] == pytest.approx(1.0) and scaled["row_cosine"] == pytest.approx(1.0)
    assert scaled["max_abs_error"] == pytest.approx(np.abs(a).max()) and scaled["max_rel_error"] == pytest.approx(1.0)
    # one row exactly opposite, one identical: mean row cosine 0
    b = np.concatenate([a[:1], -a[:1]])  # exactly opposite rows
    e = output_errors([[b]], [[np.concatenate([a[:1], a[:1]])]], ["f"])["f"]
    assert e["row_cosine"] == pytest.approx(0.0, abs=1e-6)
    # (B, C, h, w) maps: feature vectors along axis 1; one pixel's vector rotated by 90 degrees
    fmap = np.zeros((1, 2, 1, 2), np.float32)
    fmap[0, 0] = 1.0
    got = fmap.copy()
    got[0, :, 0, 1] = [0.0, 1.0]
    assert output_errors([[fmap]], [[got]], ["m"])["m"]["row_cosine"] == pytest.approx(0.5)
    # masked log-probabilities (-1e12) are left out
    lp = np.array([[-1.0, -1e12], [-2.0, -3.0]], np.float32)
    noisy = lp.copy()
    noisy[0, 1] = -5e11
    assert output_errors([[lp]], [[noisy]], ["p"])["p"]["max_abs_error"] == 0.0


def test_calibration_split_keeps_pairs_together():
    feeds = {"visual": [{"x": np.full(1, i)} for i in range(6)], "fusion": [{"x": np.full(1, i)} for i in range(3)]}
    owner = {"visual": [0, 0, 1, 1, 2, 2], "fusion": [0, 1, 2]}
    cal = CalibrationSet(feeds, owner, ["a", "b", "c"], "src")
    calib, held = cal.split(1)
    assert calib.pairs == ["a", "b"] and held.pairs == ["c"]
    assert [int(f["x"][0]) for f in calib.feeds["visual"]] == [0, 1, 2, 3]
    assert [int(f["x"][0]) for f in held.feeds["visual"]] == [4, 5]
    assert held.pair_of_sample["fusion"] == [0] and held.counts() == {"visual": 2, "fusion": 1}
    with pytest.raises(InputError, match="hold back 3 of 3"):
        cal.split(3)


def test_policy_validation():
    assert make_policy()["fine"].quantize is False
    assert make_policy("int16")["visual"].activations == "int16"
    assert make_policy(float_subgraphs=("fusion",))["fusion"].quantize is False
    with pytest.raises(InputError, match="--float 'vision'"):
        make_policy(float_subgraphs=("vision",))
    with pytest.raises(InputError, match="activation type 'int4'"):
        SubgraphPolicy(True, activations="int4")


# ------------------------------------------------------------------------------- a small ONNX model


def _mlp(path: Path, outlier: float = 1.0) -> list[dict[str, np.ndarray]]:
    """x (N, 16) -> MatMul W1 -> Relu -> MatMul W2 -> y (N, 8); W2 optionally has one huge entry.

    Returns 12 feeds of real-valued inputs."""
    rng = np.random.default_rng(1)
    w1 = rng.normal(size=(16, 32)).astype(np.float32) / 4
    w2 = rng.normal(size=(32, 8)).astype(np.float32) / 6
    w2[0, 0] = outlier * np.abs(w2).max() if outlier != 1.0 else w2[0, 0]
    graph = helper.make_graph(
        [
            helper.make_node("MatMul", ["x", "w1"], ["h"], name="mm1"),
            helper.make_node("Relu", ["h"], ["r"], name="relu"),
            helper.make_node("MatMul", ["r", "w2"], ["y"], name="mm2"),
        ],
        "mlp",
        [helper.make_tensor_value_info("x", TensorProto.FLOAT, ["n", 16])],
        [helper.make_tensor_value_info("y", TensorProto.FLOAT, ["n", 8])],
        [numpy_helper.from_array(w1, "w1"), numpy_helper.from_array(w2, "w2")],
    )
    onnx.save(helper.make_model(graph, opset_imports=[helper.make_opsetid("", 17)]), str(path))
    return [{"x": rng.normal(size=(64, 16)).astype(np.float32)} for _ in range(12)]


def test_quantize_subgraph_meets_tolerance_with_qdq(tmp_path):
    feeds = _mlp(tmp_path / "mlp.onnx")
    r = quantize_subgraph(
        "mlp",
        tmp_path / "mlp.onnx",
        tmp_path / "q.onnx",
        SubgraphPolicy(True),
        feeds[:8],
        feeds[8:],
        ["y"],
        tmp_path,
        tolerance=0.99,
        min_speedup=0,
    )
    assert r.precision == "int8" and r.tolerance_met and r.excluded_nodes == []
    assert r.quantized_nodes == 2 and r.errors["worst_cosine"] >= 0.99
    ops = {n.op_type for n in onnx.load(str(tmp_path / "q.onnx")).graph.node}
    assert {"QuantizeLinear", "DequantizeLinear", "MatMul"} <= ops


def test_int16_activations_are_more_accurate_than_uint8(tmp_path):
    # the ViT option for activations with outliers: one input channel 50x larger than the rest
    feeds = _mlp(tmp_path / "mlp.onnx")
    for f in feeds:
        f["x"][:, 3] *= 50.0
    worst = {}
    for act in ("uint8", "int16"):
        work = tmp_path / act
        work.mkdir()
        r = quantize_subgraph(
            "mlp",
            tmp_path / "mlp.onnx",
            work / "q.onnx",
            SubgraphPolicy(True, activations=act),
            feeds[:8],
            feeds[8:],
            ["y"],
            work,
            tolerance=0.0,
            min_speedup=0,
        )
        worst[act] = r.errors["worst_cosine"]
        assert "QuantizeLinear" in {n.op_type for n in onnx.load(str(work / "q.onnx")).graph.node}
    assert 1 - worst["int16"] < (1 - worst["uint8"]) / 10, worst


def test_sensitivity_ranks_outlier_weights_first_and_fallback_reaches_tolerance(tmp_path):
    # one entry of W2 is 200x the others: per-tensor INT8 then rounds the rest of W2 to almost nothing
    feeds = _mlp(tmp_path / "mlp.onnx", outlier=200.0)
    policy = SubgraphPolicy(True, per_channel=False)
    r = quantize_subgraph(
        "mlp",
        tmp_path / "mlp.onnx",
        tmp_path / "q.onnx",
        policy,
        feeds[:8],
        feeds[8:],
        ["y"],
        tmp_path,
        tolerance=0.999,
        min_speedup=0,
    )
    assert r.rounds[0]["worst_cosine"] < 0.999  # fully quantized misses the tolerance
    assert r.rounds[0]["node_sqnr_db"] and next(iter(r.rounds[0]["node_sqnr_db"])) == "mm2"
    assert r.excluded_nodes[0] == "mm2" and r.tolerance_met and r.errors["worst_cosine"] >= 0.999
    assert len(r.rounds) >= 2 and r.rounds[-1]["worst_cosine"] > r.rounds[0]["worst_cosine"]
    # the ranking itself, from the fully quantized model
    onnx_q, work = tmp_path / "all.onnx", tmp_path / "work"
    work.mkdir()
    quantize_subgraph(
        "mlp", tmp_path / "mlp.onnx", onnx_q, policy, feeds[:8], feeds[8:], ["y"], work, tolerance=0.0, min_speedup=0
    )
    assert set(quantized_nodes(onnx.load(str(onnx_q)), ["MatMul"])) == {"mm1", "mm2"}
    scores = node_sqnr(tmp_path / "mlp.onnx", onnx_q, feeds[8:], ["MatMul"])
    assert rank_by_sensitivity(scores) == ["mm2", "mm1"] and scores["mm2"] < scores["mm1"]


def test_speed_check_keeps_a_subgraph_float_when_int8_is_not_faster(tmp_path):
    feeds = _mlp(tmp_path / "mlp.onnx")
    r = quantize_subgraph(
        "mlp",
        tmp_path / "mlp.onnx",
        tmp_path / "q.onnx",
        SubgraphPolicy(True),
        feeds[:8],
        feeds[8:],
        ["y"],
        tmp_path,
        tolerance=0.99,
        min_speedup=1000.0,
    )  # no INT8 graph is 1000x faster
    assert r.precision == "fp32" and "under the 1000x minimum" in r.kept_float
    assert r.timing["fp32_ms"] > 0 and r.timing["int8_ms"] > 0 and r.timing["int8_worst_cosine"] >= 0.99
    assert sha256_file(tmp_path / "q.onnx") == sha256_file(tmp_path / "mlp.onnx")


# -------------------------------------------------------------------------- bundles on real frames


@pytest.fixture(scope="module")
def int8_bundle(tiny_bundle, tmp_path_factory):
    """The random-init tiny bundle quantized on 3 real redkitchen pairs (1 held back), speed check off."""
    from dinoreg_edge.quantize.bundle_quantizer import quantize_bundle

    fp32, _ = tiny_bundle
    out = tmp_path_factory.mktemp("int8") / "tiny-int8"
    messages = []
    doc = quantize_bundle(fp32, out, require(REDKITCHEN), samples=3, threads=2, min_speedup=0, say=messages.append)
    return fp32, out, doc, messages


def test_quantized_bundle_manifest_records_policy_calibration_and_errors(int8_bundle):
    fp32, out, doc, messages = int8_bundle
    manifest = verify_bundle(out)  # every sha256 matches the written files
    q = manifest.quantization
    assert q["format"] == "int8-qdq" and "onnxruntime" in q["tool"]
    cal = q["calibration"]
    assert cal["source"] == str(require(REDKITCHEN)) and len(cal["pairs"]) == 2 and len(cal["held_back_pairs"]) == 1
    assert cal["samples"]["visual"] == 4 and cal["held_back_samples"]["visual"] == 2 and cal["samples"]["fine"] == 2
    precision = {s.name: s.precision for s in manifest.subgraphs}
    assert precision == {"visual": "int8", "geometric": "int8", "fusion": "int8", "fine": "fp32"}
    for name in ("visual", "geometric", "fusion"):
        r = q["subgraphs"][name]
        assert r["quantized_nodes"] > 0 and r["errors"]["samples"] >= 1
        assert r["errors"]["worst_cosine"] >= 0.99, (name, r["errors"])
        sub = manifest.subgraph(name)
        assert sub.verification["vs_fp32"]["worst_cosine"] == r["errors"]["worst_cosine"]
        assert {o.name for o in sub.outputs} == set(r["errors"]["outputs"])
    # the float subgraph is the FP32 file, byte for byte, and keeps its PyTorch parity record
    assert manifest.subgraph("fine").sha256 == read_manifest(fp32).subgraph("fine").sha256
    assert q["subgraphs"]["fine"]["policy"]["quantize"] is False
    assert any("worst cosine" in m for m in messages)


def test_int8_bundle_registers_a_real_pair_close_to_fp32(int8_bundle):
    from realdata import load_rgbd

    from dinoreg_edge.runtime.pipeline import Registrar

    fp32, out, _, _ = int8_bundle
    scan = require(REDKITCHEN)
    c0, d0, K, _ = load_rgbd(scan, 0)
    c1, d1, _, _ = load_rgbd(scan, 20)
    results = {}
    for label, path in (("fp32", fp32), ("int8", out)):
        reg = Registrar(path, threads=2)
        ref, src = reg.prepare_rgbd(c0, d0, K), reg.prepare_rgbd(c1, d1, K)
        results[label] = (reg.register(ref, src), ref, src)
    r8, ref8, _ = results["int8"]
    r32, ref32, _ = results["fp32"]
    assert r8.T.shape == (4, 4) and np.isfinite(r8.T).all() and r8.num_correspondences > 0
    # same preprocessing, close features: the geometric features of the INT8 bundle point the same way
    cos = (
        (ref8.coarse * ref32.coarse).sum(1) / np.linalg.norm(ref8.coarse, axis=1) / np.linalg.norm(ref32.coarse, axis=1)
    )
    assert cos.mean() >= 0.99, cos.mean()


def test_quantize_cli_report_and_bad_input(int8_bundle, tmp_path):
    fp32, int8, _, _ = int8_bundle
    runner = CliRunner()
    scan = require(REDKITCHEN)
    K = np.loadtxt(scan / "camera-intrinsics.txt").tolist()
    pose = {i: np.loadtxt(scan / f"frame-{i:06d}.pose.txt") for i in (0, 20)}
    side = lambda i: {"color": f"frame-{i:06d}.color.jpg", "depth": f"frame-{i:06d}.depth.png"}  # noqa: E731
    pairs = tmp_path / "pairs.json"
    pairs.write_text(
        json.dumps(
            {
                "K": K,
                "pairs": [
                    {
                        "ref": side(0),
                        "src": side(20),
                        "T": np.linalg.solve(pose[0], pose[20]).tolist(),
                        "overlap": 0.6,
                        "bin": "3DMatch",
                        "scene": "redkitchen",
                    }
                ],
            }
        )
    )

    from dinoreg_edge.bench.quantization_report import build_report, render_report

    report = build_report(fp32, int8, pairs, scan, bins=["3DMatch"], threads=2, latency_pairs=1, repeats=1)
    (e2e,) = report["end_to_end"]
    assert e2e["bin"] == "3DMatch" and e2e["fp32"]["n"] == e2e["int8"]["n"] == 1
    d = e2e["int8_minus_fp32"]["IR_points"]
    assert d == pytest.approx(100 * (e2e["int8"]["IR"] - e2e["fp32"]["IR"]), abs=0.01)
    for mode in ("pairwise", "stream"):
        lat = report["latency"][mode]
        assert lat["speedup"] == pytest.approx(
            lat["fp32"]["end_to_end_ms_p50"] / lat["int8"]["end_to_end_ms_p50"], rel=1e-3
        )
        assert "visual" in lat["stage_speedup"]
    assert report["subgraphs"]["fine"]["why_float"]
    render_report(report)  # renders without error

    bad = runner.invoke(
        app, ["quantize", str(fp32), "--calib", str(tmp_path / "nowhere"), "--out", str(tmp_path / "o")]
    )
    assert bad.exit_code == 2 and "expected a 3DMatch-layout scan folder or a pairs file" in bad.stderr
    again = runner.invoke(app, ["quantize", str(int8), "--calib", str(scan), "--out", str(tmp_path / "o2")])
    assert again.exit_code == 2 and "already quantized" in again.stderr
    unknown = runner.invoke(
        app, ["quantize", str(fp32), "--calib", str(scan), "--out", str(tmp_path / "o3"), "--float", "vision"]
    )
    assert unknown.exit_code == 2 and "--float 'vision'" in unknown.stderr
    same = runner.invoke(app, ["quantize", str(fp32), "--calib", str(scan), "--out", str(fp32)])
    assert same.exit_code == 2 and "--out must differ" in same.stderr
