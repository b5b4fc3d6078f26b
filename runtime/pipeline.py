"""The torch-free registration pipeline over an exported bundle (DESIGN.md steps 2-10).

``Registrar.prepare_*`` does the per-frame work (geometry, visual and geometric subgraphs,
spatial mapping + window gather); ``Registrar.register`` does the per-pair work (fusion
subgraph, coarse matching, fine subgraph, correspondences, LGR, verified ICP refinement
(:mod:`runtime.icp`)). With a per-frame-normalised
model a stream prepares each frame once (:class:`StreamRegistrar`). With tracking on, a stream's
frames are prepared lazily (the dense ICP cloud and the depth view only) and a predicted pose is
verified by ICP first (``Registrar.track``, :mod:`runtime.tracking`); the model's per-frame stages
run (``Registrar.complete``) only for a frame that needs them.
"""

from __future__ import annotations

import dataclasses
import functools
import time
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from dinoreg_edge.core.depth import check_intrinsics
from dinoreg_edge.core.voxel import voxel_subsample
from dinoreg_edge.errors import ConfigError, GeometryError, InputError
from dinoreg_edge.runtime.acceptance import AcceptanceRule, free_space_violation
from dinoreg_edge.runtime.bundle import Bundle
from dinoreg_edge.runtime.feeds import (
    fine_feeds,
    frame_windows,
    fusion_feeds,
    geometric_feeds,
    patch_points,
    split_geometric,
    visual_feeds,
)
from dinoreg_edge.runtime.frame_geometry import FrameGeometry, prepare_frame_geometry
from dinoreg_edge.runtime.icp import IcpSettings, IcpTarget, cap_points, refine_with_icp
from dinoreg_edge.runtime.lgr import inlier_mask, local_to_global_registration
from dinoreg_edge.runtime.matching import extract_correspondences, superpoint_matching
from dinoreg_edge.runtime.model_scale import (
    pose_to_metres,
    pose_to_model_units,
    to_metres,
    to_model_units,
)
from dinoreg_edge.runtime.model_spec import RuntimeModelSpec
from dinoreg_edge.runtime.preprocess import (
    DenseCloud,
    check_same_grid,
    dense_cloud,
    prepare_rgbd_frame,
    preprocess_image,
)
from dinoreg_edge.runtime.settings import AcceptanceMode, RefineMode, RegistrationSettings, parse_mode
from dinoreg_edge.runtime.tracking import TrackingSettings, TrackOutcome, track_with_icp
from dinoreg_edge.runtime.view_check import DepthView, view_agreement

MIN_INLIERS = 3


class _Clock:
    def __init__(self, into: dict[str, float]) -> None:
        self.into = into
        self.t = time.perf_counter()

    def lap(self, name: str) -> None:
        now = time.perf_counter()
        self.into[name] = self.into.get(name, 0.0) + (now - self.t) * 1e3
        self.t = now


@dataclass
class PreparedFrame:
    """Per-frame results, reusable across pairs (steps 2-5).

    Attributes:
        geometry: pyramid, kept superpoints, mapping and patch partition.
        image: (1, 3, H_in, W_in) normalised image or None.
        coarse: (M, C_c) geometric features of the kept superpoints (None for 'pair' models).
        fine: (N_1, C_f) fine point features (None for 'pair' models).
        windows: (M, K*K*C_v) gathered visual windows or None.
        timings_ms: cost of each per-frame stage.
        icp_cloud: (M, 3) float32 dense cloud the ICP refinement runs on (``IcpSettings.cloud_voxel_m``),
            None when the refinement is off (it then uses the fine points).
        icp_target: the ICP cloud as a target (KD-tree + normals), built the first time the frame is
            a reference of the ICP refinement and reused after (a stream's keyframe).
        view: the frame's depth (and intensity) image, sub-sampled, for the acceptance rule's dense
            view check (:mod:`runtime.view_check`); None for frames without a depth image (LiDAR).
        inputs: an RGB-D frame's inputs. A lazily prepared frame (``prepare_rgbd(lazy=True)``: the
            ICP cloud and the view only, what tracking needs) has ``geometry`` None until
            :meth:`Registrar.complete` runs the model's per-frame stages from them; they are kept
            after, so that the frame can be prepared again at another model scale for a partner
            that needs a finer one. None for ready-made clouds and LiDAR frames.
        scale: the model scale (:mod:`runtime.model_scale`) ``geometry`` and the features are in:
            the network saw lengths divided by it; ``geometry``'s points are in units of ``scale`` m.
        scale_limit: the coarsest model scale this frame allows (its own superpoint count).
    """

    geometry: FrameGeometry | None
    image: np.ndarray | None
    coarse: np.ndarray | None = None
    fine: np.ndarray | None = None
    windows: np.ndarray | None = None
    timings_ms: dict[str, float] = field(default_factory=dict)
    icp_cloud: np.ndarray | None = None
    icp_target: IcpTarget | None = None
    view: DepthView | None = None
    inputs: RgbdInput | None = None
    scale: float = 1.0
    scale_limit: float = 1.0

    @property
    def complete(self) -> bool:
        """Whether the model's per-frame stages have run (False for a lazily prepared frame)."""
        return self.geometry is not None

    @property
    def fine_points_m(self) -> np.ndarray:
        """(N_1, 3) the fine points in metres (``geometry.fine_points`` are in units of ``scale`` m)."""
        if self.geometry is None:
            raise InputError("a lazily prepared frame has no fine points until its model stages run (complete)")
        return to_metres(self.geometry.fine_points, self.scale)


@dataclass(frozen=True)
class RgbdInput:
    """The inputs of an RGB-D frame, from which its model stages run (at the pair's model scale).

    Attributes: colour (H, W, 3) uint8 BGR or None, depth (H, W) metres, K (3, 3), the keyword
    arguments of :meth:`Registrar.prepare_rgbd`, and the dense cloud the tracking preparation built.
    """

    color_bgr: np.ndarray | None
    depth_m: np.ndarray
    K: np.ndarray
    options: dict[str, Any]
    dense: DenseCloud | None = None  # the frame's dense cloud, reused by the model's stages


@dataclass
class RegistrationResult:
    """Outcome of one pair: ``T`` maps src points into the ref frame (p_ref = R p_src + t).

    Attributes:
        status: 'ok' or 'failed'; ``reason`` says why it failed (empty when ok).
        T: (4, 4) float64 (identity when failed).
        ref_points, src_points: (C, 3) correspondences (metres, each in its own frame); scores (C,).
        inlier_mask: (C,) bool, correspondences within the acceptance radius under ``T``.
        inliers: inlier count; num_correspondences: C.
        confidence: inlier ratio in [0, 1] (0 when failed).
        superpoint_pairs: (P, 2) selected (ref, src) superpoint indices.
        timings_ms: per-stage wall time, including the per-frame stages of both frames.
        T_lgr: (4, 4) the LGR estimate before refinement (None when failed before LGR).
        refinement: what the ICP refinement did (:meth:`runtime.icp.IcpOutcome.to_json`), or None
            when it did not run (``refine='off'`` or a failed LGR).
        patch_index: (C,) the row of ``superpoint_pairs`` each correspondence came from (None when
            failed before correspondences).
        model_scale: the model scale the pair was registered at (:mod:`runtime.model_scale`); the
            pose and the correspondences are in metres whatever it is.
        first_model_scale: the coarser scale tried first when ICP did not verify its estimate and the
            pair was registered again at ``model_scale`` (its per-pair stage timings are added to
            ``timings_ms``); None when the pair ran at one scale.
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
    timings_ms: dict[str, float]
    T_lgr: np.ndarray | None = None
    refinement: dict[str, Any] | None = None
    patch_index: np.ndarray | None = None
    tracking: dict[str, Any] | None = None
    model_scale: float = 1.0
    first_model_scale: float | None = None

    @property
    def ok(self) -> bool:
        return self.status == "ok"

    @property
    def tracked(self) -> bool:
        """Whether the pose came from tracking (a verified prediction) rather than the model."""
        return bool(self.tracking is not None and self.tracking.get("accepted"))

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
        }  # streams only

    @classmethod
    def from_tracking(cls, outcome: TrackOutcome, ms: float | None = None) -> RegistrationResult:
        """An accepted tracking outcome as a result: ``inliers`` = overlapping src points, ``confidence``
        = their share; no learned correspondences. ``ms``: the stage's wall time (default: the ICP's)."""
        z3 = np.zeros((0, 3))
        return cls(
            "ok",
            "",
            outcome.T,
            z3,
            z3,
            np.zeros(0),
            np.zeros(0, bool),
            outcome.paired,
            0,
            outcome.fitness,
            np.zeros((0, 2), np.int64),
            {"tracking": outcome.ms if ms is None else ms},
            tracking=outcome.to_json(),
        )

    @classmethod
    def failed(
        cls,
        reason: str,
        timings_ms: dict[str, float] | None = None,
        superpoint_pairs: np.ndarray | None = None,
        model_scale: float = 1.0,
    ) -> RegistrationResult:
        z3 = np.zeros((0, 3))
        return cls(
            "failed",
            reason,
            np.eye(4),
            z3,
            z3,
            np.zeros(0),
            np.zeros(0, bool),
            0,
            0,
            0.0,
            np.zeros((0, 2), np.int64) if superpoint_pairs is None else superpoint_pairs,
            timings_ms or {},
            model_scale=model_scale,
        )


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
        settings = settings or RegistrationSettings()
        self.settings = settings.registration().replace(**changes) if changes else settings.registration()
        self.refine = self.settings.refine
        self.model_scale = self.settings.scale_rule
        if self.refine is RefineMode.OFF:  # a coarse scale only where ICP can verify its estimate
            self.model_scale = self.model_scale.unverified()
        threads = self.settings.threads
        self.bundle = (
            bundle
            if isinstance(bundle, Bundle)
            else Bundle(bundle, threads=threads, bounded_memory=self.settings.bounded_memory)
        )
        if isinstance(acceptance_rule, str) and acceptance_rule == "bundle":
            on = self.settings.acceptance is AcceptanceMode.BUNDLE
            acceptance_rule = self.bundle.acceptance if on else None
        if acceptance_rule is not None and not isinstance(acceptance_rule, AcceptanceRule):
            raise ConfigError(f"acceptance_rule must be 'bundle', None or an AcceptanceRule, got {acceptance_rule!r}")
        self.acceptance = acceptance_rule
        self.threads = int(threads)
        self.spec = RuntimeModelSpec.from_config(self.bundle.config)
        self.icp = IcpSettings.for_model(
            self.spec.acceptance_radius, self.spec.positive_radius, self.spec.pyramid.voxel_size
        )
        self.max_points = self.settings.max_points
        # every RGB-D frame gets a dense cloud (the ICP's and tracking's, and the model scale's count)
        self._dense_voxel = self.icp.cloud_voxel_m or self.spec.pyramid.voxel_size
        self._superpoint_voxel = self.spec.pyramid.stage_voxel(self.spec.pyramid.num_stages - 1)
        self.tracking = TrackingSettings.for_model(self.icp, None if self.acceptance is None else self.acceptance.view)
        # the exported embedding tables cover superpoint distances up to this (metres)
        self.max_extent_m = float(self.bundle.manifest.model.get("max_superpoint_distance_m") or np.inf)
        self._pair_pool: ThreadPoolExecutor | None = None  # prepare_rgbd_pair's two workers, made on first use

    # ------------------------------------------------------------------ per frame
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
        """Colour (H, W, 3) uint8 BGR + depth (H, W) m + K (3, 3) -> :class:`PreparedFrame`.

        ``T_color_depth`` (4, 4): depth-camera -> colour-camera extrinsics for sensors whose depth is
        not registered to the colour image (identity when it is); superpoints are mapped through it.
        ``pixel_noise`` (S, 2): offsets added to the superpoints' projected pixels (stress tests).
        ``lazy``: prepare only what tracking needs (the dense ICP cloud and, with a view rule, the
        view); the model's stages run when :meth:`complete` (or :meth:`register`) needs them.
        ``scale``: the model scale of the model's stages (default: the coarsest this frame allows);
        :meth:`register` prepares a frame again when its partner needs a finer one.
        """
        if self.spec.has_visual and color_bgr is None:
            raise InputError("this bundle has a visual branch: a colour image is needed")
        options = dict(
            pixel_noise=pixel_noise, seed=seed, min_depth=min_depth, max_depth=max_depth, T_color_depth=T_color_depth
        )
        frame = self._prepare_base(
            RgbdInput(color_bgr, check_same_grid(color_bgr, depth_m), check_intrinsics(K), options)
        )
        return frame if lazy else self.complete(frame, scale)

    def _prepare_base(self, inputs: RgbdInput) -> PreparedFrame:
        """What every RGB-D frame needs first: the dense cloud (ICP, tracking, the model scale's
        superpoint count), the ICP cloud, the view and the frame's scale limit."""
        timings: dict[str, float] = {}
        clock = _Clock(timings)
        o = inputs.options
        dense = dense_cloud(inputs.depth_m, inputs.K, self._dense_voxel, o["min_depth"], o["max_depth"])
        if len(dense.points) < 3:
            raise GeometryError(
                f"the depth image has {len(dense.points)} valid voxels in [{o['min_depth']}, {o['max_depth']}] m"
            )
        frame = PreparedFrame(
            None,
            None,
            timings_ms=timings,
            icp_cloud=self._icp_cloud(dense.points, o["seed"]),
            inputs=dataclasses.replace(inputs, dense=dense),
        )
        clock.lap("dense_cloud")
        frame.scale_limit = frame.scale = self.model_scale.frame_limit(dense.points, self._superpoint_voxel)
        clock.lap("model_scale")
        if o["T_color_depth"] is None and self._wants_view:
            # the view needs depth on the colour image's pixel grid
            frame.view = DepthView.from_rgbd(
                inputs.color_bgr, inputs.depth_m, inputs.K, o["min_depth"], o["max_depth"], detail=self._reads_detail
            )
            clock.lap("view")
        return frame

    def complete(self, frame: PreparedFrame, scale: float | None = None) -> PreparedFrame:
        """Run an RGB-D frame's model stages at model ``scale`` (default: the frame's own limit), in
        place; a no-op when they already ran at that scale.

        Raises:
            InputError: the frame has no inputs to prepare it from (a ready-made cloud) and was
                prepared at another scale.
        """
        scale = frame.scale_limit if scale is None else float(scale)
        if frame.complete and frame.scale == scale:
            return frame
        inputs = frame.inputs
        if inputs is None:
            if frame.complete:
                raise InputError(
                    f"a frame prepared from a ready-made cloud at model scale {frame.scale:g} cannot be "
                    f"prepared again at {scale:g} (give the Registrar a fixed model_scale)"
                )
            raise InputError("a prepared frame without geometry must keep its inputs (prepare_rgbd(lazy=True))")
        full = self._prepare_rgbd(
            inputs.color_bgr, inputs.depth_m, inputs.K, dense=inputs.dense, scale=scale, **inputs.options
        )
        frame.geometry, frame.image, frame.coarse, frame.fine, frame.windows = (
            full.geometry,
            full.image,
            full.coarse,
            full.fine,
            full.windows,
        )
        frame.scale = scale
        for key, value in full.timings_ms.items():
            frame.timings_ms[key] = frame.timings_ms.get(key, 0.0) + value
        return frame

    @property
    def _wants_view(self) -> bool:
        """Whether frames need a depth view: only a rule with a view part reads one (a few ms per frame)."""
        return self.acceptance is not None and self.acceptance.view is not None

    @property
    def _reads_detail(self) -> bool:
        """Whether the view rule reads the band-pass detail correlation (-1 switches that test off)."""
        return self._wants_view and self.acceptance.view.min_detail_correlation > -1.0

    def _prepare_rgbd(
        self,
        color_bgr: np.ndarray | None,
        depth_m: np.ndarray,
        K: np.ndarray,
        pixel_noise: np.ndarray | None,
        seed: int,
        min_depth: float,
        max_depth: float,
        T_color_depth: np.ndarray | None,
        dense: DenseCloud,
        scale: float,
    ) -> PreparedFrame:
        """The model's per-frame stages at model ``scale``: the cloud voxelised at the model voxel times
        ``scale`` (metres) from the dense cloud, then divided by ``scale`` (the network's units)."""
        timings: dict[str, float] = {}
        clock = _Clock(timings)
        rgbd = prepare_rgbd_frame(
            color_bgr if self.spec.has_visual else None,
            depth_m,
            K,
            self.spec.pyramid.voxel_size * scale,
            self.spec.input_hw,
            min_depth,
            max_depth,
            self.max_points,
            seed,
            dense_voxel=dense.voxel,
            dense=dense,
        )
        geometry = self._geometry(
            to_model_units(rgbd.points, scale),
            rgbd.K,
            rgbd.image_hw,
            None if T_color_depth is None else pose_to_model_units(T_color_depth, scale),
            pixel_noise,
        )
        clock.lap("geometry")
        return self._finish(geometry, None if rgbd.image is None else rgbd.image[None], timings, clock)

    def prepare_cloud(
        self,
        points_cam: np.ndarray,
        color_bgr: np.ndarray | None,
        K: np.ndarray,
        image_hw: tuple[int, int],
        pixel_noise: np.ndarray | None = None,
    ) -> PreparedFrame:
        """A ready-made camera-frame cloud (N, 3) metres (used as stage 0 as given) + its colour image.

        It is prepared at the Registrar's fixed model scale, or at 1 with 'auto' (no depth to choose from).
        """
        timings: dict[str, float] = {}
        clock = _Clock(timings)
        points = np.asarray(points_cam, np.float32)
        scale = self._fixed_scale
        geometry = self._geometry(to_model_units(points, scale), np.asarray(K, np.float64), image_hw, None, pixel_noise)
        image = self._model_image(color_bgr)
        clock.lap("geometry")
        return self._finish(geometry, image, timings, clock, self._icp_cloud(self._dense(points)), scale)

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
        """Camera + LiDAR frame: points (N, 3) in the LiDAR frame, cropped to the camera's field of view.

        The registration then runs in the LiDAR frame; superpoints are mapped into the image through
        ``T_cam_lidar`` (4, 4, LiDAR -> camera) and ``K``.
        """
        from dinoreg_edge.calib.projection import project_points

        timings: dict[str, float] = {}
        clock = _Clock(timings)
        if image_hw is None:
            if color_bgr is None:
                raise InputError("prepare_lidar needs the image size when no colour image is given")
            image_hw = color_bgr.shape[:2]
        pts = np.asarray(points_lidar, dtype=np.float32)
        if pts.ndim != 2 or pts.shape[1] < 3:
            raise InputError(f"LiDAR points: expected (N, 3+) array, got shape {pts.shape}")
        pts = pts[:, :3][np.isfinite(pts[:, :3]).all(axis=1)]
        uv, z = project_points(pts, K, T_cam_lidar)
        H, W = image_hw
        with np.errstate(invalid="ignore"):
            fov = (z > 0) & (uv[:, 0] >= -0.5) & (uv[:, 0] < W - 0.5) & (uv[:, 1] >= -0.5) & (uv[:, 1] < H - 0.5)
        if not fov.any():
            raise GeometryError("no LiDAR point falls inside the camera image: check T_cam_lidar and K")
        scale = self._fixed_scale
        cloud = voxel_subsample(pts[fov], self.spec.pyramid.voxel_size * scale)
        if self.max_points is not None and cloud.shape[0] > self.max_points:
            keep = np.sort(np.random.default_rng(seed).choice(cloud.shape[0], self.max_points, replace=False))
            cloud = cloud[keep]
        geometry = self._geometry(
            to_model_units(cloud, scale),
            np.asarray(K, np.float64),
            (int(H), int(W)),
            pose_to_model_units(T_cam_lidar, scale),
            pixel_noise,
        )
        image = self._model_image(color_bgr)
        clock.lap("geometry")
        return self._finish(geometry, image, timings, clock, self._icp_cloud(self._dense(pts[fov]), seed), scale)

    @property
    def _fixed_scale(self) -> float:
        """The model scale of frames without a depth image to choose one from: the fixed one, else 1."""
        return 1.0 if self.model_scale.fixed is None else self.model_scale.fixed

    def _model_image(self, color_bgr: np.ndarray | None) -> np.ndarray | None:
        """(1, 3, H_in, W_in) network input, or None for geometry-only bundles."""
        if not self.spec.has_visual:
            return None
        if color_bgr is None:
            raise InputError("this bundle has a visual branch: a colour image is needed")
        return preprocess_image(color_bgr, self.spec.input_hw, self.spec.patch_size)[None]

    def _geometry(self, points, K, image_hw, T_cam_points, pixel_noise) -> FrameGeometry:
        s = self.spec
        K = check_intrinsics(K)
        return prepare_frame_geometry(
            points,
            s.pyramid,
            s.point_limit,
            s.min_superpoints,
            K=K if s.has_visual else None,
            image_hw=image_hw,
            grid_hw=s.grid_hw,
            window=s.window,
            T_cam_points=T_cam_points,
            pixel_noise=pixel_noise,
            workers=self.bundle.threads,
        )

    @property
    def _icp_voxel(self) -> float | None:
        """The dense ICP cloud's voxel when the refinement needs one, else None."""
        return self.icp.cloud_voxel_m if self.refine == "icp" else None

    def _dense(self, points: np.ndarray) -> np.ndarray | None:
        """``points`` (N, 3) voxelised at the ICP voxel, or None when no dense cloud is needed."""
        voxel = self._icp_voxel
        return None if voxel is None or len(points) == 0 else voxel_subsample(points, voxel)

    def _icp_cloud(self, dense: np.ndarray | None, seed: int = 0) -> np.ndarray | None:
        """The dense cloud capped at the ICP target size (a frame may be a reference later)."""
        return None if dense is None else cap_points(dense, self.icp.max_target_points, seed)

    def _finish(
        self, geometry: FrameGeometry, image, timings, clock, icp_cloud: np.ndarray | None = None, scale: float = 1.0
    ) -> PreparedFrame:
        frame = PreparedFrame(geometry, image, timings_ms=timings, icp_cloud=icp_cloud, scale=scale, scale_limit=scale)
        if image is not None:
            fmap = self.bundle.run("visual", visual_feeds(image))[0]
            clock.lap("visual")
            frame.windows = frame_windows(fmap, geometry)
            clock.lap("mapping")
        if self.spec.norm_mode == "frame":
            frame.coarse, frame.fine = self._geometric([frame])[0]
            clock.lap("geometric")
        return frame

    def _geometric(self, frames: list[PreparedFrame]) -> list[tuple[np.ndarray, np.ndarray]]:
        geometries = [f.geometry for f in frames]
        coarse, fine = self.bundle.run("geometric", geometric_feeds(geometries))
        return split_geometric(coarse, fine, geometries)

    # ------------------------------------------------------------------ per pair
    def register(self, ref: PreparedFrame, src: PreparedFrame) -> RegistrationResult:
        """Register ``src`` to ``ref`` (steps 6-10); data-dependent failures give a 'failed' result.

        Both frames run the model at the pair's model scale (:meth:`pair_scale`): a lazily prepared
        frame gets its model stages first, a frame prepared at another scale gets them again
        (:meth:`complete`). The network's output is in model units; the pose, the correspondences,
        ICP and the acceptance rule are in metres. When ICP does not verify an estimate of a coarse
        automatic scale, the pair is registered again at scale 1 and that result is returned
        (:meth:`ModelScaleRule.second_opinion_scale`; ``first_model_scale`` says so).
        """
        scale = self.pair_scale(ref, src)
        result = self._register_at(ref, src, scale)
        verified = None if result.refinement is None else bool(result.refinement.get("accepted"))
        again = self.model_scale.second_opinion_scale(scale, verified)
        if again is None or ref.inputs is None or src.inputs is None:  # a ready-made cloud keeps its scale
            return result
        self._both_frames(self.complete, (ref, again), (src, again))
        second = self._register_at(ref, src, again)
        for key, value in result.timings_ms.items():  # the first try's per-pair stages (frames' stages add up already)
            if not key.startswith(("ref_", "src_")):
                second.timings_ms[key] = second.timings_ms.get(key, 0.0) + value
        second.first_model_scale = scale
        return second

    def _register_at(self, ref: PreparedFrame, src: PreparedFrame, scale: float) -> RegistrationResult:
        """:meth:`register` at one model ``scale`` (both frames prepared at it first)."""
        self.complete(ref, scale)
        self.complete(src, scale)
        timings = {f"ref_{k}": v for k, v in ref.timings_ms.items()}
        timings.update({f"src_{k}": v for k, v in src.timings_ms.items()})
        clock = _Clock(timings)
        s = self.spec
        if s.norm_mode == "frame":
            (rc, rf), (sc, sf) = (ref.coarse, ref.fine), (src.coarse, src.fine)
        else:
            (rc, rf), (sc, sf) = self._geometric([ref, src])
            clock.lap("geometric")
        rg, sg = ref.geometry, src.geometry
        for which, g in (("reference", rg), ("source", sg)):
            extent = float(np.linalg.norm(g.superpoints.max(axis=0) - g.superpoints.min(axis=0)))  # model units
            if extent > self.max_extent_m:
                return RegistrationResult.failed(
                    f"the {which} cloud spans {extent * scale:.1f} m, more than the {self.max_extent_m * scale:.0f} m "
                    f"this bundle's embedding tables cover at model scale {scale:g} (crop the cloud or re-export "
                    "with a larger max distance)",
                    timings,
                    model_scale=scale,
                )
        windows = (ref.windows, src.windows) if s.has_visual else None
        ref_c, src_c = self.bundle.run("fusion", fusion_feeds(rc, sc, rg, sg, windows))
        clock.lap("fusion")
        ri, si, _ = superpoint_matching(
            ref_c, src_c, s.num_correspondences, s.dual_normalization, rg.node_masks, sg.node_masks
        )
        pairs = np.stack([ri, si], axis=1).astype(np.int64)
        clock.lap("coarse_matching")
        if len(ri) == 0:
            return RegistrationResult.failed("no superpoint pair could be matched", timings, pairs, scale)
        feeds = fine_feeds(rf, sf, rg, sg, ri, si)
        log_probs = self.bundle.run("fine", feeds)[0]
        clock.lap("fine_matching")
        ref_pts, src_pts = to_metres(patch_points(rg, ri), scale), to_metres(patch_points(sg, si), scale)
        ref_masks, src_masks = feeds["ref_knn_masks"], feeds["src_knn_masks"]
        corr = extract_correspondences(
            log_probs,
            ref_pts,
            src_pts,
            ref_masks,
            src_masks,
            topk=s.topk,
            threshold=s.confidence_threshold,
            mutual=s.mutual,
        )
        clock.lap("correspondences")
        if len(corr) < MIN_INLIERS:
            return RegistrationResult.failed(
                f"only {len(corr)} point correspondences passed the confidence threshold "
                f"{s.confidence_threshold} (need {MIN_INLIERS})",
                timings,
                pairs,
                scale,
            )
        # LGR's radii are the network's, in its units: it runs on the correspondences seen at the model scale
        lgr = local_to_global_registration(
            corr.scaled(1.0 / scale),
            s.acceptance_radius,
            s.correspondence_threshold,
            s.refinement_steps,
            raise_on_failure=False,
        )
        T_lgr = pose_to_metres(lgr.T, scale)
        clock.lap("lgr")
        if not lgr.success:
            return RegistrationResult(
                "failed",
                lgr.message,
                T_lgr,
                corr.ref_points,
                corr.src_points,
                corr.scores,
                lgr.inlier_mask,
                int(lgr.inlier_count),
                len(corr),
                0.0,
                pairs,
                timings,
                T_lgr,
                model_scale=scale,
            )
        T, refinement = T_lgr, None
        if self.refine == "icp":
            src_cloud = src.fine_points_m if src.icp_cloud is None else src.icp_cloud
            outcome = refine_with_icp(
                self._icp_target(ref), src_cloud, T_lgr, corr.ref_points, corr.src_points, self.icp, self.threads
            )
            refinement = outcome.to_json()
            if outcome.accepted:
                T = outcome.T
            clock.lap("icp")
        # inliers under the returned pose, in metres at the acceptance radius: what the acceptance rule
        # was calibrated on (LGR's own mask counts them at its radius in the network's units)
        mask = inlier_mask(T, corr.ref_points, corr.src_points, s.acceptance_radius)
        count = int(mask.sum())
        rejected = (
            None
            if self.acceptance is None
            else self.acceptance.rejection(
                count,
                len(corr),
                lambda: free_space_violation(ref.fine_points_m, src.fine_points_m, T),
                lambda: None if ref.view is None or src.view is None else view_agreement(ref.view, src.view, T),
            )
        )
        clock.lap("acceptance")
        if rejected is not None:  # the estimate is kept in T_lgr / refinement for diagnosis, not returned as T
            return RegistrationResult(
                "failed",
                rejected,
                np.eye(4),
                corr.ref_points,
                corr.src_points,
                corr.scores,
                mask,
                count,
                len(corr),
                count / len(corr),
                pairs,
                timings,
                T_lgr,
                refinement,
                corr.patch_index,
                model_scale=scale,
            )
        return RegistrationResult(
            "ok",
            "",
            T,
            corr.ref_points,
            corr.src_points,
            corr.scores,
            mask,
            count,
            len(corr),
            count / len(corr),
            pairs,
            timings,
            T_lgr,
            refinement,
            corr.patch_index,
            model_scale=scale,
        )

    def pair_scale(self, ref: PreparedFrame, src: PreparedFrame) -> float:
        """The model scale a pair registers at: the finer of its frames' limits (a frame that cannot be
        prepared again, a ready-made cloud, keeps the scale it was prepared at)."""
        return self.model_scale.for_pair([f.scale_limit if f.inputs is not None else f.scale for f in (ref, src)])

    def _icp_target(self, frame: PreparedFrame, run: Any = None) -> IcpTarget:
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
            self._icp_target(ref), src.icp_cloud, T_prior, self.tracking, ref.view, src.view, self.threads
        )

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
        if self.refine == "icp":
            # the reference's ICP target, its normals in two halves side by side (a frame's model
            # stages and the target on one worker would leave the other idle for as long)
            clock = _Clock(ref.timings_ms)
            self._icp_target(ref, run=self._side_by_side if self.threads >= 2 else None)
            clock.lap("icp_target")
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


class StreamRegistrar:
    """Streaming registration that prepares each frame once (per-frame-normalised bundles).

    ``add(key, ...)`` prepares and caches a frame; ``register(ref_key, src_key)`` costs only the
    per-pair steps. The cache keeps the ``capacity`` most recent frames (keyframes can be pinned).
    With a 'pair'-normalised bundle the geometric subgraph runs per pair (no backbone caching).

    With ``tracking='icp'`` (:mod:`runtime.tracking`) frames are added lazily (the ICP cloud and the
    view only) and ``register(..., T_prior=...)`` first tries to verify the predicted pose by ICP; the
    model's stages run only for a frame whose prediction fails (and for its keyframe, once).
    """

    def __init__(self, registrar: Registrar, capacity: int = 4, tracking: str = "off") -> None:
        self.registrar = registrar
        self.capacity = max(2, int(capacity))
        self.tracking = parse_mode("tracking", tracking)
        self.frames: dict[Any, PreparedFrame] = {}
        self.pinned: set[Any] = set()

    @property
    def caches_backbone(self) -> bool:
        return self.registrar.spec.norm_mode == "frame"

    def add_rgbd(self, key: Any, color_bgr, depth_m, K, **kwargs) -> PreparedFrame:
        lazy = self.tracking != "off" and kwargs.get("T_color_depth") is None
        frame = self.registrar.prepare_rgbd(color_bgr, depth_m, K, lazy=lazy, **kwargs)
        self._store(key, frame)
        return frame

    def add_prepared(self, key: Any, frame: PreparedFrame) -> None:
        self._store(key, frame)

    def pin(self, key: Any) -> None:
        """Keep ``key`` (e.g. the current keyframe) in the cache; unpins the previous pin."""
        self.pinned = {key}

    def _store(self, key: Any, frame: PreparedFrame) -> None:
        self.frames[key] = frame
        while len(self.frames) > self.capacity:
            victim = next(k for k in self.frames if k not in self.pinned and k != key)
            del self.frames[victim]

    def register(
        self, ref_key: Any, src_key: Any, T_prior: np.ndarray | None = None, model: bool = True
    ) -> RegistrationResult:
        """``src`` against ``ref``: by tracking from ``T_prior`` (4, 4, src -> ref) when tracking is on
        and a prior is given, else (or when tracking refuses the prediction) by the model; with
        ``model=False`` a refused prediction comes back ``failed`` (its reason says why) instead.

        The result's timings hold the pair's stages and any per-frame stage that ran in this call (a
        lazily prepared frame's model stages); the rest was paid when the frame was added.
        """
        try:
            ref, src = self.frames[ref_key], self.frames[src_key]
        except KeyError as exc:
            raise InputError(f"frame {exc.args[0]!r} is not in the stream cache") from None
        outcome, tracking_ms = None, 0.0
        if self.tracking != "off" and T_prior is not None and ref.icp_cloud is not None and src.icp_cloud is not None:
            t0 = time.perf_counter()
            outcome = self.registrar.track(ref, src, T_prior)
            tracking_ms = (time.perf_counter() - t0) * 1e3  # with the keyframe's ICP target, built once
            if outcome.accepted:
                return RegistrationResult.from_tracking(outcome, tracking_ms)
            if not model:
                refused = RegistrationResult.failed(
                    f"tracking refused the predicted pose: {outcome.reason}", {"tracking": tracking_ms}
                )
                refused.tracking = outcome.to_json()
                return refused
        before = {f"ref_{k}": v for k, v in ref.timings_ms.items()}
        before.update({f"src_{k}": v for k, v in src.timings_ms.items()})
        result = self.registrar.register(ref, src)
        # per-frame work paid when the frame was added is not this call's: keep only what ran now
        result.timings_ms = {
            k: v - before.get(k, 0.0)
            for k, v in result.timings_ms.items()
            if not k.startswith(("ref_", "src_")) or v - before.get(k, 0.0) > 0.0
        }
        if outcome is not None:
            result.tracking = outcome.to_json()
            result.timings_ms["tracking"] = tracking_ms
        return result
