"""Kinect-like sensor noise on rendered depth and colour."""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from dinoreg_edge.devices.synthetic.camera import KINECT_FX
from dinoreg_edge.devices.synthetic.validation import SyntheticError


@dataclass
class SensorNoise:
    """Kinect-like depth and colour noise (the defaults); every term can be switched off with 0.

    Depth, in this order: additive Gaussian with ``sigma = depth_sigma_coeff * z**2`` (metres),
    disparity quantisation (``z = f * baseline / d`` with d rounded to ``disparity_step`` pixels of a
    sensor with focal length ``disparity_focal``, default the Kinect's native 585 px, so the step is
    the same at any render resolution: about 2.85e-3 * z**2 m for 1/8 px),
    rounding to ``depth_step`` metres (uint16 millimetre storage), range gate
    ``[min_depth, max_depth]``, dropout of pixels at depth discontinuities (relative jump over
    ``edge_threshold`` in a 3x3 window) with probability ``edge_dropout``, random dropout of a
    ``dropout`` fraction of pixels, and an invalid border ``border`` pixels wide on all sides.
    Colour: additive Gaussian ``color_sigma`` (8-bit levels) per channel, clipped.
    """

    depth_sigma_coeff: float = 0.0015
    disparity_step: float = 0.125
    baseline: float = 0.075
    disparity_focal: float | None = KINECT_FX
    depth_step: float = 0.001
    min_depth: float = 0.35
    max_depth: float = 6.0
    edge_threshold: float = 0.05
    edge_dropout: float = 0.5
    dropout: float = 0.01
    border: int = 4
    color_sigma: float = 2.0

    def __post_init__(self) -> None:
        for name in (
            "depth_sigma_coeff",
            "disparity_step",
            "baseline",
            "depth_step",
            "min_depth",
            "edge_threshold",
            "color_sigma",
        ):
            if not (getattr(self, name) >= 0.0):
                raise SyntheticError(f"SensorNoise.{name} must be >= 0, got {getattr(self, name)!r}")
        for name in ("edge_dropout", "dropout"):
            if not (0.0 <= getattr(self, name) <= 1.0):
                raise SyntheticError(f"SensorNoise.{name} must be in [0, 1], got {getattr(self, name)!r}")
        if not self.max_depth > self.min_depth:
            raise SyntheticError(f"SensorNoise: max_depth ({self.max_depth}) must exceed min_depth ({self.min_depth})")
        if self.border < 0:
            raise SyntheticError(f"SensorNoise.border must be >= 0 pixels, got {self.border}")
        if self.disparity_step > 0 and self.baseline <= 0:
            raise SyntheticError("SensorNoise: disparity quantisation needs baseline > 0")
        if self.disparity_focal is not None and not self.disparity_focal > 0:
            raise SyntheticError(f"SensorNoise.disparity_focal must be > 0 pixels or None, got {self.disparity_focal}")

    @classmethod
    def gaussian_only(cls, depth_sigma_coeff: float = 0.0015, color_sigma: float = 0.0) -> SensorNoise:
        """Only the z^2 Gaussian depth term (and optional colour noise): no quantisation/dropout."""
        return cls(
            depth_sigma_coeff=depth_sigma_coeff,
            disparity_step=0.0,
            depth_step=0.0,
            min_depth=0.0,
            max_depth=1e9,
            edge_dropout=0.0,
            dropout=0.0,
            border=0,
            color_sigma=color_sigma,
        )


def apply_sensor_noise(
    depth: np.ndarray, color: np.ndarray, K: np.ndarray, noise: SensorNoise, rng: np.random.Generator
) -> tuple[np.ndarray, np.ndarray]:
    """Noisy copies of a clean (H, W) float32 metre depth and (H, W, 3) uint8 colour image.

    See :class:`SensorNoise` for the model; ``K`` supplies fx for disparity quantisation when
    ``noise.disparity_focal`` is None.
    Random draws happen in a fixed order, so the same ``rng`` state gives the same result.
    """
    depth = np.asarray(depth, dtype=np.float32)
    if depth.ndim != 2:
        raise SyntheticError(f"depth: expected (H, W), got shape {depth.shape}")
    if color.shape != depth.shape + (3,):
        raise SyntheticError(f"color: expected {depth.shape + (3,)}, got {color.shape}")
    valid = depth > 0
    z = depth.astype(np.float64)
    gauss = rng.standard_normal(depth.shape)
    if noise.depth_sigma_coeff > 0:
        z = z + gauss * noise.depth_sigma_coeff * z * z
    if noise.disparity_step > 0:
        focal = float(K[0, 0]) if noise.disparity_focal is None else float(noise.disparity_focal)
        fb = focal * noise.baseline
        with np.errstate(divide="ignore", invalid="ignore"):
            disp = np.round(fb / np.maximum(z, 1e-6) / noise.disparity_step) * noise.disparity_step
            z = np.where(disp > 0, fb / np.maximum(disp, 1e-12), 0.0)
    if noise.depth_step > 0:
        z = np.round(z / noise.depth_step) * noise.depth_step
    keep = valid & (z >= noise.min_depth) & (z <= noise.max_depth)
    u = rng.random(depth.shape)
    if noise.edge_dropout > 0:
        # Structured-light sensors lose pixels along depth discontinuities (shadowing).
        k = np.ones((3, 3), np.uint8)
        dmax = cv2.dilate(depth, k)
        dmin = cv2.erode(np.where(valid, depth, np.float32(1e9)), k)
        edge = (dmax - dmin) > noise.edge_threshold * np.maximum(depth, 1e-6)
        keep &= ~(edge & (u < noise.edge_dropout))
    if noise.dropout > 0:
        keep &= rng.random(depth.shape) >= noise.dropout
    if noise.border > 0:
        b = noise.border
        keep[:b], keep[-b:], keep[:, :b], keep[:, -b:] = False, False, False, False
    out_depth = np.where(keep, z, 0.0).astype(np.float32)
    out_color = color
    if noise.color_sigma > 0:
        c = color.astype(np.float32) + rng.normal(0.0, noise.color_sigma, color.shape).astype(np.float32)
        out_color = np.clip(np.round(c), 0, 255).astype(np.uint8)
    else:
        out_color = color.copy()
    return out_depth, out_color
