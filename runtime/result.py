"""The outcome of one pair: :class:`RegistrationResult`, built only by its keyword factories.

``registered`` (an accepted estimate), ``failed`` (no estimate, or one the acceptance rule refused) and
``from_tracking`` (a verified motion prediction). A failed result's ``T`` is always the identity; the
estimate it refused, if any, is kept in ``T_lgr`` and ``refinement`` for diagnosis (docs/design.md,
"The pair and the stream").
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from dinoreg_edge.runtime.matching import Correspondences
from dinoreg_edge.runtime.stage_timer import pair_timings
from dinoreg_edge.runtime.tracking import TrackOutcome


@dataclass(frozen=True)
class FrameStages:
    """The per-frame stage timings (ms) a pair's result reports: the reference's and the source's."""

    ref: dict[str, float] = field(default_factory=dict)
    src: dict[str, float] = field(default_factory=dict)


@dataclass(frozen=True)
class PairEstimate:
    """What a pair's steps found, for a result: the correspondences (metres), the inlier mask (C,)
    under the pose returned, the selected superpoint pairs (P, 2), LGR's estimate (4, 4), what the ICP
    refinement did (or None) and the model scale."""

    correspondences: Correspondences
    inlier_mask: np.ndarray
    superpoint_pairs: np.ndarray
    T_lgr: np.ndarray
    refinement: dict[str, Any] | None
    model_scale: float


@dataclass
class RegistrationResult:
    """Outcome of one pair: ``T`` maps src points into the ref frame (p_ref = R p_src + t).

    Attributes:
        status: 'ok' or 'failed'; ``reason`` says why it failed (empty when ok).
        T: (4, 4) float64 (identity when failed).
        ref_points, src_points: (C, 3) correspondences (metres, each in its own frame); scores (C,).
        inlier_mask: (C,) bool, correspondences within the acceptance radius under the estimate.
        inliers: inlier count; num_correspondences: C.
        confidence: inlier ratio in [0, 1] (0 when no estimate passed LGR).
        superpoint_pairs: (P, 2) selected (ref, src) superpoint indices.
        pair_ms: the pair's own stage timings (fusion, matching, LGR, ICP, acceptance, tracking).
        frame_ms: the frames' stage timings reported with it (:class:`FrameStages`).
        T_lgr: (4, 4) the LGR estimate before refinement (None when failed before LGR).
        refinement: what the ICP refinement did (:meth:`runtime.icp.IcpOutcome.to_json`), or None
            when it did not run (``refine='off'`` or a failed LGR).
        patch_index: (C,) the row of ``superpoint_pairs`` each correspondence came from (None when
            failed before correspondences).
        tracking: what tracking did (:meth:`runtime.tracking.TrackOutcome.to_json`) in a stream, or None.
        model_scale: the model scale the pair was registered at (:mod:`runtime.model_scale`); the
            pose and the correspondences are in metres whatever it is.
        first_model_scale: the coarser scale tried first when ICP did not verify its estimate and the
            pair was registered again at ``model_scale`` (its pair stage timings are added to
            ``pair_ms``); equal to ``model_scale`` when only the first answer was trusted and kept;
            None when the pair ran at one scale.
        method: where ``T`` came from: 'learned' (the model), 'classical' (the FPFH + RANSAC second
            opinion, :mod:`runtime.classical`) or 'tracked' (a verified motion prediction).
        candidates: when the classical second opinion ran, each candidate's verdict
            (``{"learned": {...}, "classical": {...}}``); None otherwise.
        verification: the pose verifier's verdict on the learned estimate (p(right) and its evidence,
            :class:`runtime.verifier.Verdict`), or None when no verifier judged it.
    """

    status: str
    reason: str
    T: np.ndarray
    ref_points: np.ndarray
    src_points: np.ndarray
    scores: np.ndarray
    inlier_mask: np.ndarray
    inliers: int
    num_correspondences: int
    confidence: float
    superpoint_pairs: np.ndarray
    pair_ms: dict[str, float] = field(default_factory=dict)
    frame_ms: FrameStages = field(default_factory=FrameStages)
    T_lgr: np.ndarray | None = None
    refinement: dict[str, Any] | None = None
    patch_index: np.ndarray | None = None
    tracking: dict[str, Any] | None = None
    model_scale: float = 1.0
    first_model_scale: float | None = None
    method: str = "learned"
    candidates: dict[str, Any] | None = None
    verification: dict[str, Any] | None = None

    @property
    def ok(self) -> bool:
        return self.status == "ok"

    @property
    def tracked(self) -> bool:
        """Whether the pose came from tracking (a verified prediction) rather than the model."""
        return bool(self.tracking is not None and self.tracking.get("accepted"))

    @property
    def timings_ms(self) -> dict[str, float]:
        """Every stage as one ``{name: ms}``: the frames' as ``ref_<stage>`` / ``src_<stage>``, then the pair's."""
        return pair_timings(self.pair_ms, self.frame_ms.ref, self.frame_ms.src)

    # ------------------------------------------------------------------ factories
    @classmethod
    def registered(
        cls, T: np.ndarray, estimate: PairEstimate, pair_ms: dict[str, float], frame_ms: FrameStages
    ) -> RegistrationResult:
        """An accepted estimate: ``T`` (4, 4) with the pair's correspondences and the inliers under it."""
        return cls._with_estimate("ok", "", T, estimate, pair_ms, frame_ms)

    @classmethod
    def refused(
        cls, reason: str, estimate: PairEstimate, pair_ms: dict[str, float], frame_ms: FrameStages
    ) -> RegistrationResult:
        """An estimate the acceptance rule does not trust: failed, ``T`` the identity; the estimate is
        kept in ``T_lgr`` / ``refinement`` and the inliers are counted under it."""
        return cls._with_estimate("failed", reason, np.eye(4), estimate, pair_ms, frame_ms)

    @classmethod
    def _with_estimate(
        cls,
        status: str,
        reason: str,
        T: np.ndarray,
        estimate: PairEstimate,
        pair_ms: dict[str, float],
        frame_ms: FrameStages,
    ) -> RegistrationResult:
        corr, count = estimate.correspondences, int(estimate.inlier_mask.sum())
        return cls(
            status=status,
            reason=reason,
            T=T,
            ref_points=corr.ref_points,
            src_points=corr.src_points,
            scores=corr.scores,
            inlier_mask=estimate.inlier_mask,
            inliers=count,
            num_correspondences=len(corr),
            confidence=count / len(corr),
            superpoint_pairs=estimate.superpoint_pairs,
            pair_ms=dict(pair_ms),
            frame_ms=frame_ms,
            T_lgr=estimate.T_lgr,
            refinement=estimate.refinement,
            patch_index=corr.patch_index,
            model_scale=estimate.model_scale,
        )

    @classmethod
    def failed(
        cls,
        reason: str,
        *,
        model_scale: float = 1.0,
        pair_ms: dict[str, float] | None = None,
        frame_ms: FrameStages | None = None,
        superpoint_pairs: np.ndarray | None = None,
        correspondences: Correspondences | None = None,
        inlier_mask: np.ndarray | None = None,
        T_lgr: np.ndarray | None = None,
    ) -> RegistrationResult:
        """No estimate to return: ``T`` the identity; what the pair got as far as it went is kept
        (the superpoint pairs, the correspondences and LGR's inliers among them, LGR's estimate)."""
        z3 = np.zeros((0, 3))
        mask = np.zeros(0, bool) if inlier_mask is None else inlier_mask
        return cls(
            status="failed",
            reason=reason,
            T=np.eye(4),
            ref_points=z3 if correspondences is None else correspondences.ref_points,
            src_points=z3 if correspondences is None else correspondences.src_points,
            scores=np.zeros(0) if correspondences is None else correspondences.scores,
            inlier_mask=mask,
            inliers=int(mask.sum()),
            num_correspondences=0 if correspondences is None else len(correspondences),
            confidence=0.0,
            superpoint_pairs=np.zeros((0, 2), np.int64) if superpoint_pairs is None else superpoint_pairs,
            pair_ms=dict(pair_ms or {}),
            frame_ms=frame_ms or FrameStages(),
            T_lgr=T_lgr,
            model_scale=model_scale,
        )

    @classmethod
    def from_tracking(cls, outcome: TrackOutcome, pair_ms: dict[str, float]) -> RegistrationResult:
        """An accepted tracking outcome: ``inliers`` = overlapping src points, ``confidence`` = their
        share; no learned correspondences."""
        z3 = np.zeros((0, 3))
        return cls(
            status="ok",
            reason="",
            T=outcome.T,
            ref_points=z3,
            src_points=z3,
            scores=np.zeros(0),
            inlier_mask=np.zeros(0, bool),
            inliers=outcome.paired,
            num_correspondences=0,
            confidence=outcome.fitness,
            superpoint_pairs=np.zeros((0, 2), np.int64),
            pair_ms=dict(pair_ms),
            tracking=outcome.to_json(),
            method="tracked",
        )

    @classmethod
    def classical(
        cls, T: np.ndarray, inliers: int, fitness: float, learned: RegistrationResult, candidates: dict[str, Any]
    ) -> RegistrationResult:
        """The classical candidate ``T`` (4, 4), verified, returned in place of the refused ``learned``
        result: ``inliers`` = RANSAC's inliers, ``confidence`` = the ICP fitness; the learned estimate
        stays in ``T_lgr`` / ``refinement``, its timings and model scale are kept."""
        z3 = np.zeros((0, 3))
        return dataclasses.replace(
            learned,
            status="ok",
            reason="",
            T=T,
            ref_points=z3,
            src_points=z3,
            scores=np.zeros(0),
            inlier_mask=np.zeros(0, bool),
            inliers=int(inliers),
            num_correspondences=0,
            confidence=float(fitness),
            patch_index=None,
            method="classical",
            candidates=candidates,
        )

    # ------------------------------------------------------------------ derived results
    def after_first_try(self, first: RegistrationResult) -> RegistrationResult:
        """This result of a second try, with the first try's scale and pair stages added (its
        frames' stages are in this result's frame stages already: they accumulate per frame)."""
        merged = dict(self.pair_ms)
        for name, ms in first.pair_ms.items():
            merged[name] = merged.get(name, 0.0) + ms
        return dataclasses.replace(self, pair_ms=merged, first_model_scale=first.model_scale)

    def with_timings(
        self, frame_ms: FrameStages, pair_ms: dict[str, float] | None = None, tracking: dict[str, Any] | None = None
    ) -> RegistrationResult:
        """This result reporting other frame stages (a stream reports what ran in its call), and with
        extra pair stages and a tracking outcome when given."""
        extra = {} if pair_ms is None else pair_ms
        return dataclasses.replace(
            self,
            frame_ms=frame_ms,
            pair_ms={**self.pair_ms, **extra},
            tracking=self.tracking if tracking is None else tracking,
        )

    def to_json(self) -> dict[str, Any]:
        return {
            "status": self.status,
            "reason": self.reason,
            "T": self.T.tolist(),
            "inliers": int(self.inliers),
            "num_correspondences": int(self.num_correspondences),
            "confidence": float(self.confidence),
            "timings_ms": {k: round(v, 3) for k, v in self.timings_ms.items()},
            "T_lgr": None if self.T_lgr is None else self.T_lgr.tolist(),
            "refinement": self.refinement,
            "model_scale": float(self.model_scale),
            **({} if self.first_model_scale is None else {"first_model_scale": float(self.first_model_scale)}),
            **({} if self.tracking is None else {"tracking": self.tracking}),
            "method": self.method,
            **({} if self.candidates is None else {"candidates": self.candidates}),
            **({} if self.verification is None else {"verification": self.verification}),
        }
