"""Depth map -> 3D points in the camera frame (pinhole back-projection)."""

from __future__ import annotations

import numpy as np

from dinoreg_edge.errors import GeometryError, InputError

# Focal-length bounds in pixels for any camera matrix (calib.camera.Camera adds bounds relative to its
# image size). Below 1 pixel a 640-pixel-wide pinhole image would see 179.6 degrees: a focal length in
# metres or a normalised K, not a pixel K (fx = 1e-9 ended as "points span too large a volume").
MIN_FOCAL_PX = 1.0
# Above calib.camera's largest (1000 x a 65535-pixel side, 6.6e7), so the two never disagree; only a
# corrupted value (1e300) is refused here.
MAX_FOCAL_PX = 1e8


def check_intrinsics(K: np.ndarray, name: str = "intrinsics") -> np.ndarray:
    """Validate a 3x3 pinhole matrix and return it as float64.

    Raises :class:`InputError` for a wrong shape, non-finite entries or focal lengths outside
    [:data:`MIN_FOCAL_PX`, :data:`MAX_FOCAL_PX`] pixels.
    """
    K = np.asarray(K, dtype=np.float64)
    if K.shape != (3, 3):
        raise InputError(f"{name}: expected a 3x3 camera matrix, got shape {K.shape}")
    if not np.all(np.isfinite(K)):
        raise InputError(f"{name}: camera matrix contains NaN or inf: {K.tolist()}")
    fx, fy = float(K[0, 0]), float(K[1, 1])
    if not (MIN_FOCAL_PX <= fx <= MAX_FOCAL_PX and MIN_FOCAL_PX <= fy <= MAX_FOCAL_PX):
        raise InputError(
            f"{name}: focal lengths fx={fx!r}, fy={fy!r}: expected each in [{MIN_FOCAL_PX:g}, {MAX_FOCAL_PX:g}] pixels"
        )
    return K


def check_float_dtype(dtype: type) -> np.dtype:
    """``dtype`` as np.float32 or np.float64; InputError for anything else."""
    dt = np.dtype(dtype)
    if dt not in (np.float32, np.float64):
        raise InputError(f"dtype must be np.float32 or np.float64, got {dt}")
    return dt


def depth_to_points(
    depth: np.ndarray,
    K: np.ndarray,
    min_depth: float = 0.1,
    max_depth: float = 6.0,
    return_pixels: bool = False,
    dtype: type = np.float32,
) -> np.ndarray | tuple[np.ndarray, np.ndarray]:
    """Back-project a depth map into camera-frame points.

    Args:
        depth: (H, W) depth in metres; 0, NaN, inf and values outside [min_depth, max_depth] are invalid.
        K: (3, 3) pinhole intrinsics in pixels (distortion-free: the depth is assumed rectified).
        min_depth, max_depth: valid depth range in metres.
        return_pixels: also return the (u, v) pixel of each point.
        dtype: ``np.float32`` (default) or ``np.float64``; with float64 the depth is read and the
            points are computed in float64 throughout (exact ground-truth geometry).

    Returns:
        points (N, 3) ``dtype`` metres in the camera frame (x right, y down, z forward), and with
        ``return_pixels`` also pixels (N, 2) ``dtype`` (u = column, v = row, pixel centres at integers).

    Raises:
        GeometryError: depth is not 2-D, or has no valid pixel.
    """
    depth = np.asarray(depth)
    if depth.ndim != 2 or depth.size == 0:
        raise GeometryError(f"depth: expected an (H, W) depth map, got shape {depth.shape}")
    K = check_intrinsics(K)
    dtype = check_float_dtype(dtype)
    d = depth.astype(dtype, copy=False)
    with np.errstate(invalid="ignore"):
        # NaN compares false and +-inf falls outside any finite range: no separate isfinite pass
        valid = (d >= min_depth) & (d <= max_depth)
    if not np.isfinite(min_depth) or not np.isfinite(max_depth):
        valid &= np.isfinite(d)
    if not valid.any():
        raise GeometryError(
            f"depth: no valid pixel in the {depth.shape[1]}x{depth.shape[0]} depth map "
            f"(all zero, NaN or outside [{min_depth}, {max_depth}] m; is the depth scale right?)"
        )
    z = d[valid]
    # (u - cx) and (v - cy) per pixel, masked like the depth: the same float64 products as the
    # per-point formula x = (u - cx) z / fx, without the (N,) index arrays of np.nonzero
    H, W = depth.shape
    du = np.broadcast_to(np.arange(W, dtype=np.float64) - K[0, 2], (H, W))[valid]
    dv = np.broadcast_to((np.arange(H, dtype=np.float64) - K[1, 2])[:, None], (H, W))[valid]
    points = np.empty((z.shape[0], 3), dtype=dtype)
    points[:, 0] = du * z / K[0, 0]
    points[:, 1] = dv * z / K[1, 1]
    points[:, 2] = z
    if return_pixels:
        u = du + K[0, 2]
        v = dv + K[1, 2]
        return points, np.stack([np.rint(u), np.rint(v)], axis=1).astype(dtype)
    return points
