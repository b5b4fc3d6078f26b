"""Perturbed copies of calibrations for stress tests (the paper's calibration-noise protocol).

Every random function takes a ``numpy.random.Generator`` (or an int seed), so a stress test is
reproducible. Extrinsic errors are applied on the camera side: T' = dT @ T_cam_lidar, i.e. the
error is a rotation about / a shift in the camera frame, which is what a mis-calibrated mount does
to the projected points.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import TypeVar

import numpy as np

from dinoreg_edge.calib.camera import CalibrationError, Camera
from dinoreg_edge.calib.extrinsics import (
    CameraLidarCalibration,
    RigidTransform,
    rotation_about_axis,
    validate_transform,
)

RngLike = np.random.Generator | int
Extrinsic = TypeVar("Extrinsic", np.ndarray, RigidTransform, CameraLidarCalibration)


def _rng(rng: RngLike) -> np.random.Generator:
    if isinstance(rng, np.random.Generator):
        return rng
    if isinstance(rng, (int, np.integer)) and not isinstance(rng, bool):
        return np.random.default_rng(int(rng))
    raise CalibrationError(f"rng: expected a numpy.random.Generator or an int seed, got {type(rng).__name__}")


def random_unit_vector(rng: RngLike) -> np.ndarray:
    """(3,) unit vector, uniform on the sphere."""
    g = _rng(rng)
    while True:
        v = g.standard_normal(3)
        n = float(np.linalg.norm(v))
        if n > 1e-12:
            return v / n


def scale_focal(K: np.ndarray, factor: float | Sequence[float]) -> np.ndarray:
    """A copy of K (3, 3) with fx, fy times ``factor`` (one number or (x, y)); skew scales with fx, the
    principal point stays."""
    f = np.broadcast_to(np.asarray(factor, dtype=np.float64), (2,))
    K = np.array(K, dtype=np.float64)
    K[0, 0] *= f[0]
    K[0, 1] *= f[0]
    K[1, 1] *= f[1]
    return K


def perturb_focal(camera: Camera, relative: float | Sequence[float]) -> Camera:
    """Camera with fx, fy scaled by (1 + relative): 0.02 = focal lengths 2 % too long.

    ``relative`` may be one number or (rel_x, rel_y). Skew scales with fx.
    """
    rel = np.broadcast_to(np.asarray(relative, dtype=np.float64), (2,))
    return camera.replace(K=scale_focal(camera.K, 1.0 + rel))


def perturb_principal_point(camera: Camera, pixels: float | Sequence[float], rng: RngLike | None = None) -> Camera:
    """Camera with the principal point moved.

    Args:
        pixels: (du, dv) shift in pixels, or one number: a shift of that length in a random
            direction drawn from ``rng`` (required then).
    """
    shift = np.asarray(pixels, dtype=np.float64).reshape(-1)
    if shift.size == 1:
        if rng is None:
            raise CalibrationError("rng: a principal-point error given as a length needs a random generator")
        angle = _rng(rng).uniform(0.0, 2.0 * math.pi)
        shift = float(shift[0]) * np.array([math.cos(angle), math.sin(angle)])
    elif shift.size != 2:
        raise CalibrationError(f"pixels: expected a number or (du, dv), got {pixels!r}")
    K = np.array(camera.K)
    K[0, 2] += shift[0]
    K[1, 2] += shift[1]
    return camera.replace(K=K)


def _apply_delta(T: Extrinsic, delta: np.ndarray) -> Extrinsic:
    if isinstance(T, CameraLidarCalibration):
        return CameraLidarCalibration(T.camera, delta @ T.T_cam_lidar)
    if isinstance(T, RigidTransform):
        return RigidTransform(delta @ T.matrix)
    return delta @ validate_transform(T, "T")


def perturb_rotation(T: Extrinsic, degrees: float, rng: RngLike) -> Extrinsic:
    """Copy of ``T`` (a (4, 4) matrix, RigidTransform or CameraLidarCalibration) rotated by
    ``degrees`` about a random axis through the camera centre: T' = [dR | 0] @ T."""
    delta = np.eye(4)
    delta[:3, :3] = rotation_about_axis(random_unit_vector(rng), math.radians(degrees))
    return _apply_delta(T, delta)


def perturb_translation(T: Extrinsic, metres: float, rng: RngLike) -> Extrinsic:
    """Copy of ``T`` shifted by ``metres`` in a random direction of the camera frame: T' = [I | dt] @ T."""
    delta = np.eye(4)
    delta[:3, 3] = metres * random_unit_vector(rng)
    return _apply_delta(T, delta)


def pixel_noise(num_points: int, sigma: float, rng: RngLike) -> np.ndarray:
    """(N, 2) float64 Gaussian pixel offsets with standard deviation ``sigma`` pixels per axis
    (``runtime.mapping.spatial_mapping(..., pixel_noise=...)`` takes them)."""
    if sigma < 0:
        raise CalibrationError(f"sigma: must be >= 0 pixels, got {sigma!r}")
    return _rng(rng).normal(0.0, sigma, size=(int(num_points), 2)) if sigma > 0 else np.zeros((int(num_points), 2))


def add_pixel_noise(uv: np.ndarray, sigma: float, rng: RngLike) -> np.ndarray:
    """Copy of (N, 2) pixel positions with Gaussian noise of ``sigma`` pixels per axis."""
    uv = np.asarray(uv, dtype=np.float64)
    if uv.ndim != 2 or uv.shape[1] != 2:
        raise CalibrationError(f"uv: expected an (N, 2) array, got shape {uv.shape}")
    return uv + pixel_noise(uv.shape[0], sigma, rng)
