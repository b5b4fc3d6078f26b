"""The pose verifier (runtime/verifier.py) and its calibration (bench/verifier.py).

Closed forms: the logistic fit against the class frequencies it must reproduce, the probability
against sigmoid by hand, the evidence's inlier counts and dense fit on constructed clouds; the
manifest form and its errors; on real frames, the evidence of the ground truth against a pose
30 cm off, and a registrar with a verifier in its bundle returning its verdict.
"""

from __future__ import annotations

import dataclasses
import json
import shutil

import numpy as np
import pytest
from realdata import REDKITCHEN, load_rgbd, require
from scipy.spatial import cKDTree

from dinoreg_edge.bench.verifier import fit_logistic, fit_verifier, runtime_outcome
from dinoreg_edge.data.locations import MODELS_DIR
from dinoreg_edge.errors import ConfigError
from dinoreg_edge.runtime.verifier import FEATURE_SIGNS, FEATURES, PoseEvidence, PoseVerifier, pose_evidence
from dinoreg_edge.runtime.view_check import DepthView


def _evidence(**changes: float) -> PoseEvidence:
    base = dict(
        free_space=0.02,
        consistent=0.4,
        correlation=0.8,
        detail_correlation=0.5,
        inlier_ratio=0.3,
        inliers=40,
        inlier_confidence=0.5,
        dense_fit=0.5,
        dense_rmse=0.4,
        mirror_rigid=-0.8,
    )
    return PoseEvidence(**{**base, **changes})


def _verifier(threshold: float = 0.5, **weights: float) -> PoseVerifier:
    w = {k: weights.get(k, 0.0) for k in FEATURES}
    return PoseVerifier(w, dict.fromkeys(FEATURES, 0.0), dict.fromkeys(FEATURES, 1.0), 0.0, threshold)


def test_probability_is_the_logistic_of_the_weighted_features() -> None:
    v = PoseVerifier(
        {k: (2.0 if k == "log_free_space" else 0.0) for k in FEATURES},
        {k: (-3.0 if k == "log_free_space" else 0.0) for k in FEATURES},
        {k: (0.5 if k == "log_free_space" else 1.0) for k in FEATURES},
        bias=0.5,
        threshold=0.6,
    )
    e = _evidence(free_space=0.2)
    z = 0.5 + 2.0 * (np.log(0.2 + 0.01) + 3.0) / 0.5
    assert v.probability(e) == pytest.approx(1.0 / (1.0 + np.exp(-z)))
    assert v.rejection(e) is None
    low = _evidence(free_space=0.0)  # z = 0.5 + 4 (log 0.01 + 3) = -6.4 -> p = 0.0017
    reason = v.rejection(low)
    assert reason.startswith("not accepted: the verifier gives p(right) 0.00 (at least 0.60)")
    assert "log_free_space -4.61" in reason


def test_logistic_fit_reproduces_the_class_frequencies_of_a_binary_feature() -> None:
    """One binary feature, no penalty: the class-balanced MLE puts sigmoid(b) and sigmoid(w + b) at
    the weighted share of positives among x = 0 and x = 1 (closed form)."""
    x = np.r_[np.zeros(40), np.ones(60)]
    y = np.r_[np.ones(10), np.zeros(30), np.ones(45), np.zeros(15)]
    w, b = fit_logistic(x[:, None], y, penalty=0.0)
    pos, neg = y.sum(), len(y) - y.sum()

    def share(mask: np.ndarray) -> float:
        p, n = (y[mask] == 1).sum() / pos, (y[mask] == 0).sum() / neg
        return p / (p + n)

    sigmoid = lambda z: 1.0 / (1.0 + np.exp(-z))  # noqa: E731
    assert sigmoid(b) == pytest.approx(share(x == 0), abs=1e-4)
    assert sigmoid(w[0] + b) == pytest.approx(share(x == 1), abs=1e-4)


def _row(right: bool, **changes: float) -> dict:
    e = _evidence(**changes)
    return {**{k: getattr(e, k) for k in PoseEvidence.__dataclass_fields__}, "right": right}


def test_fitted_threshold_lets_through_at_most_the_allowed_share_of_wrong_poses() -> None:
    rng = np.random.default_rng(0)
    right = [_row(True, free_space=float(f)) for f in rng.uniform(0.0, 0.12, 200)]
    wrong = [_row(False, free_space=float(f)) for f in rng.uniform(0.08, 0.6, 200)]
    for allowed in (0.0, 0.05):
        v = fit_verifier(right + wrong, allowed)
        accepted = sum(
            v.rejection(PoseEvidence(**{k: r[k] for k in PoseEvidence.__dataclass_fields__})) is None for r in wrong
        )
        assert accepted <= allowed * len(wrong)
        assert v.weights["log_free_space"] < 0  # more free space, less likely right


def test_monotone_weights_keep_their_signs_where_a_free_fit_learns_a_shortcut() -> None:
    """Calibration rows in which the wrong poses happen to fit the surfaces tightly (as planted poses
    that ICP locked onto a wall do) teach a free fit that a tighter dense fit means a wrong pose; the
    monotone fit may not, and with it a pose whose evidence only gets worse never gains p(right)."""
    rng = np.random.default_rng(1)
    right = [
        _row(True, free_space=float(f), dense_fit=float(d))
        for f, d in zip(rng.uniform(0, 0.1, 150), rng.uniform(0.1, 0.5, 150))
    ]
    wrong = [
        _row(False, free_space=float(f), dense_fit=float(d))
        for f, d in zip(rng.uniform(0.05, 0.5, 150), rng.uniform(0.4, 0.9, 150))
    ]
    free = fit_verifier(right + wrong, 0.02, weights="free")
    mono = fit_verifier(right + wrong, 0.02, weights="monotone")
    assert free.weights["log_dense_fit"] < 0  # the shortcut
    for k in mono.features:
        assert FEATURE_SIGNS[k] * mono.weights[k] >= 0, k
    good = _evidence(free_space=0.02, dense_fit=0.3)
    worse = _evidence(free_space=0.02, dense_fit=0.03)  # the surfaces barely meet
    assert free.probability(worse) > free.probability(good)
    assert mono.probability(worse) <= mono.probability(good)
    # a refusal names what weighs against the pose, never a feature the fit gave no weight
    reason = mono.rejection(_evidence(free_space=0.4, dense_fit=0.03))
    named = [k for k in FEATURES if f" {k} " in reason]
    assert named and all(mono.weights[k] != 0.0 for k in named), reason
    with pytest.raises(ValueError, match="signs: expected 2 entries, got 1"):
        fit_logistic(np.zeros((4, 2)), np.r_[0.0, 1.0, 0.0, 1.0], signs=(1,))


def test_runtime_outcome_takes_the_first_accepted_candidate_in_the_runtimes_order() -> None:
    rows = [
        {"pose": "classical", "right": True},
        {"pose": "learned", "right": False},
        {"pose": "learned_s1", "right": True},
    ]
    assert runtime_outcome(rows, lambda r: r["pose"] != "learned") == "right"  # s1 before classical
    assert runtime_outcome(rows, lambda r: True) == "wrong"  # the learned pose was accepted, and is wrong
    assert runtime_outcome(rows, lambda r: False) == "refused"


def test_manifest_form_round_trips_and_bad_fields_are_named() -> None:
    v = _verifier(0.7, log_free_space=-1.5, log_dense_fit=2.0)
    assert PoseVerifier.from_json(json.loads(json.dumps(v.to_json()))) == v
    bad = v.to_json()
    bad["features"] = ["free_space", "consistent"]  # an older verifier
    with pytest.raises(ConfigError, match=r"acceptance.verifier.features: this runtime computes"):
        PoseVerifier.from_json(bad)
    bad = v.to_json()
    bad["weights"]["log_dense_fit"] = "high"
    with pytest.raises(ConfigError, match=r"verifier weights.log_dense_fit: expected a finite number, got 'high'"):
        PoseVerifier.from_json(bad)
    bad = v.to_json()
    bad["threshold"] = 1.5
    with pytest.raises(ConfigError, match=r"threshold: expected a probability in \(0, 1\), got 1.5"):
        PoseVerifier.from_json(bad)
    with pytest.raises(ConfigError, match="expected the fields"):
        PoseVerifier.from_json({"weights": {}})


def test_a_verifier_of_the_frames_alone_reads_no_correspondence_and_round_trips() -> None:
    """Fitted on FRAME_FEATURES, it stores only those, and a pose gets the same p whatever the learned
    correspondences say (a classical pose is not weighed by its agreement with the model)."""
    from dinoreg_edge.runtime.verifier import EVIDENCE_SETS, FRAME_FEATURES, MATCH_FEATURES

    assert EVIDENCE_SETS["frames"] == FRAME_FEATURES and not set(FRAME_FEATURES) & set(MATCH_FEATURES)
    rng = np.random.default_rng(1)
    right = [_row(True, free_space=float(f), inliers=0, inlier_ratio=0.0) for f in rng.uniform(0.0, 0.1, 100)]
    wrong = [_row(False, free_space=float(f), inliers=90, inlier_ratio=0.6) for f in rng.uniform(0.1, 0.5, 100)]
    v = fit_verifier(right + wrong, 0.02, features=FRAME_FEATURES)
    assert v.features == FRAME_FEATURES and v.to_json()["features"] == list(FRAME_FEATURES)
    assert PoseVerifier.from_json(json.loads(json.dumps(v.to_json()))) == v
    supported, unsupported = _evidence(inliers=200, inlier_ratio=0.9), _evidence(inliers=0, inlier_ratio=0.0)
    assert v.probability(supported) == v.probability(unsupported)
    full = fit_verifier(right + wrong, 0.02, features=EVIDENCE_SETS["frames+matches"], weights="free")
    assert full.features == FEATURES and full.weights["log_inliers"] < 0  # these rows teach the opposite
    monotone = fit_verifier(right + wrong, 0.02, features=EVIDENCE_SETS["frames+matches"], weights="monotone")
    assert monotone.weights["log_inliers"] == 0.0  # which a monotone fit may not learn
    bad = v.to_json()
    bad["features"] = list(FEATURES)  # names more than it has weights for
    with pytest.raises(ConfigError, match="acceptance.verifier.features: names .* but the weights are for"):
        PoseVerifier.from_json(bad)
    with pytest.raises(ConfigError, match="verifier mean: expected a number for each of log_free_space"):
        PoseVerifier({"log_free_space": 1.0}, {}, {"log_free_space": 1.0}, 0.0, 0.5)
    with pytest.raises(ConfigError, match="verifier weights: expected a number for some of"):
        PoseVerifier({}, {}, {}, 0.0, 0.5)


def test_evidence_counts_inliers_and_dense_fit_in_closed_form() -> None:
    """A flat textured wall 2 m ahead seen by one camera; under the identity every point meets itself,
    shifted 10 cm along the wall none of the dense points is within 2.5 cm of a point 5 cm apart ...
    so the dense fit falls, and of four correspondences the two with a 5 cm residual are inliers."""
    K = np.array([[500.0, 0, 160], [0, 500.0, 120], [0, 0, 1]])
    depth = np.full((240, 320), 2.0, np.float32)
    color = (np.random.default_rng(0).uniform(0, 255, (240, 320, 3))).astype(np.uint8)
    view = DepthView.from_rgbd(color, depth, K)
    cloud = view.points.astype(np.float64)
    tree = cKDTree(cloud)
    ref_pts = np.array([[0.0, 0, 2], [0.1, 0, 2], [0.2, 0, 2], [0.3, 0, 2]])
    src_pts = ref_pts + np.array([[0.05, 0, 0], [0.05, 0, 0], [0.5, 0, 0], [0.5, 0, 0]])
    scores = np.array([0.9, 0.7, 0.2, 0.2])
    e = pose_evidence(view, view, np.eye(4), (ref_pts, src_pts, scores), 0.1, tree, cloud)
    assert e.inliers == 2 and e.inlier_ratio == 0.5 and e.inlier_confidence == pytest.approx(0.8)
    assert e.dense_fit == 1.0 and e.dense_rmse == 0.0 and e.free_space == 0.0
    T = np.eye(4)
    T[2, 3] = -0.5  # the wall moved 0.5 m towards the camera: all in free space, no dense partner
    off = pose_evidence(view, view, T, None, 0.1, tree, cloud)
    assert off.dense_fit == 0.0 and off.free_space == 1.0 and off.inliers == 0 and off.inlier_ratio == 0.0
    assert off.mirror_rigid == 0.0  # no correspondences, no handedness


def test_evidence_reads_the_handedness_of_the_correspondences_whatever_the_pose() -> None:
    """Correspondences that a reflection explains (x mirrored) give mirror_rigid > 0 under any pose, and
    the same correspondences moved rigidly < 0; the verifier's weight on it is the handedness check."""
    from dinoreg_edge.runtime.mirror_check import mirror_support

    K = np.array([[500.0, 0, 160], [0, 500.0, 120], [0, 0, 1]])
    view = DepthView.from_rgbd(None, np.full((240, 320), 2.0, np.float32), K)
    cloud = view.points.astype(np.float64)
    rng = np.random.default_rng(3)
    src = rng.uniform(-1, 1, (400, 3)) + [0.0, 0.0, 2.5]
    scores = rng.uniform(0.1, 1.0, 400)
    mirrored = (src * [-1.0, 1.0, 1.0], src, scores)
    rigid = (src + [0.1, 0.0, 0.0], src, scores)
    T = np.eye(4)
    T[0, 3] = 0.3
    values = [
        pose_evidence(view, view, pose, mirrored, 0.05, cKDTree(cloud), cloud).mirror_rigid for pose in (np.eye(4), T)
    ]
    assert values[0] == values[1] == pytest.approx(mirror_support(*mirrored, 0.05).log_ratio) and values[0] > 1.0
    assert pose_evidence(view, view, T, rigid, 0.05, cKDTree(cloud), cloud).mirror_rigid < -1.0
    v = _verifier(0.5, log_mirror_rigid=-2.0)
    e = pose_evidence(view, view, np.eye(4), rigid, 0.05, cKDTree(cloud), cloud)
    assert v.probability(dataclasses.replace(e, mirror_rigid=1.0)) < v.probability(e)


def test_evidence_on_real_frames_separates_the_truth_from_a_shifted_pose() -> None:
    scan = require(REDKITCHEN)
    c0, d0, K, p0 = load_rgbd(scan, 0)
    c1, d1, _, p1 = load_rgbd(scan, 10)
    ref, src = DepthView.from_rgbd(c0, d0, K), DepthView.from_rgbd(c1, d1, K)
    tree = cKDTree(ref.points.astype(np.float64))
    T_gt = np.linalg.solve(p0, p1)
    shifted = T_gt.copy()
    shifted[:3, 3] += [0.3, 0.0, 0.0]
    right = pose_evidence(ref, src, T_gt, None, 0.1, tree, src.points)
    wrong = pose_evidence(ref, src, shifted, None, 0.1, tree, src.points)
    assert right.dense_fit > 2 * wrong.dense_fit and right.free_space < wrong.free_space
    assert right.consistent > wrong.consistent and right.correlation > 0.5


@pytest.fixture(scope="module")
def bundle_with_verifier(tmp_path_factory):
    """The default bundle with its own verifier (skips when the manifest has none)."""
    source = MODELS_DIR / "default-int8"
    manifest = json.loads((source / "manifest.json").read_text())
    if "verifier" not in (manifest.get("acceptance") or {}):
        pytest.skip("models/default-int8 has no calibrated verifier (dinoreg-edge bench verifier --write-bundle)")
    out = tmp_path_factory.mktemp("bundle") / "b"
    shutil.copytree(source, out)
    return out


def test_registrar_with_a_verifier_returns_its_verdict_and_refuses_a_mirror(bundle_with_verifier) -> None:
    from dinoreg_edge.runtime.pipeline import Registrar

    scan = require(REDKITCHEN)
    c0, d0, K, p0 = load_rgbd(scan, 0)
    c1, d1, _, p1 = load_rgbd(scan, 10)
    registrar = Registrar(bundle_with_verifier, threads=2, fallback="off")
    assert registrar.acceptance.verifier is not None
    ref = registrar.prepare_rgbd(c0, d0, K)
    result = registrar.register(ref, registrar.prepare_rgbd(c1, d1, K))
    assert result.ok and result.verification["p_right"] >= registrar.acceptance.verifier.threshold
    assert np.linalg.norm(result.T[:3, 3] - np.linalg.solve(p0, p1)[:3, 3]) < 0.05
    Km = K.copy()
    Km[0, 2] = c0.shape[1] - 1 - K[0, 2]
    mirror = registrar.prepare_rgbd(np.ascontiguousarray(c0[:, ::-1]), np.ascontiguousarray(d0[:, ::-1]), Km)
    refused = registrar.register(ref, mirror)
    assert refused.status == "failed" and "the verifier gives p(right)" in refused.reason
    assert refused.verification["p_right"] < registrar.acceptance.verifier.threshold


def test_storing_the_rule_keeps_the_verifier_and_a_verifier_needs_a_rule(tmp_path) -> None:
    from dinoreg_edge.bench.acceptance import write_rule
    from dinoreg_edge.bench.verifier import write_verifier
    from dinoreg_edge.errors import InputError
    from dinoreg_edge.runtime.acceptance import AcceptanceRule

    (tmp_path / "manifest.json").write_text(json.dumps({"format": "x"}))
    v = _verifier(0.7, log_free_space=-1.0)
    with pytest.raises(InputError, match="no acceptance rule to add the verifier to"):
        write_verifier(tmp_path, v, {}, "cmd")
    rates = {"calibration": {}, "test": {}}
    write_rule(tmp_path, AcceptanceRule(3, 0.3), rates, "first")
    write_verifier(tmp_path, v, {"right_refused": [1, 2]}, "cmd")
    write_rule(tmp_path, AcceptanceRule(4, 0.25), rates, "again")  # the rule calibrated again
    stored = json.loads((tmp_path / "manifest.json").read_text())["acceptance"]
    assert stored["min_inliers"] == 4 and stored["calibration"]["command"] == "again"
    assert PoseVerifier.from_json(stored["verifier"]) == v
    assert AcceptanceRule.from_json(stored).verifier == v


def test_a_bad_rows_file_is_one_line_naming_the_file_row_and_field(tmp_path) -> None:
    from dinoreg_edge.bench.verifier import read_rows
    from dinoreg_edge.errors import InputError

    bad = tmp_path / "rows.json"
    bad.write_text('{"a": 1}')
    with pytest.raises(InputError, match=r"rows.json: expected a list of rows"):
        read_rows(bad)
    bad.write_text('[{"kind": "true", "pose": "none"}]')
    with pytest.raises(InputError, match=r"rows.json: row 0: missing split, scene, bin, ref, src, mirror, right \("):
        read_rows(bad)
    with pytest.raises(InputError, match="file not found"):
        read_rows(tmp_path / "absent.json")


def test_a_fold_verifier_never_sees_the_left_out_scene() -> None:
    from dinoreg_edge.bench.verifier_rows import fold_keeps

    # calibration: nothing that shows the kitchen, alone or beside another scene
    assert not fold_keeps("calibration", "true", "redkitchen", "redkitchen")
    assert not fold_keeps("calibration", "different_scenes", "apc+redkitchen", "redkitchen")
    assert not fold_keeps("calibration", "no_overlap", "redkitchen", "redkitchen")
    assert fold_keeps("calibration", "true", "tum", "redkitchen")
    assert fold_keeps("calibration", "different_scenes", "apc+tum", "redkitchen")
    # test: the kitchen's true pairs and every pair of different places, no other scene's true pairs
    assert fold_keeps("test", "true", "redkitchen", "redkitchen")
    assert not fold_keeps("test", "true", "tum", "redkitchen")
    assert fold_keeps("test", "mirror", "apc", "redkitchen")
    assert all(fold_keeps(s, k, "tum", None) for s in ("calibration", "test") for k in ("true", "mirror"))


def test_a_bundle_without_a_rule_takes_the_donors_thresholds_with_the_new_verifier(tmp_path) -> None:
    from dinoreg_edge.bench.acceptance import write_rule
    from dinoreg_edge.bench.verifier import write_verifier
    from dinoreg_edge.errors import InputError
    from dinoreg_edge.runtime.acceptance import AcceptanceRule

    donor, fold = tmp_path / "donor", tmp_path / "fold"
    for folder in (donor, fold):
        folder.mkdir()
        (folder / "manifest.json").write_text(json.dumps({"format": "x"}))
    with pytest.raises(InputError, match=r"donor/manifest.json has no acceptance rule to take"):
        write_verifier(fold, _verifier(0.7), {}, "cmd", rule_from=donor)
    write_rule(donor, AcceptanceRule(5, 0.2), {"calibration": {}, "test": {}}, "donor's command")
    write_verifier(donor, _verifier(0.9, log_free_space=-1.0), {}, "donor's verifier")
    mine = _verifier(0.6, correlation=2.0)
    write_verifier(fold, mine, {"right_refused": [0, 3]}, "fold cmd", rule_from=donor)
    stored = json.loads((fold / "manifest.json").read_text())["acceptance"]
    rule = AcceptanceRule.from_json(stored)
    assert (rule.min_inliers, rule.min_inlier_ratio, rule.verifier) == (5, 0.2, mine)
    assert stored["calibration"]["taken_from"] == str(donor)
    assert stored["verifier"]["calibration"] == {"command": "fold cmd", "test": {"right_refused": [0, 3]}}


def test_a_bad_leave_out_rule_from_or_evidence_is_refused_before_any_pair_is_measured(tmp_path) -> None:
    from dinoreg_edge.bench.verifier import calibrate_verifier
    from dinoreg_edge.errors import InputError

    absent = tmp_path / "absent-data"  # measuring would fail on it: the options must be refused first
    with pytest.raises(InputError, match="--leave-out 'kitchen': expected one of redkitchen, tum, apc, icl"):
        calibrate_verifier(data=absent, leave_out="kitchen")
    with pytest.raises(InputError, match="--rule-from takes a rule into the bundle: it needs --write-bundle"):
        calibrate_verifier(data=absent, rule_from=tmp_path)
    with pytest.raises(InputError, match="manifest.json: file not found"):
        calibrate_verifier(data=absent, rule_from=tmp_path, write_bundle=True)
    with pytest.raises(InputError, match="--evidence 'matches': expected one of frames, frames\\+matches"):
        calibrate_verifier(data=absent, evidence="matches")
    with pytest.raises(InputError, match="--weights 'signed': expected one of monotone, free"):
        calibrate_verifier(data=absent, weights="signed")


def test_threshold_sweep_accepts_more_the_lower_the_threshold_and_holds_the_fitted_one() -> None:
    from dinoreg_edge.bench.verifier import threshold_sweep

    rng = np.random.default_rng(2)

    def pair(k: int, right: bool, free: float) -> dict:
        row = _row(right, free_space=free)
        return dict(
            row,
            kind="true",
            split="test",
            scene="s",
            bin="3DMatch",
            ref=f"s:{k}",
            src="x",
            mirror=False,
            pose="learned",
        )

    rows = [pair(k, True, float(f)) for k, f in enumerate(rng.uniform(0, 0.15, 30))]
    rows += [pair(100 + k, False, float(f)) for k, f in enumerate(rng.uniform(0.05, 0.6, 30))]
    v = fit_verifier(rows, 0.05)
    sweep = threshold_sweep(rows, rows, v)
    assert round(v.threshold, 3) in [e["threshold"] for e in sweep]
    right = [e["test_pairs"]["s 3DMatch"]["right"] for e in sweep]
    wrong = [e["calibration"]["wrong_accepted"][0] for e in sweep]
    assert right == sorted(right, reverse=True) and wrong == sorted(wrong, reverse=True)
    assert right[0] > right[-1] and wrong[0] > wrong[-1]  # the sweep spans a real trade-off
    fitted = next(e for e in sweep if e["threshold"] == round(v.threshold, 3))
    assert fitted["calibration"]["wrong_accepted"][0] <= 0.05 * 30 + 1


def test_the_cli_fits_the_default_evidence_unless_told() -> None:
    import inspect

    from dinoreg_edge.bench.verifier import DEFAULT_EVIDENCE, DEFAULT_WEIGHTS
    from dinoreg_edge.cli.bench.verifier import command

    assert inspect.signature(command).parameters["evidence"].default == DEFAULT_EVIDENCE
    assert inspect.signature(command).parameters["weights"].default == DEFAULT_WEIGHTS


def test_a_view_rule_chosen_on_the_verifiers_rows_refuses_their_wrong_candidates() -> None:
    from dinoreg_edge.bench.verifier import view_rule_accepts, view_rule_on_rows
    from dinoreg_edge.runtime.acceptance import AcceptanceRule

    rng = np.random.default_rng(3)

    def row(right: bool, free: float, kind: str = "true") -> dict:
        return dict(_row(right, free_space=free, correlation=0.8, consistent=0.4), kind=kind, pose="learned")

    rows = [row(True, float(f)) for f in rng.uniform(0.0, 0.06, 40)]
    rows += [row(False, float(f), "different_scenes") for f in rng.uniform(0.12, 0.6, 40)]
    like = AcceptanceRule(5, 0.25)
    rule = view_rule_on_rows(rows, like)
    assert (rule.min_inliers, rule.min_inlier_ratio) == (5, 0.25) and rule.verifier is None
    assert 0.06 <= rule.view.max_free_space < 0.12  # between the right and the wrong rows' free space
    assert all(view_rule_accepts(rule, r) == r["right"] for r in rows)


def test_the_handedness_counts_only_towards_a_mirror_image() -> None:
    """Below the floor a more rigid fit says how planar the scene is, not how right the pose: a desk's
    -0.3 and a kitchen's -0.9 must weigh the same, a reflection's +0.3 less."""
    from dinoreg_edge.runtime.verifier import MIRROR_RIGID_FLOOR

    planar, rigid, mirror = (_evidence(mirror_rigid=x).features()["log_mirror_rigid"] for x in (-0.5, -2.0, 0.3))
    assert planar == rigid == MIRROR_RIGID_FLOOR and mirror == pytest.approx(0.3)


def test_the_view_rule_keeps_a_refused_pose_only_where_the_matches_are_rigid() -> None:
    """AcceptanceRule.keeps_rigid_view: the thresholds decide a pose the verifier refused, unless the
    correspondences fit a reflection at least as well; the classical pose by the view tests alone."""
    from dinoreg_edge.runtime.acceptance import RIGID_MATCHES_BELOW, AcceptanceRule, ViewRule

    rule = AcceptanceRule(3, 0.3, view=ViewRule(0.09, 0.08, 0.10, 0.6, -1.0))
    good = _evidence(free_space=0.02, consistent=0.4, correlation=0.8, inlier_ratio=0.3, inliers=40)
    assert rule.keeps_rigid_view(dataclasses.replace(good, mirror_rigid=-0.8), learned_pose=True)
    assert not rule.keeps_rigid_view(dataclasses.replace(good, mirror_rigid=RIGID_MATCHES_BELOW), learned_pose=True)
    assert not rule.keeps_rigid_view(dataclasses.replace(good, mirror_rigid=0.4), learned_pose=False)
    few = dataclasses.replace(good, mirror_rigid=-0.8, inlier_ratio=0.05, inliers=2)
    assert not rule.keeps_rigid_view(few, learned_pose=True)  # the learned estimate's inlier tests
    assert rule.keeps_rigid_view(few, learned_pose=False)  # a classical pose: the view tests alone
    assert not rule.keeps_rigid_view(dataclasses.replace(good, mirror_rigid=-0.8, free_space=0.2), learned_pose=True)
    assert not AcceptanceRule(3, 0.3).keeps_rigid_view(dataclasses.replace(good, mirror_rigid=-0.8), True)


def test_registrar_lets_the_view_rule_keep_a_right_pose_the_verifier_refuses(bundle_with_verifier, tmp_path) -> None:
    """With a verifier that trusts nothing (threshold 0.9999), a real kitchen pair still comes back ok,
    accepted by the view rule and right; a frame against its mirror image does not (its matches fit a
    reflection)."""
    from dinoreg_edge.runtime.bundle import update_manifest
    from dinoreg_edge.runtime.pipeline import Registrar

    def strict(acceptance: dict) -> dict:
        acceptance["verifier"]["threshold"] = 0.9999
        return acceptance

    bundle = shutil.copytree(bundle_with_verifier, tmp_path / "strict")  # the fixture stays as it is
    update_manifest(bundle, "acceptance", strict)
    scan = require(REDKITCHEN)
    c0, d0, K, p0 = load_rgbd(scan, 0)
    c1, d1, _, p1 = load_rgbd(scan, 10)
    registrar = Registrar(bundle, threads=2, fallback="off")
    ref = registrar.prepare_rgbd(c0, d0, K)
    result = registrar.register(ref, registrar.prepare_rgbd(c1, d1, K))
    assert result.ok and result.verification["accepted_by"] == "view rule"
    assert result.verification["p_right"] < 0.9999 and result.verification["mirror_rigid"] < 0.0
    assert np.linalg.norm(result.T[:3, 3] - np.linalg.solve(p0, p1)[:3, 3]) < 0.05
    Km = K.copy()
    Km[0, 2] = c0.shape[1] - 1 - K[0, 2]
    mirror = registrar.prepare_rgbd(np.ascontiguousarray(c0[:, ::-1]), np.ascontiguousarray(d0[:, ::-1]), Km)
    refused = registrar.register(ref, mirror)
    assert refused.status == "failed" and refused.verification["accepted_by"] == ""


def test_refused_right_says_how_far_off_the_refused_right_poses_are() -> None:
    """Medians and counts by hand: of three right learned poses of one bin, the judge refuses the two
    far-off ones; wrong poses, planted ones and the ground truth are not counted."""
    from dinoreg_edge.bench.verifier import refused_right

    def row(pose: str, right: bool, rre: float, rte: float, split: str = "test") -> dict:
        fine = rre < 2.0 and rte < 0.05
        return dict(
            kind="true", split=split, scene="apc", bin="3DMatch", pose=pose, right=right, fine=fine, rre=rre, rte=rte
        )

    rows = [
        row("learned", True, 1.0, 0.01),
        row("learned", True, 20.0, 0.3),
        row("learned_s1", True, 10.0, 0.1),
        row("classical", False, 90.0, 0.9),
        row("rotated0", True, 5.0, 0.05),
        row("gt", True, 0.0, 0.0),
        row("learned", True, 1.5, 0.02, split="calibration"),
    ]
    summary = refused_right(rows, lambda r: r["rre"] < 5.0)
    test = next(e for e in summary if e["split"] == "test")
    assert (test["right"], test["refused"], test["refused_fine"]) == (3, 2, 0)
    assert test["refused_rre_deg"] == pytest.approx(15.0) and test["refused_rte_m"] == pytest.approx(0.2)
    assert test["kept_rre_deg"] == pytest.approx(1.0) and test["kept_rte_m"] == pytest.approx(0.01)
    calibration = next(e for e in summary if e["split"] == "calibration")
    assert (calibration["right"], calibration["refused"], calibration["refused_rre_deg"]) == (1, 0, None)
