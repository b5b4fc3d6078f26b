"""Benchmark metrics (core.metrics) on constructed cases with closed-form answers."""

from __future__ import annotations

import math
from types import SimpleNamespace

import numpy as np
import pytest

from dinoreg_edge.core import metrics as M
from dinoreg_edge.errors import InputError


def rot(axis: str, deg: float) -> np.ndarray:
    c, s = math.cos(math.radians(deg)), math.sin(math.radians(deg))
    if axis == "z":
        return np.array([[c, -s, 0], [s, c, 0], [0, 0, 1.0]])
    if axis == "x":
        return np.array([[1.0, 0, 0], [0, c, -s], [0, s, c]])
    return np.array([[c, 0, s], [0, 1.0, 0], [-s, 0, c]])


def rigid(R: np.ndarray, t) -> np.ndarray:
    T = np.eye(4)
    T[:3, :3], T[:3, 3] = R, t
    return T


def apply(T, p):
    return p @ T[:3, :3].T + T[:3, 3]


T_GT = rigid(rot("x", 20) @ rot("z", -35), [0.3, -0.2, 1.1])


def test_perfect_estimate_and_correspondences():
    rng = np.random.default_rng(0)
    src = rng.uniform(-1, 1, (500, 3))
    ref = apply(T_GT, src)
    m = M.pair_metrics(T_GT, T_GT, src, (ref, src))
    assert m.IR == 1.0 and m.FMR is True and m.num_correspondences == 500
    assert m.RR and m.KITTI_RR
    assert m.RRE == pytest.approx(0.0, abs=1e-5) and m.RTE == pytest.approx(0.0, abs=1e-12)
    assert m.RMSE == pytest.approx(0.0, abs=1e-12)
    assert m.PIR is None


@pytest.mark.parametrize("deg", [1.0, 7.5, 30.0])
def test_known_rotation_error_and_rmse_closed_form(deg):
    # Source points on a circle of radius r in the plane z = 0.4 (source frame). An estimate that
    # is off by a rotation about the source z axis: T_est = T_gt @ Rz. Then RRE = deg, RTE = 0 and
    # every point moves by the chord 2 r sin(theta / 2), so the RMSE is exactly that chord.
    r = 1.3
    a = np.linspace(0, 2 * np.pi, 360, endpoint=False)
    src = np.stack([r * np.cos(a), r * np.sin(a), np.full_like(a, 0.4)], axis=1)
    T_est = T_GT @ rigid(rot("z", deg), [0, 0, 0])
    rre, rte = M.rotation_translation_error(T_est, T_GT)
    assert rre == pytest.approx(deg, abs=1e-6)
    assert rte == pytest.approx(0.0, abs=1e-12)
    assert M.registration_rmse(src, T_est, T_GT) == pytest.approx(2 * r * math.sin(math.radians(deg) / 2), rel=1e-9)


def test_translation_offset_and_rr_threshold():
    rng = np.random.default_rng(1)
    src = rng.uniform(-2, 2, (300, 3))
    for offset, registered in ((0.199, True), (0.2, False), (0.25, False)):
        T_est = T_GT.copy()
        T_est[:3, 3] += offset * np.array([0.6, 0.0, 0.8])  # unit direction
        m = M.pair_metrics(T_est, T_GT, src)
        assert m.RMSE == pytest.approx(offset, rel=1e-9)
        assert m.RTE == pytest.approx(offset, rel=1e-9)
        assert m.RR is registered
        assert m.IR is None and m.FMR is None  # no correspondences given


def test_rmse_is_root_mean_square_not_mean():
    # Two points, one moved by 0.3 m (a rotation about the other): RMS = 0.3 / sqrt(2), mean = 0.15.
    src = np.array([[0.0, 0, 0], [0.3 / (2 * math.sin(math.radians(45))), 0, 0]])
    T_est = rigid(rot("z", 90), [0, 0, 0])
    assert M.registration_rmse(src, T_est, np.eye(4)) == pytest.approx(0.3 / math.sqrt(2), rel=1e-9)


def test_inlier_ratio_known_fraction_and_radius_edge():
    rng = np.random.default_rng(2)
    src = rng.uniform(-1, 1, (20, 3))
    ref = apply(T_GT, src)
    wrong = ref.copy()
    wrong[:7] += np.array([0.5, 0, 0])
    assert M.inlier_ratio(wrong, src, T_GT) == pytest.approx(13 / 20)
    # residual just below / above 0.1 m (strict <, GeoTransformer's torch.lt)
    near = ref.copy()
    near[0] += np.array([0, 0.0999, 0])
    near[1] += np.array([0, 0, 0.1001])
    assert M.inlier_ratio(near, src, T_GT) == pytest.approx(19 / 20)
    assert M.inlier_ratio(np.zeros((0, 3)), np.zeros((0, 3)), T_GT) == 0.0


def test_fmr_threshold_edge():
    rng = np.random.default_rng(3)
    for n, expect in ((20, True), (21, False)):
        src = rng.uniform(-1, 1, (n, 3))
        ref = apply(T_GT, src) + np.array([1.0, 0, 0])  # all wrong ...
        ref[0] = apply(T_GT, src[:1])[0]  # ... but one
        m = M.pair_metrics(T_GT, T_GT, src, (ref, src))
        assert m.IR == pytest.approx(1 / n)
        assert m.FMR is expect, (n, m.IR)


@pytest.mark.parametrize("deg, t, expect", [(4.9, 1.9, True), (5.1, 0.0, False), (0.0, 2.1, False), (4.99, 1.99, True)])
def test_kitti_rr_thresholds(deg, t, expect):
    src = np.random.default_rng(4).uniform(-1, 1, (50, 3))
    T_est = rigid(rot("y", deg) @ T_GT[:3, :3], T_GT[:3, 3] + np.array([0, 0, t]))
    m = M.pair_metrics(T_est, T_GT, src)
    assert m.RRE == pytest.approx(deg, abs=1e-6) and m.RTE == pytest.approx(t, abs=1e-12)
    assert m.KITTI_RR is expect


# ------------------------------------------------------------------------------------------------- PIR


def _patch(center, n=8, spread=0.02, seed=0):
    rng = np.random.default_rng(seed)
    return np.asarray(center, float) + rng.uniform(-spread, spread, (n, 3))


def test_pir_constructed_case():
    # ref patches at x = 0, 1, 2; src patches: 0 and 1 coincide with ref 0 and 1 under T_gt, src 2 is
    # 3 m away from everything. Selected pairs (0,0), (1,1), (2,2), (0,1): two of four are GT -> 0.5.
    ref_nodes = np.array([[0.0, 0, 0], [1.0, 0, 0], [2.0, 0, 0]])
    ref_knn = np.stack([_patch(c, seed=i) for i, c in enumerate(ref_nodes)])
    T_inv = np.linalg.inv(T_GT)
    src_nodes_ref = np.array([[0.0, 0, 0], [1.0, 0, 0], [5.0, 0, 0]])
    src_knn_ref = np.stack([_patch(c, seed=10 + i) for i, c in enumerate(src_nodes_ref)])
    src_nodes = apply(T_inv, src_nodes_ref)
    src_knn = apply(T_inv, src_knn_ref.reshape(-1, 3)).reshape(src_knn_ref.shape)
    masks = np.ones((3, 8), bool)
    gt, ov = M.gt_patch_correspondences(ref_nodes, src_nodes, ref_knn, src_knn, masks, masks, T_GT)
    assert {tuple(x) for x in gt.tolist()} == {(0, 0), (1, 1)}
    assert np.all(ov > 0) and np.all(ov <= 1)
    sel = np.array([[0, 0], [1, 1], [2, 2], [0, 1]])
    assert M.patch_inlier_ratio(sel, gt) == 0.5
    assert M.patch_inlier_ratio(np.zeros((0, 2), np.int64), gt) is None

    # the same through FrameGeometry-like objects (superpoints, fine points, patch indices)
    def geom(nodes, knn):
        return SimpleNamespace(
            superpoints=nodes,
            fine_points=knn.reshape(-1, 3),
            node_knn_indices=np.arange(24).reshape(3, 8),
            node_knn_masks=masks,
        )

    assert M.patch_inlier_ratio_from_geometry(geom(ref_nodes, ref_knn), geom(src_nodes, src_knn), sel, T_GT) == 0.5


def test_gt_patch_correspondences_match_the_torch_targets():
    """Independent check against the model's (PyTorch) GeoTransformer target generator."""
    torch = pytest.importorskip("torch")
    from dinoreg_edge.model.targets import get_node_correspondences

    rng = np.random.default_rng(5)
    M_, N_, K = 30, 25, 12
    ref_nodes = rng.uniform(0, 1.0, (M_, 3))
    ref_knn = ref_nodes[:, None] + rng.normal(0, 0.04, (M_, K, 3))
    src_nodes_ref = ref_nodes[:N_] + rng.normal(0, 0.03, (N_, 3))
    src_knn_ref = src_nodes_ref[:, None] + rng.normal(0, 0.04, (N_, K, 3))
    T_inv = np.linalg.inv(T_GT)
    src_nodes = apply(T_inv, src_nodes_ref)
    src_knn = apply(T_inv, src_knn_ref.reshape(-1, 3)).reshape(N_, K, 3)
    rm = rng.random((M_, K)) > 0.2
    sm = rng.random((N_, K)) > 0.2
    rm[:, 0] = True
    sm[:, 0] = True
    got_idx, got_ov = M.gt_patch_correspondences(ref_nodes, src_nodes, ref_knn, src_knn, rm, sm, T_GT, 0.05)
    t = lambda a: torch.as_tensor(a, dtype=torch.float64)  # noqa: E731
    exp_idx, exp_ov = get_node_correspondences(
        t(ref_nodes),
        t(src_nodes),
        t(ref_knn),
        t(src_knn),
        t(T_GT),
        0.05,
        ref_knn_masks=torch.as_tensor(rm),
        src_knn_masks=torch.as_tensor(sm),
    )
    assert len(got_idx) > 20
    exp = {tuple(map(int, ij)): float(o) for ij, o in zip(exp_idx, exp_ov)}
    got = {tuple(map(int, ij)): float(o) for ij, o in zip(got_idx, got_ov)}
    assert set(got) == set(exp)
    assert max(abs(got[k] - exp[k]) for k in exp) <= 1e-9


# ------------------------------------------------------------------------------------------- summarize


def _pm(scene, rr, rre, ir, ms=10.0):
    return M.PairMetrics(
        name="p",
        scene=scene,
        overlap=0.5,
        bin="3DMatch",
        status="ok",
        PIR=None,
        IR=ir,
        FMR=None if ir is None else ir >= 0.05,
        num_correspondences=None,
        RMSE=0.1 if rr else 1.0,
        RR=rr,
        RRE=rre,
        RTE=rre / 10,
        KITTI_RR=rr,
        ms=ms,
    )


def test_summarize_scene_mean_and_pair_mean():
    rows = [_pm("a", True, 2.0, 0.5), _pm("a", False, 90.0, 0.01), _pm("a", True, 4.0, 0.2), _pm("b", True, 1.0, 0.3)]
    s = M.summarize(rows)
    assert s["pair_mean"]["n"] == 4
    assert s["pair_mean"]["RR"] == pytest.approx(3 / 4)
    assert s["per_scene"]["a"]["RR"] == pytest.approx(2 / 3)
    assert s["scene_mean"]["RR"] == pytest.approx((2 / 3 + 1) / 2)
    # RRE: mean over registered pairs only; medians over all pairs include the failure
    assert s["pair_mean"]["RRE"] == pytest.approx((2 + 4 + 1) / 3)
    assert s["per_scene"]["a"]["RRE"] == pytest.approx(3.0)
    assert s["scene_mean"]["RRE"] == pytest.approx((3.0 + 1.0) / 2)
    assert s["pair_mean"]["RRE_median_all"] == pytest.approx(3.0)
    assert s["pair_mean"]["FMR"] == pytest.approx(3 / 4)
    assert s["pair_mean"]["PIR"] is None
    none = M.summarize([_pm("a", False, 50.0, None)])
    assert none["scene_mean"]["RRE"] is None and none["scene_mean"]["IR"] is None
    with pytest.raises(InputError):
        M.summarize([])


def test_bad_inputs_are_clear():
    with pytest.raises(InputError, match="same shape"):
        M.inlier_ratio(np.zeros((3, 3)), np.zeros((4, 3)), T_GT)
    with pytest.raises(InputError, match=r"\(4, 4\)"):
        M.registration_rmse(np.zeros((3, 3)), np.eye(3), T_GT)
    with pytest.raises(InputError, match="NaN"):
        M.registration_rmse(np.full((3, 3), np.nan), T_GT, T_GT)


def test_rr_and_pass_are_the_one_pair_of_recall_definitions():
    """RR is RMSE < 0.2 m; pass is RRE < 2 deg and RTE < 0.05 m; pair_metrics and summarize carry both."""
    from scipy.spatial.transform import Rotation

    assert M.is_registered(0.199) and not M.is_registered(0.2)
    assert M.passes(1.99, 0.049) and not M.passes(2.0, 0.01) and not M.passes(0.5, 0.05)
    src = np.random.default_rng(0).uniform(-1, 1, (500, 3))
    T_est = np.eye(4)
    T_est[:3, :3] = Rotation.from_euler("z", 3.0, degrees=True).as_matrix()  # 3 deg off: registered, not passed
    rows = [M.pair_metrics(np.eye(4), np.eye(4), src, name="exact"), M.pair_metrics(T_est, np.eye(4), src, name="3deg")]
    assert [(r.RR, r.passed) for r in rows] == [(True, True), (True, False)]
    summary = M.summarize(rows, by_scene=False)["pair_mean"]
    assert summary["RR"] == 1.0 and summary["pass"] == 0.5
    assert "RMSE < 0.2 m" in M.RR_DEFINITION and "RRE < 2 deg" in M.PASS_DEFINITION


def test_a_failed_pair_is_never_registered_even_when_its_fallback_is_near_the_truth():
    """A refused estimate comes back as identity; for a small true motion identity is within the RR
    threshold, but a 'failed' answer is not a registration."""
    rng = np.random.default_rng(0)
    src = rng.uniform(-1, 1, (500, 3))
    T_small = np.eye(4)
    T_small[0, 3] = 0.01
    ok = M.pair_metrics(np.eye(4), T_small, src)
    refused = M.pair_metrics(np.eye(4), T_small, src, status="failed", reason="not accepted")
    assert ok.RR and ok.passed and ok.KITTI_RR
    assert not refused.RR and not refused.passed and not refused.KITTI_RR and refused.RMSE == ok.RMSE


def test_ok_wrong_counts_the_pairs_returned_ok_with_a_pose_that_does_not_register_them():
    rng = np.random.default_rng(0)
    src = rng.uniform(-1, 1, (500, 3))
    far = np.eye(4)
    far[0, 3] = 0.5  # RMSE 0.5 m: not registered
    rows = [
        M.pair_metrics(np.eye(4), np.eye(4), src, scene="a"),  # ok and right
        M.pair_metrics(far, np.eye(4), src, scene="a"),  # ok and wrong
        M.pair_metrics(np.eye(4), far, src, scene="b", status="failed", reason="not accepted"),  # refused
        M.pair_metrics(far, np.eye(4), src, scene="b"),  # ok and wrong
    ]
    summary = M.summarize(rows)
    assert summary["pair_mean"]["ok_wrong"] == 2 and summary["pair_mean"]["failed"] == 1
    assert summary["scene_mean"]["ok_wrong"] == 2  # a count, not averaged over scenes
    assert summary["per_scene"]["a"]["ok_wrong"] == 1 and summary["per_scene"]["b"]["ok_wrong"] == 1
