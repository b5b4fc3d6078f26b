"""Spatial mapping of superpoints to DINOv2 patch cells and K x K window gather (docs/design.md, step 4).

A superpoint at pixel (u, v) of an H x W image falls in feature-grid cell
(row, col) = (floor((v + 1/2) * H' / H), floor((u + 1/2) * W' / W)) of the H' x W' patch-feature map:
the paper's floor of the scaled position (appendix, eq. 2dscale), written for continuous positions
with pixel centres at integers (pixel u covers [u - 1/2, u + 1/2)); for integer pixels both agree. Its visual feature is the K x K window of cells centred there, zero-padded
outside the grid; the fusion network aggregates the window with one linear map (a K x K conv).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from dinoreg_edge.calib.projection import project_points
from dinoreg_edge.errors import InputError


@dataclass
class SpatialMapping:
    """Mapping of N superpoints onto an image and its patch-feature grid.

    Attributes:
        valid: (N,) bool, superpoint projects inside the image with positive depth.
        uv: (N, 2) float64 pixel positions (u = column, v = row) in the input image; NaN if behind.
        uv_norm: (N, 2) float32 normalised positions ((u + 1/2) / W, (v + 1/2) / H) in [0, 1) for valid points.
        cells: (N, 2) int64 grid cell (row, col) of valid points (garbage for invalid ones).
        window_index: (N, K*K) int64 flat indices into the (H'*W') grid, row-major window order
            (row offset outer, column offset inner, both -r..r); cells outside the grid hold the
            padding index H'*W' (a zero feature).
    """

    valid: np.ndarray
    uv: np.ndarray
    uv_norm: np.ndarray
    cells: np.ndarray
    window_index: np.ndarray

    @property
    def num_valid(self) -> int:
        return int(self.valid.sum())


def pixels_to_cells(uv: np.ndarray, image_hw: tuple[int, int], grid_hw: tuple[int, int]) -> np.ndarray:
    """Grid cells (row, col) of pixel positions: floor of the position scaled to the grid.

    Args:
        uv: (N, 2) pixel positions (u, v) in an image of size ``image_hw`` = (H, W).
        grid_hw: (H', W') feature-grid size.

    Returns:
        (N, 2) int64 (row, col); may lie outside the grid for pixels outside the image.
    """
    H, W = image_hw
    Hg, Wg = grid_hw
    col = np.floor((uv[:, 0] + 0.5) * (Wg / W))
    row = np.floor((uv[:, 1] + 0.5) * (Hg / H))
    return np.stack([row, col], axis=1).astype(np.int64)


def window_indices(cells: np.ndarray, grid_hw: tuple[int, int], window: int) -> np.ndarray:
    """Flat grid indices of the K x K window around each cell, with padding index H'*W' outside.

    Args:
        cells: (N, 2) int64 (row, col) centre cells.
        grid_hw: (H', W').
        window: odd window size K.

    Returns:
        (N, K*K) int64.
    """
    if window < 1 or window % 2 == 0:
        raise InputError(f"window size must be a positive odd integer, got {window}")
    Hg, Wg = grid_hw
    r = window // 2
    offsets = np.arange(-r, r + 1)
    rows = cells[:, 0:1, None] + offsets[None, :, None]  # (N, K, 1)
    cols = cells[:, 1:2, None] + offsets[None, None, :]  # (N, 1, K)
    inside = (rows >= 0) & (rows < Hg) & (cols >= 0) & (cols < Wg)
    flat = np.where(inside, rows * Wg + cols, Hg * Wg)
    return flat.reshape(cells.shape[0], window * window).astype(np.int64)


def spatial_mapping(
    superpoints: np.ndarray,
    K: np.ndarray,
    image_hw: tuple[int, int],
    grid_hw: tuple[int, int],
    window: int = 3,
    T_cam_points: np.ndarray | None = None,
    pixel_noise: np.ndarray | None = None,
) -> SpatialMapping:
    """Project superpoints to pixels and find their feature-grid windows.

    Args:
        superpoints: (N, 3) metres (camera frame, or the LiDAR frame with ``T_cam_points``).
        K: (3, 3) intrinsics of the image the points are mapped into (original resolution).
        image_hw: (H, W) of that image in pixels.
        grid_hw: (H', W') of the visual feature map.
        window: K of the K x K window.
        T_cam_points: optional (4, 4) points-frame -> camera transform (``T_cam_lidar``).
        pixel_noise: optional (N, 2) pixel offsets added to the projections (the paper's mapping-noise
            protocol for stress tests).
    """
    H, W = image_hw
    uv, z = project_points(superpoints, K, T_cam_points)
    if pixel_noise is not None:
        uv = uv + np.asarray(pixel_noise, dtype=np.float64)
    with np.errstate(invalid="ignore"):
        # The image spans [-1/2, W - 1/2) x [-1/2, H - 1/2) with pixel centres at integers.
        valid = (z > 0) & np.isfinite(uv).all(axis=1)
        valid &= (uv[:, 0] >= -0.5) & (uv[:, 0] < W - 0.5) & (uv[:, 1] >= -0.5) & (uv[:, 1] < H - 0.5)
    safe_uv = np.where(valid[:, None], uv, 0.0)
    cells = pixels_to_cells(safe_uv, image_hw, grid_hw)
    uv_norm = ((safe_uv + 0.5) / np.array([W, H], dtype=np.float64)).astype(np.float32)
    return SpatialMapping(valid, uv, uv_norm, cells, window_indices(cells, grid_hw, window))


def gather_windows(feature_map: np.ndarray, window_index: np.ndarray) -> np.ndarray:
    """Gather K x K windows of visual features (numpy; the model does the same in torch).

    Args:
        feature_map: (C, H', W') patch features.
        window_index: (N, K*K) from :func:`window_indices` (padding index H'*W').

    Returns:
        (N, K*K*C) float32, window-position-major: element [n, w*C + c] is channel c of window cell w.
    """
    C = feature_map.shape[0]
    flat = feature_map.reshape(C, -1).T  # (H'*W', C)
    padded = np.concatenate([flat, np.zeros((1, C), dtype=flat.dtype)], axis=0)
    return padded[window_index].reshape(window_index.shape[0], -1).astype(np.float32, copy=False)
