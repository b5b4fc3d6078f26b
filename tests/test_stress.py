"""Calibration-noise stress sweeps: level structure, determinism, parallel and Ray backends, plot."""

from __future__ import annotations

import json

import numpy as np
import pytest
from realdata import REDKITCHEN, require

from dinoreg_edge.bench.stress import build_levels, parse_levels, plot_stress, run_stress, write_json
from dinoreg_edge.errors import InputError


def _pairs_file(tmp_path):
    require(REDKITCHEN)
    K = np.loadtxt(REDKITCHEN / "camera-intrinsics.txt").tolist()
    pose = lambda i: np.loadtxt(REDKITCHEN / f"frame-{i:06d}.pose.txt")  # noqa: E731

    def frame(i):
        return {
            "color": str(REDKITCHEN / f"frame-{i:06d}.color.jpg"),  # noqa: E731
            "depth": str(REDKITCHEN / f"frame-{i:06d}.depth.png"),
        }

    pairs = [
        {
            "ref": frame(0),
            "src": frame(15),
            "T": (np.linalg.inv(pose(0)) @ pose(15)).tolist(),
            "overlap": 0.6,
            "bin": "3DMatch",
            "scene": "redkitchen",
            "ref_index": 0,
            "src_index": 15,
        }
    ]
    path = tmp_path / "pairs.json"
    path.write_text(json.dumps({"K": K, "pairs": pairs}))
    return path


def test_levels_are_one_error_source_at_a_time():
    levels = build_levels({"pixel_noise": [0, 5, 10], "depth_noise": [0.01]})
    assert levels == [{}, {"pixel_noise": 5.0}, {"pixel_noise": 10.0}, {"depth_noise": 0.01}]
    with pytest.raises(InputError, match="--focal-error"):
        parse_levels("1,x", "focal_error")
    with pytest.raises(InputError, match=">= 0"):
        parse_levels("-1", "pixel_noise")


def test_stress_backends_agree_and_write_json_and_plot(tmp_path, tiny_bundle):
    bundle, _ = tiny_bundle
    pairs = _pairs_file(tmp_path)
    sweeps = {"pixel_noise": [0, 10], "extrinsic_rotation": [2.0]}
    serial = run_stress(pairs, bundle, sweeps, workers=1)
    assert [lv["varied"] for lv in serial["levels"]] == [None, "pixel_noise", "extrinsic_rotation"]
    for lv in serial["levels"]:
        assert lv["n"] == 1 and set(lv["noise"]) >= {"pixel_noise", "focal_error", "depth_noise"}
        assert {"PIR", "IR", "FMR", "RR", "RRE", "RTE", "ms_per_pair"} <= set(lv)
    parallel = run_stress(pairs, bundle, sweeps, workers=2)
    ray_run = run_stress(pairs, bundle, sweeps, workers=1, ray_address="local")
    for other in (parallel, ray_run):
        for a, b in zip(serial["levels"], other["levels"]):
            assert a["IR"] == pytest.approx(b["IR"], abs=1e-9) and a["RR"] == b["RR"]
    assert ray_run["backend"] == "ray:local" and parallel["backend"].startswith("local processes")
    # noise changes the mapping: the noisy level's correspondences differ from the clean ones
    rows = {json.dumps(r["level"]): r for r in serial["rows"]}
    assert (
        rows["{}"]["num_correspondences"] != rows['{"pixel_noise": 10.0}']["num_correspondences"]
        or rows["{}"]["IR"] != rows['{"pixel_noise": 10.0}']["IR"]
    )
    out = write_json(serial, tmp_path / "stress.json")
    assert json.loads(out.read_text())["levels"][0]["noise"]["pixel_noise"] == 0.0
    png = plot_stress(serial, tmp_path / "stress.png")
    assert png.stat().st_size > 10_000
