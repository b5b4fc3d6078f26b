"""Frame preprocessing shared by training, export verification and the runtime.

Image: BGR uint8 -> RGB, resized to the model's input size (a multiple of the 14-pixel patch),
ImageNet-normalised, CHW float32 (docs/design.md, step 4). Depth: metres -> voxelised camera-frame points
(step 2).
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from dinoreg_edge.core.depth import check_intrinsics, depth_to_points
from dinoreg_edge.core.voxel import voxel_subsample
from dinoreg_edge.errors import GeometryError, InputError

IMAGENET_MEAN = np.array([0.485, 0.456, 0.406], dtype=np.float32)
IMAGENET_STD = np.array([0.229, 0.224, 0.225], dtype=np.float32)


def preprocess_image(image_bgr: np.ndarray, input_hw: tuple[int, int], patch_size: int = 14) -> np.ndarray:
    """Resize and normalise a colour image for the DINOv2 backbone.

    Args:
        image_bgr: (H, W, 3) uint8 BGR image (OpenCV order).
        input_hw: (H_in, W_in) model input size, multiples of ``patch_size``.

    Returns:
        (3, H_in, W_in) float32, RGB, ImageNet mean/std normalised.
    """
    image = np.asarray(image_bgr)
    if image.ndim != 3 or image.shape[2] != 3 or image.dtype != np.uint8:
        raise InputError(
            f"colour image: expected an (H, W, 3) uint8 image, got shape {image.shape} dtype {image.dtype}"
        )
    H_in, W_in = input_hw
    if H_in < patch_size or W_in < patch_size or H_in % patch_size or W_in % patch_size:
        raise InputError(f"model input size {input_hw} must be positive multiples of the {patch_size}-pixel patch")
    if image.shape[0] < patch_size or image.shape[1] < patch_size:
        raise InputError(
            f"colour image is {image.shape[1]}x{image.shape[0]} pixels, smaller than one {patch_size}x{patch_size} patch"
        )
    # INTER_AREA when shrinking avoids aliasing; bilinear when enlarging.
    interp = cv2.INTER_AREA if (H_in < image.shape[0] and W_in < image.shape[1]) else cv2.INTER_LINEAR
    resized = cv2.resize(image, (W_in, H_in), interpolation=interp)
    rgb = resized[:, :, ::-1].astype(np.float32) / 255.0
    return np.ascontiguousarray(((rgb - IMAGENET_MEAN) / IMAGENET_STD).transpose(2, 0, 1))


@dataclass
class PreprocessedFrame:
    """One preprocessed RGB-D frame.

    Attributes:
        points: (N, 3) float32 camera-frame points (m), voxelised at the model's voxel size.
        image: (3, H_in, W_in) float32 normalised image, or None for geometry-only models.
        K: (3, 3) float64 intrinsics of the original image.
        image_hw: (H, W) of the original image (the pixel frame ``K`` refers to).
        T_cam_points: (4, 4) points-frame -> camera transform, None when points are camera-frame.
        dense_points: (M, 3) float32 camera-frame points voxelised at the finer ``dense_voxel``
            (the ICP refinement's cloud), or None when not asked for.
    """

    points: np.ndarray
    image: np.ndarray | None
    K: np.ndarray
    image_hw: tuple[int, int]
    T_cam_points: np.ndarray | None = None
    dense_points: np.ndarray | None = None


def check_same_grid(color_bgr: np.ndarray | None, depth_m: np.ndarray) -> np.ndarray:
    """``depth_m`` as an array, after checking that the colour image (or None) shares its pixel grid."""
    depth_m = np.asarray(depth_m)
    if color_bgr is not None and np.asarray(color_bgr).shape[:2] != depth_m.shape[:2]:
        raise InputError(
            f"depth is {depth_m.shape[1] if depth_m.ndim > 1 else '?'}x{depth_m.shape[0]} but the colour image is "
            f"{color_bgr.shape[1]}x{color_bgr.shape[0]}: they must share one pixel grid"
        )
    return depth_m


@dataclass(frozen=True)
class DenseCloud:
    """A depth image voxelised at ``voxel`` metres: barycentres (M, 3) float32 and how many pixels
    each averaged (M,) float64 (the weights a nested coarser grid is built from)."""

    points: np.ndarray
    counts: np.ndarray
    voxel: float


def dense_cloud(
    depth_m: np.ndarray, K: np.ndarray, voxel: float, min_depth: float = 0.1, max_depth: float = 6.0
) -> DenseCloud:
    """Depth (H, W) metres + K (3, 3) -> its :class:`DenseCloud` at ``voxel`` metres.

    Raises:
        GeometryError: no pixel has a depth in [min_depth, max_depth].
    """
    raw = depth_to_points(depth_m, K, min_depth, max_depth)
    if len(raw) == 0:
        raise GeometryError(f"the depth image has no valid pixel in [{min_depth}, {max_depth}] m")
    points, counts = voxel_subsample(raw, voxel, return_weights=True)
    return DenseCloud(points, counts, float(voxel))


def prepare_rgbd_frame(
    color_bgr: np.ndarray | None,
    depth_m: np.ndarray,
    K: np.ndarray,
    voxel_size: float,
    input_hw: tuple[int, int] | None,
    min_depth: float = 0.1,
    max_depth: float = 6.0,
    max_points: int | None = 30000,
    seed: int = 0,
    dense_voxel: float | None = None,
    dense: DenseCloud | None = None,
) -> PreprocessedFrame:
    """Depth + colour -> voxelised cloud and model-ready image.

    Args:
        color_bgr: (H, W, 3) uint8 registered to the depth map, or None (geometry-only model).
        depth_m: (H, W) float32 depth in metres.
        K: (3, 3) intrinsics of the depth/colour pixel grid.
        voxel_size: metres.
        input_hw: model input size or None (no visual branch).
        max_points: cap on the voxelised cloud (random subset, seeded; GeoTransformer caps at 30k).
        dense_voxel: also keep the cloud voxelised at this finer size, metres (``dense_points``).
        dense: that dense cloud, already computed from this depth image (:func:`dense_cloud`, at
            ``dense_voxel``): a lazily prepared stream frame's, so it is not computed twice.
    """
    K = check_intrinsics(K)
    depth_m = check_same_grid(color_bgr, depth_m)
    if dense_voxel is None:
        points = voxel_subsample(depth_to_points(depth_m, K, min_depth, max_depth), voxel_size)
    else:
        if dense is None or dense.voxel != dense_voxel:
            dense = dense_cloud(depth_m, K, dense_voxel, min_depth, max_depth)
        ratio = voxel_size / dense_voxel
        # the model's grid nests the dense one: voxelise the dense barycentres, weighted by their
        # point counts (the same barycentres, an eighth of the points to bin)
        nested = abs(ratio - round(ratio)) < 1e-9 and round(ratio) >= 1
        points = (
            voxel_subsample(dense.points, voxel_size, weights=dense.counts)
            if nested
            else voxel_subsample(depth_to_points(depth_m, K, min_depth, max_depth), voxel_size)
        )
    if max_points is not None and points.shape[0] > max_points:
        keep = np.sort(np.random.default_rng(seed).choice(points.shape[0], max_points, replace=False))
        points = points[keep]
    image = None
    if color_bgr is not None and input_hw is not None:
        image = preprocess_image(color_bgr, input_hw)
    return PreprocessedFrame(
        points=points,
        image=image,
        K=K,
        image_hw=(int(depth_m.shape[0]), int(depth_m.shape[1])),
        dense_points=None if dense is None else dense.points,
    )
