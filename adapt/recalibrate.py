"""Recalibrate the adapted bundle's acceptance on the site (step 3).

The base bundle's rule and pose verifier (:mod:`runtime.verifier`) come along: the verifier's
weights read geometric evidence that means the same on any scene, and it was fitted on pairs of
different places and mirrors that a single recording cannot supply. What fine-tuning changes is the
learned part of the evidence (how many correspondences support a pose, how confident they are), so
the threshold is chosen again on the site's own pairs, with the same rule ``bench verifier`` uses:
the lowest p(right) at which at most 2 % of the adapted model's wrong answers and at most 1 % of
the deliberately misregistered poses that do not register the pair (:mod:`core.misregistration`,
:func:`wrong_misregistrations`) pass. Right and wrong are judged
against the estimated poses. The threshold never drops below the base's: a lower one would be
licensed only by pairs of the one place the recording shows.
"""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np

from dinoreg_edge.core import metrics as M
from dinoreg_edge.core.misregistration import misregistered
from dinoreg_edge.errors import GeometryError
from dinoreg_edge.runtime.bundle import update_manifest
from dinoreg_edge.runtime.verifier import PoseVerifier, handedness_of, lowest_threshold, pose_evidence

MAX_WRONG_ACCEPT = 0.02
MAX_PLANTED_ACCEPT = 0.01


def site_probabilities(
    bundle: Path, pairs: list[Any], verifier: PoseVerifier, threads: int, seed: int = 0
) -> dict[str, list[float]]:
    """p(right) of the adapted model's answers (right / wrong under the estimated poses) and of the
    misregistered poses, on ``pairs`` (:class:`data.pairs.PairSpec`)."""
    from dinoreg_edge.runtime.pipeline import Registrar

    registrar = Registrar(bundle, threads=threads, fallback="off")
    rng = np.random.default_rng([seed, 41])
    out: dict[str, list[float]] = {"right": [], "wrong": [], "planted": []}
    for spec in pairs:
        for kind, values in _pair_probabilities(registrar, spec, verifier, rng).items():
            out[kind] += values
    return out


def _pair_probabilities(
    registrar: Any, spec: Any, verifier: PoseVerifier, rng: np.random.Generator
) -> dict[str, list[float]]:
    """One pair's p(right) of its answer (as ``right`` or ``wrong``) and of its misregistered poses."""
    from dinoreg_edge.data.pairs import read_pair

    pair = read_pair(spec)
    try:
        ref, src = registrar.prepare_rgbd_pair(pair.ref_color, pair.ref_depth, pair.src_color, pair.src_depth, pair.K)
        result = registrar.register(ref, src)
    except GeometryError:
        return {}
    if ref.view is None or src.view is None:
        return {}
    corr = (result.ref_points, result.src_points, result.scores) if result.num_correspondences else None
    src_cloud = np.asarray(src.icp_cloud, np.float64)
    tree = registrar.icp_target(ref).tree
    radius = registrar.spec.acceptance_radius
    handedness = handedness_of(corr, radius)  # the correspondences', the same for every pose below

    def p_right(T: np.ndarray) -> float:
        evidence = pose_evidence(ref.view, src.view, T, corr, radius, tree, src_cloud, handedness)
        return verifier.probability(evidence)

    eval_cloud = M.rmse_source_cloud(pair.src_depth, pair.K)
    out = {"planted": [p_right(T) for T in wrong_misregistrations(spec.T, src_cloud, eval_cloud, rng)]}
    answer = result.T if result.ok else result.T_lgr
    if answer is not None and np.isfinite(answer).all():
        rmse = M.registration_rmse(eval_cloud, answer, spec.T)
        out["right" if M.is_registered(rmse) else "wrong"] = [p_right(answer)]
    return out


def wrong_misregistrations(
    T_true: np.ndarray, src_cloud: np.ndarray, eval_cloud: np.ndarray, rng: np.random.Generator
) -> list[np.ndarray]:
    """The misregistered poses near ``T_true`` ((4, 4) src -> ref, metres; :mod:`core.misregistration`,
    drawn from the source cloud (N, 3) m) that do not register the pair: RR's RMSE over ``eval_cloud``
    (M, 3) m, the source cloud the metric reads, is at least 0.2 m.

    Why: a 5 deg turn or a 0.1 m shift of a close or small cloud stays within the metric's 0.2 m, and
    a pose the metric calls right is not one the threshold must refuse (``bench verifier`` counts only
    the wrong planted poses too). Counting them raised a room's site threshold until it refused the
    adapted model's right answers."""
    planted = misregistered(T_true, src_cloud, rng).values()
    return [T for T in planted if not M.is_registered(M.registration_rmse(eval_cloud, T, T_true))]


def recalibrated(base: PoseVerifier, p: dict[str, list[float]]) -> tuple[PoseVerifier, dict[str, Any]]:
    """The verifier with the site's threshold (never below the base's) and what it was chosen on."""
    wrong, planted, right = (np.asarray(p[k], np.float64) for k in ("wrong", "planted", "right"))
    site = max(
        lowest_threshold(wrong, MAX_WRONG_ACCEPT) if len(wrong) else 1e-3,
        lowest_threshold(planted, MAX_PLANTED_ACCEPT) if len(planted) else 1e-3,
    )
    threshold = float(np.clip(max(site, base.threshold), 1e-3, 0.999))
    chosen = PoseVerifier(base.weights, base.mean, base.scale, base.bias, threshold)

    def passing(values: np.ndarray, t: float) -> str:
        return f"{int((values >= t).sum())}/{len(values)}"

    report = {
        "base_threshold": base.threshold,
        "site_threshold": round(site, 4),
        "threshold": threshold,
        "rule": f"lowest p with <= {MAX_WRONG_ACCEPT:.0%} of wrong answers and <= {MAX_PLANTED_ACCEPT:.0%} of "
        "misregistered poses passing, never below the base's",
        "right_accepted": {"base": passing(right, base.threshold), "site": passing(right, threshold)},
        "wrong_accepted": {"base": passing(wrong, base.threshold), "site": passing(wrong, threshold)},
        "misregistered_accepted": {"base": passing(planted, base.threshold), "site": passing(planted, threshold)},
    }
    return chosen, report


def recalibrate_acceptance(
    bundle: Path,
    base_acceptance: dict[str, Any] | None,
    pairs: list[Any],
    threads: int,
    say: Callable[[str], None] = print,
) -> dict[str, Any] | None:
    """Write the base's acceptance into ``bundle``, its verifier's threshold chosen on ``pairs``;
    returns the recalibration report (None when the base has no verifier: its rule is carried over)."""
    if not base_acceptance:
        say("the base bundle has no acceptance rule: the adapted one has none either")
        return None
    update_manifest(bundle, "acceptance", lambda _current: dict(base_acceptance))
    if "verifier" not in base_acceptance:
        return None
    base = PoseVerifier.from_json(base_acceptance["verifier"])
    say(f"recalibrating the verifier's threshold on {len(pairs)} pairs of the recording")
    chosen, report = recalibrated(base, site_probabilities(bundle, pairs, base, threads))
    stored = dict(chosen.to_json(), calibration=dict(base_acceptance["verifier"].get("calibration", {}), site=report))
    update_manifest(bundle, "acceptance", lambda current: dict(current, verifier=stored))
    return report
