"""One rendered synthetic RGB-D frame with its ground truth."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass
class SyntheticFrame:
    """One rendered RGB-D frame with ground truth.

    Attributes:
        color: (H, W, 3) uint8, BGR.
        depth: (H, W) float32 metres, camera-frame z; 0 = invalid (no hit, beyond range, dropout).
        K: (3, 3) float64 pinhole intrinsics in pixels.
        pose: (4, 4) float64 camera-to-world transform (camera: x right, y down, z forward).
        timestamp: seconds.
        index: frame number in its sequence (0 and 1 for a sampled pair).
    """

    color: np.ndarray
    depth: np.ndarray
    K: np.ndarray
    pose: np.ndarray
    timestamp: float = 0.0
    index: int = 0

    @property
    def size(self) -> tuple[int, int]:
        """(width, height) in pixels."""
        return int(self.depth.shape[1]), int(self.depth.shape[0])
