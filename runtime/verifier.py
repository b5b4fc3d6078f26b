"""The pose verifier: how likely a candidate pose of two RGB-D frames is right, from what is computed.

Every candidate a pair produces - the learned estimate at a coarse model scale, at scale 1, the
classical FPFH + RANSAC pose - is judged the same way (docs/design.md, step 11). Under the pose,
:func:`pose_evidence` gathers what the runtime already has:

* the dense view check (:mod:`runtime.view_check`): free-space and consistent fractions, the
  intensity correlation (not the band-pass detail one: with it as a feature the fitted weight was
  small, and its two extra blurs cost a stream 4 ms a frame);
* the learned correspondences (when the model got that far): the share and the number within the
  acceptance radius under the pose, and the mean matching confidence of those;
* the handedness of those correspondences (:mod:`runtime.mirror_check`): how much better a
  reflection fits them than a rigid motion - the one cue here that tells a view from its mirror
  image, which a rigid pose can meet well in every other respect;
* the dense clouds: the share of the source's ICP cloud with a reference point within a few
  centimetres under the pose (how tightly the surfaces meet), and the RMSE of those partners.

A single threshold on any one of these either refuses right poses at low overlap (where few pixels
meet) or lets wrong ones through on symmetric scenes (where the geometry meets but the images do
not). :class:`PoseVerifier` is a logistic combination of them, p(right) = sigmoid(w . z + b) on
standardised features z, fitted by ``dinoreg-edge bench verifier`` on pairs drawn like the
validation splits plus pairs of different places, mirror images and deliberately misregistered poses,
and stored in the bundle's manifest (``acceptance.verifier``). "Right" is the 3DMatch criterion
(RMSE < 0.2 m). Applying it is a dot product: no library, no model file.

A verifier reads a subset of the features (:data:`EVIDENCE_SETS`, the manifest's ``features``):
``frames`` reads only what the two frames show under the pose, so it means the same for any model
(a fine-tuned one, one that never saw the scene) and judges a classical pose without asking the
model's correspondences; ``frames+matches`` adds their support.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import asdict, dataclass
from typing import Any

import numpy as np

from dinoreg_edge.core.transforms import transform_points
from dinoreg_edge.errors import ConfigError
from dinoreg_edge.runtime.mirror_check import mirror_support
from dinoreg_edge.runtime.view_check import DepthView, view_agreement

DENSE_FIT_RADIUS_M = 0.025  # a source point "meets" the reference surface within this (Kinect noise ~1-2 cm)
MAX_EVIDENCE_POINTS = 3000  # source points the dense fit is measured on (the ICP's source cap)
# the handedness speaks only towards a mirror image: below this log ratio (the rigid motion's support
# 1.65 x the reflection's) how far below says how planar the scene is (a desk: -0.3, a kitchen:
# -0.9), not how right the pose is, and a fit that rewarded it refused more of an unseen desk's pairs
MIRROR_RIGID_FLOOR = -0.5


@dataclass(frozen=True)
class PoseEvidence:
    """What a pose makes of a pair of RGB-D frames (all in [0, 1] unless said otherwise).

    Attributes:
        free_space, consistent, correlation, detail_correlation: the view agreement
            (:class:`runtime.view_check.ViewAgreement`; correlations in [-1, 1]).
        inlier_ratio: share of the learned correspondences within the acceptance radius (0 with none).
        inliers: how many (a count).
        inlier_confidence: their mean matching probability (0 with none).
        dense_fit: share of the source's dense points within :data:`DENSE_FIT_RADIUS_M` of a
            reference point.
        dense_rmse: RMSE of those partners over the radius (0 when none).
        mirror_rigid: log((reflection's support + 1) / (rigid motion's support + 1)) of the learned
            correspondences (:class:`runtime.mirror_check.MirrorSupport`; 0 with none): > 0 where
            they look like a mirror image. The same for every pose of one set of correspondences.
    """

    free_space: float
    consistent: float
    correlation: float
    detail_correlation: float
    inlier_ratio: float
    inliers: int
    inlier_confidence: float
    dense_fit: float
    dense_rmse: float
    mirror_rigid: float

    def features(self) -> dict[str, float]:
        """The verifier's inputs by name (:data:`FEATURES`). Shares enter as logarithms (a floor keeps
        0 finite): a linear model of logs is a product of factors, so one very bad number can outweigh
        several good ones, as a rule of thresholds does - the linear shares fitted worse (docs/acceptance.md)."""
        log_free, log_consistent = np.log(self.free_space + 0.01), np.log(self.consistent + 0.01)
        return {
            "log_free_space": float(log_free),
            "log_consistent": float(log_consistent),
            "correlation": float(self.correlation),
            "log_inlier_ratio": float(np.log(self.inlier_ratio + 0.005)),
            "log_inliers": float(np.log1p(self.inliers)),
            "inlier_confidence": float(self.inlier_confidence),
            "log_dense_fit": float(np.log(self.dense_fit + 0.01)),
            "dense_rmse": float(self.dense_rmse),
            "free_per_consistent": float(log_free - log_consistent),
            "log_mirror_rigid": float(max(self.mirror_rigid, MIRROR_RIGID_FLOOR)),
        }

    def to_json(self) -> dict[str, float]:
        return {k: (int(v) if k == "inliers" else round(float(v), 4)) for k, v in asdict(self).items()}


FEATURES = (
    "log_free_space",
    "log_consistent",
    "correlation",
    "log_inlier_ratio",
    "log_inliers",
    "inlier_confidence",
    "log_dense_fit",
    "dense_rmse",
    "free_per_consistent",
    "log_mirror_rigid",
)
# the direction in which each feature speaks for a pose: +1 more of it is better evidence, -1 less
# is. ``bench verifier --weights monotone`` fits the weights within these signs, so that no accident
# of the calibration pairs makes worse evidence raise p(right) (the free fit gives the dense fit a
# negative weight: the planted poses that ICP locked onto a wall fit tightly). Measured, it kept the
# unseen desk's right answers and lost the kitchen's, so the default fit is free (docs/acceptance.md)
FEATURE_SIGNS = {
    "log_free_space": -1,
    "log_consistent": 1,
    "correlation": 1,
    "log_inlier_ratio": 1,
    "log_inliers": 1,
    "inlier_confidence": 1,
    "log_dense_fit": 1,
    "dense_rmse": -1,
    "free_per_consistent": -1,
    "log_mirror_rigid": -1,
}
# what the learned correspondences say about a pose: it depends on the model that made them, so it
# means less on a scene the model never saw, and it weighs a classical pose by its agreement with them
MATCH_FEATURES = ("log_inlier_ratio", "log_inliers", "inlier_confidence", "log_mirror_rigid")
# what the two frames alone say about a pose: the same for any model and any candidate
FRAME_FEATURES = tuple(k for k in FEATURES if k not in MATCH_FEATURES)
# the evidence a verifier may be fitted on (``bench verifier --evidence``), by name
EVIDENCE_SETS = {"frames": FRAME_FEATURES, "frames+matches": FEATURES}


def pose_evidence(
    ref_view: DepthView,
    src_view: DepthView,
    T: np.ndarray,
    correspondences: tuple[np.ndarray, np.ndarray, np.ndarray] | None,
    acceptance_radius_m: float,
    ref_tree: Any,
    src_cloud: np.ndarray,
    handedness: float | None = None,
) -> PoseEvidence:
    """The evidence for ``T`` (4, 4, src -> ref, metres).

    Args:
        ref_view, src_view: the frames' depth views.
        correspondences: (ref (C, 3), src (C, 3) metres, scores (C,)) learned correspondences, or None.
        acceptance_radius_m: a correspondence is an inlier within this residual.
        ref_tree: a KD-tree (scipy ``cKDTree``) of the reference's dense cloud, metres.
        src_cloud: (N, 3) the source's dense cloud, metres (the first :data:`MAX_EVIDENCE_POINTS`
            evenly spaced rows are used).
        handedness: the correspondences' :func:`handedness` when already known (it does not depend
            on the pose: a caller judging many poses of one set computes it once); None computes it.
    """
    agreement = view_agreement(ref_view, src_view, T)
    ratio, count, confidence, mirror = 0.0, 0, 0.0, 0.0
    if correspondences is not None and len(correspondences[2]):
        ref_pts, src_pts, scores = correspondences
        mirror = handedness_of(correspondences, acceptance_radius_m) if handedness is None else handedness
        residual = np.linalg.norm(transform_points(T, np.asarray(src_pts, np.float64)) - ref_pts, axis=1)
        inlier = residual < acceptance_radius_m
        count = int(inlier.sum())
        ratio = count / len(scores)
        confidence = float(np.mean(scores[inlier])) if count else 0.0
    fit, rmse = _dense_fit(ref_tree, src_cloud, T)
    return PoseEvidence(
        agreement.free_space,
        agreement.consistent,
        agreement.correlation,
        agreement.detail_correlation,
        ratio,
        count,
        confidence,
        fit,
        rmse,
        mirror,
    )


def handedness_of(correspondences: tuple[np.ndarray, np.ndarray, np.ndarray] | None, radius_m: float) -> float:
    """:class:`PoseEvidence.mirror_rigid` of (ref (C, 3), src (C, 3) metres, scores (C,)) correspondences:
    :func:`runtime.mirror_check.mirror_support`'s log ratio, 0 without any (about 10 ms,
    docs/latency.md)."""
    if correspondences is None or not len(correspondences[2]):
        return 0.0
    return mirror_support(*correspondences, radius_m).log_ratio


def _dense_fit(tree: Any, src_cloud: np.ndarray, T: np.ndarray) -> tuple[float, float]:
    """(share of the source points with a reference partner within the radius, their RMSE / radius)."""
    step = max(1, len(src_cloud) // MAX_EVIDENCE_POINTS)
    moved = transform_points(T, np.asarray(src_cloud[::step], np.float64))
    dist, _ = tree.query(moved, k=1, distance_upper_bound=DENSE_FIT_RADIUS_M)
    met = np.isfinite(dist)
    if not met.any():
        return 0.0, 0.0
    return float(met.mean()), float(np.sqrt(np.mean(dist[met] ** 2)) / DENSE_FIT_RADIUS_M)


@dataclass(frozen=True)
class Verdict:
    """The verifier on one pose: p(right), why it is refused ('' when accepted), the evidence, and
    which judge accepted it ("verifier", or "view rule" for a pose the verifier refused and the view
    rule's thresholds kept: runtime.acceptance.AcceptanceRule.keeps_rigid_view; "" when refused)."""

    p_right: float
    reason: str
    evidence: PoseEvidence
    accepted_by: str = ""

    @property
    def accepted(self) -> bool:
        return not self.reason

    def to_json(self) -> dict[str, Any]:
        return {"p_right": round(float(self.p_right), 4), "accepted_by": self.accepted_by, **self.evidence.to_json()}


@dataclass(frozen=True)
class PoseVerifier:
    """p(right | evidence) = sigmoid(sum_k w_k (x_k - mean_k) / scale_k + bias); a pose is accepted
    when p >= ``threshold``. ``weights``, ``mean`` and ``scale`` are keyed by the features it reads:
    any non-empty subset of :data:`FEATURES` (e.g. one of :data:`EVIDENCE_SETS`)."""

    weights: Mapping[str, float]
    mean: Mapping[str, float]
    scale: Mapping[str, float]
    bias: float
    threshold: float

    def __post_init__(self) -> None:
        if not isinstance(self.weights, Mapping) or not self.weights or set(self.weights) - set(FEATURES):
            got = ", ".join(sorted(self.weights)) if isinstance(self.weights, Mapping) else type(self.weights).__name__
            raise ConfigError(
                f"verifier weights: expected a number for some of {', '.join(FEATURES)}, got {got or 'none'}"
            )
        for name in ("weights", "mean", "scale"):
            given = getattr(self, name)
            if not isinstance(given, Mapping) or set(given) != set(self.weights):
                raise ConfigError(
                    f"verifier {name}: expected a number for each of {', '.join(self.features)}, "
                    f"got {', '.join(sorted(given)) if isinstance(given, Mapping) else type(given).__name__}"
                )
            for key, value in given.items():
                if isinstance(value, bool) or not isinstance(value, (int, float)) or not np.isfinite(value):
                    raise ConfigError(f"verifier {name}.{key}: expected a finite number, got {value!r}")
        if any(self.scale[k] <= 0 for k in self.features):
            raise ConfigError("verifier scale: every feature's scale must be > 0")
        if not 0.0 < float(self.threshold) < 1.0:
            raise ConfigError(f"verifier threshold: expected a probability in (0, 1), got {self.threshold!r}")

    @property
    def features(self) -> tuple[str, ...]:
        """The features it reads, in :data:`FEATURES` order."""
        return tuple(k for k in FEATURES if k in self.weights)

    def _terms(self, evidence: PoseEvidence) -> dict[str, float]:
        x = evidence.features()
        return {k: self.weights[k] * (x[k] - self.mean[k]) / self.scale[k] for k in self.features}

    def probability(self, evidence: PoseEvidence) -> float:
        """p(right) in [0, 1]."""
        logit = float(self.bias) + sum(self._terms(evidence).values())
        return float(1.0 / (1.0 + np.exp(-np.clip(logit, -60.0, 60.0))))

    def rejection(self, evidence: PoseEvidence) -> str | None:
        """Why the pose is not trusted (p below the threshold, and the evidence that weighs most
        against it), or None when it is."""
        p = self.probability(evidence)
        if p >= self.threshold:
            return None
        x, terms = evidence.features(), self._terms(evidence)
        # name what weighs against the pose: a feature the fit gave no weight says nothing either way
        weighed = [k for k in terms if self.weights[k] != 0.0] or list(terms)
        against = sorted(weighed, key=terms.__getitem__)[:2]
        told = ", ".join(f"{k} {x[k]:.3g}" for k in against)
        return (
            f"not accepted: the verifier gives p(right) {p:.2f} (at least {self.threshold:.2f}); most against: "
            f"{told} (the frames may not show the same place, or the pose is off)"
        )

    def to_json(self) -> dict[str, Any]:
        return {
            "features": list(self.features),
            "weights": {k: float(self.weights[k]) for k in self.features},
            "mean": {k: float(self.mean[k]) for k in self.features},
            "scale": {k: float(self.scale[k]) for k in self.features},
            "bias": float(self.bias),
            "threshold": float(self.threshold),
        }

    @classmethod
    def from_json(cls, data: Any, where: str = "acceptance.verifier") -> PoseVerifier:
        """The verifier from its :meth:`to_json` form; ConfigError naming ``where`` and the field otherwise."""
        if not isinstance(data, dict):
            raise ConfigError(f"{where}: expected a mapping, got {type(data).__name__}")
        expected = {"features", "weights", "mean", "scale", "bias", "threshold"}
        if set(data) - {"calibration"} != expected:
            raise ConfigError(
                f"{where}: expected the fields {', '.join(sorted(expected))}, got {', '.join(sorted(data)) or 'none'}"
            )
        named = data["features"]
        if not isinstance(named, list) or not named or not set(map(str, named)) <= set(FEATURES):
            raise ConfigError(
                f"{where}.features: this runtime computes {', '.join(FEATURES)}; the bundle's verifier reads "
                f"{', '.join(map(str, named)) if isinstance(named, list) else named!r} (remove acceptance.verifier "
                "from the manifest, then fit it again with `dinoreg-edge bench verifier --write-bundle`)"
            )
        if isinstance(data["weights"], dict) and set(named) != set(data["weights"]):
            raise ConfigError(
                f"{where}.features: names {', '.join(map(str, named))}, but the weights are for "
                f"{', '.join(sorted(data['weights']))}"
            )
        for key in ("bias", "threshold"):
            if isinstance(data[key], bool) or not isinstance(data[key], (int, float)):
                raise ConfigError(f"{where}.{key}: expected a number, got {data[key]!r}")
        try:
            return cls(data["weights"], data["mean"], data["scale"], float(data["bias"]), float(data["threshold"]))
        except ConfigError as exc:
            raise ConfigError(f"{where}: {exc}") from None


def lowest_threshold(p_wrong: np.ndarray, share: float) -> float:
    """The lowest threshold at which at most ``share`` of ``p_wrong`` ((N,) the wrong poses' p) pass
    (1e-3 when all may)."""
    ordered = np.sort(p_wrong)[::-1]
    allowed = int(np.floor(share * len(ordered)))
    return float(np.nextafter(ordered[allowed], 1.0)) if allowed < len(ordered) else 1e-3
