"""The acceptance rule and its free-space check (runtime/acceptance.py), and the calibration bench.

Item 4 of M8: closed-form cases for the free-space check, the rule's decisions and messages, the
rule on real frames (a frame against its mirror image and against another scene is refused, a true
pair is kept), a refused frame does not move a stream's trajectory, and the calibration's choice.
"""

from __future__ import annotations

import numpy as np
import pytest
from realdata import DATA, REDKITCHEN, load_rgbd, require

from dinoreg_edge.data.locations import MODELS_DIR
from dinoreg_edge.errors import ConfigError
from dinoreg_edge.runtime.acceptance import AcceptanceRule, ViewRule, free_space_violation
from dinoreg_edge.runtime.settings import AcceptanceMode, parse_mode
from dinoreg_edge.runtime.view_check import ViewAgreement

RULE = AcceptanceRule(min_inliers=3, min_inlier_ratio=0.39, min_verified_ratio=0.19, max_free_space=0.09)


def _wall(n: int = 4000, z: float = 2.0, seed: int = 0) -> np.ndarray:
    rng = np.random.default_rng(seed)
    return np.stack([rng.uniform(-1, 1, n), rng.uniform(-1, 1, n), np.full(n, z)], axis=1)


def test_free_space_closed_form() -> None:
    """A wall 2 m ahead: the same wall fits (0); moved 0.5 m towards the sensor it is all in free space (1);
    moved 0.5 m away it is hidden behind the seen wall from one side, and the other side sees the
    seen wall in front of it: free space again (1); sideways beyond the field of view nothing is seen (0)."""
    wall = _wall()
    T = np.eye(4)
    assert free_space_violation(wall, wall, T) == 0.0
    T[2, 3] = -0.5
    assert free_space_violation(wall, wall, T) == 1.0
    T[2, 3] = 0.5
    assert free_space_violation(wall, wall, T) == 1.0
    T = np.eye(4)
    T[0, 3] = 50.0
    assert free_space_violation(wall, wall, T) == 0.0


def test_rule_decisions_and_reasons() -> None:
    assert RULE.rejection(400, 1000) is None  # ratio 0.4 >= 0.39
    assert "fewer than the 3" in RULE.rejection(2, 10)
    assert "below 0.39" in RULE.rejection(100, 1000)  # 0.1 < 0.19: no verification
    assert RULE.rejection(200, 1000, lambda: 0.05) is None  # 0.2, verified
    reason = RULE.rejection(200, 1000, lambda: 0.5)
    assert "50.0% of the points land in space the other view saw empty" in reason
    calls = []
    RULE.rejection(500, 1000, lambda: calls.append(1) or 0.0)
    assert not calls, "the free-space check runs only when the ratio alone does not decide"
    with pytest.raises(ConfigError, match="min_inliers"):
        AcceptanceRule(min_inliers=1, min_inlier_ratio=0.3)
    with pytest.raises(ConfigError, match="min_verified_ratio"):
        AcceptanceRule(min_inliers=3, min_inlier_ratio=0.3, min_verified_ratio=0.5)


def test_view_rule_decisions_and_reasons() -> None:
    view = ViewRule(
        min_inlier_ratio=0.15,
        max_free_space=0.07,
        min_consistent=0.16,
        min_correlation=0.6,
        min_detail_correlation=-1.0,
    )
    rule = AcceptanceRule(3, 0.37, 0.15, 0.05, view=view)
    right = ViewAgreement(free_space=0.02, consistent=0.4, correlation=0.9, detail_correlation=0.5)
    assert rule.rejection(200, 1000, view=lambda: right) is None  # 0.2 >= 0.15, views agree
    # a high inlier ratio no longer accepts on its own when the views say otherwise
    mirror = ViewAgreement(free_space=0.01, consistent=0.5, correlation=0.2, detail_correlation=0.1)
    reason = rule.rejection(500, 1000, view=lambda: mirror)
    assert reason.startswith("not accepted: the images disagree where the surfaces meet (intensity correlation 0.20")
    elsewhere = ViewAgreement(free_space=0.6, consistent=0.01, correlation=0.1, detail_correlation=0.0)
    reason = rule.rejection(100, 1000, view=lambda: elsewhere)
    for part in (
        "inlier ratio 0.100",
        "60.0% of the pixels land in space the other camera saw empty",
        "only 1.0% of the pixels land on the other view's surface",
        "intensity correlation 0.10",
    ):
        assert part in reason
    # without a view (a LiDAR frame) the sparse thresholds decide
    assert rule.rejection(400, 1000, lambda: 1.0, lambda: None) is None
    assert "below 0.37" in rule.rejection(100, 1000, lambda: 0.0, lambda: None)
    assert AcceptanceRule.from_json(rule.to_json()) == rule
    assert parse_mode("acceptance", "off") is AcceptanceMode.OFF and parse_mode("acceptance", "bundle") == "bundle"
    with pytest.raises(ConfigError, match="acceptance: expected one of bundle, view-rule, off, got .on."):
        parse_mode("acceptance", "on")
    assert parse_mode("acceptance", "View-Rule") is AcceptanceMode.VIEW_RULE


def test_the_view_rule_mode_keeps_the_bundles_thresholds_and_drops_its_verifier() -> None:
    from dinoreg_edge.runtime.pipeline import Registrar

    bundle = MODELS_DIR / "default-int8"
    full = Registrar(bundle, threads=1).acceptance
    if full is None or full.verifier is None:
        pytest.skip("models/default-int8 has no calibrated verifier (dinoreg-edge bench verifier --write-bundle)")
    thresholds = Registrar(bundle, threads=1, acceptance="view-rule").acceptance
    assert thresholds.verifier is None and thresholds.view == full.view
    assert (thresholds.min_inliers, thresholds.min_inlier_ratio) == (full.min_inliers, full.min_inlier_ratio)
    assert Registrar(bundle, threads=1, acceptance="off").acceptance is None


def test_calibration_of_the_view_rule() -> None:
    """On rows whose views separate them, the chosen view rule accepts every right pair and no other."""
    from dinoreg_edge.bench.acceptance import choose_rule, rates

    def row(kind, ratio, free, consistent, corr, correct=True):
        return {
            "kind": kind,
            "status": "ok",
            "inliers": int(ratio * 1000),
            "correspondences": 1000,
            "inlier_ratio": ratio,
            "free_space": 0.0,
            "correct": correct,
            "view": {"free_space": free, "consistent": consistent, "correlation": corr, "detail_correlation": 0.0},
        }

    rows = [
        row("true", 0.5, 0.01, 0.5, 0.95),
        row("true", 0.2, 0.05, 0.3, 0.8),
        row("true", 0.18, 0.03, 0.25, 0.7),
        row("mirror", 0.4, 0.01, 0.5, 0.3),
        row("different_scenes", 0.1, 0.5, 0.01, 0.1),
        row("different_shelf_bins", 0.2, 0.2, 0.2, 0.6),
        row("true", 0.3, 0.4, 0.1, 0.2, correct=False),
    ]
    rule = choose_rule(rows)
    r = rates(rows, rule)
    assert r["false_accepts"] == 0 and r["wrong_accepts"] == 0 and r["false_rejects"] == 0
    v = rule.view
    assert 0.3 < v.min_correlation <= 0.7 and 0.05 <= v.max_free_space < 0.2 and v.min_inlier_ratio <= 0.18


@pytest.fixture(scope="module")
def registrar():
    """The default bundle with its own calibrated rule (the default of Registrar, register and run)."""
    from dinoreg_edge.runtime.pipeline import Registrar

    registrar = Registrar(MODELS_DIR / "default-int8", threads=2)
    assert registrar.acceptance is not None and registrar.acceptance.view is not None, (
        "models/default-int8/manifest.json has no calibrated acceptance rule"
    )
    return registrar


def _mirror(color: np.ndarray, depth: np.ndarray, K: np.ndarray):
    K = K.copy()
    K[0, 2] = color.shape[1] - 1 - K[0, 2]
    return np.ascontiguousarray(color[:, ::-1]), np.ascontiguousarray(depth[:, ::-1]), K


def test_item4_unrelated_frames_come_back_failed_and_a_true_pair_ok(registrar) -> None:
    scan = require(REDKITCHEN)
    color, depth, K, pose = load_rgbd(scan, 0)
    color1, depth1, _, pose1 = load_rgbd(scan, 10)
    true = registrar.register(registrar.prepare_rgbd(color, depth, K), registrar.prepare_rgbd(color1, depth1, K))
    assert true.ok
    T_gt = np.linalg.solve(pose, pose1)
    assert np.linalg.norm(true.T[:3, 3] - T_gt[:3, 3]) < 0.05
    mirrored = registrar.register(
        registrar.prepare_rgbd(color, depth, K), registrar.prepare_rgbd(*_mirror(color, depth, K))
    )
    assert mirrored.status == "failed" and mirrored.reason.startswith("not accepted")
    assert np.array_equal(mirrored.T, np.eye(4)) and mirrored.T_lgr is not None  # the estimate kept for diagnosis
    from dinoreg_edge.runtime.pipeline import Registrar

    # the view is built only for a rule that reads it: not on the hot path of an unchecked registrar
    unchecked = Registrar(registrar.bundle, threads=2, acceptance="off")
    assert unchecked.prepare_rgbd(color, depth, K).view is None
    assert registrar.prepare_rgbd(color, depth, K).view is not None
    shelf = require(DATA / "apc-shelf" / "seq-A")
    c2, d2, K2, _ = load_rgbd(shelf, 0)
    other = registrar.register(registrar.prepare_rgbd(color, depth, K), registrar.prepare_rgbd(c2, d2, K2))
    assert other.status == "failed" and other.reason.startswith("not accepted")


@pytest.mark.parametrize("tracking", ["off", "icp"])
def test_item4_a_refused_frame_does_not_move_the_trajectory(registrar, tracking) -> None:
    from types import SimpleNamespace

    from dinoreg_edge.app.run_stats import RunStats
    from dinoreg_edge.app.stream_session import StreamSession
    from dinoreg_edge.calib.camera import Camera
    from dinoreg_edge.runtime.stream import KeyframePolicy, StreamRegistrar

    scan = require(REDKITCHEN)
    color, depth, K, _ = load_rgbd(scan, 0)
    camera = Camera(K=K, image_size=(color.shape[1], color.shape[0]))
    mc, md, _ = _mirror(color, depth, K)  # K's principal point is the centre here, so the camera stays valid
    frames = [
        SimpleNamespace(
            index=i, timestamp=float(i), is_rgbd=True, color=c, depth=d, camera=camera, points=None, T_cam_lidar=None
        )
        for i, (c, d) in enumerate([(color, depth), (mc, md)])
    ]
    # with tracking on, the mirror image is first tried as a tracked frame: tracking must refuse it
    # too, and the model's answer then goes through the same rule
    session = StreamSession(
        StreamRegistrar(registrar, KeyframePolicy(30, 0.05, 30), capacity=3, tracking=tracking), RunStats(), 1e9
    )
    poses = []
    records = [session.process(f, lambda ts, T: poses.append(T.copy())) for f in frames]
    assert [r["status"] for r in records] == ["keyframe", "failed"]
    assert "not accepted" in records[1]["reason"]
    assert records[1]["method"] == "model"
    assert ("tracking_refused" in records[1]) == (tracking == "icp")
    assert np.array_equal(poses[1], poses[0])  # held: the refused estimate did not move the trajectory


def test_calibration_picks_the_rule_with_no_false_accepts() -> None:
    from dinoreg_edge.bench.acceptance import choose_rule, rates

    def row(kind, ratio, free=0.0, correct=True):
        return {
            "kind": kind,
            "status": "ok",
            "inliers": int(ratio * 1000),
            "correspondences": 1000,
            "free_space": free,
            "correct": correct,
        }

    rows = [
        row("true", 0.6),
        row("true", 0.25, 0.02),
        row("true", 0.21, 0.3),
        row("mirror", 0.3, 0.2),
        row("different_scenes", 0.12, 0.0),
    ]
    rule = choose_rule(rows)
    r = rates(rows, rule)
    assert r["false_accepts"] == 0 and r["false_rejects"] == 1  # the 0.21 pair with 30 % free space is lost
    assert rule.min_inlier_ratio > 0.3 and 0.12 < rule.min_verified_ratio <= 0.25 and 0.02 <= rule.max_free_space < 0.2


def test_held_out_split_is_the_recipes_validation_split() -> None:
    """The acceptance bench's test frames are the frames the recipe never trains on."""
    from pathlib import Path

    from dinoreg_edge.bench import acceptance

    recipe = (Path(__file__).resolve().parents[1] / "scripts" / "splits.sh").read_text()  # the recipes' splits
    assert f'redkitchen" --frames {acceptance.KITCHEN_TEST_FROM}:500' in recipe
    assert f'redkitchen-train) SPLIT=("$DATA/redkitchen" --frames 0:{acceptance.KITCHEN_TEST_FROM} ' in recipe
    assert f'tum-fr1-xyz" --frames {acceptance.DESK_TEST_FROM}: ' in recipe
    assert f'tum-fr1-xyz" --frames 0:{acceptance.DESK_TEST_FROM} ' in recipe
    shelves = ",".join(acceptance.SHELF_TEST_SEQUENCES)
    assert f"--exclude-scenes {shelves} " in recipe and f"--scenes {shelves} " in recipe
