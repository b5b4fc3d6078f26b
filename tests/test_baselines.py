"""Classical baselines (bench.baselines) on real redkitchen pairs and the benchmark runner (bench.evaluate)."""

from __future__ import annotations

import csv
import json
import os

os.environ.setdefault("OMP_NUM_THREADS", "2")  # Open3D reads it when its OpenMP runtime starts

import numpy as np
import pytest
from realdata import load_rgbd

from dinoreg_edge.bench import baselines as B
from dinoreg_edge.bench import evaluate as E
from dinoreg_edge.cli.bench.registration import command as bench_command
from dinoreg_edge.core.metrics import rotation_translation_error
from dinoreg_edge.data.pairs import write_pairs
from dinoreg_edge.errors import ConfigError, InputError

# 10-frame gaps (overlap ~0.9-1.0); both baselines register them (measured RRE < 1.1 deg, RTE < 4 cm)
PAIRS = [(0, 10), (200, 210)]


def _pair(scan, i, j):
    rc, rd, K, pr = load_rgbd(scan, i)
    sc, sd, _, ps = load_rgbd(scan, j)
    return rc, rd, sc, sd, K, np.linalg.inv(pr) @ ps


@pytest.mark.parametrize("name", ["fpfh", "sift"])
@pytest.mark.parametrize("ij", PAIRS)
def test_baseline_registers_high_overlap_pairs(redkitchen, name, ij):
    rc, rd, sc, sd, K, T_gt = _pair(redkitchen, *ij)
    r = B.get_baseline(name)(rc, rd, sc, sd, K)
    rre, rte = rotation_translation_error(r.T, T_gt)
    assert r.status == "ok", r.reason
    assert rre < 5.0 and rte < 0.1, (name, ij, rre, rte)
    ref_pts, src_pts = r.correspondences
    assert ref_pts.shape == src_pts.shape and ref_pts.shape[0] >= 20 and ref_pts.shape[1] == 3
    assert r.ms > 0


def test_fpfh_icp_refines(redkitchen):
    rc, rd, sc, sd, K, T_gt = _pair(redkitchen, 0, 10)
    r = B.fpfh_icp(rc, rd, sc, sd, K)
    rre, rte = rotation_translation_error(r.T, T_gt)
    assert r.status == "ok" and rre < 2.0 and rte < 0.03, (rre, rte)


def test_rigid_ransac_recovers_a_known_transform_with_outliers():
    rng = np.random.default_rng(0)
    src = rng.uniform(-1, 1, (200, 3))
    a = np.radians(25.0)
    R = np.array([[np.cos(a), -np.sin(a), 0], [np.sin(a), np.cos(a), 0], [0, 0, 1]])
    T = np.eye(4)
    T[:3, :3], T[:3, 3] = R, [0.4, -0.1, 0.3]
    ref = src @ R.T + T[:3, 3]
    outliers = rng.random(200) < 0.4
    ref[outliers] += rng.uniform(-1, 1, (int(outliers.sum()), 3))
    est, mask = B.rigid_ransac(src, ref, threshold=0.05, seed=1)
    np.testing.assert_allclose(est, T, atol=1e-9)
    assert np.array_equal(mask, ~outliers | (np.linalg.norm(ref - (src @ R.T + T[:3, 3]), axis=1) < 0.05))
    est2, _ = B.rigid_ransac(src, ref, threshold=0.05, seed=1)
    assert np.array_equal(est, est2)  # fixed seed: deterministic
    eye, m = B.rigid_ransac(src[:2], ref[:2])
    assert np.array_equal(eye, np.eye(4)) and not m.any()


def test_sift_rejects_bad_images(redkitchen):
    rc, rd, sc, sd, K, _ = _pair(redkitchen, 0, 10)
    with pytest.raises(InputError, match="colour image"):
        B.sift(rc[:100], rd, sc, sd, K)
    with pytest.raises(InputError, match="unknown baseline"):
        B.get_baseline("orb")


@pytest.fixture()
def tiny_pairs(redkitchen, tmp_path):
    K = np.loadtxt(redkitchen / "camera-intrinsics.txt")
    pairs = []
    for i, j, b in ((0, 10, "3DMatch"), (200, 210, "3DMatch"), (100, 140, "3DLoMatch")):
        pi = np.loadtxt(redkitchen / f"frame-{i:06d}.pose.txt")
        pj = np.loadtxt(redkitchen / f"frame-{j:06d}.pose.txt")

        def side(k):
            return {
                "color": str(redkitchen / f"frame-{k:06d}.color.jpg"),  # noqa: E731
                "depth": str(redkitchen / f"frame-{k:06d}.depth.png"),
            }

        pairs.append(
            {
                "ref": side(i),
                "src": side(j),
                "T": (np.linalg.inv(pi) @ pj).tolist(),
                "overlap": 0.5,
                "bin": b,
                "scene": "redkitchen",
                "ref_index": i,
                "src_index": j,
            }
        )
    return write_pairs({"K": K.tolist(), "pairs": pairs, "params": {}}, tmp_path / "tiny.json")


REQUIRED = (
    "n",
    "PIR",
    "IR",
    "FMR",
    "RR",
    "RRE",
    "RTE",
    "ms_per_pair",
    "RRE_median_all",
    "RTE_median_all",
    "bin",
    "method",
    "scenes",
)


def test_run_benchmark_sift_writes_json_and_csv(tiny_pairs, tmp_path):
    calls = []
    summary, rows = E.run_benchmark(
        tiny_pairs, method=("baseline", "sift"), threads=2, progress=lambda d, t: calls.append((d, t))
    )
    assert calls == [(1, 3), (2, 3), (3, 3)]
    for key in REQUIRED:
        assert key in summary, key
    assert summary["n"] == 3 and summary["method"] == "baseline:sift" and summary["scenes"] == ["redkitchen"]
    assert summary["PIR"] is None  # baselines select no superpoints
    assert 0 <= summary["IR"] <= 1 and 0 <= summary["FMR"] <= 1 and 0 <= summary["RR"] <= 1
    # the two 10-frame pairs register (see test above), so at least 2/3
    assert summary["RR"] >= 2 / 3 and summary["RRE"] < 5 and summary["ms_per_pair"] > 0
    j, (c,) = E.write_outputs([(summary, rows)], tmp_path / "out" / "sift.json")
    assert c == tmp_path / "out" / "sift.csv"
    (loaded,) = json.loads(j.read_text())["runs"]  # one run: the same {"runs": [...]} shape as several
    assert all(k in loaded for k in REQUIRED) and loaded["per_pair_csv"] == "sift.csv"
    assert E.read_runs(j) == [loaded]
    with c.open() as fh:
        table = list(csv.DictReader(fh))
    assert len(table) == 3 and table[0]["name"] == "redkitchen:0-10" and table[0]["PIR"] == ""
    assert float(table[0]["RRE"]) < 5
    # bin filter and fixed-seed limit
    s_bin, r_bin = E.run_benchmark(tiny_pairs, method=("baseline", "sift"), bin="3DLoMatch")
    assert s_bin["n"] == 1 and s_bin["bin"] == "3DLoMatch" and r_bin[0]["name"] == "redkitchen:100-140"
    sel1 = E.select_pairs(list(range(10)), limit=4, seed=3)
    assert sel1 == E.select_pairs(list(range(10)), limit=4, seed=3) and len(sel1) == 4 and sel1 == sorted(sel1)


def test_bench_command_inputs(tiny_pairs, tmp_path, capsys):
    with pytest.raises(InputError, match="at least one"):
        bench_command(tiny_pairs)
    with pytest.raises(InputError, match="unknown baseline"):
        bench_command(tiny_pairs, baseline="orb")
    with pytest.raises(InputError, match="no pair in bin"):
        bench_command(tiny_pairs, baseline="sift", bin="KITTI")
    with pytest.raises(InputError, match="--limit"):
        bench_command(tiny_pairs, baseline="sift", limit=0)
    with pytest.raises(InputError, match="bundle folder not found"):
        bench_command(tiny_pairs, bundle=tmp_path / "absent")
    bench_command(tiny_pairs, baseline="sift", limit=1, json_out=tmp_path / "b.json")
    assert json.loads((tmp_path / "b.json").read_text())["runs"][0]["n"] == 1 and (tmp_path / "b.csv").is_file()
    assert "baseline:sift" in capsys.readouterr().out
    # several methods in one run: one table, one combined JSON, a CSV per (method, bin)
    bench_command(tiny_pairs, baseline=["sift", "fpfh"], limit=1, json_out=tmp_path / "both.json")
    runs = json.loads((tmp_path / "both.json").read_text())["runs"]
    assert [r["method"] for r in runs] == ["baseline:sift", "baseline:fpfh"]
    assert all((tmp_path / r["per_pair_csv"]).is_file() for r in runs) and len({r["per_pair_csv"] for r in runs}) == 2
    out = capsys.readouterr().out
    assert "baseline:sift" in out and "baseline:fpfh" in out and "RRE med reg" in out


def test_bench_refine_modes_give_a_row_each(tiny_pairs, tiny_bundle, tmp_path):
    bundle, _ = tiny_bundle
    with pytest.raises(InputError, match="refine: expected one of icp, off, got 'fast'"):
        bench_command(tiny_pairs, bundle=bundle, refine="fast")
    bench_command(tiny_pairs, bundle=bundle, refine=["icp", "off"], limit=1, json_out=tmp_path / "r.json")
    runs = json.loads((tmp_path / "r.json").read_text())["runs"]
    assert [r["method"] for r in runs] == [f"bundle:{bundle} refine=icp", f"bundle:{bundle} refine=off"]
    assert len({r["per_pair_csv"] for r in runs}) == 2
    with pytest.raises(
        InputError, match=r"\('bundle', dir\[, refine\[, acceptance\[, model_scale\[, fallback\]\]\]\]\)"
    ):
        E.run_benchmark(tiny_pairs, method=("baseline", "sift", "icp"))


def test_bench_model_scales_give_a_row_each(tiny_pairs, tiny_bundle, tmp_path):
    bundle, _ = tiny_bundle
    with pytest.raises(ConfigError, match="model_scale: expected 'auto' or a number >= 1, got '0.5'"):
        bench_command(tiny_pairs, bundle=bundle, model_scale=["0.5"])
    bench_command(tiny_pairs, bundle=bundle, model_scale=["1", "auto"], limit=1, json_out=tmp_path / "s.json")
    runs = json.loads((tmp_path / "s.json").read_text())["runs"]
    assert [r["method"] for r in runs] == [f"bundle:{bundle} refine=icp model_scale=1", f"bundle:{bundle} refine=icp"]


def test_bench_can_apply_the_bundles_acceptance_rule(tiny_pairs, tiny_bundle, tmp_path):
    bundle, _ = tiny_bundle
    with pytest.raises(InputError, match="acceptance: expected one of bundle, view-rule, off, got 'on'"):
        bench_command(tiny_pairs, bundle=bundle, acceptance="on")
    bench_command(tiny_pairs, bundle=bundle, acceptance="bundle", limit=1, json_out=tmp_path / "a.json")
    assert E.read_runs(tmp_path / "a.json")[0]["method"] == f"bundle:{bundle} refine=icp acceptance=bundle"


def test_focal_scale_scales_fx_and_fy_only_and_is_recorded(tiny_pairs):
    from dinoreg_edge.data.pairs import load_pairs

    pairs = load_pairs(tiny_pairs).pairs
    scaled = E.with_focal_scale(pairs, 0.97)
    for a, b in zip(pairs, scaled):
        assert b.K[0, 0] == pytest.approx(0.97 * a.K[0, 0]) and b.K[1, 1] == pytest.approx(0.97 * a.K[1, 1])
        assert np.array_equal(b.K[:, 2], a.K[:, 2]) and np.array_equal(b.T, a.T) and b.ref_depth == a.ref_depth
    assert all(x is y for x, y in zip(E.with_focal_scale(pairs, 1.0), pairs))  # the file's own intrinsics
    with pytest.raises(InputError, match="--focal-scale: expected a factor in \\[0.5, 2\\], got 3"):
        E.with_focal_scale(pairs, 3)
    summary, _ = E.run_benchmark(tiny_pairs, method=("baseline", "sift"), bin="3DLoMatch", focal_scale=0.97)
    assert summary["settings"]["focal_scale"] == 0.97
