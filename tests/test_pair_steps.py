"""The pair core as named steps (runtime/pipeline.py, frames.py, frame_preparer.py, stage_timer.py,
result.py): the stage timer, explicit frame states, preparation by input kind, and the failed-``T``
contract (a failed result's ``T`` is the identity; the estimate it did not return is kept in ``T_lgr``)."""

from __future__ import annotations

import dataclasses
import time
from pathlib import Path

import numpy as np
import pytest
from realdata import REDKITCHEN, load_rgbd, require

from dinoreg_edge.data.locations import MODELS_DIR
from dinoreg_edge.errors import InputError
from dinoreg_edge.runtime import pipeline
from dinoreg_edge.runtime.frames import CloudInput, RgbdInput
from dinoreg_edge.runtime.pipeline import Registrar
from dinoreg_edge.runtime.stage_timer import StageTimer, pair_timings

BUNDLE = MODELS_DIR / "default-int8"


def test_stage_timer_accumulates_and_reports_what_ran_since_a_mark():
    timer = StageTimer()
    with timer.stage("a"):
        time.sleep(0.002)
    mark = timer.mark()
    with timer.stage("b"):
        time.sleep(0.001)
    timer.add("a", 5.0)
    with pytest.raises(RuntimeError), timer.stage("c"):  # a stage that raised still spent its time
        raise RuntimeError("boom")
    assert list(timer.ms) == ["a", "b", "c"] and timer.ms["a"] >= 7.0 and timer.ms["b"] >= 1.0
    assert set(timer.since(mark)) == {"b", "a", "c"} and timer.since(mark)["a"] == 5.0
    assert timer.since(timer.mark()) == {}
    flat = pair_timings({"fusion": 1.0}, {"geometry": 2.0}, {"geometry": 3.0})
    assert flat == {"ref_geometry": 2.0, "src_geometry": 3.0, "fusion": 1.0}


@pytest.fixture(scope="module")
def registrar() -> Registrar:
    """The learned path alone (fallback off): the contracts below are the learned steps'."""
    return Registrar(require(BUNDLE), threads=2, fallback="off")


@pytest.fixture(scope="module")
def kitchen():
    require(REDKITCHEN)
    c0, d0, K, _ = load_rgbd(REDKITCHEN, 0)
    c1, d1, _, _ = load_rgbd(REDKITCHEN, 20)
    return c0, d0, c1, d1, K


def test_a_lazy_frame_says_what_it_lacks_and_a_completed_one_has_its_stages(registrar, kitchen):
    c0, d0, _, _, K = kitchen
    frame = registrar.prepare(RgbdInput(c0, d0, K), lazy=True)
    assert frame.model is None and not frame.complete and frame.icp_cloud is not None
    assert frame.can_prepare_again and set(frame.timings_ms) >= {"dense_cloud", "model_scale"}
    with pytest.raises(InputError, match="lazily prepared frame has no model stages"):
        _ = frame.geometry
    registrar.complete(frame)
    assert frame.complete and frame.scale == frame.scale_limit == frame.model.scale
    assert {"geometry", "visual", "mapping"} <= set(frame.timings_ms)


def test_prepare_dispatches_on_the_input_kind(registrar, kitchen):
    c0, d0, _, _, K = kitchen
    rgbd = registrar.prepare(RgbdInput(c0, d0, K), scale=1.0)
    points = registrar.preparer.fixed_scale * rgbd.fine_points_m
    cloud = registrar.prepare(CloudInput(points, c0, K, d0.shape))
    same = registrar.prepare_cloud(points, c0, K, d0.shape)
    np.testing.assert_array_equal(cloud.geometry.superpoints, same.geometry.superpoints)
    assert not cloud.can_prepare_again and cloud.complete
    with pytest.raises(InputError, match="cannot prepare a dict: expected one of RgbdInput, CloudInput, LidarInput"):
        registrar.prepare({"depth": d0})


def test_a_failed_estimate_returns_the_identity_and_keeps_the_estimate(registrar, kitchen, monkeypatch):
    """LGR without enough inliers: 'failed' with LGR's message, ``T`` the identity, the estimate in ``T_lgr``."""
    real = pipeline.local_to_global_registration

    def unsuccessful(*args, **kwargs):
        return dataclasses.replace(real(*args, **kwargs), success=False, message="too few inliers (test)")

    # one model scale: at 'auto' a failed coarse try asks for scale 1, whose estimate is another one
    one_scale = Registrar(registrar.bundle, registrar.settings, model_scale=1.0)
    good = one_scale.register_rgbd(*kitchen)
    assert good.ok and not np.allclose(good.T, np.eye(4), atol=1e-3)
    monkeypatch.setattr(pipeline, "local_to_global_registration", unsuccessful)
    failed = one_scale.register_rgbd(*kitchen)
    assert failed.status == "failed" and failed.reason == "too few inliers (test)"
    np.testing.assert_array_equal(failed.T, np.eye(4))
    np.testing.assert_allclose(failed.T_lgr, good.T_lgr, atol=1e-9)  # the estimate, kept for diagnosis
    assert failed.refinement is None and failed.num_correspondences == good.num_correspondences
    assert failed.confidence == 0.0 and failed.inliers == int(failed.inlier_mask.sum()) > 0
    assert {"lgr", "fusion", "ref_geometry", "src_geometry"} <= set(failed.timings_ms)
    assert "icp" not in failed.timings_ms and "acceptance" not in failed.timings_ms


def test_a_refused_estimate_returns_the_identity_and_keeps_the_estimate(registrar, kitchen):
    """The acceptance rule's refusal: the same contract (its own test of the rule is test_acceptance)."""
    rule = registrar.acceptance
    view = None if rule.view is None else dataclasses.replace(rule.view, min_inlier_ratio=1.0)
    strict_rule = dataclasses.replace(
        rule, min_inlier_ratio=1.0, view=view, verifier=None
    )  # only a pair with every correspondence an inlier passes
    strict = Registrar(registrar.bundle, registrar.settings, acceptance_rule=strict_rule)
    refused = strict.register_rgbd(*kitchen)
    assert refused.status == "failed" and refused.reason.startswith("not accepted")
    np.testing.assert_array_equal(refused.T, np.eye(4))
    assert refused.T_lgr is not None and refused.refinement is not None and refused.inliers > 0


def test_the_classical_second_opinion_returns_a_verified_pose_when_the_learned_one_fails(
    registrar, kitchen, monkeypatch
):
    """runtime/classical.py: with the learned path failing (LGR made unsuccessful) and the rule off,
    the FPFH + RANSAC candidate, refined by ICP, is returned (method 'classical'), near the ground truth."""
    require(REDKITCHEN)
    _, _, _, p0 = load_rgbd(REDKITCHEN, 0)
    _, _, _, p1 = load_rgbd(REDKITCHEN, 20)
    T_gt = np.linalg.solve(p0, p1)
    real = pipeline.local_to_global_registration
    monkeypatch.setattr(
        pipeline,
        "local_to_global_registration",
        lambda *a, **k: dataclasses.replace(real(*a, **k), success=False, message="too few inliers (test)"),
    )
    unchecked = Registrar(registrar.bundle, registrar.settings, acceptance_rule=None, fallback="classical")
    result = unchecked.register_rgbd(*kitchen)
    assert result.ok and result.method == "classical" and result.to_json()["method"] == "classical"
    rre = np.degrees(np.arccos(np.clip((np.trace(result.T[:3, :3].T @ T_gt[:3, :3]) - 1) / 2, -1, 1)))
    assert rre < 3.0 and np.linalg.norm(result.T[:3, 3] - T_gt[:3, 3]) < 0.08, (rre, result.T, T_gt)
    learned, classical = result.candidates["learned"], result.candidates["classical"]
    assert learned == {"status": "failed", "reason": "too few inliers (test)"} and classical["status"] == "ok"
    assert classical["ransac_inliers"] >= 3 and {"classical", "classical_icp", "lgr"} <= set(result.timings_ms)
    assert result.T_lgr is not None  # the learned estimate, kept for diagnosis
    off = Registrar(registrar.bundle, registrar.settings, acceptance_rule=None).register_rgbd(*kitchen)
    assert off.status == "failed" and off.method == "learned" and off.candidates is None  # fallback off: as before


def test_the_classical_pose_of_another_place_is_refused(registrar, kitchen):
    """Two frames of different places: the learned answer is refused and so is the classical one (the
    dense view check judges it); the result names both verdicts and returns the identity."""
    shelf = require(REDKITCHEN.parent / "apc-shelf" / "seq-A")
    c2, d2, K2, _ = load_rgbd(shelf, 0)
    c0, d0, _, _, K = kitchen
    with_fallback = Registrar(registrar.bundle, registrar.settings, fallback="classical")
    ref = with_fallback.prepare_rgbd(c0, d0, K, lazy=True)
    src = with_fallback.prepare_rgbd(c2, d2, K2, lazy=True)
    result = with_fallback.register(ref, src)
    assert result.status == "failed" and result.method == "learned"
    np.testing.assert_array_equal(result.T, np.eye(4))
    assert result.candidates["classical"]["status"] == "failed" and result.candidates["classical"]["reason"]


def test_open3d_loads_only_on_the_classical_path():
    """A pair the learned path settles never imports Open3D (the edge process's memory)."""
    import subprocess
    import sys

    require(REDKITCHEN)
    probe = (
        "import sys\n"
        "from realdata import REDKITCHEN, load_rgbd\n"
        "from dinoreg_edge.data.locations import MODELS_DIR\n"
        "from dinoreg_edge.runtime.pipeline import Registrar\n"
        "c0, d0, K, _ = load_rgbd(REDKITCHEN, 0); c1, d1, _, _ = load_rgbd(REDKITCHEN, 20)\n"
        "r = Registrar(MODELS_DIR / 'default-int8', fallback='classical').register_rgbd(c0, d0, c1, d1, K)\n"
        "assert r.ok and r.method == 'learned', (r.status, r.reason)\n"
        "assert 'open3d' not in sys.modules\n"
    )
    tests = str(Path(__file__).resolve().parent)
    done = subprocess.run([sys.executable, "-c", probe], capture_output=True, text=True, timeout=300, cwd=tests)
    assert done.returncode == 0, done.stderr
