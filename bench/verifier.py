"""Fit and rate the pose verifier (:mod:`runtime.verifier`) on real pairs; store it in a bundle.

    dinoreg-edge bench verifier [--bundle models/default-int8] [--per-bin 15] [--unrelated 12]
        [--rows-out ROWS.json | --rows-in ROWS.json] [--json-out OUT.json] [--write-bundle]
        [--evidence frames|frames+matches] [--weights free|monotone]

The rows (:mod:`bench.verifier_rows`): every candidate pose of every pair, with its evidence and
whether it is right. The verifier is a logistic regression of ``right`` on the standardised
evidence (:data:`runtime.verifier.FEATURES`), fitted on the ``calibration`` split by L-BFGS on the
L2-penalised log-loss (scipy.optimize: nine weights need no machine-learning library), classes
weighted equally; ``--weights monotone`` bounds each weight to its feature's sign
(:data:`runtime.verifier.FEATURE_SIGNS`). Its threshold is the lowest p at which at most
``--max-false-accept`` of the calibration split's wrong runtime candidates (of pairs of different places, and wrong candidates of
true pairs) and at most 1 % of its deliberately misregistered poses are accepted.

It is rated on the ``test`` split (the validation splits' frames, which neither the model nor the
verifier saw) per scene and bin, beside the bundle's current view rule: right poses refused, wrong
poses accepted, pairs of different places accepted; and as the runtime would use it on each pair
(learned at the pair's scale, then at scale 1, then the classical candidate: the first one
accepted is returned). Leave-one-scene-out: fitted without a scene's calibration rows, rated on
that scene's test rows. The JSON's ``refused_right`` says how far off the right candidates are that
the runtime's judge refuses (:func:`refused_right`).
"""

from __future__ import annotations

import dataclasses
import json
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np

from dinoreg_edge.bench.common import emit
from dinoreg_edge.core.threads import pin_threads
from dinoreg_edge.data.locations import MODELS_DIR, SHARED_DATA
from dinoreg_edge.errors import InputError
from dinoreg_edge.runtime.acceptance import AcceptanceRule
from dinoreg_edge.runtime.verifier import (
    EVIDENCE_SETS,
    FEATURE_SIGNS,
    FEATURES,
    PoseEvidence,
    PoseVerifier,
    lowest_threshold,
)

# the candidates the runtime judges, in the order it asks for them (bench/verifier_rows.py)
RUNTIME_ORDER = ("learned", "learned_s1", "classical")
DEFAULT_EVIDENCE = "frames+matches"  # docs/acceptance.md: the frames alone kept fewer right poses
# how the weights are fitted: within runtime.verifier.FEATURE_SIGNS ("monotone") or unconstrained ("free")
WEIGHT_MODES = ("monotone", "free")
DEFAULT_WEIGHTS = "free"  # docs/acceptance.md: monotone kept the unseen desk's right answers but lost the kitchen's
L2_PENALTY = 1e-2


ROW_KEYS = ("kind", "split", "scene", "bin", "ref", "src", "mirror", "pose", "right")
MAX_ROWS_BYTES = 1 << 30  # a --rows-out file of 300 pairs is ~3 MB


def read_rows(path: Path) -> list[dict[str, Any]]:
    """A ``--rows-out`` file's rows; InputError naming the file, the row and the field for anything else."""
    from dinoreg_edge.core.documents import load_json

    rows = load_json(path, max_bytes=MAX_ROWS_BYTES)
    if not isinstance(rows, list):
        raise InputError(
            f"{path}: expected a list of rows (a `bench verifier --rows-out` file), got {type(rows).__name__}"
        )
    for k, row in enumerate(rows):
        if not isinstance(row, dict):
            raise InputError(f"{path}: row {k}: expected a mapping, got {type(row).__name__}")
        needed = ROW_KEYS + (() if row.get("pose") == "none" else tuple(PoseEvidence.__dataclass_fields__))
        missing = [key for key in needed if key not in row]
        if missing:
            raise InputError(
                f"{path}: row {k}: missing {', '.join(missing)} (a `bench verifier --rows-out` file has them)"
            )
    return rows


def evidence_of(row: dict[str, Any]) -> PoseEvidence:
    return PoseEvidence(**{k: row[k] for k in PoseEvidence.__dataclass_fields__})


def feature_matrix(rows: list[dict[str, Any]], features: tuple[str, ...] = FEATURES) -> np.ndarray:
    """(N, F) the inputs ``features`` of each row, in that order."""
    return np.array([[evidence_of(r).features()[k] for k in features] for r in rows], dtype=np.float64)


def fit_logistic(
    X: np.ndarray, y: np.ndarray, penalty: float = L2_PENALTY, signs: tuple[int, ...] | None = None
) -> tuple[np.ndarray, float]:
    """(weights (F,), bias) of the L2-penalised, class-balanced logistic regression of y (N,) on X (N, F).

    ``signs`` (F,) of +1 / -1 / 0: weight k is kept >= 0 / <= 0 / free (L-BFGS-B's bounds); None: all free."""
    from scipy.optimize import minimize

    if signs is not None and len(signs) != X.shape[1]:
        raise ValueError(f"signs: expected {X.shape[1]} entries, got {len(signs)}")
    box = {1: (0.0, None), -1: (None, 0.0), 0: (None, None)}
    bounds = None if signs is None else [box[int(s)] for s in signs] + [(None, None)]

    pos = max(1, int(y.sum()))
    neg = max(1, len(y) - pos)
    w_row = np.where(y, 0.5 / pos, 0.5 / neg)

    def loss(theta: np.ndarray) -> tuple[float, np.ndarray]:
        z = X @ theta[:-1] + theta[-1]
        # log(1 + e^z) - y z, stably; its gradient is sigmoid(z) - y
        value = np.sum(w_row * (np.logaddexp(0.0, z) - y * z)) + 0.5 * penalty * theta[:-1] @ theta[:-1]
        g = w_row * (1.0 / (1.0 + np.exp(-z)) - y)
        grad = np.r_[X.T @ g + penalty * theta[:-1], g.sum()]
        return float(value), grad

    theta = minimize(loss, np.zeros(X.shape[1] + 1), jac=True, method="L-BFGS-B", bounds=bounds).x
    return theta[:-1], float(theta[-1])


def weight_signs(weights: str, features: tuple[str, ...]) -> tuple[int, ...] | None:
    """The sign bounds of ``features`` for ``weights`` (a :data:`WEIGHT_MODES` name): their
    :data:`FEATURE_SIGNS` for 'monotone', None (unbounded) for 'free'; InputError otherwise."""
    if weights not in WEIGHT_MODES:
        raise InputError(f"--weights {weights!r}: expected one of {', '.join(WEIGHT_MODES)}")
    return tuple(FEATURE_SIGNS[k] for k in features) if weights == "monotone" else None


def is_planted(row: dict[str, Any]) -> bool:
    """Whether the row is a deliberately misregistered pose (not a candidate the runtime makes)."""
    return row.get("kind") == "true" and row.get("pose") not in RUNTIME_ORDER + ("gt", "lgr", "ransac")


def fit_verifier(
    rows: list[dict[str, Any]],
    max_false_accept: float,
    max_planted_accept: float = 0.01,
    features: tuple[str, ...] = EVIDENCE_SETS[DEFAULT_EVIDENCE],
    weights: str = DEFAULT_WEIGHTS,
) -> PoseVerifier:
    """The verifier fitted on ``rows`` (the module docstring). Its threshold is the lowest p at which at
    most ``max_false_accept`` of the wrong runtime candidates (of pairs of different places, and wrong
    candidates of true pairs) and at most ``max_planted_accept`` of the deliberately misregistered
    poses pass: the planted poses are many and mostly far off, so a share of all wrong poses together
    would let the hard cases through. ``features``: the evidence it reads (:data:`EVIDENCE_SETS`);
    ``weights``: 'monotone' keeps each weight's sign as :data:`FEATURE_SIGNS` says, 'free' does not."""
    signs = weight_signs(weights, features)
    X, y = feature_matrix(rows, features), np.array([bool(r["right"]) for r in rows])
    mean, scale = X.mean(axis=0), X.std(axis=0) + 1e-6
    w, b = fit_logistic((X - mean) / scale, y.astype(np.float64), signs=signs)
    names = list(features)
    draft = PoseVerifier(dict(zip(names, w)), dict(zip(names, mean)), dict(zip(names, scale)), b, 0.5)
    p = np.array([draft.probability(evidence_of(r)) for r in rows])
    planted = np.array([is_planted(r) for r in rows])
    threshold = max(
        lowest_threshold(p[~y & ~planted], max_false_accept), lowest_threshold(p[~y & planted], max_planted_accept)
    )
    return PoseVerifier(draft.weights, draft.mean, draft.scale, b, float(np.clip(threshold, 1e-3, 0.999)))


def view_rule_accepts(rule: AcceptanceRule, row: dict[str, Any]) -> bool:
    """Whether the rule's view thresholds accept the row's pose, as the runtime judges it
    (:meth:`AcceptanceRule.view_accepts`: learned poses with their inlier tests)."""
    return rule.view_accepts(evidence_of(row), row["pose"].startswith("learned"))


def view_rule_on_rows(calibration: list[dict[str, Any]], like: AcceptanceRule | None) -> AcceptanceRule:
    """A view rule chosen on the verifier's own calibration rows (``bench acceptance``'s grid and
    criterion, :func:`bench.acceptance.choose_view_rule`, on the runtime's candidates), with
    ``like``'s sparse thresholds: the rule of thresholds given the same pairs as the verifier, so that
    the two compare on a scene that neither saw (the bundle's own rule may have been chosen on it)."""
    from dinoreg_edge.bench.acceptance import choose_view_rule

    rows = [
        {
            "status": "ok",
            "kind": r["kind"],
            "correct": bool(r["right"]),
            "inlier_ratio": r["inlier_ratio"],
            "view": {k: r[k] for k in ("free_space", "consistent", "correlation", "detail_correlation")},
        }
        for r in calibration
        if r["pose"] in RUNTIME_ORDER
    ]
    return dataclasses.replace(like or AcceptanceRule(3, 0.3), view=choose_view_rule(rows), verifier=None)


def _rate(hits: int, of: int) -> str:
    return f"{hits}/{of}" if of else "-"


def rate_candidates(rows: list[dict[str, Any]], accepts: Callable[[dict], bool]) -> dict[str, Any]:
    """On true pairs: right candidates refused / wrong candidates accepted (runtime candidates, and the
    deliberately misregistered poses); on pairs of different places: candidates accepted, per kind."""
    true = [r for r in rows if r["kind"] == "true"]
    runtime = [r for r in true if r["pose"] in RUNTIME_ORDER]
    planted = [r for r in true if is_planted(r)]
    other = [r for r in rows if r["kind"] != "true" and r["pose"] in RUNTIME_ORDER]
    right = [r for r in runtime if r["right"]]
    wrong = [r for r in runtime if not r["right"]]
    return {
        "right_refused": [sum(not accepts(r) for r in right), len(right)],
        "wrong_accepted": [sum(accepts(r) for r in wrong), len(wrong)],
        "misregistered_accepted": [
            sum(accepts(r) for r in planted if not r["right"]),
            sum(not r["right"] for r in planted),
        ],
        "gt_refused": [sum(not accepts(r) for r in true if r["pose"] == "gt"), sum(r["pose"] == "gt" for r in true)],
        "different_places_accepted": {
            k: [sum(accepts(r) for r in other if r["kind"] == k), sum(r["kind"] == k for r in other)]
            for k in sorted({r["kind"] for r in other})
        },
    }


def runtime_outcome(pair_rows: list[dict[str, Any]], accepts: Callable[[dict], bool]) -> str:
    """What the runtime returns for one pair: 'right', 'wrong' (ok with a wrong pose) or 'refused'."""
    by_pose = {r["pose"]: r for r in pair_rows}
    for name in RUNTIME_ORDER:
        row = by_pose.get(name)
        if row is not None and accepts(row):
            return "right" if row["right"] else "wrong"
    return "refused"


def pairs_of(rows: list[dict[str, Any]]) -> dict[tuple, list[dict[str, Any]]]:
    out: dict[tuple, list[dict[str, Any]]] = {}
    for r in rows:
        out.setdefault((r["split"], r["ref"], r["src"], r["mirror"]), []).append(r)
    return out


def scene_table(rows: list[dict[str, Any]], judges: dict[str, Callable[[dict], bool]]) -> list[dict[str, Any]]:
    """Per scene and bin (true pairs) and per kind (different places): the runtime's outcome with
    each judge, and the rule-off learned and classical recall on the same pairs."""
    groups: dict[tuple, list[list[dict]]] = {}
    for pair in pairs_of(rows).values():
        head = pair[0]
        if head["pose"] == "none":
            continue
        key = (head["scene"], head["bin"]) if head["kind"] == "true" else (head["kind"], None)
        groups.setdefault(key, []).append(pair)
    table = []
    for (name, bin_), pairs in sorted(groups.items(), key=lambda kv: (kv[0][1] is None, kv[0][0], kv[0][1] or "")):
        entry: dict[str, Any] = {"group": name, "bin": bin_, "pairs": len(pairs)}
        for label, judge in judges.items():
            outcomes = [runtime_outcome(p, judge) for p in pairs]
            entry[label] = {k: outcomes.count(k) for k in ("right", "wrong", "refused")}
        for pose in ("learned", "classical"):
            entry[f"{pose}_rule_off_right"] = sum(any(r["pose"] == pose and r["right"] for r in p) for p in pairs)
        table.append(entry)
    return table


SWEPT_THRESHOLDS = (0.5, 0.6, 0.7, 0.8, 0.85, 0.9, 0.95)


def threshold_sweep(
    calibration: list[dict[str, Any]], test: list[dict[str, Any]], verifier: PoseVerifier
) -> list[dict[str, Any]]:
    """What other thresholds would have done with the fitted weights: per threshold, the calibration
    split's wrong candidates accepted and the test pairs' outcomes (right / wrong / refused per group)."""
    p = {id(r): verifier.probability(evidence_of(r)) for r in calibration + test}
    out = []
    for t in sorted({*SWEPT_THRESHOLDS, round(verifier.threshold, 3)}):

        def judge(r: dict, t: float = t) -> bool:
            return p[id(r)] >= t

        rates = rate_candidates(calibration, judge)
        outcomes = {
            f"{e['group']} {e['bin']}" if e["bin"] else e["group"]: e["verifier"]
            for e in scene_table(test, {"verifier": judge})
        }
        out.append({"threshold": t, "calibration": rates, "test_pairs": outcomes})
    return out


def pose_summary(rows: list[dict[str, Any]]) -> list[dict[str, Any]]:
    """Per scene and bin of the true pairs, for the ground truth, LGR, the learned (ICP-refined) and the
    classical pose: medians of the free-space share, the dense fit, the inlier ratio, the handedness
    of the correspondences (``mirror_rigid``) and the errors, and the share that
    is fine (RRE < 2 deg, RTE < 5 cm) - whether a pose agrees with the depth better than the ground
    truth does, and what ICP does to it."""
    out = []
    keys = sorted({(r["scene"], r["bin"]) for r in rows if r["kind"] == "true"})
    for scene, bin_ in keys:
        for pose in ("gt", "lgr", "learned", "classical"):
            sel = [
                r for r in rows if r["kind"] == "true" and (r["scene"], r["bin"]) == (scene, bin_) and r["pose"] == pose
            ]
            if sel:
                out.append({"scene": scene, "bin": bin_, "pose": pose, **_medians(sel)})
    # the learned pose of pairs of different places, for comparison
    for kind in sorted({r["kind"] for r in rows if r["kind"] != "true"}):
        sel = [r for r in rows if r["kind"] == kind and r["pose"] == "learned"]
        if sel:
            out.append({"scene": kind, "bin": None, "pose": "learned", **_medians(sel)})
    return out


def _medians(sel: list[dict[str, Any]]) -> dict[str, Any]:
    def median(key: str) -> float | None:
        values = [r[key] for r in sel if key in r]
        return float(np.median(values)) if values else None

    return {
        "n": len(sel),
        "free_space": median("free_space"),
        "dense_fit": median("dense_fit"),
        "inlier_ratio": median("inlier_ratio"),
        "mirror_rigid": median("mirror_rigid"),
        "rre_deg": median("rre"),
        "rte_m": median("rte"),
        "fine": float(np.mean([r["fine"] for r in sel])),
        "right": float(np.mean([r["right"] for r in sel])),
    }


def refused_right(rows: list[dict[str, Any]], accepts: Callable[[dict], bool]) -> list[dict[str, Any]]:
    """Per split, scene and bin of the true pairs: how far off the right runtime candidates are that
    ``accepts`` refuses, beside those it keeps - the medians of their rotation (deg) and translation
    (m) errors and how many are fine (RRE < 2 deg, RTE < 5 cm). *Right* is RMSE < 0.2 m over the
    source cloud, which at close range (a shelf bin a few decimetres across) admits poses tens of
    degrees off: this table says whether a refusal costs a pose a user would call right."""

    def median(sel: list[dict[str, Any]], key: str) -> float | None:
        return float(np.median([r[key] for r in sel])) if sel else None

    out = []
    keys = sorted({(r["split"], r["scene"], r["bin"]) for r in rows if r["kind"] == "true"})
    for split, scene, bin_ in keys:
        right = [
            r
            for r in rows
            if (r["split"], r["scene"], r["bin"]) == (split, scene, bin_) and r["pose"] in RUNTIME_ORDER and r["right"]
        ]
        refused = [r for r in right if not accepts(r)]
        kept = [r for r in right if accepts(r)]
        out.append(
            {
                "split": split,
                "scene": scene,
                "bin": bin_,
                "right": len(right),
                "refused": len(refused),
                "refused_fine": sum(bool(r["fine"]) for r in refused),
                "refused_rre_deg": median(refused, "rre"),
                "refused_rte_m": median(refused, "rte"),
                "kept_rre_deg": median(kept, "rre"),
                "kept_rte_m": median(kept, "rte"),
            }
        )
    return out


def leave_one_scene_out(
    rows: list[dict[str, Any]], max_false_accept: float, features: tuple[str, ...], weights: str = DEFAULT_WEIGHTS
) -> list[dict[str, Any]]:
    """Per scene: the verifier fitted on the other scenes' calibration rows, rated on this scene's test rows."""
    out = []
    for scene in sorted({r["scene"] for r in rows if r["kind"] == "true"}):
        fit_rows = [r for r in rows if r["split"] == "calibration" and scene not in r["scene"].split("+")]
        verifier = fit_verifier(fit_rows, max_false_accept, features=features, weights=weights)
        test = [r for r in rows if r["split"] == "test" and scene in r["scene"].split("+")]

        def judge(r: dict, v: PoseVerifier = verifier) -> bool:
            return v.rejection(evidence_of(r)) is None

        out.append(
            {
                "unseen_scene": scene,
                "rates": rate_candidates(test, judge),
                "pairs": scene_table(test, {"verifier": judge}),
            }
        )
    return out


def calibrate_verifier(
    bundle: Path = MODELS_DIR / "default-int8",
    data: Path = SHARED_DATA,
    per_bin: int = 15,
    unrelated: int = 12,
    threads: int = 2,
    seed: int = 0,
    max_false_accept: float = 0.02,
    rows_out: Path | None = None,
    rows_in: Path | None = None,
    json_out: Path | None = None,
    write_bundle: bool = False,
    leave_out: str | None = None,
    rule_from: Path | None = None,
    evidence: str = DEFAULT_EVIDENCE,
    weights: str = DEFAULT_WEIGHTS,
) -> dict[str, Any]:
    """Measure the rows (or read them), fit the verifier on the calibration split, rate it on the
    test split beside the bundle's view rule, print JSON and a table; ``write_bundle`` stores it.

    ``leave_out``: a scene of :data:`bench.verifier_rows.SCENES` the verifier never sees (for the
    bundle of a leave-one-scene-out fold, rated on that scene's test pairs); ``rule_from``: the bundle
    whose acceptance thresholds a bundle without a rule takes, with this verifier deciding;
    ``evidence``: which features it reads (a key of :data:`runtime.verifier.EVIDENCE_SETS`);
    ``weights``: how they are fitted (:data:`WEIGHT_MODES`)."""
    pin_threads(threads)
    from dinoreg_edge.bench.verifier_rows import SCENES, build_pairs, fold_keeps, measure_rows
    from dinoreg_edge.runtime.bundle import Bundle

    if evidence not in EVIDENCE_SETS:
        raise InputError(f"--evidence {evidence!r}: expected one of {', '.join(EVIDENCE_SETS)}")
    features = EVIDENCE_SETS[evidence]
    weight_signs(weights, features)  # checked before any pair is measured
    if leave_out is not None and leave_out not in SCENES:
        raise InputError(f"--leave-out {leave_out!r}: expected one of {', '.join(SCENES)}")
    if rule_from is not None:  # checked before the measurement, not after it
        if not write_bundle:
            raise InputError("--rule-from takes a rule into the bundle: it needs --write-bundle")
        _rule_of(rule_from)
    if rows_in is not None:
        rows = [r for r in read_rows(rows_in) if fold_keeps(r["split"], r["kind"], r["scene"], leave_out)]
    else:
        pairs = build_pairs(data, per_bin, unrelated, seed, leave_out)
        print(f"{len(pairs)} pairs: {sum(p.kind == 'true' for p in pairs)} true", flush=True)
        rows = measure_rows(pairs, bundle, threads, seed, progress=lambda m: print(m, flush=True))
    if rows_out is not None:
        rows_out.write_text(json.dumps(rows) + "\n")
    rows = [r for r in rows if r["pose"] != "none"]
    calibration = [r for r in rows if r["split"] == "calibration"]
    test = [r for r in rows if r["split"] == "test"]
    verifier = fit_verifier(calibration, max_false_accept, features=features, weights=weights)
    current = Bundle(bundle).acceptance

    def by_verifier(r: dict) -> bool:
        return verifier.rejection(evidence_of(r)) is None

    judges = {"verifier": by_verifier}
    if current is not None:
        judges["view_rule"] = lambda r: view_rule_accepts(current, r)
        # what the runtime applies: the verifier, and the view rule where the verifier refuses and the
        # correspondences fit a rigid motion better than a reflection (AcceptanceRule.keeps_rigid_view)
        judges["verifier_or_rigid_view_rule"] = lambda r: (
            by_verifier(r) or current.keeps_rigid_view(evidence_of(r), r["pose"].startswith("learned"))
        )
    refit = view_rule_on_rows(calibration, current)
    judges["view_rule_same_rows"] = lambda r: view_rule_accepts(refit, r)
    result = {
        "bundle": str(bundle),
        "evidence": evidence,
        "weights": weights,
        "verifier": verifier.to_json(),
        "view_rule_same_rows": refit.to_json(),
        "calibration": {k: rate_candidates(calibration, j) for k, j in judges.items()},
        "test": {k: rate_candidates(test, j) for k, j in judges.items()},
        "test_pairs": scene_table(test, judges),
        "leave_one_scene_out": leave_one_scene_out(rows, max_false_accept, features, weights),
        "threshold_sweep": threshold_sweep(calibration, test, verifier),
        "poses": pose_summary(rows),
        # the runtime's judge: the verifier, and the view rule where the matches are rigid
        "refused_right": refused_right(rows, judges.get("verifier_or_rigid_view_rule", by_verifier)),
    }
    if write_bundle:
        source = f"--rows-in {rows_in}" if rows_in else f"--per-bin {per_bin} --unrelated {unrelated} --seed {seed}"
        fold = "" if leave_out is None else f" --leave-out {leave_out}"
        base = "" if rule_from is None else f" --rule-from {rule_from}"
        command = (
            f"dinoreg-edge bench verifier --bundle {bundle} {source}{fold}{base} --evidence {evidence} "
            f"--weights {weights} --write-bundle"
        )
        write_verifier(bundle, verifier, result["test"]["verifier"], command, rule_from)
    emit(result, _table(result["test_pairs"], list(judges)), _HEADER, json_out)
    return result


_HEADER = (
    "test group",
    "bin",
    "pairs",
    "verifier: right / wrong / refused",
    "view rule: right / wrong / refused",
    "verifier or view rule where the matches are rigid",
    "view rule, same rows",
    "learned right (rule off)",
    "classical right (rule off)",
)


def _table(entries: list[dict[str, Any]], judges: list[str]) -> list[tuple[str, ...]]:
    def cell(e: dict, judge: str) -> str:
        c = e.get(judge)
        return "-" if c is None else f"{c['right']} / {c['wrong']} / {c['refused']}"

    return [
        (
            e["group"],
            e["bin"] or "-",
            str(e["pairs"]),
            cell(e, "verifier"),
            cell(e, "view_rule"),
            cell(e, "verifier_or_rigid_view_rule"),
            cell(e, "view_rule_same_rows"),
            str(e["learned_rule_off_right"]),
            str(e["classical_rule_off_right"]),
        )
        for e in entries
    ]


def _rule_of(bundle: Path) -> dict[str, Any]:
    """``bundle``'s acceptance rule as its manifest stores it (validated); InputError when it has none."""
    from dinoreg_edge.core.documents import load_json

    path = bundle / "manifest.json"
    manifest = load_json(path)
    rule = manifest.get("acceptance") if isinstance(manifest, dict) else None
    if not rule:
        raise InputError(f"--rule-from {bundle}: {path} has no acceptance rule to take")
    AcceptanceRule.from_json(rule, f"{path}: field 'acceptance'")
    return rule


def write_verifier(
    bundle: Path, verifier: PoseVerifier, test_rates: dict[str, Any], command: str, rule_from: Path | None = None
) -> None:
    """Store ``verifier`` in the bundle's manifest (``acceptance.verifier``) with its test rates and the
    command; the subgraph files and their hashes are untouched. A bundle without an acceptance rule
    takes ``rule_from``'s thresholds (its verifier replaced by this one)."""
    from dinoreg_edge.bench.acceptance import update_acceptance

    stored = dict(verifier.to_json(), calibration={"command": command, "test": test_rates})
    donor = None if rule_from is None else _rule_of(rule_from)

    def change(current: dict[str, Any] | None) -> dict[str, Any]:
        if not current and not donor:
            raise InputError(
                f"{bundle / 'manifest.json'}: no acceptance rule to add the verifier to (run `dinoreg-edge "
                "bench acceptance --write-bundle` first, or take one from another bundle with --rule-from)"
            )
        if not current:
            taken = dict(donor.get("calibration") or {}, taken_from=str(rule_from))
            current = dict({k: v for k, v in donor.items() if k != "verifier"}, calibration=taken)
        return dict(current, verifier=stored)

    path = update_acceptance(bundle, change)
    print(f"wrote the verifier into {path} (field 'acceptance.verifier')")
