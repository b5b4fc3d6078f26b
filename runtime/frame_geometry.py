"""Per-frame geometric inputs of the network (docs/design.md, steps 3-4: everything before a network).

For one cloud: the KPConv pyramid, the spatial mapping of its superpoints into the image (dropping
superpoints that fall outside it), and the partition of the fine points into patches around the
kept superpoints. All of it depends on this frame alone, so a stream computes it once per frame.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from dinoreg_edge.errors import GeometryError
from dinoreg_edge.runtime.geometry.config import PyramidConfig
from dinoreg_edge.runtime.geometry.pyramid import Pyramid, build_pyramid
from dinoreg_edge.runtime.mapping import SpatialMapping, spatial_mapping
from dinoreg_edge.runtime.matching import point_to_node_partition

FINE_STAGE = 1  # fine (point) features live on the first downsampled level, as in GeoTransformer


@dataclass
class FrameGeometry:
    """Network-ready geometry of one frame.

    Attributes:
        pyramid: single-cloud pyramid (B = 1).
        superpoint_index: (M,) int64 rows of ``pyramid.points[-1]`` kept as superpoints (those that
            map into the image; all of them without a visual branch).
        superpoints: (M, 3) float32 metres.
        mapping: spatial mapping of the kept superpoints (``valid`` all True), or None.
        fine_points: (N_f, 3) float32 = ``pyramid.points[1]``.
        node_knn_indices: (M, point_limit) int64 fine-point indices per patch, shadow N_f.
        node_knn_masks: (M, point_limit) bool.
        node_masks: (M,) bool, patch has at least one fine point.
    """

    pyramid: Pyramid
    superpoint_index: np.ndarray
    superpoints: np.ndarray
    mapping: SpatialMapping | None
    fine_points: np.ndarray
    node_knn_indices: np.ndarray
    node_knn_masks: np.ndarray
    node_masks: np.ndarray

    @property
    def num_superpoints(self) -> int:
        return int(self.superpoints.shape[0])


def prepare_frame_geometry(
    points: np.ndarray,
    pyramid_config: PyramidConfig,
    point_limit: int,
    min_superpoints: int = 8,
    K: np.ndarray | None = None,
    image_hw: tuple[int, int] | None = None,
    grid_hw: tuple[int, int] | None = None,
    window: int = 3,
    T_cam_points: np.ndarray | None = None,
    pixel_noise: np.ndarray | None = None,
    workers: int = 2,
) -> FrameGeometry:
    """Build the pyramid, map superpoints into the image and partition fine points into patches.

    Args:
        points: (N, 3) float32 metres, voxelised at ``pyramid_config.voxel_size``.
        pyramid_config: stages, radii, neighbour limits.
        point_limit: fine points per patch.
        min_superpoints: fewest kept superpoints for a usable frame.
        K, image_hw, grid_hw, window, T_cam_points: spatial mapping inputs (see
            :func:`runtime.mapping.spatial_mapping`); leave K None for geometry-only models.
        pixel_noise: optional (S', 2) pixel offsets, S' >= the number of last-stage superpoints; the
            first S rows are used (stress tests).

    Raises:
        GeometryError: too few superpoints overall or inside the image.
    """
    pyramid = build_pyramid([points], pyramid_config, workers=workers, min_superpoints=min_superpoints)
    nodes_all = pyramid.points[-1]
    mapping = None
    keep = np.arange(nodes_all.shape[0])
    if K is not None:
        if image_hw is None or grid_hw is None:
            raise GeometryError("spatial mapping needs image_hw and grid_hw together with K")
        noise = None if pixel_noise is None else pixel_noise[: nodes_all.shape[0]]
        full = spatial_mapping(nodes_all, K, image_hw, grid_hw, window, T_cam_points, noise)
        keep = np.nonzero(full.valid)[0]
        if keep.size < min_superpoints:
            raise GeometryError(
                f"only {keep.size} of {nodes_all.shape[0]} superpoints project into the {image_hw[1]}x{image_hw[0]} "
                f"image (need >= {min_superpoints}): check the calibration / extrinsics"
            )
        mapping = SpatialMapping(
            valid=full.valid[keep],
            uv=full.uv[keep],
            uv_norm=full.uv_norm[keep],
            cells=full.cells[keep],
            window_index=full.window_index[keep],
        )
    superpoints = nodes_all[keep]
    fine = pyramid.points[FINE_STAGE]
    _, node_masks, knn_idx, knn_masks = point_to_node_partition(fine, superpoints, point_limit)
    return FrameGeometry(pyramid, keep.astype(np.int64), superpoints, mapping, fine, knn_idx, knn_masks, node_masks)
