"""Per-frame preparation, one preparer per input kind (docs/design.md, steps 2-5).

:class:`FramePreparer` turns a :data:`~dinoreg_edge.runtime.frames.FrameInput` into a
:class:`~dinoreg_edge.runtime.frames.PreparedFrame`. :data:`PREPARERS` is the registry of input kinds
(input type -> method name): a new kind is one method and one line there.

An RGB-D frame is prepared in two parts. First what every RGB-D frame needs (:meth:`FramePreparer.rgbd`):
the dense cloud (for ICP, tracking and the model scale's superpoint count), the ICP cloud, the depth
view and the frame's model-scale limit. Then, when a pair needs them, the model's per-frame stages at
the pair's model scale (:meth:`FramePreparer.complete`): the cloud voxelised at the model voxel times
the scale, divided by the scale (the network's units), the pyramid and superpoints, the visual
subgraph and window gather, and for per-frame-normalised bundles the geometric subgraph.
"""

from __future__ import annotations

import dataclasses
from typing import Any

import numpy as np

from dinoreg_edge.core.depth import check_intrinsics
from dinoreg_edge.core.voxel import voxel_subsample
from dinoreg_edge.errors import GeometryError, InputError
from dinoreg_edge.runtime.bundle import Bundle
from dinoreg_edge.runtime.feeds import frame_windows, geometric_feeds, split_geometric, visual_feeds
from dinoreg_edge.runtime.frame_geometry import FrameGeometry, prepare_frame_geometry
from dinoreg_edge.runtime.frames import CloudInput, FrameInput, LidarInput, ModelStages, PreparedFrame, RgbdInput
from dinoreg_edge.runtime.icp import IcpSettings, cap_points
from dinoreg_edge.runtime.model_scale import ModelScaleRule, pose_to_model_units, to_model_units
from dinoreg_edge.runtime.model_spec import RuntimeModelSpec
from dinoreg_edge.runtime.preprocess import check_same_grid, dense_cloud, prepare_rgbd_frame, preprocess_image
from dinoreg_edge.runtime.stage_timer import StageTimer
from dinoreg_edge.runtime.view_check import DepthView

# input kind -> the FramePreparer method that prepares it
PREPARERS: dict[type, str] = {RgbdInput: "rgbd", CloudInput: "cloud", LidarInput: "lidar"}


@dataclasses.dataclass(frozen=True)
class ViewNeeds:
    """What the acceptance rule's view check reads: a depth view at all, and its detail channel."""

    view: bool = False
    detail: bool = False


class FramePreparer:
    """Prepares frames for one bundle and one set of settings.

    Args:
        bundle: the loaded bundle (its subgraphs and thread budget).
        spec: the bundle's :class:`RuntimeModelSpec`.
        icp: the ICP settings (the dense cloud's voxel and the target size).
        refine_icp: whether the ICP refinement runs (clouds and LiDAR frames then get an ICP cloud).
        model_scale: the model-scale rule (a frame's limit; the fixed scale of clouds and LiDAR).
        max_points: cap on a frame's voxelised cloud, or None.
        view_needs: what the acceptance rule's view check reads.
    """

    def __init__(
        self,
        bundle: Bundle,
        spec: RuntimeModelSpec,
        icp: IcpSettings,
        refine_icp: bool,
        model_scale: ModelScaleRule,
        max_points: int | None,
        view_needs: ViewNeeds,
    ) -> None:
        self.bundle, self.spec, self.icp = bundle, spec, icp
        self.refine_icp, self.model_scale, self.max_points = refine_icp, model_scale, max_points
        self.view_needs = view_needs
        # every RGB-D frame gets a dense cloud (the ICP's and tracking's, and the model scale's count)
        self.dense_voxel = icp.cloud_voxel_m or spec.pyramid.voxel_size
        self.superpoint_voxel = spec.pyramid.stage_voxel(spec.pyramid.num_stages - 1)

    def prepare(self, inputs: FrameInput, lazy: bool = False, scale: float | None = None) -> PreparedFrame:
        """``inputs`` prepared by its kind's preparer; an RGB-D frame with ``lazy`` only up to what
        tracking needs, else with the model's stages at ``scale`` (default: its own limit)."""
        method = PREPARERS.get(type(inputs))
        if method is None:
            kinds = ", ".join(t.__name__ for t in PREPARERS)
            raise InputError(f"cannot prepare a {type(inputs).__name__}: expected one of {kinds}")
        frame = getattr(self, method)(inputs)
        return frame if lazy or frame.complete else self.complete(frame, scale)

    # ------------------------------------------------------------------ RGB-D
    def rgbd(self, inputs: RgbdInput) -> PreparedFrame:
        """What every RGB-D frame needs first: dense cloud, ICP cloud, model-scale limit, depth view."""
        if self.spec.has_visual and inputs.color_bgr is None:
            raise InputError("this bundle has a visual branch: a colour image is needed")
        inputs = dataclasses.replace(
            inputs, depth_m=check_same_grid(inputs.color_bgr, inputs.depth_m), K=check_intrinsics(inputs.K)
        )
        frame = PreparedFrame(inputs)
        with frame.timer.stage("dense_cloud"):
            frame.dense = self._dense_cloud(inputs)
            frame.icp_cloud = self._icp_cloud(frame.dense.points, inputs.seed)
        with frame.timer.stage("model_scale"):
            frame.scale_limit = self.model_scale.frame_limit(frame.dense.points, self.superpoint_voxel)
        if inputs.T_color_depth is None and self.view_needs.view:  # the view needs depth on the colour grid
            with frame.timer.stage("view"):
                frame.view = DepthView.from_rgbd(
                    inputs.color_bgr,
                    inputs.depth_m,
                    inputs.K,
                    inputs.min_depth,
                    inputs.max_depth,
                    detail=self.view_needs.detail,
                )
        return frame

    def _dense_cloud(self, inputs: RgbdInput):
        dense = dense_cloud(inputs.depth_m, inputs.K, self.dense_voxel, inputs.min_depth, inputs.max_depth)
        if len(dense.points) < 3:
            raise GeometryError(
                f"the depth image has {len(dense.points)} valid voxels in [{inputs.min_depth}, {inputs.max_depth}] m"
            )
        return dense

    def complete(self, frame: PreparedFrame, scale: float | None = None) -> PreparedFrame:
        """Run an RGB-D frame's model stages at model ``scale`` (default: the frame's own limit), in
        place; a no-op when they already ran at that scale.

        Raises:
            InputError: a cloud or LiDAR frame asked for another scale than it was prepared at.
        """
        scale = frame.scale_limit if scale is None else float(scale)
        if frame.complete and frame.scale == scale:
            return frame
        if not frame.can_prepare_again:
            raise InputError(
                f"a frame prepared from a ready-made cloud at model scale {frame.scale:g} cannot be "
                f"prepared again at {scale:g} (give the Registrar a fixed model_scale)"
            )
        frame.model = self._rgbd_model_stages(frame, scale)
        return frame

    def _rgbd_model_stages(self, frame: PreparedFrame, scale: float) -> ModelStages:
        """The RGB-D model stages at ``scale``: the cloud voxelised at the model voxel times ``scale``
        (metres) from the dense cloud, then divided by ``scale`` (the network's units)."""
        o = frame.inputs
        with frame.timer.stage("geometry"):
            rgbd = prepare_rgbd_frame(
                o.color_bgr if self.spec.has_visual else None,
                o.depth_m,
                o.K,
                self.spec.pyramid.voxel_size * scale,
                self.spec.input_hw,
                o.min_depth,
                o.max_depth,
                self.max_points,
                o.seed,
                dense_voxel=frame.dense.voxel,
                dense=frame.dense,
            )
            T_cam_points = None if o.T_color_depth is None else pose_to_model_units(o.T_color_depth, scale)
            geometry = self._geometry(to_model_units(rgbd.points, scale), rgbd.K, rgbd.image_hw, T_cam_points, o)
        image = None if rgbd.image is None else rgbd.image[None]
        return self._network_stages(geometry, image, frame.timer, scale)

    # ------------------------------------------------------------------ ready-made cloud, LiDAR
    def cloud(self, inputs: CloudInput) -> PreparedFrame:
        """A ready-made camera-frame cloud, prepared at the fixed model scale (1 with 'auto': there
        is no depth image to choose one from)."""
        frame, scale = PreparedFrame(inputs), self.fixed_scale
        points = np.asarray(inputs.points_cam, np.float32)
        with frame.timer.stage("geometry"):
            geometry = self._geometry(to_model_units(points, scale), inputs.K, inputs.image_hw, None, inputs)
            image = self._model_image(inputs.color_bgr)
        frame.icp_cloud = self._icp_cloud(self._icp_dense(points))
        frame.scale_limit = scale
        frame.model = self._network_stages(geometry, image, frame.timer, scale)
        return frame

    def lidar(self, inputs: LidarInput) -> PreparedFrame:
        """A camera + LiDAR frame: the scan cropped to the camera's field of view, voxelised at the
        model voxel times the fixed scale; superpoints mapped into the image through ``T_cam_lidar``."""
        image_hw = self._lidar_image_hw(inputs)
        frame, scale = PreparedFrame(inputs), self.fixed_scale
        with frame.timer.stage("geometry"):
            seen = self._lidar_points_in_view(inputs, image_hw)
            cloud = self._cap(voxel_subsample(seen, self.spec.pyramid.voxel_size * scale), inputs.seed)
            T_cam_lidar = pose_to_model_units(inputs.T_cam_lidar, scale)
            geometry = self._geometry(to_model_units(cloud, scale), inputs.K, image_hw, T_cam_lidar, inputs)
            image = self._model_image(inputs.color_bgr)
        frame.icp_cloud = self._icp_cloud(self._icp_dense(seen), inputs.seed)
        frame.scale_limit = scale
        frame.model = self._network_stages(geometry, image, frame.timer, scale)
        return frame

    @staticmethod
    def _lidar_image_hw(inputs: LidarInput) -> tuple[int, int]:
        if inputs.image_hw is not None:
            return (int(inputs.image_hw[0]), int(inputs.image_hw[1]))
        if inputs.color_bgr is None:
            raise InputError("prepare_lidar needs the image size when no colour image is given")
        return tuple(int(v) for v in inputs.color_bgr.shape[:2])

    @staticmethod
    def _lidar_points_in_view(inputs: LidarInput, image_hw: tuple[int, int]) -> np.ndarray:
        """(N, 3) float32 the finite LiDAR points in front of the camera and inside its image."""
        from dinoreg_edge.calib.projection import project_points

        pts = np.asarray(inputs.points_lidar, dtype=np.float32)
        if pts.ndim != 2 or pts.shape[1] < 3:
            raise InputError(f"LiDAR points: expected (N, 3+) array, got shape {pts.shape}")
        pts = pts[:, :3][np.isfinite(pts[:, :3]).all(axis=1)]
        uv, z = project_points(pts, inputs.K, inputs.T_cam_lidar)
        H, W = image_hw
        with np.errstate(invalid="ignore"):
            fov = (z > 0) & (uv[:, 0] >= -0.5) & (uv[:, 0] < W - 0.5) & (uv[:, 1] >= -0.5) & (uv[:, 1] < H - 0.5)
        if not fov.any():
            raise GeometryError("no LiDAR point falls inside the camera image: check T_cam_lidar and K")
        return pts[fov]

    # ------------------------------------------------------------------ shared stages
    @property
    def fixed_scale(self) -> float:
        """The model scale of frames without a depth image to choose one from: the fixed one, else 1."""
        return 1.0 if self.model_scale.fixed is None else self.model_scale.fixed

    def _cap(self, cloud: np.ndarray, seed: int) -> np.ndarray:
        """``cloud`` capped at ``max_points`` (a seeded random subset, in order)."""
        if self.max_points is None or cloud.shape[0] <= self.max_points:
            return cloud
        return cloud[np.sort(np.random.default_rng(seed).choice(cloud.shape[0], self.max_points, replace=False))]

    def _model_image(self, color_bgr: np.ndarray | None) -> np.ndarray | None:
        """(1, 3, H_in, W_in) network input, or None for geometry-only bundles."""
        if not self.spec.has_visual:
            return None
        if color_bgr is None:
            raise InputError("this bundle has a visual branch: a colour image is needed")
        return preprocess_image(color_bgr, self.spec.input_hw, self.spec.patch_size)[None]

    def _geometry(self, points, K, image_hw, T_cam_points, inputs: Any) -> FrameGeometry:
        """The pyramid, superpoints and patch mapping of ``points`` (model units)."""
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
            pixel_noise=inputs.pixel_noise,
            workers=self.bundle.threads,
        )

    def _icp_dense(self, points: np.ndarray) -> np.ndarray | None:
        """``points`` (N, 3) voxelised at the ICP voxel, or None when the refinement is off."""
        voxel = self.icp.cloud_voxel_m if self.refine_icp else None
        return None if voxel is None or len(points) == 0 else voxel_subsample(points, voxel)

    def _icp_cloud(self, dense: np.ndarray | None, seed: int = 0) -> np.ndarray | None:
        """The dense cloud capped at the ICP target size (a frame may be a reference later)."""
        return None if dense is None else cap_points(dense, self.icp.max_target_points, seed)

    def _network_stages(
        self, geometry: FrameGeometry, image: np.ndarray | None, timer: StageTimer, scale: float
    ) -> ModelStages:
        """The visual subgraph + window gather and, for per-frame-normalised bundles, the geometric subgraph."""
        windows = coarse = fine = None
        if image is not None:
            with timer.stage("visual"):
                fmap = self.bundle.run("visual", visual_feeds(image))[0]
            with timer.stage("mapping"):
                windows = frame_windows(fmap, geometry)
        if self.spec.norm_mode == "frame":
            with timer.stage("geometric"):
                coarse, fine = self.geometric([geometry])[0]
        return ModelStages(geometry, image, windows, coarse, fine, scale)

    def geometric(self, geometries: list[FrameGeometry]) -> list[tuple[np.ndarray, np.ndarray]]:
        """The geometric subgraph on one frame or a stacked pair -> per frame (coarse (M, C_c), fine (N_1, C_f))."""
        coarse, fine = self.bundle.run("geometric", geometric_feeds(geometries))
        return split_geometric(coarse, fine, geometries)
