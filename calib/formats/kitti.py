"""KITTI calibration text files: one ``KEY: numbers`` line per matrix, row-major.

* object / tracking split (``calib/000000.txt``): ``P0``..``P3`` (3x4 rectified projections),
  ``R0_rect`` (3x3, cam0 -> rectified cam0), ``Tr_velo_to_cam`` (3x4, LiDAR -> cam0),
  ``Tr_imu_to_velo`` (tracking spells them ``R_rect``, ``Tr_velo_cam``, ``Tr_imu_velo``);
* odometry (``sequences/XX/calib.txt``): ``P0``..``P3`` and ``Tr`` (3x4, LiDAR -> rectified cam0).

KITTI projects a LiDAR point x of camera i's image as ``P_i @ R0_rect @ Tr_velo_to_cam @ [x; 1]``
(odometry: ``P_i @ Tr @ [x; 1]``). ``P_i = K_i [I | t_i]`` (the rectified cameras share one
rotation and differ by the stereo baseline), so K_i = P_i[:, :3], t_i = inv(K_i) @ P_i[:, 3], and

    T_cam_lidar = [I | t_i] @ [R0_rect | 0] @ Tr_velo_to_cam      (as 4x4 matrices)

represents the KITTI projection exactly: K_i @ (T_cam_lidar @ [x; 1])[:3] = P_i @ R0_rect @ Tr @ [x; 1].

The files hold no image size: it is read from an image (``image_path``) or given; the default
1242 x 375 is the most common KITTI size (sizes vary per drive, e.g. 1224 x 370).
"""

from __future__ import annotations

import os
import re
import struct
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from dinoreg_edge.calib.camera import CalibrationError, Camera
from dinoreg_edge.calib.extrinsics import CameraLidarCalibration, validate_transform
from dinoreg_edge.calib.formats._common import checked, fail, num_str, read_text

FORMAT = "kitti calib"
DEFAULT_IMAGE_SIZE = (1242, 375)
_LINE = re.compile(r"^\s*([A-Za-z_][A-Za-z0-9_]*)\s*:(.*)$")
_ALIASES = {"R_rect": "R0_rect", "Tr_velo_cam": "Tr_velo_to_cam", "Tr_imu_velo": "Tr_imu_to_velo"}
_SHAPES = {"R0_rect": (3, 3)}


def parse_kitti_lines(text: str) -> dict[str, np.ndarray]:
    """Numeric ``KEY: v v v`` lines as flat float64 arrays (other lines, e.g. dates, are skipped)."""
    out: dict[str, np.ndarray] = {}
    for line in text.splitlines():
        m = _LINE.match(line)
        if not m:
            continue
        try:
            values = np.array([float(v) for v in m.group(2).split()], dtype=np.float64)
        except ValueError:
            continue
        out[m.group(1)] = values
    return out


def looks_like_kitti(text: str) -> bool:
    keys = parse_kitti_lines(text)
    return any(k in keys for k in ("P0", "P1", "P2", "P3")) or "Tr_velo_to_cam" in keys or "Tr" in keys


@dataclass(frozen=True, eq=False)
class KittiCalib:
    """The matrices of a KITTI calibration file.

    Attributes:
        P: camera index -> (3, 4) rectified projection matrix.
        Tr_velo_to_cam: (3, 4) LiDAR -> (unrectified, object split) cam0; odometry ``Tr``.
        R0_rect: (3, 3) rectifying rotation (object split); None for odometry files.
        Tr_imu_to_velo: optional (3, 4).
        variant: ``"object"`` or ``"odometry"`` (how the file names its keys).
    """

    P: Mapping[int, np.ndarray]
    Tr_velo_to_cam: np.ndarray
    R0_rect: np.ndarray | None = None
    Tr_imu_to_velo: np.ndarray | None = None
    variant: str = "object"
    extra: Mapping[str, np.ndarray] = field(default_factory=dict)

    def projection(self, camera: int) -> np.ndarray:
        """(3, 4) full LiDAR -> image projection P_i @ R0_rect @ Tr (KITTI's own formula)."""
        R0 = np.eye(4)
        if self.R0_rect is not None:
            R0[:3, :3] = self.R0_rect
        Tr = np.vstack([self.Tr_velo_to_cam, [0.0, 0.0, 0.0, 1.0]])
        return self._P(camera, "<kitti>") @ R0 @ Tr

    def _P(self, camera: int, source: object) -> np.ndarray:
        if camera not in self.P:
            raise fail(FORMAT, source, f"missing key 'P{camera}' (cameras in the file: {sorted(self.P)})")
        return np.asarray(self.P[camera], dtype=np.float64)

    def camera_lidar(
        self, camera: int = 2, image_size: tuple[int, int] = DEFAULT_IMAGE_SIZE, source: object = "<kitti>"
    ) -> CameraLidarCalibration:
        """Camera i and T_cam_lidar (rectified camera i <- LiDAR), exact as the module docstring says."""
        P = self._P(camera, source)
        K = P[:, :3]
        cam = checked(FORMAT, source, lambda: Camera(K=K, image_size=image_size, name=f"cam{camera}"))
        T_i = np.eye(4)
        T_i[:3, 3] = np.linalg.solve(cam.K, P[:, 3])
        R0 = np.eye(4)
        if self.R0_rect is not None:
            R0[:3, :3] = self.R0_rect
        Tr = checked(FORMAT, source, lambda: validate_transform(self.Tr_velo_to_cam, self._tr_key))
        T = T_i @ R0 @ Tr
        return checked(FORMAT, source, lambda: CameraLidarCalibration(cam, T))

    @property
    def _tr_key(self) -> str:
        return "Tr" if self.variant == "odometry" else "Tr_velo_to_cam"

    def __eq__(self, other: object) -> bool:
        if not isinstance(other, KittiCalib):
            return NotImplemented

        def same(a: np.ndarray | None, b: np.ndarray | None) -> bool:
            return (a is None and b is None) or (a is not None and b is not None and np.array_equal(a, b))

        return (
            sorted(self.P) == sorted(other.P)
            and all(np.array_equal(self.P[i], other.P[i]) for i in self.P)
            and same(self.Tr_velo_to_cam, other.Tr_velo_to_cam)
            and same(self.R0_rect, other.R0_rect)
            and same(self.Tr_imu_to_velo, other.Tr_imu_to_velo)
            and self.variant == other.variant
            and sorted(self.extra) == sorted(other.extra)
            and all(np.array_equal(self.extra[k], other.extra[k]) for k in self.extra)
        )

    __hash__ = None  # type: ignore[assignment]


def _matrix(values: Mapping[str, np.ndarray], key: str, shape: tuple[int, int], path: object) -> np.ndarray:
    arr = values[key]
    if arr.size != shape[0] * shape[1]:
        raise fail(
            FORMAT, path, f"key {key!r}: expected {shape[0] * shape[1]} numbers ({shape[0]}x{shape[1]}), got {arr.size}"
        )
    if not np.isfinite(arr).all():
        raise fail(FORMAT, path, f"key {key!r}: contains non-finite values: {arr.tolist()!s:.120}")
    return arr.reshape(shape)


def parse_kitti_calib(text: str, path: object = "<text>") -> KittiCalib:
    """KittiCalib from the text of a calibration file."""
    raw = parse_kitti_lines(text)
    values = {_ALIASES.get(k, k): v for k, v in raw.items()}
    P = {int(k[1]): _matrix(values, k, (3, 4), path) for k in ("P0", "P1", "P2", "P3") if k in values}
    if not P:
        raise fail(FORMAT, path, "missing key 'P2' (no P0..P3 projection matrices)")
    if "Tr_velo_to_cam" in values:
        variant, tr_key = "object", "Tr_velo_to_cam"
    elif "Tr" in values:
        variant, tr_key = "odometry", "Tr"
    else:
        raise fail(FORMAT, path, "missing key 'Tr_velo_to_cam' (object split) or 'Tr' (odometry)")
    Tr = _matrix(values, tr_key, (3, 4), path)
    R0 = None
    if variant == "object":
        if "R0_rect" not in values:
            raise fail(FORMAT, path, "missing key 'R0_rect'")
        R0 = _matrix(values, "R0_rect", (3, 3), path)
    imu = _matrix(values, "Tr_imu_to_velo", (3, 4), path) if "Tr_imu_to_velo" in values else None
    known = {"P0", "P1", "P2", "P3", tr_key, "R0_rect", "Tr_imu_to_velo"}
    extra = {k: v for k, v in values.items() if k not in known}
    return KittiCalib(P, Tr, R0, imu, variant, extra)


def read_kitti_calib(path: str | os.PathLike[str]) -> KittiCalib:
    """Read the matrices of a KITTI calibration file (object/tracking split or odometry)."""
    path = Path(path)
    return parse_kitti_calib(read_text(path, FORMAT), path)


def image_size_of(path: str | os.PathLike[str]) -> tuple[int, int]:
    """(width, height) of an image file: from the PNG header, else by decoding it with OpenCV."""
    path = Path(path)
    try:
        with open(path, "rb") as f:
            head = f.read(24)
    except OSError as exc:
        raise CalibrationError(f"image {path}: cannot read it ({exc.strerror or exc})") from None
    if head[:8] == b"\x89PNG\r\n\x1a\n" and head[12:16] == b"IHDR":
        width, height = struct.unpack(">II", head[16:24])
        return int(width), int(height)
    import cv2

    img = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
    if img is None:
        raise CalibrationError(f"image {path}: OpenCV cannot decode it")
    return int(img.shape[1]), int(img.shape[0])


def load_kitti_calibration(
    path: str | os.PathLike[str],
    camera: int = 2,
    image_path: str | os.PathLike[str] | None = None,
    image_size: tuple[int, int] | None = None,
) -> CameraLidarCalibration:
    """Camera ``camera`` (default 2, the left colour camera) and T_cam_lidar of a KITTI file.

    The image size comes from ``image_path`` if given, else ``image_size``, else 1242 x 375.
    """
    if image_path is not None:
        size = image_size_of(image_path)
        if image_size is not None and tuple(image_size) != size:
            raise fail(FORMAT, path, f"image_size {tuple(image_size)} disagrees with image {image_path} ({size})")
    else:
        size = tuple(image_size) if image_size is not None else DEFAULT_IMAGE_SIZE
    return read_kitti_calib(path).camera_lidar(camera, size, Path(path))


def write_kitti_calib(path: str | os.PathLike[str], calib: KittiCalib) -> None:
    """Write the matrices in KITTI's line layout (exact float text, order P0..P3, R0_rect, Tr...)."""
    lines = []

    def put(key: str, M: np.ndarray) -> None:
        lines.append(f"{key}: " + " ".join(num_str(v) for v in np.asarray(M, dtype=np.float64).reshape(-1)))

    for i in sorted(calib.P):
        put(f"P{i}", calib.P[i])
    if calib.variant == "odometry":
        put("Tr", calib.Tr_velo_to_cam)
    else:
        if calib.R0_rect is None:
            raise fail(FORMAT, path, "an object-split file needs R0_rect")
        put("R0_rect", calib.R0_rect)
        put("Tr_velo_to_cam", calib.Tr_velo_to_cam)
    if calib.Tr_imu_to_velo is not None:
        put("Tr_imu_to_velo", calib.Tr_imu_to_velo)
    for key, M in calib.extra.items():
        put(key, M)
    Path(path).write_text("\n".join(lines) + "\n")


def kitti_from_camera_lidar(calib: CameraLidarCalibration, camera: int = 2, variant: str = "object") -> KittiCalib:
    """A KittiCalib that reads back as ``calib``: P_i = [K | 0], R0_rect = I, Tr = T_cam_lidar[:3].

    The camera's distortion and image size are not stored (KITTI images are rectified).
    """
    if variant not in ("object", "odometry"):
        raise fail(FORMAT, "<write>", f"variant must be 'object' or 'odometry', got {variant!r}")
    if calib.camera.is_distorted:
        raise fail(
            FORMAT,
            "<write>",
            "KITTI files describe rectified (undistorted) cameras; this camera has "
            f"distortion {calib.camera.distortion.tolist()}",
        )
    P = {camera: np.hstack([np.array(calib.camera.K), np.zeros((3, 1))])}
    R0 = np.eye(3) if variant == "object" else None
    return KittiCalib(P, np.array(calib.T_cam_lidar[:3]), R0, None, variant)
