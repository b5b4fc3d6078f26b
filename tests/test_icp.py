"""Verified ICP refinement (runtime/icp.py): closed-form recovery on a real depth frame, the verification that
keeps the learned pose when ICP disagrees with the correspondences, settings errors, and the pipeline switch."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
from realdata import REDKITCHEN, load_rgbd, require
from scipy.spatial.transform import Rotation

from dinoreg_edge.core.depth import depth_to_points
from dinoreg_edge.core.transforms import relative_rotation_error_deg, relative_translation_error
from dinoreg_edge.core.voxel import voxel_subsample
from dinoreg_edge.errors import InputError
from dinoreg_edge.runtime.icp import IcpSettings, refine_with_icp
from dinoreg_edge.runtime.lgr import inlier_mask
from dinoreg_edge.runtime.settings import parse_mode

SETTINGS = IcpSettings.for_model(acceptance_radius=0.1, positive_radius=0.05)


def _transform(rotvec_deg, t) -> np.ndarray:
    T = np.eye(4)
    T[:3, :3] = Rotation.from_rotvec(np.deg2rad(rotvec_deg)).as_matrix()
    T[:3, 3] = t
    return T


def _apply(T: np.ndarray, p: np.ndarray) -> np.ndarray:
    return p @ T[:3, :3].T + T[:3, 3]


@pytest.fixture(scope="module")
def kitchen_cloud() -> np.ndarray:
    """(N, 3) metres: one real 7-Scenes depth frame, voxelised at 5 cm (the tiny preset's fine level)."""
    _, depth, K, _ = load_rgbd(require(REDKITCHEN), 0)
    return voxel_subsample(depth_to_points(depth, K), 0.05).astype(np.float64)


def _errors(T, T_true) -> tuple[float, float]:
    return (
        float(relative_rotation_error_deg(T[:3, :3], T_true[:3, :3])),
        float(relative_translation_error(T[:3, 3], T_true[:3, 3])),
    )


def test_icp_recovers_a_known_motion_and_the_correspondences_verify_it(kitchen_cloud):
    ref = kitchen_cloud
    T_true = _transform([3.0, -20.0, 2.0], [0.15, -0.05, 0.1])  # src -> ref
    src = _apply(np.linalg.inv(T_true), ref)  # the same surface seen from the moved camera
    T_init = _transform([4.0, 3.0, -2.0], [0.04, 0.03, -0.02]) @ T_true  # ~5 deg, 5 cm off, like a weak LGR
    rng = np.random.default_rng(0)
    pick = rng.choice(len(ref), 300, replace=False)
    out = refine_with_icp(ref, src, T_init, ref[pick], src[pick], SETTINGS)
    assert _errors(T_init, T_true)[0] > 4.0
    rre, rte = _errors(out.T, T_true)
    assert rre < 0.05 and rte < 0.002, (rre, rte)
    assert out.accepted and out.support_icp == 300 > out.support_initial
    assert out.fitness > 0.99 and out.inlier_rmse < 1e-3 and out.ms > 0
    assert set(out.to_json()) == {
        "method",
        "accepted",
        "reason",
        "support_initial",
        "support_icp",
        "fitness",
        "inlier_rmse_m",
        "ms",
    }


def test_icp_pose_the_correspondences_contradict_is_rejected(kitchen_cloud):
    """The clouds say T_true, the learned matches say T_init (4 deg away): the matches win."""
    ref = kitchen_cloud
    T_true = _transform([0.0, 10.0, 0.0], [0.1, 0.0, 0.0])
    src = _apply(np.linalg.inv(T_true), ref)
    T_init = _transform([0.0, 0.0, 4.0], [0.03, 0.0, 0.0]) @ T_true
    pick = np.random.default_rng(1).choice(len(ref), 300, replace=False)
    corr_src = _apply(np.linalg.inv(T_init), ref[pick])  # exact under T_init
    out = refine_with_icp(ref, src, T_init, ref[pick], corr_src, SETTINGS)
    assert _errors(out.T_icp, T_true)[0] < 0.1  # ICP itself converged to the clouds' pose
    assert not out.accepted and out.support_icp < out.support_initial == 300
    np.testing.assert_array_equal(out.T, T_init)


def test_dense_rule_keeps_a_sharper_icp_pose_and_vetoes_a_slide(kitchen_cloud):
    """The runtime's rule (IcpSettings.for_model with a voxel): ICP may lose some learned support to
    fit the surfaces, not more than half of it, and may not move further than LGR errs."""
    settings = IcpSettings.for_model(0.1, 0.05, 0.03)
    assert settings.cloud_voxel_m == pytest.approx(0.015) and settings.distances_m[-1] == pytest.approx(0.015)
    ref = kitchen_cloud
    T_true = _transform([0.0, 10.0, 0.0], [0.1, 0.0, 0.0])
    src = _apply(np.linalg.inv(T_true), ref)
    T_init = _transform([0.0, 0.0, 1.5], [0.02, 0.0, 0.0]) @ T_true  # LGR 1.5 deg / 2 cm off
    pick = np.random.default_rng(1).choice(len(ref), 300, replace=False)
    noisy = _apply(np.linalg.inv(T_init), ref[pick])  # matches that agree with LGR ...
    half = _apply(np.linalg.inv(T_true), ref[pick[:200]])  # ... and matches that agree with the truth
    corr_ref = np.concatenate([ref[pick[200:]], ref[pick[:200]]])
    corr_src = np.concatenate([noisy[200:], half])
    kept = refine_with_icp(ref, src, T_init, corr_ref, corr_src, settings)
    assert kept.accepted and kept.reason == "" and _errors(kept.T, T_true)[0] < 0.1
    # LGR 8 deg away and every learned match agrees with it: ICP's pose keeps few of them -> vetoed
    T_far = _transform([0.0, 0.0, 8.0], [0.05, 0.0, 0.0]) @ T_true
    far = _apply(np.linalg.inv(T_far), ref[pick])
    slid = refine_with_icp(ref, src, T_far, ref[pick], far, settings)
    assert _errors(slid.T_icp, T_true)[0] < 0.1
    assert not slid.accepted and "learned support fell" in slid.reason and slid.support_icp < 150
    np.testing.assert_array_equal(slid.T, T_far)
    # a bound on the move: a limit of 1 deg vetoes the 1.5 deg correction
    tight = dataclasses.replace(settings, max_rotation_deg=1.0)
    moved = refine_with_icp(ref, src, T_init, corr_ref, corr_src, tight)
    assert not moved.accepted and "moved" in moved.reason


def test_inlier_mask_matches_a_direct_residual(kitchen_cloud):
    T = _transform([5.0, 1.0, -3.0], [0.2, 0.1, 0.0])
    src = kitchen_cloud[:500]
    ref = _apply(T, src) + np.random.default_rng(2).normal(0, 0.05, src.shape)
    expected = np.linalg.norm(_apply(T, src) - ref, axis=1) < 0.08
    np.testing.assert_array_equal(inlier_mask(T, ref, src, 0.08), expected)


@pytest.mark.parametrize(
    "kwargs, needle",
    [
        ({"distances_m": (), "verify_radius_m": 0.05}, "ICP distances"),
        ({"distances_m": (0.1, -1.0), "verify_radius_m": 0.05}, "ICP distances"),
        ({"distances_m": (0.1,), "verify_radius_m": float("nan")}, "ICP verify radius"),
        ({"distances_m": (0.1,), "verify_radius_m": 0.05, "iterations": 0}, "ICP iterations"),
    ],
)
def test_bad_settings_are_clear_errors(kwargs, needle):
    with pytest.raises(InputError, match=needle):
        IcpSettings(**kwargs)


def test_bad_clouds_and_modes_are_clear_errors():
    with pytest.raises(InputError, match="refine: expected one of icp, off, got .fast."):
        parse_mode("refine", "fast")
    with pytest.raises(InputError, match=r"ICP src_cloud: expected an \(N >= 3, 3\) array"):
        refine_with_icp(np.zeros((10, 3)), np.zeros((2, 3)), np.eye(4), np.zeros((3, 3)), np.zeros((3, 3)), SETTINGS)


def test_registrar_refine_modes_on_a_real_pair(tiny_bundle):
    """'none' returns the LGR pose untouched; 'icp' keeps either pose, consistently with its record."""
    from dinoreg_edge.runtime.pipeline import Registrar

    bundle, _ = tiny_bundle
    scan = require(REDKITCHEN)
    rc, rd, K, pose_r = load_rgbd(scan, 0)
    sc, sd, _, _ = load_rgbd(scan, 10)
    results = {}
    for mode in ("off", "icp"):
        # one model scale for both (with refine off, auto keeps scale 1; with ICP it may coarsen)
        reg = Registrar(bundle, threads=2, refine=mode, model_scale=1.0)
        results[mode] = reg.register_rgbd(rc, rd, sc, sd, K)
        assert reg.spec.positive_radius == pytest.approx(0.05)
    none, icp = results["off"], results["icp"]
    if not none.ok:
        pytest.skip(f"the random-weight tiny bundle did not register this pair ({none.reason})")
    assert none.refinement is None and "icp" not in none.timings_ms
    np.testing.assert_array_equal(none.T, none.T_lgr)
    # same LGR either way, to rounding: with the ICP on, the model's cloud is voxelised from the dense
    # cloud's barycentres (runtime/preprocess.py), the same barycentres to ~1e-7 m. A difference that
    # small can still move a correspondence across the confidence threshold, which moves LGR's
    # weighted fit by ~1e-4 (0.1 mm, 0.005 deg); a different pose would be centimetres / degrees off.
    np.testing.assert_allclose(icp.T_lgr, none.T_lgr, atol=5e-4)
    rec = icp.refinement
    assert rec is not None and rec["method"] == "icp" and icp.timings_ms["icp"] > 0
    if rec["accepted"]:  # the runtime's rule: at least half of LGR's learned support, a bounded move
        assert rec["support_icp"] >= 0.5 * rec["support_initial"] and rec["reason"] == ""
    else:
        assert rec["reason"]
        np.testing.assert_array_equal(icp.T, icp.T_lgr)
    assert icp.inliers == int(inlier_mask(icp.T, icp.ref_points, icp.src_points, 0.1).sum())
    assert icp.to_json()["refinement"] == rec
    # a reference frame (a stream's keyframe) builds its ICP target once and reuses it
    reg = Registrar(bundle, threads=2, refine="icp")
    ref, src = reg.prepare_rgbd(rc, rd, K), reg.prepare_rgbd(sc, sd, K)
    first = reg.register(ref, src)
    target = ref.icp_target
    assert target is not None and src.icp_target is None
    again = reg.register(ref, src)
    assert ref.icp_target is target
    np.testing.assert_array_equal(again.T, first.T)
    with pytest.raises(InputError, match="refine: expected one of icp, off"):
        Registrar(bundle, refine="ransac")


def test_point_to_plane_icp_agrees_with_open3d_on_real_frames():
    """Two real depth frames 20 apart, from 5 deg / 5 cm off the ground truth: same pose as Open3D's ICP."""
    o3d = pytest.importorskip("open3d")
    from dinoreg_edge.runtime.icp import estimate_normals, point_to_plane_icp

    scan = require(REDKITCHEN)
    clouds, poses = [], []
    for i in (0, 20):
        _, depth, K, pose = load_rgbd(scan, i)
        clouds.append(voxel_subsample(depth_to_points(depth, K), 0.05).astype(np.float64))
        poses.append(pose)
    ref, src = clouds
    T_gt = np.linalg.inv(poses[0]) @ poses[1]
    # the pose files' rotations are orthonormal to ~6e-6 only, which alone reads as ~0.2 deg of RRE near 0
    T_gt[:3, :3] = Rotation.from_matrix(T_gt[:3, :3]).as_matrix()
    T0 = _transform([3.0, -3.0, 2.0], [0.03, -0.03, 0.02]) @ T_gt
    reg = o3d.pipelines.registration
    pr = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(ref))
    ps = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(src))
    pr.estimate_normals(o3d.geometry.KDTreeSearchParamHybrid(radius=0.1, max_nn=30))
    ours_normals = estimate_normals(ref, 0.1)
    theirs_normals = np.asarray(pr.normals)
    has = np.any(ours_normals != 0, axis=1)
    assert has.mean() > 0.95
    assert np.median(np.abs(np.einsum("ij,ij->i", ours_normals[has], theirs_normals[has]))) > 0.999
    for dist in (0.1, 0.05):
        theirs = reg.registration_icp(
            ps, pr, dist, T0, reg.TransformationEstimationPointToPlane(), reg.ICPConvergenceCriteria(max_iteration=30)
        )
        ours, fitness, rmse = point_to_plane_icp(ref, src, T0, dist, 30, ours_normals)
        rre, rte = _errors(ours, np.asarray(theirs.transformation))
        assert rre < 0.01 and rte < 0.001, (dist, rre, rte)
        assert fitness == pytest.approx(theirs.fitness, abs=0.01)
        assert rmse == pytest.approx(theirs.inlier_rmse, rel=0.05)
        assert _errors(ours, T0)[0] > 1.0  # it did move


def test_icp_from_ground_truth_bench_stays_put_on_identical_frames(tmp_path, capsys):
    """A frame against itself (T = I): ICP started at the truth must not move; the JSON and table say so."""
    import json

    from dinoreg_edge.bench import icp_from_ground_truth

    scan = require(REDKITCHEN)
    side = {"color": "frame-000000.color.jpg", "depth": "frame-000000.depth.png"}
    doc = {
        "K": np.loadtxt(scan / "camera-intrinsics.txt").tolist(),
        "depth_scale": 1000.0,
        "pairs": [
            {
                "ref": side,
                "src": side,
                "T": np.eye(4).tolist(),
                "overlap": 1.0,
                "scene": "redkitchen",
                "ref_index": 0,
                "src_index": 0,
            }
        ],
    }
    pairs = tmp_path / "pairs.json"
    pairs.write_text(json.dumps(doc))
    icp_from_ground_truth.icp_from_ground_truth(pairs, root=scan, threads=1, json_out=tmp_path / "o.json")
    out = capsys.readouterr().out.splitlines()
    result = json.loads(out[0])
    assert result == json.loads((tmp_path / "o.json").read_text())
    (pair,) = result["pairs"]
    assert pair["RRE_deg"] < 1e-3 and pair["RTE_m"] < 1e-5 and pair["fitness"] == 1.0
    assert result["bins"]["unbinned"]["n"] == 1 and "ICP-vs-GT RRE median (deg)" in out[1]


def test_small_kdtree_queries_run_on_one_thread():
    from dinoreg_edge.core.threads import kdtree_workers

    assert kdtree_workers(3000, 1, 2) == 1  # an ICP round's source points
    assert kdtree_workers(10186, 34, 2) == 2  # the pyramid's first stage
    assert kdtree_workers(10186, 34, 1) == 1
