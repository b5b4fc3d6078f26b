"""The acceptance rule: whether a registration is trusted (``ok``) or returned as ``failed``.

Two frames of different places must come back ``failed``, never ``ok`` with a made-up pose. LGR
always finds *some* rigid motion that a few learned correspondences agree with, so an estimate is
accepted only when

* at least ``min_inliers`` correspondences lie within the acceptance radius under the final pose, and
* their share of all correspondences (the inlier ratio) is at least ``min_inlier_ratio``, or at least
  ``min_verified_ratio`` with the free-space check passed: under the pose, at most
  ``max_free_space`` of either cloud's points land in space the other sensor saw as empty
  (:func:`free_space_violation`).

``python -m dinoreg_edge.bench.acceptance`` calibrates the thresholds on real pairs that overlap and
real pairs that do not (different scenes, different shelf bins, frames of one scene with no overlap,
mirrored frames) and measures their false-accept and false-reject rates on held-out frames. The
rule is not applied by default yet: on the current default model the calibrated rule also rejects a
quarter to a third of the correctly registered pairs (README, "Acceptance").
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Callable

import numpy as np

from dinoreg_edge.errors import ConfigError


@dataclass(frozen=True)
class AcceptanceRule:
    """The thresholds (see the module docstring); ratios are fractions in [0, 1]."""

    min_inliers: int
    min_inlier_ratio: float
    min_verified_ratio: float | None = None
    max_free_space: float = 0.0

    def __post_init__(self) -> None:
        if isinstance(self.min_inliers, bool) or not isinstance(self.min_inliers, int) or self.min_inliers < 3:
            raise ConfigError(f"acceptance min_inliers must be an integer >= 3, got {self.min_inliers!r}")
        for name in ("min_inlier_ratio", "max_free_space"):
            if not 0.0 <= float(getattr(self, name)) <= 1.0:
                raise ConfigError(f"acceptance {name} must be in [0, 1], got {getattr(self, name)!r}")
        if self.min_verified_ratio is not None and not 0.0 <= self.min_verified_ratio <= self.min_inlier_ratio:
            raise ConfigError(f"acceptance min_verified_ratio must be in [0, min_inlier_ratio], got "
                              f"{self.min_verified_ratio!r}")

    def rejection(self, inliers: int, correspondences: int,
                  free_space: Callable[[], float] | None = None) -> str | None:
        """Why an estimate with ``inliers`` of ``correspondences`` is not accepted, or None when it is.

        ``free_space()`` gives the estimate's free-space violation; it is called only when the
        inlier ratio alone does not decide.
        """
        ratio = inliers / correspondences if correspondences else 0.0
        if inliers < self.min_inliers:
            return (f"not accepted: {inliers} inliers of {correspondences} correspondences, fewer than the "
                    f"{self.min_inliers} a trusted registration has (the frames may not overlap)")
        if ratio >= self.min_inlier_ratio:
            return None
        if self.min_verified_ratio is None or ratio < self.min_verified_ratio or free_space is None:
            return (f"not accepted: inlier ratio {ratio:.3f} ({inliers} of {correspondences}) below "
                    f"{self.min_inlier_ratio:g} (the frames may not overlap)")
        violation = float(free_space())
        if violation > self.max_free_space:
            return (f"not accepted: inlier ratio {ratio:.3f} below {self.min_inlier_ratio:g}, and under the pose "
                    f"{violation:.1%} of the points land in space the other view saw empty (more than "
                    f"{self.max_free_space:.0%}; the frames may not overlap)")
        return None


# ---------------------------------------------------------------------------------------------
# free-space consistency


FREE_SPACE_BIN_DEG = 1.0     # angular cell of the range images (fine points are ~1.4 deg apart at 2 m)
FREE_SPACE_MARGIN_M = 0.1    # a point counts as in free space when this much in front of the surface


def _cells(points: np.ndarray, bin_rad: float) -> tuple[np.ndarray, np.ndarray]:
    """(cell key (N,) int64 of each point's (azimuth, elevation) cell seen from the origin, range (N,) metres)."""
    p = np.asarray(points, dtype=np.float64)
    r = np.linalg.norm(p, axis=1)
    az = np.floor(np.arctan2(p[:, 0], p[:, 2]) / bin_rad).astype(np.int64)
    el = np.floor(np.arctan2(p[:, 1], np.hypot(p[:, 0], p[:, 2])) / bin_rad).astype(np.int64)
    return (az + 4096) * 8192 + (el + 4096), r


def _one_way_violation(seen: np.ndarray, moved: np.ndarray, margin_m: float, bin_rad: float) -> float:
    """Fraction of ``moved`` points, among those in cells ``seen`` has points in, that lie more than
    ``margin_m`` in front of the nearest ``seen`` point of their cell."""
    keys, ranges = _cells(seen, bin_rad)
    order = np.lexsort((ranges, keys))
    keys, ranges = keys[order], ranges[order]
    first = np.r_[True, keys[1:] != keys[:-1]]
    cell_keys, surface = keys[first], ranges[first]           # nearest range per seen cell, sorted by key
    moved_keys, moved_ranges = _cells(moved, bin_rad)
    at = np.clip(np.searchsorted(cell_keys, moved_keys), 0, len(cell_keys) - 1)
    looked = cell_keys[at] == moved_keys
    if not looked.any():
        return 0.0
    return float(np.mean(moved_ranges[looked] < surface[at[looked]] - margin_m))


def free_space_violation(ref_points: np.ndarray, src_points: np.ndarray, T: np.ndarray,
                         margin_m: float = FREE_SPACE_MARGIN_M, bin_deg: float = FREE_SPACE_BIN_DEG) -> float:
    """Fraction of moved points that land in space the other frame saw as empty, both ways (the max).

    Each cloud (N, 3) is in its own sensor frame (the sensor at the origin, as depth back-projection
    and LiDAR give it). Under a right ``T`` (4, 4, src -> ref) a src point seen from the ref sensor
    lies on or behind the surface the ref sensor saw in that direction; a point more than
    ``margin_m`` in front of it would be in free space, which a wrong alignment of two unrelated
    views produces a lot of. Directions the other sensor did not see are not counted.

    Returns:
        the larger of the two violation fractions, in [0, 1] (0 when no point lands on a seen cell).
    """
    from dinoreg_edge.core.transforms import invert_transform, transform_points

    bin_rad = np.radians(bin_deg)
    return max(_one_way_violation(ref_points, transform_points(T, src_points), margin_m, bin_rad),
               _one_way_violation(src_points, transform_points(invert_transform(T), ref_points), margin_m, bin_rad))

