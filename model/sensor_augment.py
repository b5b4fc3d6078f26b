"""Sensor augmentation of raw RGB-D frames, before a frame is prepared for training.

:mod:`model.augment` moves and jitters *prepared* frames at every step (cheap, exact for rigid
motions). What a different sensor changes - the field of view and principal point, depth noise
that grows with range, holes where the projector's pattern is lost, exposure - changes which
points exist, so it must happen before the KPConv pyramid is built. The trainer therefore
prepares a few *views* of each real frame (view 0 as recorded, the others through
:func:`augment_rgbd`) and draws one view per side at each step.

Every operation keeps the frame's camera coordinates, so a pair's ground truth T is unchanged:

* **crop** (intrinsics jitter): a window of ``crop_min``-1 of the image side, same aspect ratio,
  at a random place; K's principal point moves with it (the ViT input is resized from the crop,
  so the effective focal length in ViT pixels changes too);
* **depth noise**: Gaussian, sigma(z) = s * (0.0012 + 0.0019 * (z - 0.4)^2) metres, the Kinect
  v1 axial noise model of Nguyen et al. (2012), with a per-view factor s in ``noise_scale``;
* **holes**: a random share of pixels up to ``dropout`` and up to ``holes`` elliptical blobs set
  invalid (depth 0);
* **exposure**: gamma in ``gamma`` and a global gain on the colour image.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np


@dataclass(frozen=True)
class SensorAugmentation:
    """Strengths of :func:`augment_rgbd` (``views`` = 1 switches it off)."""

    views: int = 1  # prepared views per real frame, view 0 unaugmented
    crop_min: float = 0.75  # smallest crop side, fraction of the image side
    noise_scale: tuple[float, float] = (0.5, 2.5)
    dropout: float = 0.25  # max share of pixels dropped
    holes: int = 4  # max elliptical holes
    gamma: tuple[float, float] = (0.7, 1.4)
    gain: float = 0.25  # exposure gain in [1 - gain, 1 + gain]

    def __post_init__(self) -> None:
        if isinstance(self.views, bool) or not isinstance(self.views, int) or self.views < 1:
            raise ValueError(f"views must be an integer >= 1, got {self.views!r}")
        if not 0.2 <= self.crop_min <= 1.0:
            raise ValueError(f"crop_min must be in [0.2, 1], got {self.crop_min!r}")


def augment_rgbd(
    color: np.ndarray | None, depth: np.ndarray, K: np.ndarray, rng: np.random.Generator, aug: SensorAugmentation
) -> tuple[np.ndarray | None, np.ndarray, np.ndarray]:
    """One augmented view of a frame.

    Args:
        color: (H, W, 3) uint8 BGR or None; depth: (H, W) float32 metres (0 = invalid); K: (3, 3).
        rng: the view's generator.

    Returns:
        (colour (h, w, 3) uint8 or None, depth (h, w) float32 metres, K (3, 3) of the crop).
    """
    H, W = depth.shape
    s = rng.uniform(aug.crop_min, 1.0)
    h, w = max(8, int(round(H * s))), max(8, int(round(W * s)))
    y0, x0 = int(rng.integers(0, H - h + 1)), int(rng.integers(0, W - w + 1))
    depth = depth[y0 : y0 + h, x0 : x0 + w].astype(np.float32, copy=True)
    K = np.array(K, np.float64, copy=True)
    K[0, 2] -= x0
    K[1, 2] -= y0
    valid = depth > 0
    z = depth[valid]
    sigma = rng.uniform(*aug.noise_scale) * (0.0012 + 0.0019 * (z - 0.4) ** 2)
    depth[valid] = np.maximum(z + rng.normal(size=z.shape).astype(np.float32) * sigma.astype(np.float32), 0.0)
    drop = rng.random(depth.shape) < rng.uniform(0.0, aug.dropout)
    mask = np.zeros(depth.shape, np.uint8)
    for _ in range(int(rng.integers(0, aug.holes + 1))):
        centre = (int(rng.integers(0, w)), int(rng.integers(0, h)))
        axes = (int(rng.uniform(0.03, 0.15) * w), int(rng.uniform(0.03, 0.15) * h))
        cv2.ellipse(mask, centre, axes, float(rng.uniform(0, 180)), 0, 360, 1, -1)
    depth[drop | (mask > 0)] = 0.0
    if color is not None:
        c = color[y0 : y0 + h, x0 : x0 + w].astype(np.float32) / 255.0
        c = np.clip(c ** rng.uniform(*aug.gamma) * rng.uniform(1.0 - aug.gain, 1.0 + aug.gain), 0.0, 1.0)
        color = np.ascontiguousarray((c * 255.0 + 0.5).astype(np.uint8))
    return color, depth, K
