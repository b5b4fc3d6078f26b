"""Deliberately misregistered poses near a true one: what a pose verifier must refuse.

Both the verifier's calibration (``bench verifier``) and ``adapt``'s recalibration on a site plant
these beside the right pose: rotations of 5-30 deg about the source cloud's centre, shifts of
0.1-0.5 m, and 180 deg turns about the cloud's largest and smallest principal axes (what
symmetric objects invite).
"""

from __future__ import annotations

import numpy as np

ROTATED_DEG = (5.0, 30.0)
SHIFTED_M = (0.1, 0.5)


def _about_centre(R: np.ndarray, centre: np.ndarray) -> np.ndarray:
    """(4, 4) rotation ``R`` about ``centre`` (3,)."""
    D = np.eye(4)
    D[:3, :3] = R
    D[:3, 3] = centre - R @ centre
    return D


def _axis_angle(axis: np.ndarray, deg: float) -> np.ndarray:
    from scipy.spatial.transform import Rotation

    return Rotation.from_rotvec(np.radians(deg) * axis / np.linalg.norm(axis)).as_matrix()


def misregistered(T_gt: np.ndarray, src_cloud: np.ndarray, rng: np.random.Generator) -> dict[str, np.ndarray]:
    """Deliberately wrong poses near the truth ``T_gt`` ((4, 4) src -> ref, metres) by name
    (``rotated0/1``, ``shifted0/1``, ``flipped0/1``; the module docstring); ``src_cloud`` (N, 3)
    metres in the source camera frame."""
    centre = src_cloud.mean(axis=0)
    _, vecs = np.linalg.eigh(np.cov(src_cloud.T))
    out = {}
    for k in range(2):
        deg = rng.uniform(*ROTATED_DEG)
        out[f"rotated{k}"] = T_gt @ _about_centre(_axis_angle(rng.normal(size=3), deg), centre)
        shift = np.eye(4)
        direction = rng.normal(size=3)
        shift[:3, 3] = rng.uniform(*SHIFTED_M) * direction / np.linalg.norm(direction)
        out[f"shifted{k}"] = shift @ T_gt
    for k, axis in enumerate((vecs[:, 2], vecs[:, 0])):  # the largest and the smallest principal axis
        out[f"flipped{k}"] = T_gt @ _about_centre(_axis_angle(axis, 180.0), centre)
    return out
