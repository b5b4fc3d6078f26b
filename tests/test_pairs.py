"""Pair builder (data.pair_builder): RGBD-3DMatch construction on real redkitchen frames, pairs file I/O (data.pairs)."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
from realdata import load_rgbd

from dinoreg_edge.cli.pairs import command as pairs_command
from dinoreg_edge.core.depth import depth_to_points
from dinoreg_edge.core.overlap import pair_overlap
from dinoreg_edge.core.voxel import voxel_subsample
from dinoreg_edge.data import pair_builder as B
from dinoreg_edge.data import pairs as P
from dinoreg_edge.errors import InputError

SUBSET = dict(sample_every=10, frame_range=(0, 200))  # 20 samples, one group, 190 pairs


@pytest.fixture(scope="module")
def doc(redkitchen):
    return B.build_pairs(redkitchen, **SUBSET)


def test_structure_sampling_and_bins(doc, redkitchen):
    assert doc["counts"]["traversed"] == 190
    assert doc["params"]["samples_per_scene"] == {"redkitchen": 20}
    idx = {(p["ref_index"], p["src_index"]) for p in doc["pairs"]}
    assert all(i < j and i % 10 == 0 and j % 10 == 0 and j < 200 for i, j in idx)
    assert doc["counts"]["3DMatch"] > 0 and doc["counts"]["3DLoMatch"] > 0, doc["counts"]
    K = np.loadtxt(redkitchen / "camera-intrinsics.txt")
    assert np.array_equal(np.array(doc["K"]), K)
    for p in doc["pairs"]:
        assert p["overlap"] >= 0.05
        lo_hi = {"3DMatch": (0.3, 0.7), "3DLoMatch": (0.1, 0.3)}
        if p["bin"] is None:
            assert not any(lo <= p["overlap"] < hi for lo, hi in lo_hi.values())
        else:
            lo, hi = lo_hi[p["bin"]]
            assert lo <= p["overlap"] < hi
    # T = inv(pose_ref) @ pose_src
    p = doc["pairs"][0]
    pr = np.loadtxt(redkitchen / f"frame-{p['ref_index']:06d}.pose.txt")
    ps = np.loadtxt(redkitchen / f"frame-{p['src_index']:06d}.pose.txt")
    np.testing.assert_allclose(np.array(p["T"]), np.linalg.inv(pr) @ ps, atol=1e-12)


def _brute_force_overlap(ref: np.ndarray, src: np.ndarray, T: np.ndarray, radius: float) -> float:
    """Fraction of src points (under T) with a ref point within radius, from the full distance matrix.

    Squared distances via |a|^2 + |b|^2 - 2 a.b (a matrix product, fast); the few points whose
    nearest squared distance lies within 1e-9 m^2 of radius^2 are re-decided with exact differences.
    """
    src_t = src.astype(np.float64) @ T[:3, :3].T + T[:3, 3]
    ref = ref.astype(np.float64)
    r2 = radius * radius
    nearest = np.empty(src_t.shape[0])
    ref_sq = (ref**2).sum(1)
    for s in range(0, src_t.shape[0], 2048):
        a = src_t[s : s + 2048]
        d2 = (a**2).sum(1)[:, None] + ref_sq[None, :] - 2.0 * a @ ref.T
        nearest[s : s + 2048] = d2.min(axis=1)
    hit = nearest <= r2
    for i in np.nonzero(np.abs(nearest - r2) < 1e-9)[0]:
        hit[i] = bool((np.sqrt(((ref - src_t[i]) ** 2).sum(1)) <= radius).any())
    return float(hit.mean())


def test_overlaps_match_brute_force(doc, redkitchen):
    by_bin = {}
    for p in doc["pairs"]:
        by_bin.setdefault(p["bin"], p)
    chosen = [by_bin["3DMatch"], by_bin["3DLoMatch"], by_bin[None]]
    for p in chosen:
        _, dr, K, pr = load_rgbd(redkitchen, p["ref_index"])
        _, ds, _, ps = load_rgbd(redkitchen, p["src_index"])
        ref = voxel_subsample(depth_to_points(dr, K), 0.025)
        src = voxel_subsample(depth_to_points(ds, K), 0.025)
        expect = _brute_force_overlap(ref, src, np.linalg.inv(pr) @ ps, 0.0375)
        assert abs(p["overlap"] - expect) <= 1e-6, (p["ref_index"], p["src_index"], p["overlap"], expect)


def test_overlap_modes():
    # ref: 100 points on a line 1 cm apart; src: the first 40 of them plus 60 far away points.
    ref = np.stack([np.arange(100) * 0.01, np.zeros(100), np.zeros(100)], axis=1)
    src = np.concatenate([ref[:40], ref[:60] + np.array([0, 5.0, 0])])
    T = np.eye(4)
    assert pair_overlap(ref, src, T, 0.001, "src") == pytest.approx(0.4)
    assert pair_overlap(ref, src, T, 0.001, "ref") == pytest.approx(0.4)
    src2 = ref[:40]
    assert pair_overlap(ref, src2, T, 0.001, "src") == pytest.approx(1.0)
    assert pair_overlap(ref, src2, T, 0.001, "ref") == pytest.approx(0.4)
    assert pair_overlap(ref, src2, T, 0.001, "max") == pytest.approx(1.0)
    assert pair_overlap(ref, src2, T, 0.001, "mean") == pytest.approx(0.7)
    with pytest.raises(InputError, match="overlap mode"):
        pair_overlap(ref, src, T, 0.001, "min")


def test_deterministic_and_progress(doc, redkitchen):
    calls = []
    again = B.build_pairs(redkitchen, progress=lambda d, t: calls.append((d, t)), **SUBSET)
    assert json.dumps(again, sort_keys=True) == json.dumps(doc, sort_keys=True)
    assert calls[-1] == (190, 190) and len(calls) == 190


def test_grouping_and_sample_cap(redkitchen):
    d = B.build_pairs(
        redkitchen, sample_every=20, group_size=4, max_samples_per_scene=10, min_overlap=0.0, frame_range=(0, 400)
    )
    # samples 0, 20, ..., 180; groups [0..60], [80..140], [160, 180] -> 6 + 6 + 1 pairs
    assert d["counts"]["traversed"] == 13
    groups = [{0, 20, 40, 60}, {80, 100, 120, 140}, {160, 180}]
    for p in d["pairs"]:
        assert any(p["ref_index"] in g and p["src_index"] in g for g in groups)


def test_round_trip_through_load_pairs(doc, tmp_path, redkitchen):
    path = P.write_pairs(doc, tmp_path / "sub" / "pairs.json")
    text = path.read_text()
    assert '"../' in text or str(redkitchen) not in text  # paths are written relative
    pf = P.load_pairs(path)
    assert len(pf.pairs) == len(doc["pairs"])
    for spec, p in zip(pf.pairs, doc["pairs"]):
        assert spec.ref_depth == Path(p["ref"]["depth"]) and spec.src_color == Path(p["src"]["color"])
        np.testing.assert_array_equal(spec.T, np.array(p["T"]))
        assert spec.overlap == p["overlap"] and spec.bin == p["bin"] and spec.scene == "redkitchen"
        assert (spec.ref_index, spec.src_index) == (p["ref_index"], p["src_index"])
    assert pf.params["sample_every"] == 10
    # with an explicit root
    root = redkitchen.parent
    path2 = P.write_pairs(doc, tmp_path / "rooted.json", root=root)
    first = json.loads(path2.read_text())["pairs"][0]["ref"]["depth"]
    assert first == f"redkitchen/frame-{doc['pairs'][0]['ref_index']:06d}.depth.png"
    assert P.load_pairs(path2, root=root).pairs[0].ref_depth == Path(doc["pairs"][0]["ref"]["depth"])
    with pytest.raises(InputError, match="not found"):
        P.load_pairs(path2)  # relative to the wrong folder


def _write(tmp_path: Path, doc) -> Path:
    path = tmp_path / "bad.json"
    path.write_text(doc if isinstance(doc, str) else json.dumps(doc))
    return path


def test_bad_pairs_files(doc, tmp_path):
    good = json.loads(P.write_pairs(doc, tmp_path / "good.json").read_text())
    good["pairs"] = good["pairs"][:2]
    # relative paths were written for tmp_path; keep bad files in the same folder

    def variant(fn):
        d = json.loads(json.dumps(good))
        fn(d)
        return _write(tmp_path, d)

    cases = [
        (lambda d: d.pop("K"), "missing key 'K'"),
        (lambda d: d.pop("pairs"), "missing key 'pairs'"),
        (lambda d: d.update(K=[[1, 0], [0, 1]]), r"K: expected a 3x3"),
        (lambda d: d.update(pairs=[]), "'pairs' is empty"),
        (lambda d: d["pairs"][1].pop("T"), r"pairs\[1\]: missing key 'T'"),
        (lambda d: d["pairs"][0]["src"].pop("depth"), r"pairs\[0\]\.src: missing key 'depth'"),
        (lambda d: d["pairs"][0].update(T=[[1, 0, 0], [0, 1, 0], [0, 0, 1]]), r"pairs\[0\]\.T: expected a 4x4"),
        (lambda d: d["pairs"][0].update(T=[[2, 0, 0, 0], [0, 1, 0, 0], [0, 0, 1, 0], [0, 0, 0, 1]]), "not a rotation"),
        (lambda d: d["pairs"][0].update(T=[[1, 0, 0, 0], [0, 1, 0, 0], [0, 0, 1, 0], [0, 0, 1, 1]]), "last row"),
        (lambda d: d["pairs"][0].update(T="eye"), r"pairs\[0\]\.T"),
        (lambda d: d["pairs"][0].update(overlap=1.5), r"overlap: expected a number in \[0, 1\]"),
        (lambda d: d["pairs"][1]["ref"].update(color="nowhere/frame.jpg"), r"pairs\[1\]\.ref\.color = .*nowhere"),
    ]
    for fn, message in cases:
        with pytest.raises(InputError, match=message):
            P.load_pairs(variant(fn))
    with pytest.raises(InputError, match="not valid JSON"):
        P.load_pairs(_write(tmp_path, '{"K": [1, 2,'))
    with pytest.raises(InputError, match="pairs file not found"):
        P.load_pairs(tmp_path / "absent.json")


def test_bad_build_arguments(redkitchen, tmp_path):
    with pytest.raises(InputError, match="sample_every"):
        B.build_pairs(redkitchen, sample_every=0)
    with pytest.raises(InputError, match="group_size"):
        B.build_pairs(redkitchen, group_size=1)
    with pytest.raises(InputError, match="no pair to traverse"):
        B.build_pairs(redkitchen, sample_every=400, frame_range=(0, 300))
    with pytest.raises(InputError, match="no scene in it.*TUM.*3DMatch"):
        B.build_pairs(tmp_path)
    with pytest.raises(InputError, match="scene folder not found"):
        B.build_pairs(tmp_path / "absent")
    assert B.parse_frame_range("0:200") == (0, 200)
    assert B.parse_frame_range("50:") == (50, 2**62)
    for text in ("5:2", "abc", ":"):
        with pytest.raises(InputError, match="--frames"):
            B.parse_frame_range(text)
    assert P.parse_bins("A=0.1:0.2,B=0.2:0.9") == {"A": (0.1, 0.2), "B": (0.2, 0.9)}
    with pytest.raises(InputError, match="--bins"):
        P.parse_bins("A=0.1-0.2")
    with pytest.raises(InputError, match="low < high"):
        P.parse_bins("A=0.5:0.2")
    with pytest.raises(InputError, match="--frames"):
        pairs_command(redkitchen, tmp_path / "x.json", frames="9:1")


def test_pairs_command_writes_file(redkitchen, tmp_path, capsys):
    out = tmp_path / "p.json"
    pairs_command(redkitchen, out, every=50, frames="0:200", group_size=60)
    pf = P.load_pairs(out)
    assert len(pf.pairs) == json.loads(out.read_text())["counts"]["total"] >= 1
    assert "pairs written" in capsys.readouterr().out
