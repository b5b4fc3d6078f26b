"""Calibration file readers and writers (3DMatch, ROS camera_info, OpenCV FileStorage, Kalibr, KITTI).

YAML is parsed with PyYAML's safe loader only, within bounds (:mod:`core.documents`); OpenCV files with ``cv2.FileStorage``.
"""

from __future__ import annotations

from dinoreg_edge.calib.formats.dispatch import (
    FORMATS,
    detect_format,
    load_calibration,
    load_camera,
    save_calibration,
)
from dinoreg_edge.calib.formats.kalibr import (
    KalibrCamera,
    read_kalibr_camchain,
    read_kalibr_camera,
    write_kalibr_camchain,
)
from dinoreg_edge.calib.formats.kitti import (
    KittiCalib,
    image_size_of,
    kitti_from_camera_lidar,
    load_kitti_calibration,
    read_kitti_calib,
    write_kitti_calib,
)
from dinoreg_edge.calib.formats.opencv import read_opencv_yaml, write_opencv_yaml
from dinoreg_edge.calib.formats.ros import (
    parse_ros_camera_info,
    read_ros_camera_info,
    write_ros_camera_info,
)
from dinoreg_edge.calib.formats.threedmatch import (
    read_3dmatch_intrinsics,
    write_3dmatch_intrinsics,
)

__all__ = [
    "FORMATS",
    "KalibrCamera",
    "KittiCalib",
    "detect_format",
    "image_size_of",
    "kitti_from_camera_lidar",
    "load_calibration",
    "load_camera",
    "load_kitti_calibration",
    "parse_ros_camera_info",
    "read_3dmatch_intrinsics",
    "read_kalibr_camchain",
    "read_kalibr_camera",
    "read_kitti_calib",
    "read_opencv_yaml",
    "read_ros_camera_info",
    "save_calibration",
    "write_3dmatch_intrinsics",
    "write_kalibr_camchain",
    "write_kitti_calib",
    "write_opencv_yaml",
    "write_ros_camera_info",
]
