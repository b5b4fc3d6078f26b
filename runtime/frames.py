"""What goes into a registration (one input type per kind of frame) and what a prepared frame holds.

Input kinds (docs/design.md, "The pair and the stream"):

* :class:`RgbdInput`: a colour image and a depth image on the same pixel grid (RGB-D cameras, replays).
* :class:`CloudInput`: a ready-made camera-frame cloud with its colour image.
* :class:`LidarInput`: a colour image and a LiDAR scan with the LiDAR -> camera extrinsics.

A :class:`PreparedFrame`'s state is explicit: ``model`` is None for a lazily prepared RGB-D frame
(only what tracking needs has run: the dense cloud, the ICP cloud, the depth view and the frame's
model-scale limit) and :class:`ModelStages` once the model's per-frame stages ran, at one model scale.
Only an RGB-D frame can be prepared again at another scale (it keeps its inputs and dense cloud);
clouds and LiDAR frames are prepared once, at the registrar's fixed scale.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from dinoreg_edge.errors import InputError
from dinoreg_edge.runtime.frame_geometry import FrameGeometry
from dinoreg_edge.runtime.icp import IcpTarget
from dinoreg_edge.runtime.model_scale import to_metres
from dinoreg_edge.runtime.preprocess import DenseCloud
from dinoreg_edge.runtime.stage_timer import StageTimer
from dinoreg_edge.runtime.view_check import DepthView


@dataclass(frozen=True)
class RgbdInput:
    """An RGB-D frame.

    Attributes:
        color_bgr: (H, W, 3) uint8 BGR, or None for geometry-only bundles.
        depth_m: (H, W) float depth, metres (0 or non-finite: no reading).
        K: (3, 3) intrinsics of the colour image.
        pixel_noise: (S, 2) pixel offsets added to the superpoints' projections (stress tests), or None.
        seed: seed of the point-budget subsample.
        min_depth, max_depth: the depth range used, metres.
        T_color_depth: (4, 4) depth -> colour camera extrinsics when the depth is not registered to
            the colour image, else None.
    """

    color_bgr: np.ndarray | None
    depth_m: np.ndarray
    K: np.ndarray
    pixel_noise: np.ndarray | None = None
    seed: int = 0
    min_depth: float = 0.1
    max_depth: float = 6.0
    T_color_depth: np.ndarray | None = None


@dataclass(frozen=True)
class CloudInput:
    """A ready-made camera-frame cloud (N, 3) metres (used as the pyramid's first stage as given), with
    its colour image (H, W, 3) uint8 BGR or None, the intrinsics K (3, 3) and the image size (H, W)."""

    points_cam: np.ndarray
    color_bgr: np.ndarray | None
    K: np.ndarray
    image_hw: tuple[int, int]
    pixel_noise: np.ndarray | None = None


@dataclass(frozen=True)
class LidarInput:
    """A camera + LiDAR frame: points (N, 3+) in the LiDAR frame (extra columns ignored), the colour
    image, K (3, 3), ``T_cam_lidar`` (4, 4, LiDAR -> camera) and the image size (H, W) (default: the
    colour image's). The registration runs in the LiDAR frame."""

    color_bgr: np.ndarray | None
    points_lidar: np.ndarray
    K: np.ndarray
    T_cam_lidar: np.ndarray
    image_hw: tuple[int, int] | None = None
    pixel_noise: np.ndarray | None = None
    seed: int = 0


FrameInput = RgbdInput | CloudInput | LidarInput


@dataclass(frozen=True)
class ModelStages:
    """The model's per-frame stages, at one model scale.

    Attributes:
        geometry: pyramid, kept superpoints, patch mapping (points in units of ``scale`` metres).
        image: (1, 3, H_in, W_in) the network's image input, or None for geometry-only bundles.
        windows: (M, K*K*C_v) visual windows gathered around the superpoints, or None (geometry-only).
        coarse, fine: (M, C_c) superpoint and (N_1, C_f) fine-point geometric features for bundles that
            normalise per frame; None for 'pair'-normalised bundles (the geometric subgraph then runs
            per pair).
        scale: the model scale (:mod:`runtime.model_scale`): the network saw lengths divided by it.
    """

    geometry: FrameGeometry
    image: np.ndarray | None
    windows: np.ndarray | None
    coarse: np.ndarray | None
    fine: np.ndarray | None
    scale: float

    @property
    def fine_points_m(self) -> np.ndarray:
        """(N_1, 3) the fine points in metres."""
        return to_metres(self.geometry.fine_points, self.scale)


@dataclass
class PreparedFrame:
    """One frame's per-frame results, reusable across pairs (a stream's keyframe).

    Attributes:
        inputs: what the frame was prepared from (:data:`FrameInput`).
        timer: the frame's per-frame stage timings.
        scale_limit: the coarsest model scale this frame allows (its superpoint count); for clouds and
            LiDAR frames, the fixed scale they were prepared at.
        icp_cloud: (N, 3) float32 metres, the dense cloud ICP and tracking run on (capped at the ICP
            target size); None for a cloud or LiDAR frame when the refinement is off.
        view: the depth (and intensity) view for the acceptance rule's view check, or None (no view
            rule, LiDAR, unregistered depth).
        dense: the RGB-D frame's dense cloud, reused by its model stages; None for other kinds.
        model: the model's per-frame stages (:class:`ModelStages`), None until they run.
        icp_target: the ICP cloud as a target (KD-tree + normals), built the first time the frame is a
            reference and kept.
    """

    inputs: RgbdInput | CloudInput | LidarInput
    timer: StageTimer = field(default_factory=StageTimer)
    scale_limit: float = 1.0
    icp_cloud: np.ndarray | None = None
    view: DepthView | None = None
    dense: DenseCloud | None = None
    model: ModelStages | None = None
    icp_target: IcpTarget | None = None

    @property
    def complete(self) -> bool:
        """Whether the model's per-frame stages have run (False for a lazily prepared frame)."""
        return self.model is not None

    @property
    def can_prepare_again(self) -> bool:
        """Whether the model's stages can run again at another scale (RGB-D frames only)."""
        return isinstance(self.inputs, RgbdInput)

    @property
    def scale(self) -> float:
        """The model scale of the model's stages (the frame's limit before they ran)."""
        return self.scale_limit if self.model is None else self.model.scale

    @property
    def stages(self) -> ModelStages:
        """The model's stages; a clear error for a frame whose stages have not run."""
        if self.model is None:
            raise InputError("a lazily prepared frame has no model stages until they run (Registrar.complete)")
        return self.model

    @property
    def geometry(self) -> FrameGeometry:
        """The model stages' geometry (units of ``scale`` metres)."""
        return self.stages.geometry

    @property
    def coarse(self) -> np.ndarray | None:
        return self.stages.coarse

    @property
    def fine(self) -> np.ndarray | None:
        return self.stages.fine

    @property
    def windows(self) -> np.ndarray | None:
        return self.stages.windows

    @property
    def fine_points_m(self) -> np.ndarray:
        """(N_1, 3) the fine points in metres."""
        return self.stages.fine_points_m

    @property
    def timings_ms(self) -> dict[str, float]:
        """``{stage: ms}`` of every per-frame stage that ran for this frame."""
        return self.timer.ms
