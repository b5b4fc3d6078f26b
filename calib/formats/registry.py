"""The registry of calibration file formats: name -> how to detect, read and (where it exists) write it.

:mod:`calib.formats.dispatch` (``detect_format``, ``load_calibration``, ``load_camera``,
``save_calibration``, ``FORMATS``) reads only this table. Adding a format is one new module (its
parser and writer, plus the three functions below) and one :class:`CalibrationFormat` line in
:data:`REGISTRY`:

- ``detect(probe: Probe) -> bool``: does the file look like this format (the :class:`Probe` reads
  the text and parses the YAML once, on demand, for all detectors);
- ``read(path, size, camera) -> Camera | CameraLidarCalibration``: ``size`` is the (width, height)
  the caller gave (or None), ``camera`` the caller's camera selector (or None);
- ``write(path, camera, lidar, index)``: a :class:`Camera`, the :class:`CameraLidarCalibration`
  it came from (or None) and the caller's KITTI-style camera index; None if the format is read-only.

The functions for the five built-in formats are adapters over their modules, below.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from functools import cached_property
from pathlib import Path
from typing import Any

from dinoreg_edge.calib.camera import CalibrationError, Camera
from dinoreg_edge.calib.extrinsics import CameraLidarCalibration
from dinoreg_edge.calib.formats import kalibr, kitti, opencv, ros, threedmatch
from dinoreg_edge.calib.formats._common import fail, read_text
from dinoreg_edge.core import documents

Calibration = Camera | CameraLidarCalibration
Size = tuple[int, int] | None


class Probe:
    """A calibration file as the detectors see it: path and suffix; text, head and YAML read once, on demand."""

    def __init__(self, path: Path) -> None:
        self.path = Path(path)
        self.suffix = self.path.suffix.lower()

    @cached_property
    def text(self) -> str:
        return read_text(self.path, "calibration file")

    @cached_property
    def head(self) -> str:
        """The first 200 characters after leading whitespace."""
        return self.text.lstrip()[:200]

    @cached_property
    def yaml(self) -> Any:
        """The YAML document of the text, or None when it is not YAML. A document past the loader's
        bounds (too deep, an alias bomb, a duplicate key) is refused here, naming the file."""
        try:
            return documents.parse_yaml(self.text, self.path)
        except documents.DocumentError as exc:
            if exc.kind == "syntax":
                return None
            raise fail("calibration file", self.path, exc.detail) from None


@dataclass(frozen=True)
class CalibrationFormat:
    """One calibration file format.

    Attributes:
        name: the ``format`` argument and :data:`FORMATS` entry.
        title: the format as the README's layout table and docs/design.md's file list name it
            (e.g. "ROS camera_info").
        description: the title with the file kind and what identifies a file, for the
            unknown-format message.
        priority: detection order, lowest first (the most specific markers first: an OpenCV file can
            be YAML with ROS-like keys, a KITTI or 3DMatch file parses as YAML).
        detect, read, write: see the module docstring (``write`` None: read-only).
        has_image_size: whether a file states the image size its K belongs to (3DMatch and KITTI
            files do not: their size is the caller's, or a default).
    """

    name: str
    title: str
    description: str
    priority: int
    detect: Callable[[Probe], bool]
    read: Callable[[Path, Size, Any], Calibration]
    write: Callable[[Path, Camera, CameraLidarCalibration | None, int], None] | None = None
    has_image_size: bool = True


def check_size(camera: Camera, size: Size, fmt: str, path: Path) -> None:
    """A file that records its image size must agree with the size the caller gave."""
    if size is not None and camera.image_size != size:
        raise fail(
            fmt,
            path,
            f"the file is for {camera.width}x{camera.height} images but {size[0]}x{size[1]} "
            "was given (use Camera.scaled for a resized image)",
        )


# ------------------------------------------------------------------ adapters of the built-in formats
def _camera_only(read_camera: Callable[[Path], Camera], write_camera: Callable[[Path, Camera], None], label: str):
    """read / write adapters of a format that stores one camera with its image size (no LiDAR)."""

    def read(path: Path, size: Size, camera: Any) -> Calibration:
        cam = read_camera(path)
        check_size(cam, size, label, path)
        return cam

    def write(path: Path, cam: Camera, lidar: CameraLidarCalibration | None, index: int) -> None:
        write_camera(path, cam)

    return read, write


def _is_3dmatch(probe: Probe) -> bool:
    return bool(probe.text.strip()) and threedmatch.parse_matrix_text(probe.text) is not None


def _read_3dmatch(path: Path, size: Size, camera: Any) -> Calibration:
    return threedmatch.read_3dmatch_intrinsics(path, size or threedmatch.DEFAULT_IMAGE_SIZE)


def _write_3dmatch(path: Path, cam: Camera, lidar: CameraLidarCalibration | None, index: int) -> None:
    threedmatch.write_3dmatch_intrinsics(path, cam)


def _is_ros(probe: Probe) -> bool:
    return isinstance(probe.yaml, dict) and any(k in probe.yaml for k in ros.ROS_KEYS)


_read_ros, _write_ros = _camera_only(ros.read_ros_camera_info, ros.write_ros_camera_info, ros.FORMAT)


def _is_opencv(probe: Probe) -> bool:
    if probe.suffix in (".xml", ".json"):
        return True
    return probe.head.startswith("%YAML") or "!!opencv-matrix" in probe.text or "<opencv_storage>" in probe.head


_read_opencv, _write_opencv = _camera_only(opencv.read_opencv_yaml, opencv.write_opencv_yaml, opencv.FORMAT)


def _is_kalibr(probe: Probe) -> bool:
    return isinstance(probe.yaml, dict) and any(isinstance(k, str) and kalibr.CAMERA_KEY.match(k) for k in probe.yaml)


def _read_kalibr(path: Path, size: Size, camera: Any) -> Calibration:
    entry = kalibr.read_kalibr_camera(path, "cam0" if camera is None else str(camera))
    check_size(entry.camera, size, kalibr.FORMAT, path)
    if entry.T_cam_lidar is not None:
        return CameraLidarCalibration(entry.camera, entry.T_cam_lidar)
    return entry.camera


def _write_kalibr(path: Path, cam: Camera, lidar: CameraLidarCalibration | None, index: int) -> None:
    kalibr.write_kalibr_camchain(
        path, kalibr.KalibrCamera(cam, T_cam_lidar=None if lidar is None else lidar.T_cam_lidar)
    )


def _is_kitti(probe: Probe) -> bool:
    return kitti.looks_like_kitti(probe.text)


def _read_kitti(path: Path, size: Size, camera: Any) -> Calibration:
    index = 2 if camera is None else camera
    if not isinstance(index, int):
        raise CalibrationError(f"camera: a KITTI camera is an index 0..3, got {index!r}")
    return kitti.read_kitti_calib(path).camera_lidar(index, size or kitti.DEFAULT_IMAGE_SIZE, path)


def _write_kitti(path: Path, cam: Camera, lidar: CameraLidarCalibration | None, index: int) -> None:
    if lidar is None:
        raise CalibrationError("kitti: a KITTI file needs LiDAR extrinsics; pass a CameraLidarCalibration")
    kitti.write_kitti_calib(path, kitti.kitti_from_camera_lidar(lidar, index))


# ------------------------------------------------------------------ the registry (listing order = FORMATS)
REGISTRY: dict[str, CalibrationFormat] = {
    f.name: f
    for f in (
        CalibrationFormat(
            "3dmatch",
            "3DMatch",
            "3DMatch camera-intrinsics.txt (3x3 numbers)",
            30,
            _is_3dmatch,
            _read_3dmatch,
            _write_3dmatch,
            has_image_size=False,
        ),
        CalibrationFormat(
            "ros",
            "ROS camera_info",
            "ROS camera_info YAML (camera_matrix, image_width, ...)",
            50,
            _is_ros,
            _read_ros,
            _write_ros,
        ),
        CalibrationFormat(
            "opencv",
            "OpenCV FileStorage",
            "OpenCV FileStorage (%YAML / XML / JSON with camera_matrix)",
            10,
            _is_opencv,
            _read_opencv,
            _write_opencv,
        ),
        CalibrationFormat(
            "kalibr", "Kalibr camchain", "Kalibr camchain YAML (cam0: ...)", 40, _is_kalibr, _read_kalibr, _write_kalibr
        ),
        CalibrationFormat(
            "kitti",
            "KITTI calib",
            "KITTI calib (P0..P3, R0_rect, Tr_velo_to_cam or Tr lines)",
            20,
            _is_kitti,
            _read_kitti,
            _write_kitti,
            has_image_size=False,
        ),
    )
}
DETECTION_ORDER: tuple[CalibrationFormat, ...] = tuple(sorted(REGISTRY.values(), key=lambda f: f.priority))
