"""Tracking by motion (runtime/tracking.py, the StreamRegistrar's tracking mode, the StreamTracker) on
real frames with ground truth, and the trajectory metrics against closed-form answers."""

from __future__ import annotations

import numpy as np
import pytest
from realdata import DATA, REDKITCHEN, load_rgbd, require

from dinoreg_edge.core.trajectory_metrics import rigid_alignment, trajectory_error
from dinoreg_edge.core.transforms import relative_rotation_error_deg
from dinoreg_edge.data.locations import MODELS_DIR
from dinoreg_edge.errors import InputError
from dinoreg_edge.runtime.settings import parse_mode
from dinoreg_edge.runtime.tracking import TrackingSettings

BUNDLE = MODELS_DIR / "default-int8"


def _rot_z(deg: float) -> np.ndarray:
    a = np.radians(deg)
    T = np.eye(4)
    T[:2, :2] = [[np.cos(a), -np.sin(a)], [np.sin(a), np.cos(a)]]
    return T


# ---------------------------------------------------------------------------------------------
# trajectory metrics: closed form
# ---------------------------------------------------------------------------------------------


def _helix(n: int = 30) -> np.ndarray:
    poses = np.repeat(np.eye(4)[None], n, axis=0)
    for i in range(n):
        poses[i] = _rot_z(3.0 * i)
        poses[i, :3, 3] = [np.cos(0.2 * i), np.sin(0.2 * i), 0.05 * i]
    return poses


def test_a_rigidly_moved_trajectory_has_no_ate_and_no_rpe():
    gt = _helix()
    offset = _rot_z(40.0)
    offset[:3, 3] = [0.3, -1.0, 2.0]
    est = offset[None] @ gt  # the same trajectory in another world frame
    err = trajectory_error(est, gt)
    assert err.frames == 30 and err.ate_rmse_m < 1e-9
    assert err.rpe_translation_rmse_m < 1e-9 and err.rpe_rotation_rmse_deg < 1e-6
    A = rigid_alignment(est[:, :3, 3], gt[:, :3, 3])
    assert np.allclose(A, np.linalg.inv(offset), atol=1e-9)


def test_ate_and_rpe_of_known_errors():
    gt = _helix()
    est = gt.copy()
    est[10:, 2, 3] += 0.1  # a 10 cm jump between frames 9 and 10, kept after
    err = trajectory_error(est, gt)
    # RPE: one of the 29 one-frame motions is 10 cm off
    assert err.rpe_translation_rmse_m == pytest.approx(np.sqrt(0.1**2 / 29), rel=1e-9)
    assert err.rpe_rotation_rmse_deg < 1e-6
    # ATE after the best rigid alignment is below the unaligned error and above zero
    unaligned = np.sqrt(np.mean(np.sum((est[:, :3, 3] - gt[:, :3, 3]) ** 2, axis=1)))
    assert 0.0 < err.ate_rmse_m < unaligned
    gt_nan = gt.copy()
    gt_nan[5] = np.nan  # a frame without ground truth is left out
    assert trajectory_error(est, gt_nan).frames == 29
    with pytest.raises(InputError, match="one length"):
        trajectory_error(est[:5], gt)


def test_tracking_settings_and_mode_checks():
    with pytest.raises(InputError, match="tracking: expected one of icp, off"):
        parse_mode("tracking", "on")
    with pytest.raises(InputError, match="min_fitness"):
        TrackingSettings(distances_m=(0.05,), min_fitness=0.0)


# ---------------------------------------------------------------------------------------------
# real frames
# ---------------------------------------------------------------------------------------------


@pytest.fixture(scope="module")
def registrar():
    from dinoreg_edge.runtime.pipeline import Registrar

    bundle = require(BUNDLE)
    return Registrar(bundle, threads=2)


def _gt_relative(pose_ref: np.ndarray, pose_src: np.ndarray) -> np.ndarray:
    return np.linalg.inv(pose_ref) @ pose_src


def test_a_prediction_is_refined_to_the_ground_truth_and_a_wrong_one_refused(registrar):
    scan = require(REDKITCHEN)
    c0, d0, K, p0 = load_rgbd(scan, 0)
    c1, d1, _, p1 = load_rgbd(scan, 10)
    ref = registrar.prepare_rgbd(c0, d0, K, lazy=True)
    src = registrar.prepare_rgbd(c1, d1, K, lazy=True)
    assert not ref.complete and ref.icp_cloud is not None and ref.view is not None
    T_gt = _gt_relative(p0, p1)
    # the prior a stream would have: identity (no motion known); 10 frames of a hand-held Kinect apart
    out = registrar.track(ref, src, np.eye(4))
    assert out.accepted, out.reason
    assert relative_rotation_error_deg(out.T[:3, :3], T_gt[:3, :3]) < 1.5
    assert np.linalg.norm(out.T[:3, 3] - T_gt[:3, 3]) < 0.03
    assert out.fitness > 0.8 and out.agreement is not None
    # a prediction 40 cm and 25 degrees off is not in ICP's basin: refused, whatever ICP did
    bad = T_gt @ _rot_z(25.0)
    bad[:3, 3] += [0.4, 0.0, 0.0]
    wrong = registrar.track(ref, src, bad)
    assert not wrong.accepted and wrong.reason
    assert not ref.complete and not src.complete  # tracking ran no model stage


def test_a_frame_of_another_place_is_not_tracked(registrar):
    scan = require(REDKITCHEN)
    shelf = require(DATA / "apc-shelf" / "seq-A")
    c0, d0, K, _ = load_rgbd(scan, 0)
    c2, d2, K2, _ = load_rgbd(shelf, 0)
    out = registrar.track(
        registrar.prepare_rgbd(c0, d0, K, lazy=True), registrar.prepare_rgbd(c2, d2, K2, lazy=True), np.eye(4)
    )
    assert not out.accepted


def test_a_lazy_frame_registers_exactly_as_a_fully_prepared_one(registrar):
    scan = require(REDKITCHEN)
    c0, d0, K, _ = load_rgbd(scan, 0)
    c1, d1, _, _ = load_rgbd(scan, 20)
    full = registrar.register(registrar.prepare_rgbd(c0, d0, K), registrar.prepare_rgbd(c1, d1, K))
    lazy_ref, lazy_src = registrar.prepare_rgbd(c0, d0, K, lazy=True), registrar.prepare_rgbd(c1, d1, K, lazy=True)
    lazy = registrar.register(lazy_ref, lazy_src)
    assert lazy_ref.complete and lazy_src.complete and lazy_ref.can_prepare_again
    assert lazy.status == full.status == "ok"
    assert np.allclose(lazy.T, full.T, atol=1e-9)
    assert {"ref_geometry", "src_geometric", "fusion"} <= set(lazy.timings_ms)


def test_stream_tracks_with_a_prior_and_falls_back_to_the_model(registrar):
    from dinoreg_edge.runtime.frames import RgbdInput
    from dinoreg_edge.runtime.stream import KeyframePolicy, StreamRegistrar

    scan = require(REDKITCHEN)
    c0, d0, K, p0 = load_rgbd(scan, 0)
    c1, d1, _, p1 = load_rgbd(scan, 5)
    stream = StreamRegistrar(registrar, KeyframePolicy(30, 0.05, 30), capacity=3, tracking="icp")
    first = stream.register_frame(RgbdInput(c0, d0, K), key="key")
    assert first.result is None and first.new_keyframe and not first.frame.complete
    step = stream.register_frame(RgbdInput(c1, d1, K), key="new")  # prior: identity (one pose known)
    tracked = step.result
    assert tracked.ok and tracked.tracked and tracked.tracking["method"] == "tracked"
    # the frame's own preparation and the tracking: no model stage ran for either frame
    assert set(tracked.timings_ms) == {"src_dense_cloud", "src_model_scale", "src_view", "tracking"}
    assert not stream.frames["new"].complete and not stream.frames["key"].complete
    T_gt = _gt_relative(p0, p1)
    assert np.linalg.norm(tracked.T[:3, 3] - T_gt[:3, 3]) < 0.03
    np.testing.assert_allclose(step.T_world, tracked.T)
    # no prior (a new stream, a lost track): the model registers it, and runs the frames' stages now
    model = stream.register_pair("key", "new")
    assert model.ok and not model.tracked and model.tracking is None
    assert {"fusion", "src_geometric", "ref_geometric"} <= set(model.timings_ms)
    # a refused prediction falls back to the model and says why tracking refused it
    far = np.eye(4)
    far[:3, 3] = [0.5, 0.0, 0.0]
    fallback = stream.register_pair("key", "new", far)
    assert fallback.ok and not fallback.tracked and fallback.tracking["accepted"] is False
    assert "ref_geometric" not in fallback.timings_ms  # the keyframe's stages were paid by the call before
    assert np.linalg.norm(fallback.T[:3, 3] - T_gt[:3, 3]) < 0.05
    with pytest.raises(InputError, match="not in the stream cache"):
        stream.register_pair("key", "gone")


def test_stream_on_a_real_sequence_tracks_most_frames_near_the_ground_truth(registrar):
    from dinoreg_edge.runtime.frames import RgbdInput
    from dinoreg_edge.runtime.stream import KeyframePolicy, StreamRegistrar

    scan = require(REDKITCHEN)
    stream = StreamRegistrar(registrar, KeyframePolicy(30, 0.05, 30), capacity=3, tracking="icp")
    est, gt, tracked = [], [], 0
    for i in range(0, 24, 2):
        color, depth, K, pose = load_rgbd(scan, i)
        step = stream.register_frame(RgbdInput(color, depth, K), key=i)
        est.append(step.T_world)
        gt.append(pose)
        tracked += int(step.result is not None and step.result.tracked)
    assert tracked == 11  # every frame after the first, without the model
    err = trajectory_error(np.asarray(est), np.asarray(gt))
    assert err.ate_rmse_m < 0.03 and err.rpe_rotation_rmse_deg < 1.0


def test_trajectory_bench_on_real_frames(tmp_path):
    from typer.testing import CliRunner

    from dinoreg_edge.cli import app

    def main(args: list[str]):
        return CliRunner().invoke(app, ["bench", "trajectory", *args])

    scan = require(REDKITCHEN)
    out = tmp_path / "t.json"
    ran = main(
        [
            str(scan),
            "--frames",
            "8",
            "--bundle",
            str(require(BUNDLE)),
            "--tracker",
            "dinoreg",
            "--tracker",
            "open3d-multiscale",
            "--json-out",
            str(out),
            "--plot",
            str(tmp_path / "t.png"),
        ]
    )
    assert ran.exit_code == 0, ran.output
    import json

    report = json.loads(out.read_text())
    assert [r["tracker"] for r in report["rows"]] == ["dinoreg", "open3d-multiscale"]
    for row in report["rows"]:
        assert row["frames"] == 8 and row["ate_rmse_m"] < 0.05
    assert report["rows"][0]["tracked"] == 7
    assert (tmp_path / "t.png").stat().st_size > 0
    from dinoreg_edge.bench.trajectory import run_trajectory

    with pytest.raises(InputError, match="unknown tracker"):
        run_trajectory(scan, ["kalman"])
    # bad input on the command line: one line and exit code 2 (a LiDAR recording has no depth images)
    bad = main([str(require(DATA / "kitti-object"))])
    assert bad.exit_code == 2 and bad.output.startswith("error: ") and len(bad.output.splitlines()) == 1, bad.output


def test_run_on_a_real_tum_replay_tracks_and_follows_the_ground_truth(tmp_path):
    """`run` end to end (deploy.yaml -> replay -> trajectory.txt) with tracking on, against TUM's motion capture."""
    import json

    import yaml

    from dinoreg_edge.app.deploy_config import load_deploy_config
    from dinoreg_edge.app.run import run_stream
    from dinoreg_edge.data.tum import read_tum_sequence

    tum = require(DATA / "tum-fr1-xyz")
    deploy = tmp_path / "deploy.yaml"
    deploy.write_text(
        yaml.safe_dump(
            {
                "bundle": str(require(BUNDLE)),
                "source": {"type": "tum", "path": str(tum)},
                "runtime": {"threads": 2},
                "outputs": {"dir": str(tmp_path / "out")},
            }
        )
    )
    summary = run_stream(load_deploy_config(deploy), max_frames=15, say=lambda _m: None)
    assert summary["ok"] and summary["processed"] == 15
    assert summary["tracked"] >= 12 and summary["tracked"] <= summary["registered"] == 14
    records = [json.loads(line) for line in (tmp_path / "out" / "frames.jsonl").read_text().splitlines()]
    assert sum(r.get("method") == "tracked" for r in records) == summary["tracked"]
    # trajectory.txt (TUM format, camera-to-world from the first frame) against the motion capture
    rows = np.loadtxt(tmp_path / "out" / "trajectory.txt")
    seq = read_tum_sequence(tum)
    gt = [seq.pose(i) for i in range(15)]
    est = []
    for tx, ty, tz, qx, qy, qz, qw in rows[:, 1:]:
        from scipy.spatial.transform import Rotation

        T = np.eye(4)
        T[:3, :3], T[:3, 3] = Rotation.from_quat([qx, qy, qz, qw]).as_matrix(), [tx, ty, tz]
        est.append(T)
    gt = np.asarray([np.full((4, 4), np.nan) if g is None else g for g in gt])
    err = trajectory_error(np.asarray(est), gt)
    assert err.ate_rmse_m < 0.03 and err.rpe_rotation_rmse_deg < 1.5


def test_completing_a_lazy_frame_reuses_its_dense_cloud(registrar, monkeypatch):
    from dinoreg_edge.runtime import frame_preparer, preprocess

    scan = require(REDKITCHEN)
    c0, d0, K, _ = load_rgbd(scan, 0)
    calls = []
    real = preprocess.dense_cloud

    def counting(*args, **kwargs):
        calls.append(1)
        return real(*args, **kwargs)

    monkeypatch.setattr(frame_preparer, "dense_cloud", counting)
    monkeypatch.setattr(preprocess, "dense_cloud", counting)
    frame = registrar.prepare_rgbd(c0, d0, K, lazy=True)
    full = registrar.prepare_rgbd(c0, d0, K)
    assert len(calls) == 2  # one each
    registrar.complete(frame)
    assert len(calls) == 2  # completion built no second dense cloud
    np.testing.assert_array_equal(frame.geometry.superpoints, full.geometry.superpoints)
