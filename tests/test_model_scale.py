"""The model scale (runtime.model_scale): the rule's counts in closed form, and registration at a
scale against the ground truth of real pairs."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
from realdata import REDKITCHEN, load_rgbd, require

from dinoreg_edge.core.transforms import relative_rotation_error_deg
from dinoreg_edge.core.voxel import occupied_voxels, voxel_subsample
from dinoreg_edge.data.locations import MODELS_DIR
from dinoreg_edge.errors import ConfigError, InputError
from dinoreg_edge.runtime.model_scale import (
    ModelScaleRule,
    pose_to_metres,
    pose_to_model_units,
    to_metres,
    to_model_units,
)
from dinoreg_edge.runtime.pipeline import Registrar

SUPERPOINT_VOXEL = 0.24  # the default model: 3 cm input voxel, 4 stages (3 cm x 2^3)


def _plane(side_m: float, spacing_m: float = 0.01) -> np.ndarray:
    """A square of ``side_m`` in the plane z = 1.005 m, sampled every ``spacing_m``, corner at the origin."""
    g = (np.arange(int(round(side_m / spacing_m))) + 0.5) * spacing_m
    x, y = np.meshgrid(g, g)
    return np.stack([x.ravel(), y.ravel(), np.full(x.size, 1.005)], axis=1).astype(np.float32)


def test_parse_accepts_auto_and_numbers_and_names_bad_values():
    assert ModelScaleRule.parse("auto").fixed is None and ModelScaleRule.parse(" AUTO ").label == "auto"
    assert ModelScaleRule.parse(1.5).fixed == 1.5 and ModelScaleRule.parse("2").label == "2"
    rule = ModelScaleRule(min_superpoints=10)
    assert ModelScaleRule.parse(rule) is rule
    for bad in ("coarse", 0.5, 0, -1, float("nan"), float("inf"), True, None):
        with pytest.raises(ConfigError, match="model_scale"):
            ModelScaleRule.parse(bad)


def test_occupied_voxels_counts_the_cells_of_a_plane_in_closed_form():
    plane = _plane(2.4)
    # cells of V metres over [0, 2.4) x [0, 2.4), one layer in z: ceil(2.4 / V)^2
    for voxel, cells in ((0.24, 10), (0.36, 7), (0.48, 5), (0.1, 24)):
        assert occupied_voxels(plane, voxel) == cells**2
    # nested grids: the barycentres of a finer grid occupy the same coarse cells as the points
    assert occupied_voxels(voxel_subsample(plane, 0.015), 0.36) == occupied_voxels(plane, 0.36)


@pytest.mark.parametrize("side, expected", [(1.2, 1.0), (2.4, 1.0), (3.0, 1.5), (5.0, 2.0)])
def test_auto_picks_the_coarsest_step_that_keeps_enough_superpoints(side, expected):
    # superpoints at scale s: ceil(side / (0.24 s))^2. 2.4 m: 100 at 1, 49 at 1.5 -> 1;
    # 3 m: 169, 81, 49 -> 1.5; 5 m: 441, 196, 121 -> 2 (the coarsest step); 1.2 m: 25 -> 1
    rule = ModelScaleRule()
    assert rule.min_superpoints == 60
    assert rule.frame_limit(_plane(side), SUPERPOINT_VOXEL) == expected
    assert ModelScaleRule(fixed=1.5).frame_limit(_plane(side), SUPERPOINT_VOXEL) == 1.5
    assert ModelScaleRule.for_pair([expected, 1.5, 2.0]) == min(expected, 1.5)


def test_unit_conversions_are_inverse_and_keep_rotations():
    rng = np.random.default_rng(0)
    points = rng.normal(size=(50, 3)).astype(np.float32)
    np.testing.assert_allclose(to_metres(to_model_units(points, 1.5), 1.5), points, rtol=1e-6)
    assert to_model_units(points, 1.0) is points
    T = np.eye(4)
    T[:3, :3] = np.linalg.qr(rng.normal(size=(3, 3)))[0]
    T[:3, 3] = [0.3, -0.2, 1.0]
    model = pose_to_model_units(T, 2.0)
    np.testing.assert_allclose(model[:3, :3], T[:3, :3])
    np.testing.assert_allclose(model[:3, 3], T[:3, 3] / 2.0)
    np.testing.assert_allclose(pose_to_metres(model, 2.0), T)
    # the same motion: moving points in model units, then converting, equals moving them in metres
    moved = (model[:3, :3] @ to_model_units(points, 2.0).T).T + model[:3, 3]
    np.testing.assert_allclose(to_metres(moved.astype(np.float32), 2.0), (T[:3, :3] @ points.T).T + T[:3, 3], atol=1e-5)


@pytest.fixture(scope="module")
def kitchen_pair():
    require(REDKITCHEN)
    c0, d0, K, p0 = load_rgbd(REDKITCHEN, 0)
    c1, d1, _, p1 = load_rgbd(REDKITCHEN, 20)
    return c0, d0, c1, d1, K, np.linalg.solve(p0, p1)  # src (frame 20) -> ref (frame 0)


def _errors(T: np.ndarray, T_gt: np.ndarray) -> tuple[float, float]:
    return float(relative_rotation_error_deg(T[:3, :3], T_gt[:3, :3])), float(np.linalg.norm(T[:3, 3] - T_gt[:3, 3]))


def test_auto_scale_registers_a_room_scale_pair_in_metres(kitchen_pair):
    c0, d0, c1, d1, K, T_gt = kitchen_pair
    auto = Registrar(MODELS_DIR / "default-int8", threads=2)
    ref, src = auto.prepare_rgbd_pair(c0, d0, c1, d1, K)
    # a kitchen frame holds ~200 superpoints at scale 1: auto coarsens it (fewer points for the network)
    assert ref.scale == src.scale == auto.pair_scale(ref, src) > 1.0
    one = Registrar(auto.bundle, threads=2, model_scale=1.0)
    ref1, src1 = one.prepare_rgbd_pair(c0, d0, c1, d1, K)
    assert ref.geometry.num_superpoints < 0.7 * ref1.geometry.num_superpoints
    result = auto.register(ref, src)
    assert result.ok and result.model_scale == ref.scale
    rre, rte = _errors(result.T, T_gt)
    assert rre < 5.0 and rte < 0.1, (rre, rte)
    # correspondences in metres: the inliers agree with the ground truth at the acceptance radius
    moved = (T_gt[:3, :3] @ result.src_points.T).T + T_gt[:3, 3]
    assert np.mean(np.linalg.norm(moved - result.ref_points, axis=1) < 0.1) > 0.3
    assert result.to_json()["model_scale"] == ref.scale
    # the frame's geometry is in the model's units; fine_points_m is what metric consumers read
    np.testing.assert_allclose(ref.fine_points_m, ref.geometry.fine_points * ref.scale, rtol=1e-6)
    np.testing.assert_allclose(ref1.fine_points_m, ref1.geometry.fine_points)


def test_a_pair_registers_at_the_finer_frames_scale_and_frames_are_prepared_again(kitchen_pair):
    c0, d0, c1, d1, K, T_gt = kitchen_pair
    reg = Registrar(MODELS_DIR / "default-int8", threads=2)
    ref = reg.prepare_rgbd(c0, d0, K, scale=2.0)  # prepared coarser than the pair will be
    src = reg.prepare_rgbd(c1, d1, K)
    assert ref.scale == 2.0 and src.scale == src.scale_limit
    result = reg.register(ref, src)
    assert result.model_scale == min(ref.scale_limit, src.scale_limit) == ref.scale == src.scale
    rre, rte = _errors(result.T, T_gt)
    assert result.ok and rre < 5.0 and rte < 0.1, (rre, rte)
    # a ready-made cloud has no depth to choose from: scale 1 with auto, and the pair follows it
    cloud = reg.prepare_cloud(
        voxel_subsample(to_metres(ref.geometry.pyramid.points[0], ref.scale), 0.03), c0, K, d0.shape
    )
    assert cloud.scale == 1.0 and not cloud.can_prepare_again
    assert reg.register(cloud, src).model_scale == 1.0 and src.scale == 1.0
    with pytest.raises(InputError, match="ready-made cloud at model scale 1"):
        reg.complete(cloud, 1.5)


def test_second_opinion_only_for_an_automatic_coarse_estimate_icp_refused():
    auto = ModelScaleRule()
    assert auto.second_opinion_scale(1.5, icp_verified=False) == 1.0
    assert auto.second_opinion_scale(2.0, icp_verified=False) == 1.0
    assert auto.second_opinion_scale(2.0, icp_verified=True) is None  # ICP confirmed it
    assert auto.second_opinion_scale(2.0, icp_verified=None) is None  # ICP did not run: nothing to go on
    assert auto.second_opinion_scale(1.0, icp_verified=False) is None  # already the network's own unit
    assert ModelScaleRule(fixed=2.0).second_opinion_scale(2.0, icp_verified=False) is None  # the user's choice


def test_second_opinion_also_when_the_coarse_result_is_not_trusted():
    auto = ModelScaleRule()
    assert auto.second_opinion_scale(2.0, icp_verified=True, accepted=False) == 1.0  # the verifier refused it
    assert auto.second_opinion_scale(1.5, icp_verified=None, accepted=False) == 1.0  # a step failed
    assert auto.second_opinion_scale(1.0, icp_verified=True, accepted=False) is None  # nothing finer to ask
    assert ModelScaleRule(fixed=2.0).second_opinion_scale(2.0, icp_verified=True, accepted=False) is None


def test_a_trusted_first_answer_is_kept_when_the_second_opinion_is_refused(monkeypatch):
    """ICP refused the coarse estimate but the rule trusted it; the scale-1 try is refused: the pair
    returns the first answer (with both tries' pair stages), not the refusal."""
    from types import SimpleNamespace

    from dinoreg_edge.runtime.result import RegistrationResult

    reg = Registrar(MODELS_DIR / "default-int8", threads=1)
    ok = dataclasses.replace(
        RegistrationResult.failed("placeholder", model_scale=2.0, pair_ms={"fusion": 1.0}),
        status="ok",
        reason="",
        refinement={"accepted": False},
    )
    refused = RegistrationResult.failed("not accepted: the verifier gives p(right) 0.10", pair_ms={"fusion": 2.0})
    tries = iter([ok, refused])
    monkeypatch.setattr(reg, "register_at", lambda ref, src, scale: next(tries))
    monkeypatch.setattr(reg, "pair_scale", lambda ref, src: 2.0)
    monkeypatch.setattr(reg, "complete", lambda frame, scale: frame)
    frame = SimpleNamespace(can_prepare_again=True)
    result = reg._learned(frame, frame)
    assert result.ok and result.model_scale == 2.0 and result.pair_ms["fusion"] == 3.0
    assert result.first_model_scale == 2.0  # two tries ran: the timings and the result say so


def test_without_icp_auto_keeps_scale_1_and_a_fixed_scale_stays():
    big = _plane(5.0)  # 2 with ICP (test above)
    unverified = ModelScaleRule().unverified()
    assert unverified.label == "auto" and unverified.frame_limit(big, SUPERPOINT_VOXEL) == 1.0
    assert ModelScaleRule(fixed=2.0).unverified().frame_limit(big, SUPERPOINT_VOXEL) == 2.0
    lgr_only = Registrar(MODELS_DIR / "default-int8", threads=1, refine="off")
    assert lgr_only.model_scale == unverified
    assert Registrar(lgr_only.bundle, threads=1, refine="off", model_scale=1.5).model_scale.fixed == 1.5


def test_a_coarse_estimate_icp_refuses_is_registered_again_at_scale_1():
    # redkitchen 410 -> 490 (12 % overlap): at the automatic 1.5 LGR lands 10 deg off and ICP's pose
    # loses the learned support, so ICP refuses it; at scale 1 the pair registers (RMSE < 0.2 m)
    require(REDKITCHEN)
    from dinoreg_edge.core import metrics as M

    c0, d0, K, p0 = load_rgbd(REDKITCHEN, 410)
    c1, d1, _, p1 = load_rgbd(REDKITCHEN, 490)
    T_gt = np.linalg.solve(p0, p1)
    coarse = Registrar(MODELS_DIR / "default-int8", threads=2, acceptance="off", model_scale=1.5)
    first = coarse.register(*coarse.prepare_rgbd_pair(c0, d0, c1, d1, K))
    assert first.model_scale == 1.5 and first.refinement["accepted"] is False and first.first_model_scale is None
    auto = Registrar(coarse.bundle, threads=2, acceptance="off")
    ref, src = auto.prepare_rgbd_pair(c0, d0, c1, d1, K)
    assert auto.pair_scale(ref, src) == 1.5
    result = auto.register(ref, src)
    assert result.first_model_scale == 1.5 and result.model_scale == 1.0 == ref.scale == src.scale
    assert result.to_json()["first_model_scale"] == 1.5
    cloud = M.rmse_source_cloud(d1, K)
    assert M.registration_rmse(cloud, first.T, T_gt) > 0.2  # what the coarse scale alone returns
    assert M.registration_rmse(cloud, result.T, T_gt) < 0.2
