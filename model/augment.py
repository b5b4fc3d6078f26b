"""Training augmentation of prepared frames: rigid motion, point jitter and colour jitter.

The KPConv pyramid, the superpoint-to-pixel mapping and the patch partition of a frame are computed
once (they cost more than a training step's data work should); augmentation then acts on the
prepared :class:`~dinoreg_edge.model.inputs.ModelFrame`:

* a rigid motion of the cloud moves every stage's points and keeps every index, which is exact for
  radius neighbourhoods (distances are preserved); the image and the superpoint pixels stay as they
  are, since the camera saw the scene before the (virtual) motion;
* point jitter moves only the finest stage's points (the KPConv input), a few millimetres;
* colour jitter scales and shifts each channel of the normalised image.
"""

from __future__ import annotations

import dataclasses

import numpy as np

from dinoreg_edge.model.inputs import ModelFrame
from dinoreg_edge.runtime.frame_geometry import FINE_STAGE, FrameGeometry
from dinoreg_edge.runtime.preprocess import IMAGENET_MEAN, IMAGENET_STD

_MEAN = IMAGENET_MEAN.reshape(3, 1, 1)
_STD = IMAGENET_STD.reshape(3, 1, 1)


def random_rotation(rng: np.random.Generator, max_degrees: float) -> np.ndarray:
    """(3, 3) rotation about a uniformly random axis by an angle uniform in [0, max_degrees]."""
    axis = rng.normal(size=3)
    axis /= np.linalg.norm(axis) + 1e-12
    angle = np.deg2rad(rng.uniform(0.0, max_degrees))
    k = np.array([[0, -axis[2], axis[1]], [axis[2], 0, -axis[0]], [-axis[1], axis[0], 0]])
    return np.eye(3) + np.sin(angle) * k + (1.0 - np.cos(angle)) * (k @ k)


def move_geometry(geometry: FrameGeometry, R: np.ndarray, t: np.ndarray) -> FrameGeometry:
    """The same frame geometry with every point mapped by ``x -> R x + t`` (indices unchanged).

    Args:
        R: (3, 3) rotation; t: (3,) metres.
    """
    R32 = np.asarray(R, np.float32)
    t32 = np.asarray(t, np.float32)
    points = [p @ R32.T + t32 for p in geometry.pyramid.points]
    pyramid = dataclasses.replace(geometry.pyramid, points=points)
    return dataclasses.replace(
        geometry,
        pyramid=pyramid,
        superpoints=points[-1][geometry.superpoint_index],
        fine_points=points[FINE_STAGE],
    )


def jitter_points(geometry: FrameGeometry, rng: np.random.Generator, sigma: float) -> FrameGeometry:
    """Gaussian noise of ``sigma`` metres on the finest stage's points (the KPConv input)."""
    if sigma <= 0:
        return geometry
    points = list(geometry.pyramid.points)
    points[0] = (points[0] + rng.normal(0.0, sigma, size=points[0].shape)).astype(np.float32)
    return dataclasses.replace(geometry, pyramid=dataclasses.replace(geometry.pyramid, points=points))


def jitter_colour(image: np.ndarray, rng: np.random.Generator, strength: float) -> np.ndarray:
    """Per-channel gain in [1 - s, 1 + s] and offset in [-s/2, s/2] on the 0-1 image, renormalised.

    Args:
        image: (3, H, W) float32, ImageNet-normalised.
        strength: s above; 0 returns the image unchanged.
    """
    if strength <= 0:
        return image
    raw = image * _STD + _MEAN
    gain = rng.uniform(1.0 - strength, 1.0 + strength, size=(3, 1, 1)).astype(np.float32)
    offset = rng.uniform(-strength / 2, strength / 2, size=(3, 1, 1)).astype(np.float32)
    return ((np.clip(raw * gain + offset, 0.0, 1.0) - _MEAN) / _STD).astype(np.float32)


@dataclasses.dataclass(frozen=True)
class Augmentation:
    """Augmentation strengths (0 switches one off)."""

    rotation_degrees: float = 20.0  # random-axis rotation of the src cloud
    point_noise: float = 0.005  # metres, finest stage only
    colour: float = 0.2  # colour jitter strength


def augment_pair(
    ref: ModelFrame, src: ModelFrame, T: np.ndarray, rng: np.random.Generator, aug: Augmentation
) -> tuple[ModelFrame, ModelFrame, np.ndarray]:
    """Augment one training pair; returns (ref, src, T') with T' (4, 4) the new src -> ref transform.

    The src cloud is rotated about its centroid by a random rotation R_a; with ``x' = R_a x + t_a``
    the ground truth becomes ``T' = T @ inv(A)``.
    """
    src_geometry = src.geometry
    T_new = np.asarray(T, np.float64)
    if aug.rotation_degrees > 0:
        R = random_rotation(rng, aug.rotation_degrees)
        centre = src_geometry.pyramid.points[0].mean(axis=0).astype(np.float64)
        A = np.eye(4)
        A[:3, :3] = R
        A[:3, 3] = centre - R @ centre
        src_geometry = move_geometry(src_geometry, R, A[:3, 3])
        T_new = T_new @ np.linalg.inv(A)
    ref_geometry = jitter_points(ref.geometry, rng, aug.point_noise)
    src_geometry = jitter_points(src_geometry, rng, aug.point_noise)
    ref_image = None if ref.image is None else jitter_colour(ref.image, rng, aug.colour)
    src_image = None if src.image is None else jitter_colour(src.image, rng, aug.colour)
    return ModelFrame(ref_geometry, ref_image), ModelFrame(src_geometry, src_image), T_new
