"""Undistorting registered RGB-D frames with OpenCV: colour resampled linearly, depth by nearest neighbour.

The undistorted image keeps the camera's K and image size (OpenCV's ``newCameraMatrix = K``): pixel
(u, v) of the output shows what the distorted input shows at ``K distort(K^-1 (u, v, 1))``, the
position :func:`undistortion_maps` returns (``cv2.initUndistortRectifyMap``, or
``cv2.fisheye.initUndistortRectifyMap`` for the equidistant model). Output pixels whose source lies
outside the input, or beyond the radius where the distortion polynomial folds back
(:attr:`Camera.max_valid_radius`), are black colour and depth 0 (invalid).

Depth is a z value per pixel, and z does not change when a 3-D point's pixel moves: so depth is
resampled with the nearest neighbour (each output pixel takes one measured value). Interpolating
it would average across depth edges and with the invalid zeros, making points that do not exist.
"""

from __future__ import annotations

import math

import numpy as np

from dinoreg_edge.calib.camera import EQUIDISTANT, CalibrationError, Camera
from dinoreg_edge.errors import InputError

#: Map value for output pixels without a valid source: far outside, so both nearest and linear
#: ``cv2.remap`` read only the constant border there.
INVALID_SOURCE = -100.0


def undistortion_maps(camera: Camera) -> tuple[np.ndarray, np.ndarray]:
    """Source positions of the undistorted image's pixels.

    Returns:
        map_x, map_y: (H, W) float32 distorted-image column / row of each output pixel (pixel centres
        at integers, as ``cv2.remap`` takes them); :data:`INVALID_SOURCE` where the source is not
        valid (beyond the fold radius), which ``cv2.remap`` with a constant border turns into 0.

    Raises:
        CalibrationError: a camera with skew (OpenCV's undistortion maps ignore K[0, 1]).
    """
    import cv2

    if camera.skew != 0:
        raise CalibrationError(
            f"cannot undistort a camera with skew K[0, 1]={camera.skew!r}: OpenCV's "
            "undistortion ignores skew; undistort the images first"
        )
    K = np.array(camera.K)
    D = np.array(camera.distortion)
    size = camera.image_size
    if camera.distortion_model == EQUIDISTANT:
        map_x, map_y = cv2.fisheye.initUndistortRectifyMap(K, D, np.eye(3), K, size, cv2.CV_32FC1)
    else:
        map_x, map_y = cv2.initUndistortRectifyMap(K, D, None, K, size, cv2.CV_32FC1)
    limit = camera.max_valid_radius
    if math.isfinite(limit):
        width, height = size
        u, v = np.meshgrid(np.arange(width, dtype=np.float64), np.arange(height, dtype=np.float64))
        r = np.hypot((u - camera.cx) / camera.fx, (v - camera.cy) / camera.fy)
        radius = np.arctan(r) if camera.distortion_model == EQUIDISTANT else r
        folded = radius >= limit
        map_x[folded] = INVALID_SOURCE
        map_y[folded] = INVALID_SOURCE
    return map_x, map_y


def undistort_rgbd(
    camera: Camera, color: np.ndarray | None, depth: np.ndarray
) -> tuple[np.ndarray | None, np.ndarray, Camera]:
    """Undistort one registered RGB-D frame.

    Args:
        camera: the distorted camera; its image size must be the frame's.
        color: (H, W, 3) uint8 BGR, or None.
        depth: (H, W) float32 metres (0 = invalid), registered to ``color``.

    Returns:
        (color, depth, camera): colour resampled bilinearly, depth by the nearest neighbour (both
        0 where no source pixel exists), and the same camera without distortion. An undistorted
        camera returns the inputs unchanged.
    """
    import cv2

    height, width = np.asarray(depth).shape[:2]
    if (width, height) != camera.image_size:
        raise InputError(
            f"undistort: the depth image is {width}x{height} but the camera is {camera.width}x{camera.height}"
        )
    if color is not None and np.asarray(color).shape[:2] != (height, width):
        raise InputError(
            f"undistort: the colour image is {color.shape[1]}x{color.shape[0]} but the depth image is {width}x{height}"
        )
    if not camera.is_distorted:
        return color, depth, camera
    map_x, map_y = undistortion_maps(camera)
    out_depth = cv2.remap(
        np.ascontiguousarray(depth, dtype=np.float32),
        map_x,
        map_y,
        cv2.INTER_NEAREST,
        borderMode=cv2.BORDER_CONSTANT,
        borderValue=0,
    )
    out_color = None
    if color is not None:
        out_color = cv2.remap(
            np.ascontiguousarray(color), map_x, map_y, cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT, borderValue=0
        )
    return out_color, out_depth, camera.replace(distortion=np.zeros(camera.distortion.size))
