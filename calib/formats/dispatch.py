"""Pick the reader for a calibration file from its extension and content; write any format by name.

Every format is an entry of :data:`calib.formats.registry.REGISTRY` (detect, read, write); the
functions here only walk it.
"""

from __future__ import annotations

import os
from pathlib import Path
from typing import Any

from dinoreg_edge.calib.camera import CalibrationError, Camera
from dinoreg_edge.calib.extrinsics import CameraLidarCalibration
from dinoreg_edge.calib.formats import kitti
from dinoreg_edge.calib.formats.registry import (
    DETECTION_ORDER,
    REGISTRY,
    Calibration,
    CalibrationFormat,
    Probe,
)

FORMATS = tuple(REGISTRY)
_DESCRIPTIONS = ", ".join(f.description for f in REGISTRY.values())


def _format(name: str) -> CalibrationFormat:
    if name not in REGISTRY:
        raise CalibrationError(f"format: unknown calibration format {name!r}; expected one of {FORMATS}")
    return REGISTRY[name]


def detect_format(path: str | os.PathLike[str]) -> str:
    """Which of :data:`FORMATS` a file is in, from its extension and content.

    Raises:
        CalibrationError if the file is missing or matches none of them.
    """
    path = Path(path)
    if not path.is_file():
        raise CalibrationError(f"calibration file {path} does not exist")
    probe = Probe(path)
    for fmt in DETECTION_ORDER:
        if fmt.detect(probe):
            return fmt.name
    raise CalibrationError(f"calibration file {path}: unknown format; expected one of: {_DESCRIPTIONS}")


def _size_hint(image_size: tuple[int, int] | None, image_path: str | os.PathLike[str] | None) -> tuple[int, int] | None:
    if image_path is not None:
        size = kitti.image_size_of(image_path)
        if image_size is not None and tuple(image_size) != size:
            raise CalibrationError(f"image_size {tuple(image_size)} disagrees with image {image_path} ({size})")
        return size
    return None if image_size is None else (int(image_size[0]), int(image_size[1]))


def load_calibration(
    path: str | os.PathLike[str],
    *,
    format: str | None = None,
    image_size: tuple[int, int] | None = None,
    image_path: str | os.PathLike[str] | None = None,
    camera: int | str | None = None,
) -> Calibration:
    """Read a calibration file of any supported format.

    Args:
        path: the file.
        format: one of :data:`FORMATS`, or None to detect it (:func:`detect_format`).
        image_size: (width, height) for formats without one (3DMatch: default 640 x 480; KITTI:
            default 1242 x 375); for the others it must match the file's size.
        image_path: an image to take the size from instead.
        camera: which camera: KITTI index (default 2), Kalibr key (default ``"cam0"``).

    Returns:
        A :class:`CameraLidarCalibration` when the file has LiDAR extrinsics (KITTI, Kalibr with
        ``T_cam_lidar``), else a :class:`Camera`.
    """
    path = Path(path)
    fmt = _format(detect_format(path) if format is None else format)
    return fmt.read(path, _size_hint(image_size, image_path), camera)


def load_camera(path: str | os.PathLike[str], **kwargs: Any) -> Camera:
    """The :class:`Camera` of any calibration file (see :func:`load_calibration` for the arguments)."""
    calib = load_calibration(path, **kwargs)
    return calib.camera if isinstance(calib, CameraLidarCalibration) else calib


def save_calibration(path: str | os.PathLike[str], calib: Calibration, format: str, camera: int = 2) -> None:
    """Write a Camera (or a CameraLidarCalibration) in one of :data:`FORMATS`.

    LiDAR extrinsics are kept by ``kitti`` (required there) and ``kalibr`` (as ``T_cam_lidar``);
    the other formats store the camera only. ``camera`` is the KITTI camera index.
    """
    lidar = calib if isinstance(calib, CameraLidarCalibration) else None
    cam = calib.camera if lidar is not None else calib
    if not isinstance(cam, Camera):
        raise CalibrationError(f"calib: expected a Camera or CameraLidarCalibration, got {type(calib).__name__}")
    fmt = _format(format)
    if fmt.write is None:
        raise CalibrationError(f"format: {fmt.title} files can be read but not written")
    fmt.write(path, cam, lidar, camera)
