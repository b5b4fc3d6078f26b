"""Export to a bundle and the torch-free runtime, against the PyTorch reference on real frames."""

from __future__ import annotations

import json
import subprocess
import sys

import cv2
import numpy as np
import pytest
import torch
from realdata import REDKITCHEN, TINY_SEED, load_rgbd, require

from dinoreg_edge.core.depth import depth_to_points
from dinoreg_edge.core.image_io import read_depth
from dinoreg_edge.core.transforms import relative_rotation_error_deg
from dinoreg_edge.core.voxel import voxel_subsample
from dinoreg_edge.errors import InputError
from dinoreg_edge.export.command import run_export
from dinoreg_edge.model.config import build_preset
from dinoreg_edge.model.dinoreg import build_model
from dinoreg_edge.model.inputs import frame_from_rgbd
from dinoreg_edge.runtime.bundle import Bundle, BundleError
from dinoreg_edge.runtime.model_scale import pose_to_metres
from dinoreg_edge.runtime.pipeline import Registrar
from dinoreg_edge.runtime.stream import KeyframePolicy, StreamRegistrar

torch.set_num_threads(2)
PAIRS = [(0, 20), (100, 120), (200, 220), (300, 330), (400, 420)]
SEED = TINY_SEED  # the session bundle's seed (conftest.tiny_bundle)


def test_manifest_records_parity_and_hashes(tiny_bundle):
    out, manifest = tiny_bundle
    names = [s["name"] for s in manifest["subgraphs"]]
    assert names == ["visual", "geometric", "fusion", "fine"]
    for sub in manifest["subgraphs"]:
        errors = sub["verification"]["max_relative_error"]
        assert errors and max(errors.values()) <= 1e-3, (sub["name"], errors)
        assert (out / sub["file"]).is_file() and len(sub["sha256"]) == 64
    # point / superpoint / patch counts are dynamic axes
    geo = next(s for s in manifest["subgraphs"] if s["name"] == "geometric")
    assert geo["inputs"][0]["shape"] == ["n0", 3]
    assert manifest["provenance"]["random_init"] is True


@pytest.mark.parametrize("scale", [1.0, 1.5])
def test_runtime_matches_pytorch_end_to_end_on_real_pairs(tiny_bundle, scale):
    """The runtime against the PyTorch model; at model scale s against the PyTorch model fed the
    depth divided by s (the runtime's pose in metres is that pose with its translation times s)."""
    out, _ = tiny_bundle
    cfg = build_preset("tiny")
    model = build_model(cfg, seed=SEED)
    # the PyTorch model has no ICP stage
    registrar = Registrar(out, threads=2, refine="off", model_scale=scale)
    same_pairs, rot_err, trans_err = [], [], []
    for i, j in PAIRS:
        c0, d0, K, _ = load_rgbd(REDKITCHEN, i)
        c1, d1, _, _ = load_rgbd(REDKITCHEN, j)
        with torch.no_grad():
            ref_out = model(frame_from_rgbd(c0, d0 / scale, K, cfg), frame_from_rgbd(c1, d1 / scale, K, cfg))
        result = registrar.register(registrar.prepare_rgbd(c0, d0, K), registrar.prepare_rgbd(c1, d1, K))
        assert result.model_scale == scale
        torch_pairs = set(zip(ref_out.ref_node_corr.tolist(), ref_out.src_node_corr.tolist()))
        ort_pairs = set(map(tuple, result.superpoint_pairs.tolist()))
        same_pairs.append(len(torch_pairs & ort_pairs) / len(torch_pairs))
        T_ref, T_ort = pose_to_metres(ref_out.transform, scale), result.T
        rot_err.append(float(relative_rotation_error_deg(T_ort[:3, :3], T_ref[:3, :3])))
        trans_err.append(float(np.linalg.norm(T_ort[:3, 3] - T_ref[:3, 3])))
    print(f"superpoint pairs identical: {same_pairs}; rotation diff deg {rot_err}; translation diff m {trans_err}")
    assert min(same_pairs) >= 0.95
    if scale == 1.0:
        assert max(rot_err) < 0.1 and max(trans_err) < 1e-3
    else:
        # metres / 1.5 and voxels of 4.5 cm round differently from voxels of 3 cm on depth / 1.5: about
        # 1 % of the input points fall in a neighbouring voxel, and a random-weight model's LGR can
        # then pick another hypothesis on a pair; a wrong unit (translation not scaled back) is off
        # by 5-15 cm on every pair
        assert np.median(rot_err) < 0.2 and np.median(trans_err) < 5e-3


def test_same_bundle_runs_2k_10k_30k_points(tiny_bundle):
    out, _ = tiny_bundle
    registrar = Registrar(out, threads=2, max_points=None)
    color, depth, K, _ = load_rgbd(REDKITCHEN, 0)
    dense = depth_to_points(depth, K)
    counts = []
    for voxel in (0.075, 0.03, 0.0155):
        cloud = voxel_subsample(dense, voxel)
        frame = registrar.prepare_cloud(cloud, color, K, depth.shape)
        counts.append(cloud.shape[0])
        assert frame.fine.shape[0] == frame.geometry.fine_points.shape[0]
        result = registrar.register(frame, frame)
        assert result.ok, result.reason
        assert np.allclose(result.T, np.eye(4), atol=1e-3)  # a cloud registered to itself
    assert counts[0] <= 2500 and 8000 <= counts[1] <= 12000 and counts[2] >= 28000, counts


def test_stream_caches_per_frame_work_and_matches_pairwise(tiny_bundle):
    from dinoreg_edge.runtime.frames import RgbdInput

    out, _ = tiny_bundle
    registrar = Registrar(out, threads=2, tracking="off")
    stream = StreamRegistrar(registrar, KeyframePolicy(0, 0.0, 30), capacity=3)
    frames = {i: load_rgbd(REDKITCHEN, i) for i in (0, 10, 20, 30)}
    steps = {i: stream.register_frame(RgbdInput(c, d, K), key=i) for i, (c, d, K, _) in frames.items()}
    b = registrar.register_rgbd(frames[0][0], frames[0][1], frames[10][0], frames[10][1], frames[0][2])
    a = steps[10].result
    assert np.allclose(a.T, b.T, atol=1e-9) and a.status == b.status
    # the stream's result: the new frame's stages and the pair's; the keyframe's were paid when it came in
    assert not any(k.startswith("ref_") for k in a.timings_ms) and "src_geometric" in a.timings_ms
    assert "fusion" in a.timings_ms and "ref_geometric" in b.timings_ms
    # the cache: the 3 newest frames, the keyframe always among them
    assert len(stream.frames) == 3 and stream.key_id in stream.frames and 30 in stream.frames
    gone = next(k for k in (0, 10, 20) if k not in stream.frames)
    with pytest.raises(InputError, match="not in the stream cache"):
        stream.register_pair(stream.key_id, gone)


def test_pair_prepared_side_by_side_equals_one_frame_after_the_other(tiny_bundle):
    """prepare_rgbd_pair (two workers) gives the frames prepare_rgbd gives one by one, the reference
    with its ICP target already built, and names the frame that has no geometry."""
    from dinoreg_edge.errors import GeometryError

    out, _ = tiny_bundle
    registrar = Registrar(out, threads=2)
    (rc, rd, K, _), (sc, sd, _, _) = load_rgbd(REDKITCHEN, 0), load_rgbd(REDKITCHEN, 10)
    ref, src = registrar.prepare_rgbd_pair(rc, rd, sc, sd, K)
    one, two = registrar.prepare_rgbd(rc, rd, K), registrar.prepare_rgbd(sc, sd, K)
    for got, want in ((ref, one), (src, two)):
        np.testing.assert_array_equal(got.geometry.superpoints, want.geometry.superpoints)
        np.testing.assert_array_equal(got.coarse, want.coarse)
        np.testing.assert_array_equal(got.fine, want.fine)
        np.testing.assert_array_equal(got.windows, want.windows)
    assert ref.icp_target is not None and src.icp_target is None and "icp_target" in ref.timings_ms
    np.testing.assert_array_equal(registrar.register(ref, src).T, registrar.register(one, two).T)
    with pytest.raises(GeometryError, match="^source frame: "):
        registrar.prepare_rgbd_pair(rc, rd, sc, np.zeros_like(sd), K)
    failed = registrar.register_rgbd(rc, np.zeros_like(rd), sc, sd, K)
    assert failed.status == "failed" and failed.reason.startswith("reference frame: ")


def test_lidar_frames_are_cropped_to_the_camera_and_mapped(tiny_bundle, kitti):
    from dinoreg_edge.calib.formats import load_calibration

    out, _ = tiny_bundle
    registrar = Registrar(out, threads=2, fallback="off")  # the learned path's own answer
    color = cv2.imread(str(kitti / "image_2" / "000000.png"))
    calib = load_calibration(kitti / "calib" / "000000.txt", image_path=kitti / "image_2" / "000000.png")
    points = np.fromfile(kitti / "velodyne" / "000000.bin", dtype=np.float32).reshape(-1, 4)
    frame = registrar.prepare_lidar(color, points, calib.camera.K, calib.T_cam_lidar)
    g = frame.geometry
    assert g.mapping.valid.all() and g.num_superpoints >= 8
    uv, z, inside = calib.project_lidar(g.superpoints)
    assert inside.all() and np.abs(uv - g.mapping.uv).max() < 1e-6
    assert frame.windows.shape == (g.num_superpoints, 9 * 192)
    # a 70 m LiDAR cloud exceeds the indoor bundle's 16 m embedding table: a failed result, not a crash
    result = registrar.register(frame, frame)
    assert result.status == "failed" and "embedding tables" in result.reason


def test_geometry_only_checkpoint_exports_and_runs(tmp_path):
    require(REDKITCHEN)
    import dataclasses

    from dinoreg_edge.model.checkpoint import save_model

    # geometry only (GeoTransformer-style), at the tiny preset's widths to keep the test fast
    tiny = build_preset("tiny")
    config = dataclasses.replace(
        tiny, name="tiny-geometric", vit=None, transformer=dataclasses.replace(tiny.transformer, pe="geometric")
    )
    ckpt = tmp_path / "geo.pt"
    save_model(ckpt, build_model(config, seed=1))
    out = tmp_path / "geo-bundle"
    manifest = run_export(ckpt, out, None, None, False, 0, REDKITCHEN, 1)
    assert [s["name"] for s in manifest["subgraphs"]] == ["geometric", "fusion", "fine"]
    assert len(manifest["provenance"]["checkpoint_sha256"]) == 64
    c0, d0, K, _ = load_rgbd(REDKITCHEN, 0)
    c1, d1, _, _ = load_rgbd(REDKITCHEN, 20)
    result = Registrar(out).register_rgbd(None, d0, None, d1, K)
    assert result.T.shape == (4, 4) and result.num_correspondences > 0


def test_bad_inputs_give_clear_errors_or_failed_results(tiny_bundle, tmp_path):
    out, _ = tiny_bundle
    registrar = Registrar(out, threads=2)
    color, depth, K, _ = load_rgbd(REDKITCHEN, 0)
    # all-zero depth, and a cloud with too few superpoints: failed results naming the cause
    r = registrar.register_rgbd(color, np.zeros_like(depth), color, depth, K)
    assert r.status == "failed" and "no valid pixel" in r.reason
    speck = np.zeros_like(depth)
    speck[100:110, 100:110] = 1.5
    r = registrar.register_rgbd(color, speck, color, depth, K)
    assert r.status == "failed" and "superpoints" in r.reason
    # NaN in intrinsics: a clear error
    bad_K = K.copy()
    bad_K[1, 1] = np.nan
    with pytest.raises(InputError, match="NaN"):
        registrar.prepare_rgbd(color, depth, bad_K)
    # depth of the wrong size
    with pytest.raises(InputError, match="one pixel grid"):
        registrar.prepare_rgbd(color, depth[:240, :320], K)
    # truncated PNG
    data = (REDKITCHEN / "frame-000000.depth.png").read_bytes()
    (tmp_path / "trunc.png").write_bytes(data[: len(data) // 2])
    with pytest.raises(InputError, match="trunc.png"):
        read_depth(tmp_path / "trunc.png")


def test_corrupted_bundle_is_named(tiny_bundle, tmp_path):
    import shutil

    src, _ = tiny_bundle
    bad = tmp_path / "bad"
    shutil.copytree(src, bad)
    data = bytearray((bad / "fusion.onnx").read_bytes())
    data[len(data) // 2] ^= 0xFF
    (bad / "fusion.onnx").write_bytes(bytes(data))
    with pytest.raises(BundleError, match="fusion.onnx is corrupt or was modified"):
        Bundle(bad)
    (bad / "fusion.onnx").unlink()
    with pytest.raises(BundleError, match="fusion.onnx is missing"):
        Bundle(bad)
    (bad / "manifest.json").write_text("{not json")
    with pytest.raises(BundleError, match="not valid JSON"):
        Bundle(bad)
    manifest = json.loads((src / "manifest.json").read_text())
    del manifest["subgraphs"][0]["sha256"]
    (bad / "manifest.json").write_text(json.dumps(manifest))
    with pytest.raises(BundleError, match="sha256"):
        Bundle(bad)


def test_register_cli_json_and_exit_codes(tiny_bundle, tmp_path):
    out, _ = tiny_bundle
    f = lambda i, kind: str(REDKITCHEN / f"frame-{i:06d}.{kind}")  # noqa: E731
    base = [
        sys.executable,
        "-m",
        "dinoreg_edge.cli",
        "register",
        "--bundle",
        str(out),
        "--intrinsics",
        str(REDKITCHEN / "camera-intrinsics.txt"),
    ]
    args = [
        "--ref-color",
        f(0, "color.jpg"),
        "--ref-depth",
        f(0, "depth.png"),
        "--src-color",
        f(20, "color.jpg"),
        "--src-depth",
        f(20, "depth.png"),
    ]
    proc = subprocess.run([*base, *args, "--json"], capture_output=True, text=True)
    assert proc.returncode == 0, proc.stderr
    result = json.loads(proc.stdout)
    assert set(result) == {
        "status",
        "reason",
        "T",
        "inliers",
        "num_correspondences",
        "confidence",
        "timings_ms",
        "T_lgr",
        "refinement",
        "model_scale",
        "method",
    }
    assert np.array(result["T"]).shape == (4, 4) and result["method"] == "learned"
    small = tmp_path / "small.png"
    cv2.imwrite(str(small), np.zeros((240, 320), np.uint16))
    proc = subprocess.run([*base, *args[:2], "--ref-depth", str(small), *args[4:]], capture_output=True, text=True)
    assert proc.returncode == 2 and "Traceback" not in proc.stderr
    assert "small.png is 320x240" in proc.stderr and len(proc.stderr.strip().splitlines()) == 1
