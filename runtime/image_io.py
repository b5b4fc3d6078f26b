"""Reading colour and depth images with clear errors (OpenCV I/O)."""
from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np

from .errors import InputError


def read_color(path: str | Path) -> np.ndarray:
    """(H, W, 3) uint8 BGR colour image; raises :class:`InputError` naming the file if unreadable."""
    path = Path(path)
    if not path.is_file():
        raise InputError(f"colour image not found: {path}")
    image = cv2.imread(str(path), cv2.IMREAD_COLOR)
    if image is None:
        raise InputError(f"{path}: not a readable image (truncated or not an image file?)")
    return image


def read_depth(path: str | Path, depth_scale: float = 1000.0) -> np.ndarray:
    """(H, W) float32 depth in metres from a 16-bit PNG (value / depth_scale); 0 and 65535 -> invalid.

    Args:
        depth_scale: raw units per metre (1000 for millimetre PNGs such as 3DMatch / 7-Scenes,
            5000 for TUM RGB-D).
    """
    path = Path(path)
    if not path.is_file():
        raise InputError(f"depth image not found: {path}")
    if not depth_scale > 0:
        raise InputError(f"depth scale must be > 0 (raw units per metre), got {depth_scale}")
    raw = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
    if raw is None:
        raise InputError(f"{path}: not a readable depth image (truncated or not an image file?)")
    if raw.ndim != 2:
        raise InputError(f"{path}: a depth image must have one channel, this one has shape {raw.shape}")
    if raw.dtype == np.uint16:
        depth = raw.astype(np.float32)
        depth[raw == 65535] = 0.0  # 7-Scenes marks invalid depth with 65535
    elif raw.dtype in (np.float32, np.float64):
        depth = raw.astype(np.float32)
    else:
        raise InputError(f"{path}: depth must be 16-bit or float, got {raw.dtype} (an 8-bit PNG is not depth)")
    return depth / np.float32(depth_scale)
