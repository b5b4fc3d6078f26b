"""OpenCV FileStorage calibration files (YAML ``%YAML:1.0`` / ``%YAML 1.2``, also XML and JSON),
as written by OpenCV's calibration sample::

    %YAML:1.0
    image_width: 640
    image_height: 480
    camera_matrix: !!opencv-matrix
       rows: 3
       cols: 3
       dt: d
       data: [ fx, 0., cx, 0., fy, cy, 0., 0., 1. ]
    distortion_coefficients: !!opencv-matrix
       rows: 1
       cols: 5
       dt: d
       data: [ k1, k2, p1, p2, k3 ]

Read and written with ``cv2.FileStorage`` (the ``!!opencv-matrix`` tag is not plain YAML). Common
alternative key names (``cameraMatrix``/``K``, ``dist_coeffs``/``distCoeffs``/``D``) are accepted.
Optional keys: ``distortion_model`` (``plumb_bob`` default, or ``equidistant`` / ``fisheye``),
``camera_name``, ``frame_id``.
"""

from __future__ import annotations

import os
from pathlib import Path
from typing import Any

import numpy as np

from dinoreg_edge.calib.camera import Camera
from dinoreg_edge.calib.formats._common import checked, fail

FORMAT = "opencv filestorage"
CAMERA_MATRIX_KEYS = ("camera_matrix", "cameraMatrix", "K")
DISTORTION_KEYS = ("distortion_coefficients", "dist_coeffs", "distCoeffs", "D")


class _Storage:
    """Read-only cv2.FileStorage that turns OpenCV's parse errors into CalibrationError."""

    def __init__(self, path: Path):
        import cv2

        self.path = path
        if not path.is_file():
            raise fail(FORMAT, path, "file does not exist")
        try:
            self.fs = cv2.FileStorage(str(path), cv2.FILE_STORAGE_READ)
        except Exception as exc:  # cv2.error, or SystemError wrapping it in some builds
            cause = exc.__cause__ or exc
            raise fail(FORMAT, path, f"OpenCV cannot parse it ({str(cause).strip().splitlines()[-1]})") from None
        if not self.fs.isOpened():
            raise fail(FORMAT, path, "OpenCV cannot open it as a FileStorage file")

    def node(self, *keys: str) -> Any | None:
        for key in keys:
            node = self.fs.getNode(key)
            if not node.empty() and not node.isNone():
                return node
        return None

    def require(self, *keys: str) -> Any:
        node = self.node(*keys)
        if node is None:
            alt = f" (or {', '.join(repr(k) for k in keys[1:])})" if len(keys) > 1 else ""
            raise fail(FORMAT, self.path, f"missing key {keys[0]!r}{alt}")
        return node

    def integer(self, key: str) -> int:
        node = self.require(key)
        value = node.real()
        if not node.isInt() and not (node.isReal() and value == int(value)):
            raise fail(FORMAT, self.path, f"key {key!r}: expected an integer")
        return int(value)

    def matrix(self, *keys: str) -> np.ndarray:
        node = self.require(*keys)
        if node.isSeq():  # a plain list of numbers instead of an !!opencv-matrix
            values = [node.at(i).real() for i in range(node.size())]
            return np.array(values, dtype=np.float64)
        import cv2

        try:
            mat = node.mat()
        except cv2.error as exc:  # e.g. rows x cols disagreeing with the number of data values
            reason = getattr(exc, "err", "") or str(exc).strip().splitlines()[-1]
            raise fail(
                FORMAT,
                self.path,
                f"key {keys[0]!r}: not a valid !!opencv-matrix (rows x cols must match the "
                f"number of data values; OpenCV: {reason})",
            ) from None
        if mat is None:
            raise fail(FORMAT, self.path, f"key {keys[0]!r}: expected an !!opencv-matrix or a list of numbers")
        return np.asarray(mat, dtype=np.float64)

    def string(self, key: str) -> str | None:
        node = self.node(key)
        return None if node is None or not node.isString() else node.string()

    def close(self) -> None:
        self.fs.release()


def read_opencv_yaml(path: str | os.PathLike[str]) -> Camera:
    """Read an OpenCV FileStorage calibration (YAML, XML or JSON)."""
    path = Path(path)
    fs = _Storage(path)
    try:
        width = fs.integer("image_width")
        height = fs.integer("image_height")
        K = fs.matrix(*CAMERA_MATRIX_KEYS)
        if K.size != 9:
            raise fail(FORMAT, path, f"key 'camera_matrix': expected a 3x3 matrix, got shape {K.shape}")
        D = fs.matrix(*DISTORTION_KEYS).reshape(-1) if fs.node(*DISTORTION_KEYS) is not None else np.zeros(5)
        model = fs.string("distortion_model") or "plumb_bob"
        name = fs.string("camera_name")
        frame_id = fs.string("frame_id")
    finally:
        fs.close()
    return checked(
        FORMAT,
        path,
        lambda: Camera(
            K=K.reshape(3, 3),
            image_size=(width, height),
            distortion=D,
            distortion_model=model,
            name=name,
            frame_id=frame_id,
        ),
    )


def write_opencv_yaml(path: str | os.PathLike[str], camera: Camera) -> None:
    """Write with ``cv2.FileStorage``; the extension picks YAML (.yaml/.yml), XML (.xml) or JSON (.json).

    OpenCV prints doubles with 17 significant digits, so the values read back exactly.
    """
    import cv2

    path = Path(path)
    fs = cv2.FileStorage(str(path), cv2.FILE_STORAGE_WRITE)
    if not fs.isOpened():
        raise fail(FORMAT, path, "OpenCV cannot open it for writing")
    try:
        fs.write("image_width", int(camera.width))
        fs.write("image_height", int(camera.height))
        if camera.name is not None:
            fs.write("camera_name", camera.name)
        if camera.frame_id is not None:
            fs.write("frame_id", camera.frame_id)
        fs.write("camera_matrix", np.array(camera.K))
        fs.write("distortion_model", camera.distortion_model)
        fs.write("distortion_coefficients", np.array(camera.distortion).reshape(1, -1))
    finally:
        fs.release()
