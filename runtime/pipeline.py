"""The torch-free pair registration over an exported bundle (docs/design.md, "The pair and the stream").

:class:`Registrar` prepares frames (:mod:`runtime.frame_preparer`, one preparer per input kind) and
registers a pair as named steps, each a short method, in the order :meth:`Registrar.register_at`
calls them: prepare (both frames' model stages at the pair's model scale) -> geometric -> fuse ->
match coarse -> match fine -> estimate (LGR) -> refine (verified ICP) -> accept (the bundle's rule).
A step that cannot go on raises :class:`PairFailed`; the pair is then ``failed`` with the reason and
what it found so far. :meth:`Registrar.register` adds the second opinion: when ICP does not verify an
estimate of a coarse automatic model scale, the pair is registered again at scale 1.

Streams (one frame after another, tracking, keyframes) are :class:`runtime.stream.StreamRegistrar`.
"""

from __future__ import annotations

import dataclasses
import functools
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path
from typing import Any

import numpy as np

from dinoreg_edge.errors import ConfigError, GeometryError, InputError
from dinoreg_edge.runtime.acceptance import AcceptanceRule, free_space_violation
from dinoreg_edge.runtime.bundle import Bundle
from dinoreg_edge.runtime.classical import MIN_RANSAC_INLIERS, ClassicalSettings, classical_estimate
from dinoreg_edge.runtime.feeds import fine_feeds, fusion_feeds, patch_points
from dinoreg_edge.runtime.frame_preparer import FramePreparer, ViewNeeds
from dinoreg_edge.runtime.frames import CloudInput, FrameInput, LidarInput, PreparedFrame, RgbdInput
from dinoreg_edge.runtime.icp import IcpSettings, IcpTarget, cap_points, coarse_to_fine_icp, refine_with_icp
from dinoreg_edge.runtime.lgr import inlier_mask, local_to_global_registration
from dinoreg_edge.runtime.matching import Correspondences, extract_correspondences, superpoint_matching
from dinoreg_edge.runtime.model_scale import pose_to_metres, to_metres
from dinoreg_edge.runtime.model_spec import RuntimeModelSpec
from dinoreg_edge.runtime.result import FrameStages, PairEstimate, RegistrationResult
from dinoreg_edge.runtime.settings import AcceptanceMode, FallbackMode, RefineMode, RegistrationSettings
from dinoreg_edge.runtime.stage_timer import StageTimer
from dinoreg_edge.runtime.tracking import TrackingSettings, TrackOutcome, track_with_icp
from dinoreg_edge.runtime.verifier import Verdict, pose_evidence
from dinoreg_edge.runtime.view_check import view_agreement

MIN_INLIERS = 3

__all__ = ["PairFailed", "PreparedFrame", "Registrar", "RegistrationResult"]


class PairFailed(Exception):
    """A pair step cannot go on: ``reason``, and what the pair found up to that step (the keywords of
    :meth:`RegistrationResult.failed`)."""

    def __init__(self, reason: str, **found: Any) -> None:
        super().__init__(reason)
        self.reason, self.found = reason, found


class Registrar:
    """Pairwise registration with a bundle on the CPU thread budget.

    Args:
        bundle: a :class:`Bundle` or a bundle folder.
        settings: the :class:`~dinoreg_edge.runtime.settings.RegistrationSettings` (default: its
            defaults); ``changes`` (keywords of its fields, e.g. ``threads=1, refine="off"``) are
            applied on top. With ``refine`` off, ``model_scale`` auto keeps scale 1 (nothing would
            verify a coarse estimate). ``threads`` is not applied to a given Bundle's sessions.
        acceptance_rule: an explicit :class:`AcceptanceRule` (or None: accept every estimate) instead
            of the one ``settings.acceptance`` selects (the rule calibrated for this bundle and stored
            in its manifest, none when the manifest has none, or none when the mode is off).
    """

    def __init__(
        self,
        bundle: Bundle | str | Path,
        settings: RegistrationSettings | None = None,
        *,
        acceptance_rule: AcceptanceRule | None | str = "bundle",
        **changes: Any,
    ) -> None:
        settings = (settings or RegistrationSettings()).registration()
        self.settings = settings.replace(**changes) if changes else settings
        self.refine, self.threads, self.max_points = (
            self.settings.refine,
            self.settings.threads,
            self.settings.max_points,
        )
        self.model_scale = self.settings.scale_rule
        if self.refine is RefineMode.OFF:  # a coarse scale only where ICP can verify its estimate
            self.model_scale = self.model_scale.unverified()
        self.bundle = (
            bundle
            if isinstance(bundle, Bundle)
            else Bundle(bundle, threads=self.threads, bounded_memory=self.settings.bounded_memory)
        )
        self.acceptance = self._acceptance_rule(acceptance_rule)
        self.spec = RuntimeModelSpec.from_config(self.bundle.config)
        self.icp = IcpSettings.for_model(
            self.spec.acceptance_radius, self.spec.positive_radius, self.spec.pyramid.voxel_size
        )
        view_rule = None if self.acceptance is None else self.acceptance.view
        verifier = None if self.acceptance is None else self.acceptance.verifier
        self.tracking = TrackingSettings.for_model(self.icp, view_rule)
        # the exported embedding tables cover superpoint distances up to this (model units)
        self.max_extent_m = float(self.bundle.manifest.model.get("max_superpoint_distance_m") or np.inf)
        self.preparer = FramePreparer(
            self.bundle,
            self.spec,
            self.icp,
            self.refine is RefineMode.ICP,
            self.model_scale,
            self.max_points,
            ViewNeeds(
                view_rule is not None or verifier is not None,
                view_rule is not None and view_rule.min_detail_correlation > -1.0,  # the verifier does not read it
            ),
        )
        self.classical = ClassicalSettings()
        self._pair_pool: ThreadPoolExecutor | None = None  # prepare_rgbd_pair's two workers, made on first use

    def _acceptance_rule(self, rule: AcceptanceRule | None | str) -> AcceptanceRule | None:
        """The rule in force: 'bundle' -> the bundle's own when the settings turn it on, else ``rule``."""
        if isinstance(rule, str) and rule == "bundle":
            mode, stored = self.settings.acceptance, self.bundle.acceptance
            if mode is AcceptanceMode.OFF or stored is None:
                return None
            return dataclasses.replace(stored, verifier=None) if mode is AcceptanceMode.VIEW_RULE else stored
        if rule is not None and not isinstance(rule, AcceptanceRule):
            raise ConfigError(f"acceptance_rule must be 'bundle', None or an AcceptanceRule, got {rule!r}")
        return rule

    # ------------------------------------------------------------------ per frame
    def prepare(self, inputs: FrameInput, lazy: bool = False, scale: float | None = None) -> PreparedFrame:
        """Any kind of frame (:data:`runtime.frames.FrameInput`) -> :class:`PreparedFrame`; an RGB-D
        frame with ``lazy`` gets only what tracking needs (the model's stages run when a pair needs
        them), else its model stages at ``scale`` (default: the coarsest the frame allows)."""
        return self.preparer.prepare(inputs, lazy, scale)

    def prepare_rgbd(
        self,
        color_bgr: np.ndarray | None,
        depth_m: np.ndarray,
        K: np.ndarray,
        pixel_noise: np.ndarray | None = None,
        seed: int = 0,
        min_depth: float = 0.1,
        max_depth: float = 6.0,
        T_color_depth: np.ndarray | None = None,
        lazy: bool = False,
        scale: float | None = None,
    ) -> PreparedFrame:
        """Colour (H, W, 3) uint8 BGR + depth (H, W) m + K (3, 3) -> :class:`PreparedFrame`
        (:class:`~dinoreg_edge.runtime.frames.RgbdInput` for the arguments; ``lazy`` and ``scale`` as
        in :meth:`prepare`)."""
        inputs = RgbdInput(color_bgr, depth_m, K, pixel_noise, seed, min_depth, max_depth, T_color_depth)
        return self.prepare(inputs, lazy, scale)

    def prepare_cloud(
        self,
        points_cam: np.ndarray,
        color_bgr: np.ndarray | None,
        K: np.ndarray,
        image_hw: tuple[int, int],
        pixel_noise: np.ndarray | None = None,
    ) -> PreparedFrame:
        """A ready-made camera-frame cloud (N, 3) metres + its colour image (:class:`CloudInput`),
        prepared at the fixed model scale, or at 1 with 'auto' (no depth to choose from)."""
        return self.prepare(CloudInput(points_cam, color_bgr, K, image_hw, pixel_noise))

    def prepare_lidar(
        self,
        color_bgr: np.ndarray | None,
        points_lidar: np.ndarray,
        K: np.ndarray,
        T_cam_lidar: np.ndarray,
        image_hw: tuple[int, int] | None = None,
        pixel_noise: np.ndarray | None = None,
        seed: int = 0,
    ) -> PreparedFrame:
        """Camera + LiDAR frame (:class:`LidarInput`): points (N, 3) in the LiDAR frame, cropped to the
        camera's field of view; the registration then runs in the LiDAR frame."""
        return self.prepare(LidarInput(color_bgr, points_lidar, K, T_cam_lidar, image_hw, pixel_noise, seed))

    def complete(self, frame: PreparedFrame, scale: float | None = None) -> PreparedFrame:
        """Run an RGB-D frame's model stages at model ``scale`` (default: its own limit), in place
        (:meth:`FramePreparer.complete`)."""
        return self.preparer.complete(frame, scale)

    # ------------------------------------------------------------------ per pair
    def register(self, ref: PreparedFrame, src: PreparedFrame) -> RegistrationResult:
        """Register ``src`` to ``ref``; data-dependent failures give a 'failed' result.

        Both frames run the model at the pair's model scale (:meth:`pair_scale`); the network's output
        is in model units, the pose, the correspondences, ICP and the acceptance rule in metres. When
        ICP does not verify an estimate of a coarse automatic scale, the pair is registered again at
        scale 1 and that result is returned (``first_model_scale`` says so). When the learned answer is
        refused and ``fallback`` is 'classical', the classical second opinion runs
        (:meth:`_classical_step`); its pose, when verified, is returned instead (``method='classical'``).
        """
        learned = self._learned(ref, src)
        if learned.ok or self.settings.fallback is FallbackMode.OFF:
            return learned
        return self._classical_step(ref, src, learned)

    def _learned(self, ref: PreparedFrame, src: PreparedFrame) -> RegistrationResult:
        """The model's answer: at the pair's model scale, and again at scale 1 when ICP does not verify
        a coarse automatic estimate."""
        first = self.register_at(ref, src, self.pair_scale(ref, src))
        again = self._second_opinion_scale(first, ref, src)
        if again is None:
            return first
        self._both_frames(self.complete, (ref, again), (src, again))
        second = self.register_at(ref, src, again).after_first_try(first)
        if first.ok and not second.ok:  # ICP asked again, but only the first answer is trusted
            return dataclasses.replace(first, pair_ms=second.pair_ms, first_model_scale=first.model_scale)
        return second

    def register_at(self, ref: PreparedFrame, src: PreparedFrame, scale: float) -> RegistrationResult:
        """One try at model ``scale``, step by step (docs/design.md, steps 5-12)."""
        self._prepare_step(ref, src, scale)
        timer, frames = StageTimer(), FrameStages(ref.timer.ms, src.timer.ms)
        try:
            features = self._geometric_step(ref, src, timer)
            self._check_extent(ref, src, scale)
            fused = self._fuse_step(ref, src, features, timer)
            pairs = self._match_coarse_step(ref, src, fused, timer)
            corr = self._match_fine_step(ref, src, features, pairs, scale, timer)
            T_lgr = self._estimate_step(corr, pairs, scale, timer)
            T, refinement = self._refine_step(ref, src, T_lgr, corr, timer)
            estimate = PairEstimate(corr, np.zeros(0, bool), pairs, T_lgr, refinement, scale)
            return self._accept_step(ref, src, T, estimate, timer, frames)
        except PairFailed as failure:
            return RegistrationResult.failed(
                failure.reason, model_scale=scale, pair_ms=timer.ms, frame_ms=frames, **failure.found
            )

    def _prepare_step(self, ref: PreparedFrame, src: PreparedFrame, scale: float) -> None:
        """Both frames' model stages at the pair's scale (a lazy frame's first, a frame's again at another scale)."""
        self.complete(ref, scale)
        self.complete(src, scale)

    def _geometric_step(self, ref: PreparedFrame, src: PreparedFrame, timer: StageTimer) -> list[tuple]:
        """Per frame (coarse (M, C_c), fine (N_1, C_f)) geometric features: the frames' own for a
        per-frame-normalised bundle, else the geometric subgraph on the pair, stacked."""
        if self.spec.norm_mode == "frame":
            return [(ref.coarse, ref.fine), (src.coarse, src.fine)]
        with timer.stage("geometric"):
            return self.preparer.geometric([ref.geometry, src.geometry])

    def _check_extent(self, ref: PreparedFrame, src: PreparedFrame, scale: float) -> None:
        """Both clouds within the distances the bundle's embedding tables cover (model units)."""
        for which, g in (("reference", ref.geometry), ("source", src.geometry)):
            extent = float(np.linalg.norm(g.superpoints.max(axis=0) - g.superpoints.min(axis=0)))
            if extent > self.max_extent_m:
                raise PairFailed(
                    f"the {which} cloud spans {extent * scale:.1f} m, more than the {self.max_extent_m * scale:.0f} m "
                    f"this bundle's embedding tables cover at model scale {scale:g} (crop the cloud or re-export "
                    "with a larger max distance)"
                )

    def _fuse_step(self, ref: PreparedFrame, src: PreparedFrame, features: list[tuple], timer: StageTimer) -> tuple:
        """The fusion subgraph: (M_ref, C), (M_src, C) fused superpoint features."""
        (ref_coarse, _), (src_coarse, _) = features
        windows = (ref.windows, src.windows) if self.spec.has_visual else None
        with timer.stage("fusion"):
            return self.bundle.run("fusion", fusion_feeds(ref_coarse, src_coarse, ref.geometry, src.geometry, windows))

    def _match_coarse_step(self, ref: PreparedFrame, src: PreparedFrame, fused: tuple, timer: StageTimer) -> np.ndarray:
        """(P, 2) int64 the selected (ref, src) superpoint pairs; none matched -> :class:`PairFailed`."""
        s = self.spec
        with timer.stage("coarse_matching"):
            ri, si, _ = superpoint_matching(
                fused[0],
                fused[1],
                s.num_correspondences,
                s.dual_normalization,
                ref.geometry.node_masks,
                src.geometry.node_masks,
            )
            pairs = np.stack([ri, si], axis=1).astype(np.int64)
        if len(pairs) == 0:
            raise PairFailed("no superpoint pair could be matched", superpoint_pairs=pairs)
        return pairs

    def _match_fine_step(
        self,
        ref: PreparedFrame,
        src: PreparedFrame,
        features: list[tuple],
        pairs: np.ndarray,
        scale: float,
        timer: StageTimer,
    ) -> Correspondences:
        """The fine subgraph on the selected patches, then point correspondences in metres; fewer
        than :data:`MIN_INLIERS` -> :class:`PairFailed`."""
        s, (_, ref_fine), (_, src_fine) = self.spec, *features
        rg, sg, ri, si = ref.geometry, src.geometry, pairs[:, 0], pairs[:, 1]
        with timer.stage("fine_matching"):
            feeds = fine_feeds(ref_fine, src_fine, rg, sg, ri, si)
            log_probs = self.bundle.run("fine", feeds)[0]
        with timer.stage("correspondences"):
            ref_pts, src_pts = to_metres(patch_points(rg, ri), scale), to_metres(patch_points(sg, si), scale)
            corr = extract_correspondences(
                log_probs,
                ref_pts,
                src_pts,
                feeds["ref_knn_masks"],
                feeds["src_knn_masks"],
                topk=s.topk,
                threshold=s.confidence_threshold,
                mutual=s.mutual,
            )
        if len(corr) < MIN_INLIERS:
            raise PairFailed(
                f"only {len(corr)} point correspondences passed the confidence threshold "
                f"{s.confidence_threshold} (need {MIN_INLIERS})",
                superpoint_pairs=pairs,
            )
        return corr

    def _estimate_step(self, corr: Correspondences, pairs: np.ndarray, scale: float, timer: StageTimer) -> np.ndarray:
        """(4, 4) LGR's pose in metres; LGR's radii are the network's, so it runs on the
        correspondences seen at the model scale. An unsuccessful LGR -> :class:`PairFailed` (its
        estimate kept as ``T_lgr``)."""
        s = self.spec
        with timer.stage("lgr"):
            lgr = local_to_global_registration(
                corr.scaled(1.0 / scale),
                s.acceptance_radius,
                s.correspondence_threshold,
                s.refinement_steps,
                raise_on_failure=False,
            )
            T_lgr = pose_to_metres(lgr.T, scale)
        if not lgr.success:
            raise PairFailed(
                lgr.message, superpoint_pairs=pairs, correspondences=corr, inlier_mask=lgr.inlier_mask, T_lgr=T_lgr
            )
        return T_lgr

    def _refine_step(
        self, ref: PreparedFrame, src: PreparedFrame, T_lgr: np.ndarray, corr: Correspondences, timer: StageTimer
    ) -> tuple[np.ndarray, dict[str, Any] | None]:
        """The pose kept after the verified ICP refinement (LGR's when ICP is off or not verified)
        and what ICP did (None when off)."""
        if self.refine is not RefineMode.ICP:
            return T_lgr, None
        with timer.stage("icp"):
            src_cloud = src.fine_points_m if src.icp_cloud is None else src.icp_cloud
            outcome = refine_with_icp(
                self.icp_target(ref), src_cloud, T_lgr, corr.ref_points, corr.src_points, self.icp, self.threads
            )
        return (outcome.T if outcome.accepted else T_lgr), outcome.to_json()

    def _accept_step(
        self,
        ref: PreparedFrame,
        src: PreparedFrame,
        T: np.ndarray,
        estimate: PairEstimate,
        timer: StageTimer,
        frames: FrameStages,
    ) -> RegistrationResult:
        """The inliers under ``T`` (metres, at the acceptance radius: what the rule was calibrated on),
        then the acceptance rule: 'ok' with ``T``, or 'failed' with the reason (the estimate kept)."""
        corr = estimate.correspondences
        with timer.stage("acceptance"):
            mask = inlier_mask(T, corr.ref_points, corr.src_points, self.spec.acceptance_radius)
            verdict = self._verdict(ref, src, T, (corr.ref_points, corr.src_points, corr.scores))
            if verdict is not None:
                rejected = verdict.reason or None
            elif self.acceptance is None:
                rejected = None
            else:
                rejected = self._rejection(ref, src, T, int(mask.sum()), len(corr))
        estimate = dataclasses.replace(estimate, inlier_mask=mask)
        if rejected is not None:
            result = RegistrationResult.refused(rejected, estimate, timer.ms, frames)
        else:
            result = RegistrationResult.registered(T, estimate, timer.ms, frames)
        return result if verdict is None else dataclasses.replace(result, verification=verdict.to_json())

    def _verdict(
        self, ref: PreparedFrame, src: PreparedFrame, T: np.ndarray, corr: tuple | None, learned_pose: bool = True
    ) -> Verdict | None:
        """The pose verifier's verdict on ``T`` (:mod:`runtime.verifier`) with the learned
        correspondences ``corr`` (ref (C, 3), src (C, 3) metres, scores (C,)) or None; a pose it refuses
        the view rule may keep where those correspondences are rigid (:meth:`AcceptanceRule.keeps_rigid_view`;
        ``learned_pose``: ``T`` is their own estimate). None when no verifier is in force or a frame
        has no depth view (the rule's other tests decide then)."""
        verifier = None if self.acceptance is None else self.acceptance.verifier
        if verifier is None or ref.view is None or src.view is None:
            return None
        learned = None if corr is None or len(corr[2]) == 0 else corr
        src_cloud = src.fine_points_m if src.icp_cloud is None else src.icp_cloud
        evidence = pose_evidence(
            ref.view, src.view, T, learned, self.spec.acceptance_radius, self.icp_target(ref).tree, src_cloud
        )
        p, reason = verifier.probability(evidence), verifier.rejection(evidence)
        if reason is None:
            return Verdict(p, "", evidence, "verifier")
        if self.acceptance.keeps_rigid_view(evidence, learned_pose):
            return Verdict(p, "", evidence, "view rule")
        return Verdict(p, reason, evidence)

    def _rejection(self, ref: PreparedFrame, src: PreparedFrame, T: np.ndarray, inliers: int, total: int) -> str | None:
        """The acceptance rule's reason to refuse ``T``, or None; its dense tests run only when asked."""
        return self.acceptance.rejection(
            inliers,
            total,
            lambda: free_space_violation(ref.fine_points_m, src.fine_points_m, T),
            lambda: None if ref.view is None or src.view is None else view_agreement(ref.view, src.view, T),
        )

    def _classical_step(
        self, ref: PreparedFrame, src: PreparedFrame, learned: RegistrationResult
    ) -> RegistrationResult:
        """The classical second opinion (docs/design.md, step 11): FPFH + RANSAC on the frames' dense
        clouds (:mod:`runtime.classical`), refined by ICP, judged by the dense view check; its pose
        when verified, else ``learned`` with both candidates' verdicts."""
        timer, verdicts = StageTimer(), {"learned": {"status": learned.status, "reason": learned.reason}}
        if learned.verification is not None:
            verdicts["learned"]["p_right"] = learned.verification["p_right"]
        with timer.stage("classical"):
            estimate = classical_estimate(self.dense_points(ref), self.dense_points(src), self.classical)
        verdict: dict[str, Any] = estimate.to_json()
        T, fitness = estimate.T, 0.0
        if estimate.found:
            with timer.stage("classical_icp"):
                T, fitness = self.refine_classical(ref, src, estimate.T)
            with timer.stage("classical_verify"):
                refused, p_right = self._classical_rejection(
                    ref, src, T, (learned.ref_points, learned.src_points, learned.scores)
                )
            if p_right is not None:
                verdict["p_right"] = round(p_right, 4)
        else:
            refused = f"RANSAC found {estimate.inliers} inliers (need {MIN_RANSAC_INLIERS})"
        verdicts["classical"] = {
            **verdict,
            "status": "failed" if refused else "ok",
            "reason": refused or "",
            "T": np.round(T, 6).tolist(),
        }
        learned = learned.with_timings(learned.frame_ms, timer.ms)
        if refused is not None:
            return dataclasses.replace(learned, candidates=verdicts)
        return RegistrationResult.classical(T, estimate.inliers, fitness, learned, verdicts)

    def dense_points(self, frame: PreparedFrame) -> np.ndarray:
        """(N, 3) metres: the frame's densest cloud (an RGB-D frame's dense cloud, else its ICP cloud,
        else its fine points)."""
        if frame.dense is not None:
            return frame.dense.points
        return frame.fine_points_m if frame.icp_cloud is None else frame.icp_cloud

    def refine_classical(self, ref: PreparedFrame, src: PreparedFrame, T: np.ndarray) -> tuple[np.ndarray, float]:
        """RANSAC's pose refined by the runtime's ICP, coarse to fine (its own when ICP diverges), and the fitness."""
        cloud = cap_points(np.asarray(self.dense_points(src), np.float64), self.icp.max_source_points)
        T_icp, fitness, _ = coarse_to_fine_icp(self.icp_target(ref), cloud, T, self.icp, self.threads)
        return (T_icp, float(fitness)) if np.isfinite(T_icp).all() else (T, 0.0)

    def _classical_rejection(
        self, ref: PreparedFrame, src: PreparedFrame, T: np.ndarray, learned: tuple
    ) -> tuple[str | None, float | None]:
        """(why the classical pose is not trusted or None, the verifier's p(right) or None): the pose
        verifier (with the ``learned`` correspondences' support under it), else the dense view check
        of the acceptance rule (as a tracked pose is judged); every pose with the rule off."""
        if self.acceptance is None:
            return None, None
        if ref.view is None or src.view is None or (self.acceptance.view is None and self.acceptance.verifier is None):
            return "no depth view of both frames to verify a classical pose", None
        verdict = self._verdict(ref, src, T, learned, learned_pose=False)
        if verdict is not None:
            return verdict.reason or None, verdict.p_right
        return self.acceptance.view.view_rejection(view_agreement(ref.view, src.view, T)), None

    def _second_opinion_scale(self, first: RegistrationResult, ref: PreparedFrame, src: PreparedFrame) -> float | None:
        """The scale to register again at (:meth:`ModelScaleRule.second_opinion_scale`), or None; a
        ready-made cloud keeps its scale."""
        verified = None if first.refinement is None else bool(first.refinement.get("accepted"))
        again = self.model_scale.second_opinion_scale(first.model_scale, verified, first.ok)
        return again if again is not None and ref.can_prepare_again and src.can_prepare_again else None

    def pair_scale(self, ref: PreparedFrame, src: PreparedFrame) -> float:
        """The model scale a pair registers at: the finer of its frames' limits (a frame that cannot be
        prepared again, a ready-made cloud, keeps the scale it was prepared at)."""
        return self.model_scale.for_pair([f.scale_limit if f.can_prepare_again else f.scale for f in (ref, src)])

    def icp_target(self, frame: PreparedFrame, run: Any = None) -> IcpTarget:
        """The frame's ICP target (its dense cloud, else its fine points), built the first time it is
        asked for; with ``run`` (:meth:`_side_by_side`) its normals in two halves side by side."""
        if frame.icp_target is None:
            cloud = frame.fine_points_m if frame.icp_cloud is None else frame.icp_cloud
            frame.icp_target = IcpTarget.build(
                cloud, self.icp.distances_m[0], self.threads, parts=1 if run is None else 2, run=run
            )
        return frame.icp_target

    def track(self, ref: PreparedFrame, src: PreparedFrame, T_prior: np.ndarray) -> TrackOutcome:
        """Refine and verify a predicted pose ``T_prior`` (4, 4, src -> ref) by ICP alone
        (:mod:`runtime.tracking`); no model stage runs. The ref's ICP target is built once and kept."""
        if ref.icp_cloud is None or src.icp_cloud is None:
            raise InputError(
                "tracking needs both frames' dense clouds (prepare the frames with lazy=True or refine='icp')"
            )
        return track_with_icp(
            self.icp_target(ref), src.icp_cloud, T_prior, self.tracking, ref.view, src.view, self.threads
        )

    # ------------------------------------------------------------------ both frames of a pair at once
    def prepare_rgbd_pair(
        self,
        ref_color: np.ndarray | None,
        ref_depth: np.ndarray,
        src_color: np.ndarray | None,
        src_depth: np.ndarray,
        K: np.ndarray,
        **options: Any,
    ) -> tuple[PreparedFrame, PreparedFrame]:
        """Both frames of a pair prepared from scratch (:meth:`prepare_rgbd`, ``options`` passed to both)
        at the pair's model scale, side by side on a budget of two threads or more, with the
        reference's ICP target built in its worker.

        Why: much of a frame's preparation is single-threaded numpy (depth -> clouds, the pyramid), and
        the network stages release the GIL, so two frames keep two cores busy where one frame after the
        other leaves one idle. Each frame's stage timings are its own; they overlap in wall time.

        Raises:
            GeometryError: naming the frame ('reference frame: ...') that has too little geometry.
        """

        def base(color, depth) -> PreparedFrame:
            return self.prepare_rgbd(color, depth, K, lazy=True, **options)

        # the dense clouds first: the pair's model scale depends on both frames
        ref, src = self._both_frames(base, (ref_color, ref_depth), (src_color, src_depth))
        scale = self.pair_scale(ref, src)
        self._both_frames(self.complete, (ref, scale), (src, scale))
        if self.refine is RefineMode.ICP:
            # the reference's ICP target, its normals in two halves side by side (a frame's model
            # stages and the target on one worker would leave the other idle for as long)
            with ref.timer.stage("icp_target"):
                self.icp_target(ref, run=self._side_by_side if self.threads >= 2 else None)
        return ref, src

    def _both_frames(self, step, ref_args: tuple, src_args: tuple) -> tuple[Any, Any]:
        """``step(*ref_args)`` and ``step(*src_args)`` side by side (:meth:`_side_by_side`); a
        GeometryError names its frame ('reference frame: ...')."""

        def run(which: str, args: tuple) -> Any:
            try:
                return step(*args)
            except GeometryError as exc:
                raise GeometryError(f"{which} frame: {exc}") from None

        ref, src = self._side_by_side(
            [functools.partial(run, "reference", ref_args), functools.partial(run, "source", src_args)]
        )
        return ref, src

    def _side_by_side(self, jobs: list[Any]) -> list[Any]:
        """Run ``jobs`` (callables) on the pair's two workers (in turn on a budget of one thread); results in order."""
        if self.threads < 2:
            return [job() for job in jobs]
        if self._pair_pool is None:
            self._pair_pool = ThreadPoolExecutor(max_workers=2, thread_name_prefix="dinoreg-prepare")
        futures = [self._pair_pool.submit(job) for job in jobs]
        return [f.result() for f in futures]

    def register_rgbd(self, ref_color, ref_depth, src_color, src_depth, K) -> RegistrationResult:
        """One RGB-D pair end to end (:meth:`prepare_rgbd_pair`, :meth:`register`). Too few superpoints
        etc. give a 'failed' result with the reason."""
        try:
            frames = self.prepare_rgbd_pair(ref_color, ref_depth, src_color, src_depth, K)
        except GeometryError as exc:
            return RegistrationResult.failed(str(exc))
        return self.register(*frames)
