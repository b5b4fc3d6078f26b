"""Rigid transforms: the one place that maps points, composes and inverts poses and measures pose errors.

Convention (docs/design.md, step 12): a transform T is (4, 4), float64, and maps source points into the reference
frame, ``p_ref = R @ p_src + t`` with ``R = T[:3, :3]`` and ``t = T[:3, 3]`` (metres).
"""

from __future__ import annotations

import numpy as np

from dinoreg_edge.errors import InputError


class TransformError(InputError):
    """A transform or point array that is not what a rigid-transform operation expects."""


def real_array(arr: np.ndarray, name: str, error: type[InputError] = TransformError) -> np.ndarray:
    """``arr`` as a finite float64 array; raises ``error`` naming ``name`` for non-numeric or NaN / inf values."""
    arr = np.asarray(arr)
    if not np.issubdtype(arr.dtype, np.number) or np.issubdtype(arr.dtype, np.complexfloating):
        raise error(f"{name}: expected a real numeric array, got dtype {arr.dtype}")
    arr = arr.astype(np.float64, copy=False)
    if not np.isfinite(arr).all():
        bad = int((~np.isfinite(arr)).sum())
        raise error(f"{name}: {bad} of {arr.size} values are NaN or inf")
    return arr


def check_transform(T: np.ndarray, name: str = "T", error: type[InputError] = TransformError) -> np.ndarray:
    """``T`` as a finite (4, 4) float64 array (rigidity is not checked: see ``calib.extrinsics.validate_transform``)."""
    T = real_array(T, name, error)
    if T.shape != (4, 4):
        raise error(f"{name}: expected a (4, 4) rigid transform, got shape {T.shape}")
    return T


def to_transform(R: np.ndarray, t: np.ndarray) -> np.ndarray:
    """Rotations (..., 3, 3) and translations (..., 3) -> transforms (..., 4, 4) float64."""
    T = np.zeros(R.shape[:-2] + (4, 4), dtype=np.float64)
    T[..., :3, :3] = R
    T[..., :3, 3] = t
    T[..., 3, 3] = 1.0
    return T


def transform_points(T: np.ndarray, points: np.ndarray, error: type[InputError] = TransformError) -> np.ndarray:
    """Apply a rigid transform to points, with checks.

    Args:
        T: (4, 4) transform (src -> ref by the package convention).
        points: (..., 3) points, metres.

    Returns:
        (..., 3) float64 transformed points, metres.
    """
    T = check_transform(T, "T", error)
    points = real_array(points, "points", error)
    if points.ndim < 1 or points.shape[-1] != 3:
        raise error(f"points: expected an (..., 3) array, got shape {points.shape}")
    return points @ T[:3, :3].T + T[:3, 3]


def invert_transform(T: np.ndarray) -> np.ndarray:
    """Inverse of a (4, 4) transform.

    Uses the matrix inverse rather than [R^T | -R^T t]: calibration rotations are orthonormal only
    to ~1e-7, and the inverse must undo the matrix as written.
    """
    return np.linalg.inv(np.asarray(T, dtype=np.float64))


def relative_rotation_error_deg(
    R_est: np.ndarray, R_gt: np.ndarray, error: type[InputError] = TransformError
) -> np.ndarray | float:
    """Isotropic rotation error ``arccos((trace(R_gt^T R_est) - 1) / 2)`` in degrees.

    Args:
        R_est: (..., 3, 3) estimated rotation (a 4x4 transform's block also works: pass T[:3, :3]).
        R_gt: (..., 3, 3) ground-truth rotation.

    Returns:
        (...) degrees in [0, 180] (a float for single matrices). The cosine is clipped to [-1, 1]
        so rounding never gives NaN.
    """
    R_est = real_array(R_est, "R_est", error)
    R_gt = real_array(R_gt, "R_gt", error)
    if R_est.shape[-2:] != (3, 3) or R_gt.shape[-2:] != (3, 3):
        raise error(f"expected (..., 3, 3) rotations, got {R_est.shape} and {R_gt.shape}")
    trace = np.einsum("...ji,...ji->...", R_gt, R_est)  # trace(R_gt^T R_est)
    err = np.degrees(np.arccos(np.clip(0.5 * (trace - 1.0), -1.0, 1.0)))
    return float(err) if np.ndim(err) == 0 else err


def relative_translation_error(
    t_est: np.ndarray, t_gt: np.ndarray, error: type[InputError] = TransformError
) -> np.ndarray | float:
    """Translation error ``||t_est - t_gt||`` in metres; (..., 3) inputs -> (...) (float if single)."""
    t_est = real_array(t_est, "t_est", error)
    t_gt = real_array(t_gt, "t_gt", error)
    if t_est.shape[-1:] != (3,) or t_gt.shape[-1:] != (3,):
        raise error(f"expected (..., 3) translations, got {t_est.shape} and {t_gt.shape}")
    err = np.linalg.norm(t_est - t_gt, axis=-1)
    return float(err) if np.ndim(err) == 0 else err
