"""3DMatch / 7-Scenes ``camera-intrinsics.txt``: the 3x3 matrix K as whitespace-separated rows.

The file holds no image size and no distortion. The size comes from ``image_size`` (default
640 x 480, the Kinect v1 resolution of 3DMatch / 7-Scenes) or from an image file.
"""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np

from dinoreg_edge.calib.camera import Camera
from dinoreg_edge.calib.formats._common import checked, fail, num_str, read_text

FORMAT = "3dmatch intrinsics"
DEFAULT_IMAGE_SIZE = (640, 480)


def parse_matrix_text(text: str) -> np.ndarray | None:
    """All whitespace-separated tokens as floats (flat), or None if one is not a number."""
    tokens = text.split()
    try:
        return np.array([float(t) for t in tokens], dtype=np.float64)
    except ValueError:
        return None


def read_3dmatch_intrinsics(
    path: str | os.PathLike[str], image_size: tuple[int, int] = DEFAULT_IMAGE_SIZE, name: str | None = None
) -> Camera:
    """Read ``camera-intrinsics.txt``.

    Args:
        path: the file (3 lines of 3 numbers).
        image_size: (width, height) in pixels of the images K belongs to (default 640 x 480).
        name: optional camera name.
    """
    path = Path(path)
    values = parse_matrix_text(read_text(path, FORMAT))
    if values is None:
        raise fail(FORMAT, path, "expected 9 whitespace-separated numbers (a 3x3 matrix), found non-numeric text")
    if values.size != 9:
        raise fail(FORMAT, path, f"expected 9 numbers (a 3x3 matrix), got {values.size}")
    return checked(FORMAT, path, lambda: Camera(K=values.reshape(3, 3), image_size=image_size, name=name))


def write_3dmatch_intrinsics(path: str | os.PathLike[str], camera: Camera) -> None:
    """Write K as 3 lines of 3 numbers (exact float text). Size, distortion and name are not stored."""
    if camera.is_distorted:
        raise fail(FORMAT, path, "cannot store lens distortion (the format holds K only); undistort first")
    lines = [" ".join(num_str(v) for v in row) for row in camera.K]
    Path(path).write_text("\n".join(lines) + "\n")
