"""The synthetic source's error type and its argument checks (vectors, poses, intrinsics)."""

from __future__ import annotations

import numpy as np

from dinoreg_edge.errors import InputError


class SyntheticError(InputError):
    """Bad argument to the synthetic source (wrong shape, out-of-range value, impossible request)."""


def vec3(v: object, name: str) -> np.ndarray:
    a = np.asarray(v, dtype=np.float64).reshape(-1)
    if a.shape != (3,) or not np.all(np.isfinite(a)):
        raise SyntheticError(f"{name}: expected 3 finite numbers, got {v!r}")
    return a


def check_pose(pose: np.ndarray, name: str = "pose") -> np.ndarray:
    T = np.asarray(pose, dtype=np.float64)
    if T.shape != (4, 4) or not np.all(np.isfinite(T)):
        raise SyntheticError(f"{name}: expected a finite 4x4 camera-to-world matrix, got shape {T.shape}")
    R = T[:3, :3]
    if np.abs(R.T @ R - np.eye(3)).max() > 1e-5 or np.linalg.det(R) < 0:
        raise SyntheticError(f"{name}: the 3x3 block is not a rotation matrix")
    return T


def check_K(K: np.ndarray) -> np.ndarray:
    K = np.asarray(K, dtype=np.float64)
    if K.shape != (3, 3) or not np.all(np.isfinite(K)) or K[0, 0] <= 0 or K[1, 1] <= 0:
        raise SyntheticError(f"K: expected a finite 3x3 pinhole matrix with fx, fy > 0, got {K.tolist()}")
    return K
