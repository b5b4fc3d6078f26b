"""Pinhole projection of 3D points to pixels."""

from __future__ import annotations

import numpy as np

from dinoreg_edge.core.transforms import transform_points


def project_points(
    points: np.ndarray, K: np.ndarray, T_cam_points: np.ndarray | None = None
) -> tuple[np.ndarray, np.ndarray]:
    """Project points into an undistorted pinhole image.

    Args:
        points: (N, 3) points in metres, in the camera frame or, with ``T_cam_points``, in another
            frame (e.g. the LiDAR's).
        K: (3, 3) intrinsics in pixels.
        T_cam_points: optional (4, 4) transform mapping the points' frame into the camera frame
            (for LiDAR: ``T_cam_lidar``).

    Returns:
        uv (N, 2) float64 pixel positions (u = column, v = row; NaN where z <= 0) and
        z (N,) float64 depth in the camera frame (metres).
    """
    pts = np.asarray(points, dtype=np.float64)
    if T_cam_points is not None:
        pts = transform_points(T_cam_points, pts)
    z = pts[:, 2]
    with np.errstate(divide="ignore", invalid="ignore"):
        proj = pts @ np.asarray(K, dtype=np.float64).T
        uv = proj[:, :2] / proj[:, 2:3]
    uv[z <= 0] = np.nan
    return uv, z
