"""Rigid 4x4 transforms and the camera-LiDAR calibration.

Convention (team-wide): a transform ``T_a_b`` is a (4, 4) float64 matrix mapping points from frame
b into frame a: p_a = R @ p_b + t. ``T_cam_lidar`` maps LiDAR points into the camera frame.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import numpy as np

from dinoreg_edge.calib.camera import CalibrationError, Camera, as_points
from dinoreg_edge.core.transforms import invert_transform, transform_points

# Calibration files print rotations with 6-7 significant digits (KITTI: |R^T R - I| ~ 1e-7), so
# the orthonormality tolerance must be loose enough for them and tight enough to catch a wrong
# matrix (a transposed translation, a scaled rotation, a row typo).
ORTHONORMAL_TOL = 1e-4
_LAST_ROW_TOL = 1e-9
#: Largest |translation| component in metres of a calibration transform. The sensors of a rig sit
#: within metres of each other; 1 km allows any vehicle and still catches nonsense such as 1e300
#: (or a rig measured in millimetres: 1.5 m written as 1500 is 1.5 km and refused too).
MAX_TRANSLATION_M = 1000.0


def validate_transform(
    T: Any, name: str = "transform", tol: float = ORTHONORMAL_TOL, max_translation: float = MAX_TRANSLATION_M
) -> np.ndarray:
    """Check a rigid transform and return it as a new (4, 4) float64 array.

    Args:
        T: (4, 4) or (3, 4) matrix [R | t] (a (3, 4) one gets the row [0, 0, 0, 1]).
        name: what to call it in error messages (e.g. ``"T_cam_lidar"``).
        tol: allowed max |R^T R - I| entry and |det R - 1|.
        max_translation: allowed max |t| component in metres (default :data:`MAX_TRANSLATION_M`).

    Raises:
        CalibrationError naming the check that failed and the measured value.
    """
    try:
        M = np.array(T, dtype=np.float64)
    except (TypeError, ValueError) as exc:
        raise CalibrationError(f"{name}: expected a (4, 4) or (3, 4) matrix of numbers ({exc})") from None
    if M.shape == (3, 4):
        M = np.vstack([M, [0.0, 0.0, 0.0, 1.0]])
    if M.shape != (4, 4):
        raise CalibrationError(f"{name}: expected a (4, 4) or (3, 4) matrix, got shape {M.shape}")
    if not np.isfinite(M).all():
        raise CalibrationError(f"{name}: contains non-finite values: {M.tolist()}")
    last_err = float(np.abs(M[3] - [0.0, 0.0, 0.0, 1.0]).max())
    if last_err > _LAST_ROW_TOL:
        raise CalibrationError(f"{name}: last row must be [0, 0, 0, 1], got {M[3].tolist()}")
    M[3] = [0.0, 0.0, 0.0, 1.0]
    t_max = float(np.abs(M[:3, 3]).max())
    if t_max > max_translation:
        raise CalibrationError(
            f"{name}: implausible translation {M[:3, 3].tolist()} m; expected each component within "
            f"+-{max_translation:g} m (metres, not millimetres?)"
        )
    R = M[:3, :3]
    det = float(np.linalg.det(R))
    if det < 0:
        raise CalibrationError(
            f"{name}: rotation has determinant {det:.6g} < 0 (a reflection, e.g. a flipped axis), expected +1"
        )
    ortho_err = float(np.abs(R.T @ R - np.eye(3)).max())
    if ortho_err > tol:
        raise CalibrationError(
            f"{name}: rotation is not orthonormal: max |R^T R - I| = {ortho_err:.3g} > tolerance {tol:g}"
        )
    if abs(det - 1.0) > tol:
        raise CalibrationError(f"{name}: rotation determinant {det:.9g} differs from +1 by more than {tol:g}")
    return M


def rotation_about_axis(axis: np.ndarray, angle_rad: float) -> np.ndarray:
    """(3, 3) rotation by ``angle_rad`` radians about ``axis`` (any non-zero length; Rodrigues formula)."""
    a = np.asarray(axis, dtype=np.float64).reshape(3)
    n = float(np.linalg.norm(a))
    if not n > 0:
        raise CalibrationError(f"axis: expected a non-zero 3-vector, got {a.tolist()}")
    a = a / n
    Kx = np.array([[0.0, -a[2], a[1]], [a[2], 0.0, -a[0]], [-a[1], a[0], 0.0]])
    return np.eye(3) + math.sin(angle_rad) * Kx + (1.0 - math.cos(angle_rad)) * (Kx @ Kx)


def rotation_angle_deg(R: np.ndarray) -> float:
    """Rotation angle of a (3, 3) rotation in degrees (0..180)."""
    c = (float(np.trace(np.asarray(R, dtype=np.float64))) - 1.0) / 2.0
    return math.degrees(math.acos(min(1.0, max(-1.0, c))))


def _readonly(M: np.ndarray) -> np.ndarray:
    M = np.array(M, dtype=np.float64, copy=True)
    M.setflags(write=False)
    return M


@dataclass(frozen=True, eq=False)
class RigidTransform:
    """A validated rigid transform (see :func:`validate_transform`).

    Attributes:
        matrix: (4, 4) float64, read-only; maps points of the source frame into the target frame.
    """

    matrix: np.ndarray

    def __post_init__(self) -> None:
        object.__setattr__(self, "matrix", _readonly(validate_transform(self.matrix, "RigidTransform")))

    @classmethod
    def identity(cls) -> RigidTransform:
        return cls(np.eye(4))

    @classmethod
    def from_rt(cls, R: np.ndarray, t: np.ndarray) -> RigidTransform:
        """From a (3, 3) rotation and a (3,) translation in metres."""
        M = np.eye(4)
        try:
            M[:3, :3] = np.asarray(R, dtype=np.float64)
            M[:3, 3] = np.asarray(t, dtype=np.float64).reshape(3)
        except ValueError as exc:
            raise CalibrationError(f"from_rt: expected R (3, 3) and t (3,) ({exc})") from None
        return cls(M)

    @property
    def rotation(self) -> np.ndarray:
        """(3, 3) float64."""
        return self.matrix[:3, :3]

    @property
    def translation(self) -> np.ndarray:
        """(3,) float64 metres."""
        return self.matrix[:3, 3]

    def inverse(self) -> RigidTransform:
        return RigidTransform(invert_transform(self.matrix))

    def compose(self, other: RigidTransform | np.ndarray) -> RigidTransform:
        """self @ other: apply ``other`` first."""
        M = other.matrix if isinstance(other, RigidTransform) else other
        return RigidTransform(self.matrix @ validate_transform(M, "other"))

    def __matmul__(self, other: RigidTransform | np.ndarray) -> RigidTransform:
        return self.compose(other)

    def apply(self, points: np.ndarray) -> np.ndarray:
        """(N, 3) points -> (N, 3) float64 transformed points."""
        return transform_points(self.matrix, as_points(points, "points"))

    def __eq__(self, other: object) -> bool:
        if not isinstance(other, RigidTransform):
            return NotImplemented
        return np.array_equal(self.matrix, other.matrix)

    __hash__ = None  # type: ignore[assignment]


TransformLike = RigidTransform | np.ndarray


def as_matrix(T: TransformLike, name: str = "transform") -> np.ndarray:
    """(4, 4) float64 copy of a RigidTransform or a validated matrix."""
    if isinstance(T, RigidTransform):
        return np.array(T.matrix)
    return validate_transform(T, name)


@dataclass(frozen=True, eq=False)
class CameraLidarCalibration:
    """A camera and the LiDAR-to-camera extrinsics.

    Attributes:
        camera: the :class:`Camera`.
        T_cam_lidar: (4, 4) float64 (read-only), maps LiDAR points into the camera frame.
    """

    camera: Camera
    T_cam_lidar: np.ndarray

    def __post_init__(self) -> None:
        if not isinstance(self.camera, Camera):
            raise CalibrationError(f"camera: expected a Camera, got {type(self.camera).__name__}")
        object.__setattr__(self, "T_cam_lidar", _readonly(as_matrix(self.T_cam_lidar, "T_cam_lidar")))

    @property
    def T_lidar_cam(self) -> np.ndarray:
        return invert_transform(self.T_cam_lidar)

    def lidar_to_camera(self, points_lidar: np.ndarray) -> np.ndarray:
        """(N, 3) LiDAR-frame points -> (N, 3) float64 camera-frame points (metres)."""
        return transform_points(self.T_cam_lidar, as_points(points_lidar, "points"))

    def project_lidar(self, points_lidar: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Project LiDAR points into the image.

        Args:
            points_lidar: (N, 3) metres in the LiDAR frame.

        Returns:
            uv (N, 2) float64 pixels (NaN behind the camera), z (N,) float64 camera depth in metres,
            in_image (N,) bool (see :meth:`Camera.project`).
        """
        return self.camera.project(self.lidar_to_camera(points_lidar))

    def fov_mask(self, points_lidar: np.ndarray) -> np.ndarray:
        """(N,) bool: the point is in front of the camera and projects inside the image.

        Used to crop LiDAR clouds to the camera's field of view (the DINOReg KITTI protocol keeps
        only points that have an image pixel).
        """
        return self.project_lidar(points_lidar)[2]

    def scaled(self, new_width: int, new_height: int) -> CameraLidarCalibration:
        """Same extrinsics, camera of the resized image (see :meth:`Camera.scaled`)."""
        return CameraLidarCalibration(self.camera.scaled(new_width, new_height), self.T_cam_lidar)

    def __eq__(self, other: object) -> bool:
        if not isinstance(other, CameraLidarCalibration):
            return NotImplemented
        return self.camera == other.camera and np.array_equal(self.T_cam_lidar, other.T_cam_lidar)

    __hash__ = None  # type: ignore[assignment]
