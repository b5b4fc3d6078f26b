"""``dinoreg-edge demo``: the ONNX runtime on a bundle, synthetic or pairs-file pairs, JSON, figure, exit codes.

The session's tiny bundle has random weights, so its estimates are not expected to pass the demo
thresholds: the tests check the report and the exit-code contract (0 all pass / 1 some fail), not accuracy.
"""

from __future__ import annotations

import json

import cv2
import numpy as np
import pytest
from realdata import REDKITCHEN, require
from typer.testing import CliRunner

from dinoreg_edge.app import demo as demo_module
from dinoreg_edge.cli import app

PAIR_KEYS = {
    "name",
    "overlap",
    "status",
    "reason",
    "T",
    "T_gt",
    "RRE",
    "RTE",
    "registered",
    "passed",
    "inliers",
    "num_correspondences",
    "confidence",
    "timings_ms",
}


def _invoke(args):
    return CliRunner().invoke(app, ["demo", *args])


def _summary(result) -> dict:
    assert result.exit_code in (0, 1), result.output
    lines = result.stdout.splitlines()
    assert len(lines) == 1, f"stdout must hold one JSON object only, got: {result.stdout[:500]}"
    return json.loads(lines[0])


def _check_figure(summary: dict, path) -> None:
    assert summary["figure"] == str(path)
    image = cv2.imread(str(path), cv2.IMREAD_COLOR)
    assert image is not None and image.shape[0] > 100 and image.shape[1] > 100


def _check_pair(row: dict, T_gt: np.ndarray | None = None) -> None:
    assert PAIR_KEYS <= set(row)
    assert row["status"] in ("ok", "failed")
    assert np.asarray(row["T"]).shape == (4, 4)
    assert row["passed"] == (row["RRE"] < 2.0 and row["RTE"] < 0.05)  # core.metrics.passes
    assert row["registered"] == (row["RMSE"] < 0.2)  # core.metrics.is_registered (RR)
    assert row["timings_ms"]["total"] > 0 and "ref_geometry" in row["timings_ms"]
    if T_gt is not None:
        np.testing.assert_allclose(row["T_gt"], T_gt, atol=1e-9)


def test_demo_json_on_synthetic_pair_writes_figure(tiny_bundle, tmp_path):
    bundle, _ = tiny_bundle
    fig = tmp_path / "demo.png"
    result = _invoke(["--bundle", str(bundle), "--count", "1", "--json", "--figure", str(fig)])
    summary = _summary(result)
    assert {"bundle", "model", "data", "pairs", "RR", "passed", "RRE", "RTE", "ms_per_pair", "figure"} <= set(summary)
    assert summary["bundle"] == str(bundle)
    assert summary["random_weights"] is True and "random weights" in summary["model"]
    assert len(summary["pairs"]) == 1 and summary["pairs"][0]["name"] == "synthetic-0"
    _check_pair(summary["pairs"][0])
    assert 0.25 <= summary["pairs"][0]["overlap"] <= 0.75
    assert summary["passed"] == float(summary["pairs"][0]["passed"])
    assert result.exit_code == (0 if summary["passed"] == 1.0 else 1)
    _check_figure(summary, fig)
    assert f"wrote figure: {fig}" in result.stderr


def test_demo_seed_picks_other_scenes(tiny_bundle, tmp_path):
    bundle, _ = tiny_bundle
    result = _invoke(
        [
            "--bundle",
            str(bundle),
            "--count",
            "1",
            "--seed",
            "5",
            "--json",
            "--refine",
            "off",
            "--figure",
            str(tmp_path / "d.png"),
        ]
    )
    summary = _summary(result)
    assert summary["data"].endswith("scene seeds 5..5)") and summary["refine"] == "off"
    T_gt = demo_module.synthetic_pairs(1, seed=5)[0].T
    np.testing.assert_allclose(summary["pairs"][0]["T_gt"], T_gt, atol=1e-12)
    assert not np.allclose(T_gt, demo_module.synthetic_pairs(1, seed=0)[0].T, atol=1e-3)


def test_demo_tables_say_the_bundle_is_random(tiny_bundle, tmp_path):
    bundle, _ = tiny_bundle
    fig = tmp_path / "demo.png"
    result = _invoke(["--bundle", str(bundle), "--count", "1", "--figure", str(fig)])
    assert result.exit_code in (0, 1), result.output
    out = result.stdout
    assert "random-weight bundle: estimates are not meaningful" in out
    assert "No trained model exists yet" not in out
    for text in (
        "synthetic-0",
        "estimated T (src -> ref)",
        "median per-stage time",
        "registered",
        "passed",
        f"wrote figure: {fig}",
    ):
        assert text in out
    if result.exit_code == 1:
        assert "did not pass" in out and "synthetic-0" in out
    assert fig.is_file()


def test_demo_on_a_pairs_file(tiny_bundle, tmp_path):
    bundle, _ = tiny_bundle
    scan = require(REDKITCHEN)
    K = np.loadtxt(scan / "camera-intrinsics.txt")
    poses = {i: np.loadtxt(scan / f"frame-{i:06d}.pose.txt") for i in (0, 20, 40)}
    side = lambda i: {"color": f"frame-{i:06d}.color.jpg", "depth": f"frame-{i:06d}.depth.png"}  # noqa: E731
    T = {(a, b): np.linalg.inv(poses[a]) @ poses[b] for a, b in ((0, 20), (20, 40))}
    doc = {
        "K": K.tolist(),
        "depth_scale": 1000.0,
        "pairs": [
            {
                "ref": side(a),
                "src": side(b),
                "T": T[a, b].tolist(),
                "overlap": 0.6,
                "scene": "redkitchen",
                "ref_index": a,
                "src_index": b,
            }
            for a, b in T
        ],
    }
    pairs = tmp_path / "pairs.json"
    pairs.write_text(json.dumps(doc))
    fig = tmp_path / "real.png"
    result = _invoke(
        [
            "--bundle",
            str(bundle),
            "--pairs",
            str(pairs),
            "--root",
            str(scan),
            "--limit",
            "1",
            "--json",
            "--figure",
            str(fig),
        ]
    )
    summary = _summary(result)
    assert summary["data"] == str(pairs)
    assert [r["name"] for r in summary["pairs"]] == ["redkitchen:0-20"]
    _check_pair(summary["pairs"][0], T[0, 20])
    assert summary["pairs"][0]["overlap"] == 0.6
    _check_figure(summary, fig)


def test_missing_default_bundle_is_one_line_exit_2(monkeypatch, tmp_path):
    missing = tmp_path / "models" / "default-int8"
    monkeypatch.setattr(demo_module, "DEFAULT_BUNDLE", missing)
    result = _invoke(["--count", "1", "--json", "--figure", str(tmp_path / "x.png")])
    assert result.exit_code == 2
    assert json.loads(result.stdout)["status"] == "error"  # --json: one JSON object on stdout, errors too
    lines = result.stderr.strip().splitlines()
    assert len(lines) == 1 and str(missing) in lines[0] and "dinoreg-edge quantize" in lines[0]
    assert not (tmp_path / "x.png").exists()


def test_default_bundle_is_used_when_present(monkeypatch, tiny_bundle):
    bundle, _ = tiny_bundle
    monkeypatch.setattr(demo_module, "DEFAULT_BUNDLE", bundle)
    assert demo_module.default_bundle() == bundle
    assert demo_module.resolve_demo_bundle(None, print) == bundle


@pytest.mark.parametrize(
    "args, needle",
    [
        (["--bundle", "{tmp}/no-such-bundle"], "{tmp}/no-such-bundle"),
        (["--bundle", "{tmp}", "--pairs", "{tmp}/no-pairs.json"], "{tmp}"),
        (["--pairs", "{tmp}/p.json", "--count", "2"], "--limit"),
        (["--pairs", "{tmp}/p.json", "--seed", "4"], "--seed"),
        (["--limit", "2"], "--pairs"),
        (["--figure", "{tmp}/no-dir/f.png"], "{tmp}/no-dir"),
    ],
)
def test_bad_input_is_one_line_exit_2(tmp_path, args, needle):
    result = _invoke([a.format(tmp=tmp_path) for a in args])
    assert result.exit_code == 2, result.output
    lines = result.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("error: ") and needle.format(tmp=tmp_path) in lines[0]


def test_figure_without_matplotlib_is_skipped_with_a_note(monkeypatch, tmp_path):
    import sys

    from dinoreg_edge.app.demo_figure import write_figure

    monkeypatch.setitem(sys.modules, "matplotlib", None)  # import matplotlib -> ImportError
    said = []
    assert write_figure([], tmp_path / "f.png", say=said.append) is None
    assert said and "matplotlib" in said[0] and not (tmp_path / "f.png").exists()
