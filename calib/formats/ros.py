"""ROS ``camera_info`` YAML, the layout of ``camera_calibration_parsers`` (what the ROS camera
calibrator saves and ``camera_info_manager`` loads)::

    image_width: 640
    image_height: 480
    camera_name: narrow_stereo
    camera_matrix: {rows: 3, cols: 3, data: [fx, 0, cx, 0, fy, cy, 0, 0, 1]}
    distortion_model: plumb_bob            # or rational_polynomial (8 coefficients), equidistant
    distortion_coefficients: {rows: 1, cols: 5, data: [k1, k2, p1, p2, k3]}
    rectification_matrix: {rows: 3, cols: 3, data: [...]}
    projection_matrix: {rows: 3, cols: 4, data: [...]}

The :class:`Camera` describes the raw (distorted) image: K and D. The rectification and projection
matrices (stereo rectification, new camera matrix) are checked for shape but not kept; the writer
stores R = I and P = [K | 0], the monocular convention.
"""

from __future__ import annotations

import os
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import numpy as np

from dinoreg_edge.calib.camera import EQUIDISTANT, Camera
from dinoreg_edge.calib.formats._common import (
    checked,
    dump_yaml,
    fail,
    floats,
    integer,
    load_yaml,
    numbers,
    require_key,
)

FORMAT = "ros camera_info"
ROS_KEYS = (
    "image_width",
    "image_height",
    "camera_name",
    "camera_matrix",
    "distortion_model",
    "distortion_coefficients",
    "rectification_matrix",
    "projection_matrix",
)


def _ros_matrix(data: Mapping[str, Any], key: str, path: Any, shape: tuple[int, int] | None) -> np.ndarray:
    node = require_key(data, key, FORMAT, path)
    if not isinstance(node, Mapping):
        raise fail(FORMAT, path, f"key {key!r}: expected a mapping with rows, cols, data; got {node!r:.80}")
    rows = integer(require_key(node, "rows", FORMAT, path, key), FORMAT, path, f"{key}.rows")
    cols = integer(require_key(node, "cols", FORMAT, path, key), FORMAT, path, f"{key}.cols")
    if shape is not None and (rows, cols) != shape:
        raise fail(FORMAT, path, f"key {key!r}: expected {shape[0]}x{shape[1]}, got rows={rows}, cols={cols}")
    values = numbers(require_key(node, "data", FORMAT, path, key), FORMAT, path, f"{key}.data", rows * cols)
    return values.reshape(rows, cols)


def parse_ros_camera_info(data: Any, path: Any = "<dict>") -> Camera:
    """Camera from an already parsed camera_info mapping (``path`` is only used in messages)."""
    if not isinstance(data, Mapping):
        raise fail(FORMAT, path, f"expected a YAML mapping, got {type(data).__name__}")
    width = integer(require_key(data, "image_width", FORMAT, path), FORMAT, path, "image_width")
    height = integer(require_key(data, "image_height", FORMAT, path), FORMAT, path, "image_height")
    K = _ros_matrix(data, "camera_matrix", path, (3, 3))
    if "distortion_coefficients" in data:
        D = _ros_matrix(data, "distortion_coefficients", path, None).reshape(-1)
    else:
        D = np.zeros(5)
    model = data.get("distortion_model", "plumb_bob")
    for key, shape in (("rectification_matrix", (3, 3)), ("projection_matrix", (3, 4))):
        if key in data:
            _ros_matrix(data, key, path, shape)
    name = data.get("camera_name")
    name = None if name is None else str(name)
    return checked(
        FORMAT,
        path,
        lambda: Camera(K=K, image_size=(width, height), distortion=D, distortion_model=str(model), name=name),
    )


def read_ros_camera_info(path: str | os.PathLike[str]) -> Camera:
    """Read a ROS camera_info YAML file."""
    path = Path(path)
    return parse_ros_camera_info(load_yaml(path, FORMAT), path)


def ros_camera_info_dict(camera: Camera) -> dict[str, Any]:
    """The camera_info mapping of a camera (plain Python types)."""
    D = camera.distortion
    if camera.distortion_model == EQUIDISTANT:
        model = "equidistant"
    else:
        model = "rational_polynomial" if D.size == 8 else "plumb_bob"
    P = np.hstack([camera.K, np.zeros((3, 1))])
    out: dict[str, Any] = {"image_width": camera.width, "image_height": camera.height}
    if camera.name is not None:
        out["camera_name"] = camera.name
    out["camera_matrix"] = {"rows": 3, "cols": 3, "data": floats(camera.K)}
    out["distortion_model"] = model
    out["distortion_coefficients"] = {"rows": 1, "cols": int(D.size), "data": floats(D)}
    out["rectification_matrix"] = {"rows": 3, "cols": 3, "data": floats(np.eye(3))}
    out["projection_matrix"] = {"rows": 3, "cols": 4, "data": floats(P)}
    return out


def write_ros_camera_info(path: str | os.PathLike[str], camera: Camera) -> None:
    """Write a ROS camera_info YAML file (exact float text)."""
    dump_yaml(Path(path), ros_camera_info_dict(camera))
