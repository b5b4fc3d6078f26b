"""Dense view consistency: does an estimated pose make two RGB-D frames agree with what each camera saw?

The learned correspondences and the ICP only look at the points they matched. This check looks at
every (sub-sampled) pixel instead: under a pose ``T`` (src -> ref), each src pixel's 3D point is
projected into the ref camera and compared with the ref depth there (and the other way round):

* *consistent*: within a depth margin of the ref surface (the two views saw the same surface);
* *in free space*: more than the margin in front of it (the ref camera saw through that spot, so a
  right pose cannot put a surface there);
* *occluded*: behind it (the ref camera could not have seen it; not counted).

Over the consistent pixels the two images' intensities are compared (normalised cross-correlation,
so exposure and gain changes do not matter), once smoothed and once as band-pass detail. A right
pose gives few free-space pixels and correlated intensities; a pose between two frames of different places - or between a view and its
mirror image, whose geometry a rigid motion can nearly match - gives many, or uncorrelated colours.
The acceptance rule (:mod:`runtime.acceptance`) reads these numbers. Frames without a depth image
(LiDAR, ready-made clouds) have no view and fall back to the sparse free-space check there.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass

import cv2
import numpy as np

from dinoreg_edge.calib.projection import project_points
from dinoreg_edge.core.depth import check_intrinsics, depth_to_points
from dinoreg_edge.core.transforms import invert_transform

VIEW_STRIDE = 4  # pixels: 640x480 -> a 160x120 view (19 200 samples)
DEPTH_MARGIN_M = 0.03  # consistent within max(3 cm, 3 % of the depth): Kinect / RealSense noise
DEPTH_MARGIN_REL = 0.03  # plus a pixel's footprint at a slanted surface
MIN_CONSISTENT_PIXELS = 50  # fewer shared pixels: the correlation is not measured (0)


@dataclass(frozen=True)
class DepthView:
    """One frame as its camera saw it, sub-sampled by ``VIEW_STRIDE``.

    Attributes:
        depth: (h, w) float32 metres, 0 where there is no reading.
        grey: (h, w, 2) float32 intensity channels of the colour image on the view's grid, or None
            for a frame without colour: 0 is the grey image blurred over the stride (shading and
            large patterns), 1 its band-pass detail (a difference of Gaussians: edges and print,
            which a mirror image reverses even where the shading is symmetric).
        K: (3, 3) float64 intrinsics of the view's pixel grid.
        points: (N, 3) float32 camera-frame points of the valid view pixels, metres.
        intensity: (N, 2) float32 ``grey`` at each of ``points`` (None without colour).
        near, far: (h, w) float32 nearest / farthest valid depth in each pixel's 3x3 neighbourhood
            (inf / 0 where none is valid). A point projected near a depth edge is compared with both
            sides of the edge, so that a right pose does not put a surface's rim "in free space".
    """

    depth: np.ndarray
    grey: np.ndarray | None
    K: np.ndarray
    points: np.ndarray
    intensity: np.ndarray | None
    near: np.ndarray
    far: np.ndarray

    @classmethod
    def from_rgbd(
        cls,
        color_bgr: np.ndarray | None,
        depth_m: np.ndarray,
        K: np.ndarray,
        min_depth: float = 0.1,
        max_depth: float = 6.0,
        stride: int = VIEW_STRIDE,
        detail: bool = True,
    ) -> DepthView | None:
        """A view of a (H, W) depth map in metres (and its registered (H, W, 3) uint8 BGR colour image,
        or None) with intrinsics K (3, 3); None when no pixel has a valid depth. ``detail=False``
        leaves the band-pass channel at 0 (a rule that does not read it saves its two blurs)."""
        K = check_intrinsics(K)
        depth = np.asarray(depth_m, dtype=np.float32)[::stride, ::stride]
        depth = np.where(np.isfinite(depth) & (depth >= min_depth) & (depth <= max_depth), depth, 0.0).astype(
            np.float32
        )
        Kv = K.copy()
        Kv[:2] /= stride  # pixel (stride*i, stride*j) of the image is pixel (i, j) of the view
        if not (depth > 0).any():
            return None
        points, pixels = depth_to_points(depth, Kv, min_depth, max_depth, return_pixels=True)
        grey = intensity = None
        if color_bgr is not None:
            full = cv2.cvtColor(np.ascontiguousarray(color_bgr), cv2.COLOR_BGR2GRAY).astype(np.float32) / 255.0
            # blurred over the stride so that a sample stands for its cell, not one pixel of texture
            smooth = cv2.GaussianBlur(full, (0, 0), stride / 2.0)
            band = smooth - cv2.GaussianBlur(full, (0, 0), stride * 2.0) if detail else np.zeros_like(smooth)
            grey = np.ascontiguousarray(
                np.stack([smooth, band], axis=2)[::stride, ::stride][: depth.shape[0], : depth.shape[1]]
            )
            intensity = grey[pixels[:, 1].astype(np.intp), pixels[:, 0].astype(np.intp)]
        cell = np.ones((3, 3), np.uint8)
        near = cv2.erode(np.where(depth > 0, depth, np.inf).astype(np.float32), cell, borderValue=np.inf)
        far = cv2.dilate(depth, cell, borderValue=0.0)
        return cls(depth, grey, Kv, points, intensity, near, far)


@dataclass(frozen=True)
class ViewAgreement:
    """How two views agree under a pose; each number is the worse of the two directions.

    Attributes:
        free_space: fraction of the pixels that land on a seen pixel of the other view and lie in
            front of its surface, among those that land on its surface or in front of it, in [0, 1].
        consistent: fraction of one view's pixels that land on the other view's surface (an
            overlap estimate), in [0, 1].
        correlation: normalised cross-correlation of the smooth intensities of the consistent
            pixels, in [-1, 1]; 0 when a frame has no colour or fewer than ``MIN_CONSISTENT_PIXELS`` agree.
        detail_correlation: the same for the band-pass detail channel.
    """

    free_space: float
    consistent: float
    correlation: float
    detail_correlation: float

    def to_json(self) -> dict[str, float]:
        return {k: round(float(v), 4) for k, v in asdict(self).items()}


def _correlation(a: np.ndarray, b: np.ndarray) -> float:
    """Normalised cross-correlation of two (n,) samples; 0 when either is constant."""
    a, b = a - a.mean(), b - b.mean()
    denom = np.sqrt((a * a).sum() * (b * b).sum())
    return float((a * b).sum() / denom) if denom > 1e-12 else 0.0


def _one_way(seen: DepthView, moving: DepthView, T_seen_moving: np.ndarray) -> tuple[float, float, float, float]:
    """(free-space fraction, consistent fraction, smooth and detail correlation) of ``moving``'s
    pixels projected into ``seen``."""
    uv, z = project_points(moving.points, seen.K, T_seen_moving)
    h, w = seen.depth.shape
    with np.errstate(invalid="ignore"):
        col, row = np.rint(uv[:, 0]), np.rint(uv[:, 1])
        inside = (z > 0) & (col >= 0) & (col < w) & (row >= 0) & (row < h)
    idx = np.flatnonzero(inside)
    r, c = row[idx].astype(np.intp), col[idx].astype(np.intp)
    far = seen.far[r, c].astype(np.float64)
    looked = far > 0
    idx, r, c, far = idx[looked], r[looked], c[looked], far[looked]
    near = seen.near[r, c].astype(np.float64)
    zi = z[idx]
    in_front = zi < near - np.maximum(DEPTH_MARGIN_M, DEPTH_MARGIN_REL * near)
    consistent = ~in_front & (zi <= far + np.maximum(DEPTH_MARGIN_M, DEPTH_MARGIN_REL * far))
    n_cons, n_free = int(consistent.sum()), int(in_front.sum())
    free_fraction = n_free / (n_cons + n_free) if n_cons + n_free else 0.0
    consistent_fraction = n_cons / max(1, len(moving.points))
    smooth = detail = 0.0
    if seen.grey is not None and moving.intensity is not None and n_cons >= MIN_CONSISTENT_PIXELS:
        a = moving.intensity[idx[consistent]].astype(np.float64)
        b = seen.grey[r[consistent], c[consistent]].astype(np.float64)
        smooth, detail = _correlation(a[:, 0], b[:, 0]), _correlation(a[:, 1], b[:, 1])
    return free_fraction, consistent_fraction, smooth, detail


def view_agreement(ref: DepthView, src: DepthView, T: np.ndarray) -> ViewAgreement:
    """How ``src`` moved by ``T`` (4, 4, src -> ref) agrees with ``ref``, and ``ref`` moved back with ``src``."""
    T = np.asarray(T, dtype=np.float64)
    a = _one_way(ref, src, T)
    b = _one_way(src, ref, invert_transform(T))
    return ViewAgreement(
        free_space=max(a[0], b[0]),
        consistent=min(a[1], b[1]),
        correlation=min(a[2], b[2]),
        detail_correlation=min(a[3], b[3]),
    )
