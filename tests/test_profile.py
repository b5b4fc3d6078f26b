"""Latency profiler (bench/profile.py): stage merging, statistics, budgets, pinning, and one real run
of a tiny random-init bundle on real redkitchen pairs (pairwise + stream, --vs itself, --plot)."""

from __future__ import annotations

import json
import os
import subprocess
import sys
import threading
from pathlib import Path

import numpy as np
import pytest
from realdata import REDKITCHEN, require

from dinoreg_edge.bench.profile import (
    STAGES,
    Budgets,
    flag_over_budget,
    load_budgets,
    merge_stage_timings,
    percentiles,
    plot_profile,
    run_profile,
)
from dinoreg_edge.core.threads import pin_process
from dinoreg_edge.errors import InputError

ROOT = Path(__file__).resolve().parents[1]
BLOCK_KEYS = {
    "stages",
    "end_to_end_ms",
    "fps",
    "peak_rss_mb",
    "cpu_s",
    "cpu_util",
    "threads",
    "mode",
    "over_budget",
    "overlap_ms",
}


def _naive_percentile(values: list[float], q: float) -> float:
    # the textbook linear-interpolation percentile (numpy's default method), written out
    v = sorted(values)
    pos = (len(v) - 1) * q / 100.0
    lo = int(pos)
    hi = min(lo + 1, len(v) - 1)
    return v[lo] + (v[hi] - v[lo]) * (pos - lo)


def test_percentiles_match_linear_interpolation():
    rng = np.random.default_rng(3)
    values = list(rng.gamma(2.0, 100.0, size=37))
    got = percentiles(values)
    for q in (50, 90, 99):
        assert got[f"p{q}"] == pytest.approx(_naive_percentile(values, q), abs=1e-3)
    assert got["p50"] <= got["p90"] <= got["p99"]
    assert percentiles([5.0]) == {"p50": 5.0, "p90": 5.0, "p99": 5.0}
    with pytest.raises(InputError, match="no timing samples"):
        percentiles([])


def test_merge_sums_both_frames_and_maps_names():
    timings = {
        "ref_geometry": 10.0,
        "src_geometry": 12.5,
        "ref_visual": 3.0,
        "src_visual": 4.0,
        "ref_mapping": 0.5,
        "src_mapping": 0.25,
        "ref_geometric": 20.0,
        "src_geometric": 21.0,
        "fusion": 100.0,
        "coarse_matching": 2.0,
        "fine_matching": 50.0,
        "correspondences": 5.0,
        "lgr": 1.0,
        "new_step": 7.0,
    }
    merged = merge_stage_timings(timings)
    assert merged == {
        "preprocess+geometry": 22.5,
        "visual": 7.0,
        "mapping": 0.75,
        "geometric": 41.0,
        "fusion+transformer": 100.0,
        "coarse_matching": 2.0,
        "fine_matching": 50.0,
        "correspondences": 5.0,
        "lgr": 1.0,
        "new_step": 7.0,
    }
    assert sum(merged.values()) == pytest.approx(sum(timings.values()))
    # a pair-normalised bundle times the geometric subgraph per pair (no prefix): same stage
    assert merge_stage_timings({"geometric": 3.0, "src_geometric": 1.0}) == {"geometric": 4.0}


def _deploy(tmp_path: Path, stage_budgets: dict[str, float], latency: float, name: str = "deploy.yaml") -> Path:
    lines = [
        "bundle: some/bundle",
        "source:",
        "  type: synthetic",
        "runtime:",
        "  threads: 2",
        f"  latency_budget_ms: {latency}",
        "  max_points: 8000",
    ]
    if stage_budgets:
        lines += ["  stage_budgets_ms:", *[f"    {k}: {v}" for k, v in stage_budgets.items()]]
    path = tmp_path / name
    path.write_text("\n".join(lines) + "\n")
    return path


def test_budgets_from_deploy_file(tmp_path):
    budgets, config = load_budgets(_deploy(tmp_path, {"geometry": 50, "fine_matching": 200}, 900))
    assert budgets.stages == {"preprocess+geometry": 50.0, "fine_matching": 200.0}  # runtime alias mapped
    assert budgets.end_to_end_ms == 900.0 and config.runtime.max_points == 8000
    block = {
        "stages": {"preprocess+geometry": {"p50": 60.0}, "fine_matching": {"p50": 150.0}},
        "end_to_end_ms": {"p50": 901.0},
    }
    assert flag_over_budget(block, budgets) == [
        {"stage": "preprocess+geometry", "p50": 60.0, "budget": 50.0},
        {"stage": "end_to_end", "p50": 901.0, "budget": 900.0},
    ]
    assert flag_over_budget(block, Budgets({"preprocess+geometry": 60.0}, 901.0)) == []  # equal is within budget
    assert flag_over_budget(block, Budgets()) == []
    with pytest.raises(InputError, match="unknown stage 'fusoin'"):
        load_budgets(_deploy(tmp_path, {"fusoin": 10}, 900, "typo.yaml"))
    with pytest.raises(InputError, match="deploy config not found"):
        load_budgets(tmp_path / "missing.yaml")


@pytest.mark.skipif(not hasattr(os, "sched_setaffinity"), reason="os.sched_setaffinity is Linux-only")
def test_pin_process_pins_every_thread_and_restores():
    before = os.sched_getaffinity(0)
    env_before = os.environ.get("OMP_NUM_THREADS")
    seen: dict[str, set[int]] = {}

    def record() -> None:
        seen["child"] = os.sched_getaffinity(0)

    with pin_process(1) as info:
        assert len(os.sched_getaffinity(0)) == 1
        assert sorted(os.sched_getaffinity(0)) == info["affinity"]["cpus"] or len(before) == 1
        t = threading.Thread(target=record)  # threads created later inherit the pin
        t.start()
        t.join()
        assert os.environ["OMP_NUM_THREADS"] == "1"
        assert all(b["threads"] == 1 for b in info["openblas"])
    assert len(seen["child"]) == 1
    assert os.sched_getaffinity(0) == before
    assert os.environ.get("OMP_NUM_THREADS") == env_before
    with pytest.raises(InputError, match="threads must be >= 1"):
        with pin_process(0):
            pass


def test_module_is_torch_free():
    probe = (
        "import builtins, sys\nreal = builtins.__import__\n"
        "def guard(name, *a, **k):\n"
        "    if name == 'torch' or name.startswith('torch.'):\n"
        "        raise ImportError('torch is blocked')\n"
        "    return real(name, *a, **k)\n"
        "builtins.__import__ = guard\n"
        "import dinoreg_edge.bench.profile\nassert 'torch' not in sys.modules\n"
    )
    proc = subprocess.run([sys.executable, "-c", probe], capture_output=True, text=True, cwd=ROOT)
    assert proc.returncode == 0, proc.stderr


def test_command_options_parse():
    import typer
    from typer.testing import CliRunner

    from dinoreg_edge.cli.profile import command as profile_command

    app = typer.Typer()
    app.command()(profile_command)
    result = CliRunner().invoke(app, ["--help"])
    assert result.exit_code == 0
    for option in (
        "--bundle",
        "--pairs",
        "--root",
        "--threads",
        "--stream",
        "--json-out",
        "--plot",
        "--vs",
        "--warmup",
        "--repeats",
        "--deploy",
    ):
        assert option in result.output


def test_bad_inputs(tmp_path):
    with pytest.raises(InputError, match="repeats must be >= 1"):
        run_profile(tmp_path, repeats=0)
    with pytest.raises(InputError, match="--bundle: .* is not a bundle folder"):
        run_profile(tmp_path, warmup=0, repeats=1, num_pairs=1, deploy=_deploy(tmp_path, {}, 900))
    fake = tmp_path / "fake_bundle"
    fake.mkdir()
    (fake / "manifest.json").write_text("{}")
    with pytest.raises(InputError, match="--vs: .* is not a bundle folder"):
        run_profile(fake, vs=tmp_path / "nope")


def _check_block(b: dict, mode: str, samples: int, stages: set[str] | None = None) -> None:
    assert BLOCK_KEYS <= set(b), BLOCK_KEYS - set(b)
    assert b["mode"] == mode and b["threads"] == 2 and b["samples"] == samples
    assert (set(STAGES) - {"mapping", "visual", "tracking"} if stages is None else stages) <= set(b["stages"])
    for stats in [*b["stages"].values(), b["end_to_end_ms"]]:
        assert set(stats) == {"p50", "p90", "p99"}
        assert 0.0 <= stats["p50"] <= stats["p90"] <= stats["p99"]
    e2e = b["end_to_end_ms"]
    assert e2e["p50"] > 0
    assert b["fps"] == pytest.approx(1000.0 / e2e["p50"], rel=1e-3)  # documented: fps = 1000 / p50
    samples_ms = b["end_to_end_samples_ms"]
    assert len(samples_ms) == samples
    assert e2e["p50"] == pytest.approx(_naive_percentile(samples_ms, 50), abs=1e-2)
    assert b["throughput_fps"] == pytest.approx(samples / (sum(samples_ms) / 1e3), rel=1e-2)
    # the stages account for (nearly) all of the end-to-end time and never for more, once the time the
    # two frames of a pair ran side by side is taken off
    stage_sum = sum(s["p50"] for s in b["stages"].values()) - b["overlap_ms"]["p50"]
    assert 0.7 * e2e["p50"] < stage_sum < 1.15 * e2e["p50"]
    assert mode == "pairwise" or b["overlap_ms"]["p99"] == 0.0
    assert b["peak_rss_mb"] > 50
    # a lower bound: memory freed earlier in this process (an earlier test) is reused without growing RSS
    assert b["rss_added_mb"] is None or 0.0 <= b["rss_added_mb"] < b["peak_rss_mb"]
    assert b["cpu_s"] > 0
    # pinned to 2 CPUs: the process cannot use more than 2 CPU-seconds per second (slack for clock skew)
    assert 0.0 < b["cpu_util"] <= 2.2
    assert b["cpu_util"] == pytest.approx(b["cpu_s"] / b["wall_s"], rel=1e-2)


@pytest.fixture(scope="module")
def real_pairs_file(tmp_path_factory) -> Path:
    """A pairs file (docs/design.md) of two real redkitchen pairs (frames 0/20, 40/60), absolute paths."""
    scan = require(REDKITCHEN)
    K = np.loadtxt(scan / "camera-intrinsics.txt").tolist()
    pose = {i: np.loadtxt(scan / f"frame-{i:06d}.pose.txt") for i in (0, 20, 40, 60)}
    img = lambda i, kind: str(scan / f"frame-{i:06d}.{kind}")  # noqa: E731
    pairs = [
        {
            "ref": {"color": img(a, "color.jpg"), "depth": img(a, "depth.png")},
            "src": {"color": img(b, "color.jpg"), "depth": img(b, "depth.png")},
            "T": np.linalg.solve(pose[a], pose[b]).tolist(),
            "overlap": None,
        }
        for a, b in ((0, 20), (40, 60))
    ]
    path = tmp_path_factory.mktemp("pairs") / "pairs.json"
    path.write_text(json.dumps({"K": K, "pairs": pairs}))
    return path


def test_profile_pairwise_and_stream(tiny_bundle, real_pairs_file, tmp_path):
    bundle, _ = tiny_bundle
    tiny = _deploy(tmp_path, {"fusion+transformer": 0.001, "geometry": 0.001}, 0.001, "tiny_budget.yaml")
    affinity = os.sched_getaffinity(0) if hasattr(os, "sched_getaffinity") else None
    out_json, out_png = tmp_path / "out" / "profile.json", tmp_path / "out" / "profile.png"
    calls = []

    report = run_profile(
        bundle,
        pairs=real_pairs_file,
        threads=2,
        stream=True,
        warmup=1,
        repeats=2,
        deploy=tiny,
        json_out=out_json,
        plot=out_png,
        progress=lambda m, n: calls.append(n),
        stream_frames=4,
        vs=bundle,
        vs_tracking="off",
    )

    # 2 bundles x (pairwise: 1 warm-up + 2 repeats x 2 pairs; stream: 1 warm-up + 2 repeats x 4 frames)
    assert len(calls) == 2 * ((1 + 2 * 2) + (1 + 2 * 4)) and set(calls) == {len(calls)}
    assert report["pairs"] == 2 and report["warmup"] == 1 and report["repeats"] == 2
    assert report["stream_frames"] == 4 and report["stream_data"].startswith("real: redkitchen frames 0-3")
    _check_block(report, "pairwise", 4)
    # stream: 3 frames after the keyframe per pass; tracked by ICP (a random-weight model would not register)
    _check_block(report["stream"], "stream", 6, {"tracking"})
    assert report["stream"]["tracking"] == "icp" and report["stream"]["tracked"] == 6
    assert report["stream"]["end_to_end_ms"]["p50"] < 0.5 * report["end_to_end_ms"]["p50"]
    # the --vs side streams with the model on every frame: its per-frame stages run for one frame
    model_stream = report["vs"]["stream"]
    _check_block(model_stream, "stream", 6, {"preprocess+geometry", "geometric", "fusion+transformer"})
    assert model_stream["tracking"] == "off" and model_stream["tracked"] == 0
    per_frame = "preprocess+geometry"
    assert model_stream["stages"][per_frame]["p50"] < 0.8 * report["stages"][per_frame]["p50"]
    assert report["stream"]["speedup_p50"] > 1.5
    # tiny budgets: the budgeted stages that ran and the end-to-end latency are flagged
    assert {f["stage"] for f in report["over_budget"]} == {"fusion+transformer", "preprocess+geometry", "end_to_end"}
    assert {f["stage"] for f in model_stream["over_budget"]} == {
        "fusion+transformer",
        "preprocess+geometry",
        "end_to_end",
    }
    # a tracked frame's own preprocessing is its dense cloud
    assert {f["stage"] for f in report["stream"]["over_budget"]} == {"preprocess+geometry", "end_to_end"}
    assert all(f["p50"] > f["budget"] for b in (report, model_stream) for f in b["over_budget"])
    assert report["budgets"]["source"] == str(tiny) and report["budgets"]["end_to_end_ms"] == 0.001
    assert report["pinning"]["threads"] == 2 and report["pinning"]["onnxruntime"]["intra_op_threads"] == 2
    if affinity is not None:
        assert os.sched_getaffinity(0) == affinity  # restored
    # outputs: the JSON file is the report; the PNG is a real, non-trivial image
    assert json.loads(out_json.read_text()) == json.loads(json.dumps(report))
    import cv2

    assert out_png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    image = cv2.imread(str(out_png))
    assert image is not None and image.shape[1] >= 800 and image.shape[0] >= 300
    assert image.std() > 10  # bars and curves, not a blank canvas


def test_profile_vs_same_bundle(tiny_bundle, real_pairs_file, tmp_path):
    bundle, _ = tiny_bundle
    huge = _deploy(tmp_path, {s: 1e9 for s in STAGES}, 1e9, "huge_budget.yaml")

    report = run_profile(
        bundle,
        pairs=real_pairs_file,
        num_pairs=1,
        threads=2,
        vs=bundle,
        warmup=1,
        repeats=2,
        deploy=huge,
        plot=tmp_path / "vs.png",
    )

    assert report["pairs"] == 1 and "stream" not in report  # pairwise only without --stream
    for b in (report, report["vs"]):
        _check_block(b, "pairwise", 2)
        assert b["over_budget"] == []  # huge budgets flag nothing
    # both sides present, the same bundle under two labels, ratio near 1
    assert report["vs"]["bundle"] == str(bundle) and report["vs"]["label"] != report["label"]
    assert 0.5 < report["speedup_p50"] < 2.0
    assert report["speedup_p50"] == pytest.approx(
        report["vs"]["end_to_end_ms"]["p50"] / report["end_to_end_ms"]["p50"], rel=1e-3
    )
    assert set(report["stage_speedup_p50"]) == set(report["stages"])
    assert (tmp_path / "vs.png").stat().st_size > 5000


def test_plot_without_matplotlib_says_so(monkeypatch, tmp_path):
    monkeypatch.setitem(sys.modules, "matplotlib", None)  # import matplotlib -> ImportError
    with pytest.raises(InputError, match="needs matplotlib"):
        plot_profile({}, tmp_path / "x.png")


def test_pairs_are_split_by_how_they_were_settled():
    """First try, second try at scale 1, classical second opinion: each pair counted where it belongs."""
    import dataclasses
    from types import SimpleNamespace

    from dinoreg_edge.bench.profile import Sample, _Side
    from dinoreg_edge.runtime.result import RegistrationResult

    ok = dataclasses.replace(RegistrationResult.failed("x", model_scale=2.0), status="ok", reason="")
    retried = dataclasses.replace(ok, model_scale=1.0, first_model_scale=2.0)
    classical = dataclasses.replace(ok, candidates={"learned": {}, "classical": {}})
    samples = [Sample.of(ok, 100.0, 0.1), Sample.of(ok, 300.0, 0.1), Sample.of(retried, 700.0, 0.2)]
    samples.append(Sample.of(classical, 2000.0, 0.5))
    side = SimpleNamespace(
        samples={"pairwise": samples}, bundle="b", label="b", preset="tiny", tracking=None, model_scale="auto"
    )
    side.rss_added_mb = None
    block = _Side.block(side, "pairwise", 2)
    assert block["first_try_samples"] == 2 and block["first_try_ms"]["p50"] == pytest.approx(200.0)
    assert block["learned_settled_ms"]["p50"] == pytest.approx(300.0)
    assert block["fallback_samples"] == 1 and block["fallback_ms"]["p50"] == pytest.approx(2000.0)
