"""The default camera (Kinect / 7-Scenes intrinsics) and camera poses from a position and a target.

Camera frame: x right, y down, z forward; a pose is camera-to-world (4, 4).
"""

from __future__ import annotations

import math

import numpy as np

from dinoreg_edge.devices.synthetic.validation import SyntheticError, vec3

# Kinect / 7-Scenes intrinsics at 640x480 (the brief's default camera).
KINECT_SIZE = (640, 480)
KINECT_FX = 585.0
KINECT_CX, KINECT_CY = 320.0, 240.0


def axis_angle(axis: np.ndarray, angle: float) -> np.ndarray:
    """(3, 3) rotation by ``angle`` radians about ``axis`` (Rodrigues)."""
    a = np.asarray(axis, dtype=np.float64)
    a = a / np.linalg.norm(a)
    k = np.array([[0, -a[2], a[1]], [a[2], 0, -a[0]], [-a[1], a[0], 0]])
    return np.eye(3) + math.sin(angle) * k + (1 - math.cos(angle)) * (k @ k)


def default_intrinsics(width: int = 640, height: int = 480) -> np.ndarray:
    """(3, 3) Kinect / 7-Scenes intrinsics (fx = fy = 585, cx = 320, cy = 240 at 640x480) rescaled
    to ``width x height``; rescaling keeps pixel centres at integers: c' = (c + 0.5) * s - 0.5."""
    sx, sy = width / KINECT_SIZE[0], height / KINECT_SIZE[1]
    return np.array(
        [
            [KINECT_FX * sx, 0.0, (KINECT_CX + 0.5) * sx - 0.5],
            [0.0, KINECT_FX * sy, (KINECT_CY + 0.5) * sy - 0.5],
            [0.0, 0.0, 1.0],
        ]
    )


def look_at(
    position: np.ndarray, target: np.ndarray, roll: float = 0.0, up: tuple[float, float, float] = (0.0, 0.0, 1.0)
) -> np.ndarray:
    """(4, 4) camera-to-world pose at ``position`` looking at ``target`` (world metres), camera x
    right, y down, z forward, with world ``up`` appearing upward in the image; ``roll`` radians about
    the optical axis. Raises SyntheticError when the view direction is (anti)parallel to ``up``."""
    p, q = vec3(position, "position"), vec3(target, "target")
    f = q - p
    n = np.linalg.norm(f)
    if n < 1e-9:
        raise SyntheticError("look_at: position and target coincide")
    f /= n
    x = np.cross(f, np.asarray(up, dtype=np.float64))
    if np.linalg.norm(x) < 1e-6:
        raise SyntheticError("look_at: view direction is parallel to the up vector")
    x /= np.linalg.norm(x)
    y = np.cross(f, x)
    R = np.stack([x, y, f], axis=1)
    if roll:
        R = R @ axis_angle(np.array([0.0, 0.0, 1.0]), roll)
    T = np.eye(4)
    T[:3, :3], T[:3, 3] = R, p
    return T
