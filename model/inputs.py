"""Model-side preparation of one frame: the runtime's preprocessing with the model's settings.

The model imports the runtime's torch-free preprocessing (docs/design.md: one implementation serves
training, export verification and the runtime, so they cannot drift).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from dinoreg_edge.model.config import DINORegConfig
from dinoreg_edge.runtime.frame_geometry import FrameGeometry, prepare_frame_geometry
from dinoreg_edge.runtime.preprocess import PreprocessedFrame, prepare_rgbd_frame


@dataclass
class ModelFrame:
    """One frame ready for :class:`DINOReg`: geometry (numpy) and the normalised image."""

    geometry: FrameGeometry
    image: np.ndarray | None  # (3, H_in, W_in) float32, None for geometry-only models


def frame_from_rgbd(
    color_bgr: np.ndarray | None,
    depth_m: np.ndarray,
    K: np.ndarray,
    config: DINORegConfig,
    pixel_noise_sigma: float = 0.0,
    seed: int = 0,
    max_points: int | None = 30000,
) -> ModelFrame:
    """Colour (H, W, 3) uint8 BGR + depth (H, W) metres + K (3, 3) -> :class:`ModelFrame`.

    ``pixel_noise_sigma`` (pixels) adds the paper's Gaussian mapping noise to superpoint projections.
    """
    rgbd = prepare_rgbd_frame(
        color_bgr if config.has_visual else None,
        depth_m,
        K,
        config.pyramid.voxel_size,
        config.vit.input_size if config.vit else None,
        max_points=max_points,
        seed=seed,
    )
    return frame_from_points(rgbd, config, pixel_noise_sigma, seed)


def frame_from_points(
    rgbd: PreprocessedFrame, config: DINORegConfig, pixel_noise_sigma: float = 0.0, seed: int = 0
) -> ModelFrame:
    """A preprocessed :class:`PreprocessedFrame` (or camera + LiDAR frame) -> :class:`ModelFrame`."""
    noise = None
    if pixel_noise_sigma > 0:
        # One offset per last-stage superpoint; drawn for an upper bound of their count, then cut.
        noise = np.random.default_rng(seed).normal(0.0, pixel_noise_sigma, size=(rgbd.points.shape[0], 2))
    geometry = prepare_frame_geometry(
        rgbd.points,
        config.pyramid,
        config.matching.point_limit,
        config.matching.min_superpoints,
        K=rgbd.K if config.has_visual else None,
        image_hw=rgbd.image_hw,
        grid_hw=config.grid_hw,
        window=config.fusion.window,
        T_cam_points=rgbd.T_cam_points,
        pixel_noise=noise,
    )
    return ModelFrame(geometry, rgbd.image if config.has_visual else None)
