"""Pairs of views with a requested overlap (see :meth:`SyntheticScene.sample_pair`).

The src camera is the ref camera moved by ``m`` times a random motion; ``m`` is bisected on cheap
low-resolution depth, and the full-resolution overlap decides. Random draws happen in a fixed
order, so the same generator gives the same pair.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np

from dinoreg_edge.devices.synthetic.camera import axis_angle
from dinoreg_edge.devices.synthetic.frame import SyntheticFrame
from dinoreg_edge.devices.synthetic.noise import SensorNoise, apply_sensor_noise
from dinoreg_edge.devices.synthetic.overlap import compute_overlap
from dinoreg_edge.devices.synthetic.poses import free_box
from dinoreg_edge.devices.synthetic.validation import SyntheticError

if TYPE_CHECKING:
    from dinoreg_edge.devices.synthetic.scene import SyntheticScene

_M_GRID = np.linspace(0.0, 1.0, 21)  # where a motion's src camera is checked for free space
_MIN_RANGE = 0.3  # a motion must stay in free space up to at least this m
_MOTION_DRAWS = 20  # motions drawn per ref pose before a new ref pose is drawn
_REFINES = 4  # bisections per motion, each with a bias-corrected goal
_SRC_CLEARANCE = 0.25  # metres from everything


@dataclass(frozen=True)
class _Motion:
    """A src camera motion from the ref pose, applied ``m`` times (m in [0, 1]): an orbit about
    ``pivot``, an extra rotation in the camera frame and a translation (metres)."""

    orbit_axis: np.ndarray
    orbit_angle: float
    rot_axis: np.ndarray
    rot_angle: float
    trans: np.ndarray
    pivot: np.ndarray

    def src_pose(self, pose_ref: np.ndarray, m: float) -> np.ndarray:
        Ro = axis_angle(self.orbit_axis, m * self.orbit_angle)
        T = np.eye(4)
        T[:3, 3] = Ro @ (pose_ref[:3, 3] - self.pivot) + self.pivot + m * self.trans
        T[:3, :3] = Ro @ pose_ref[:3, :3] @ axis_angle(self.rot_axis, m * self.rot_angle)
        return T


def _draw_motion(rng: np.random.Generator, pose_ref: np.ndarray, median_depth: float) -> _Motion:
    """An orbit about a point on the ref optical axis (30-100 % of the median depth away;
    60-150 deg), an extra rotation (5-40 deg) and a translation (0.1-0.8 m)."""
    pivot = pose_ref[:3, 3] + rng.uniform(0.3, 1.0) * median_depth * pose_ref[:3, 2]
    # Axes keep the roll of a hand-held camera small: the orbit is about a near-vertical
    # axis, the extra rotation mostly pans / tilts (camera y / x) rather than rolls (z).
    orbit_axis = np.array([0.0, 0.0, 1.0]) + rng.normal(0, 0.2, 3)
    orbit_angle = math.radians(rng.uniform(60.0, 150.0)) * (1 if rng.random() < 0.5 else -1)
    rot_axis = rng.normal(0, 1, 3) * [1.0, 1.0, 0.2]
    rot_angle = math.radians(rng.uniform(5.0, 40.0))
    trans = rng.normal(0, 1, 3)
    trans *= rng.uniform(0.1, 0.8) / np.linalg.norm(trans)
    return _Motion(orbit_axis, orbit_angle, rot_axis, rot_angle, trans, pivot)


def _search_camera(scene: SyntheticScene, search_width: int) -> tuple[np.ndarray, int, int]:
    """(K, width, height) of the scene camera scaled to ``search_width`` pixels wide."""
    sw = min(scene.width, int(search_width))
    sh = max(1, int(round(scene.height * sw / scene.width)))
    sx = sw / scene.width
    Ks = scene.K.copy()
    Ks[0] *= sx
    Ks[1] *= sh / scene.height
    Ks[0, 2] = (scene.K[0, 2] + 0.5) * sx - 0.5
    Ks[1, 2] = (scene.K[1, 2] + 0.5) * (sh / scene.height) - 0.5
    return Ks, sw, sh


def _src_bounds(room_size: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(lo, hi) corners of where a src camera may go: the free box, 0.6 m up to 0.35 m under the ceiling."""
    lo, hi = free_box(room_size)
    lo = lo.copy()
    lo[2] = 0.6
    hi = hi.copy()
    hi[2] = room_size[2] - 0.35
    return lo, hi


def _bisect(overlap_of: Callable[[float], float], goal: float, m_max: float) -> float:
    """m in [0, m_max] where ``overlap_of`` (falling with m) crosses ``goal``: 10 bisection steps."""
    lo, hi = 0.0, m_max
    for _ in range(10):
        mid = 0.5 * (lo + hi)
        if overlap_of(mid) > goal:
            lo = mid
        else:
            hi = mid
    return 0.5 * (lo + hi)


class _PairSearch:
    """The search for one pair: where the src camera may go, and overlaps at low / full resolution."""

    def __init__(self, scene: SyntheticScene, search_width: int, voxel: float, radius: float) -> None:
        self.scene, self.voxel, self.radius = scene, voxel, radius
        self.K, self.width, self.height = _search_camera(scene, search_width)
        self.lo, self.hi = _src_bounds(scene.layout.room_size)

    def valid(self, pose_src: np.ndarray) -> bool:
        p = pose_src[:3, 3]
        return bool(np.all(p >= self.lo) and np.all(p <= self.hi) and self.scene.is_free(p, _SRC_CLEARANCE))

    def motion_range(self, pose_ref: np.ndarray, motion: _Motion) -> float:
        """The m of the grid up to which the src camera stays valid (free space is checked on the grid only)."""
        ok = np.array([self.valid(motion.src_pose(pose_ref, float(m))) for m in _M_GRID])
        return float(_M_GRID[np.argmin(ok) - 1]) if not ok.all() else 1.0

    def find_motion(self, rng: np.random.Generator, pose_ref: np.ndarray) -> tuple[_Motion, float] | None:
        """A motion that stays in free space for a useful range of m, and that range (cheap: no render
        but one low-resolution depth for the median); None when no draw does."""
        d_ref = self.scene.render_depth(pose_ref, self.K, self.width, self.height)
        median_depth = float(np.median(d_ref[d_ref > 0]))
        for _cand in range(_MOTION_DRAWS):
            motion = _draw_motion(rng, pose_ref, median_depth)
            m_max = self.motion_range(pose_ref, motion)
            if m_max >= _MIN_RANGE:
                return motion, m_max
        return None

    def overlap_at(self, pose_ref: np.ndarray, pose_src: np.ndarray, full: bool) -> float:
        scene = self.scene
        K, w, h = (scene.K, scene.width, scene.height) if full else (self.K, self.width, self.height)
        dr = scene.render_depth(pose_ref, K, w, h)
        ds = scene.render_depth(pose_src, K, w, h)
        return compute_overlap(dr, ds, K, np.linalg.inv(pose_ref) @ pose_src, self.voxel, self.radius)

    def fit(
        self, pose_ref: np.ndarray, motion: _Motion, m_max: float, overlap: float, tol: float
    ) -> tuple[float, float] | None:
        """(m, full-resolution overlap within ``tol`` of ``overlap``), or None for this motion."""
        low_cache: dict[float, float] = {}

        def low(m: float) -> float:
            if m not in low_cache:
                low_cache[m] = self.overlap_at(pose_ref, motion.src_pose(pose_ref, m), full=False)
            return low_cache[m]

        if low(m_max) > overlap + tol:
            return None  # this motion never gets far enough: draw another
        # Bisect m on low-resolution depth for a target corrected by the full-vs-low bias
        # measured at the previous solution (the low-resolution overlap is biased by a few %).
        goal = overlap
        for _refine in range(_REFINES):
            m = _bisect(low, goal, m_max)
            if not self.valid(motion.src_pose(pose_ref, m)):  # free space is only checked on the m grid
                return None
            measured = self.overlap_at(pose_ref, motion.src_pose(pose_ref, m), full=True)
            if abs(measured - overlap) <= tol:
                return m, measured
            goal = float(np.clip(goal - (measured - overlap), 0.01, 0.99))
        return None


def _render_pair(
    scene: SyntheticScene,
    pose_ref: np.ndarray,
    pose_src: np.ndarray,
    noise: SensorNoise | None,
    rng: np.random.Generator,
) -> tuple[SyntheticFrame, SyntheticFrame]:
    ref = scene.render(pose_ref, index=0, timestamp=0.0)
    src = scene.render(pose_src, index=1, timestamp=1.0)
    if noise is not None:
        ref.depth, ref.color = apply_sensor_noise(ref.depth, ref.color, scene.K, noise, rng)
        src.depth, src.color = apply_sensor_noise(src.depth, src.color, scene.K, noise, rng)
    return ref, src


def sample_pair(
    scene: SyntheticScene,
    overlap: float,
    rng: np.random.Generator | None = None,
    tol: float = 0.03,
    noise: SensorNoise | None = None,
    voxel: float = 0.025,
    radius: float = 0.0375,
    max_attempts: int = 30,
    search_width: int = 160,
) -> tuple[SyntheticFrame, SyntheticFrame, np.ndarray, float]:
    """See :meth:`SyntheticScene.sample_pair`."""
    if not (0.0 < overlap < 1.0):
        raise SyntheticError(f"overlap must be in (0, 1), got {overlap}")
    if not (0.0 < tol < 0.5):
        raise SyntheticError(f"tol must be in (0, 0.5), got {tol}")
    rng = np.random.default_rng([scene.seed, 2]) if rng is None else rng
    search = _PairSearch(scene, search_width, voxel, radius)
    for _attempt in range(max_attempts):
        pose_ref = scene.random_pose(rng)
        found = search.find_motion(rng, pose_ref)
        if found is None:
            continue
        motion, m_max = found
        fitted = search.fit(pose_ref, motion, m_max, overlap, tol)
        if fitted is None:
            continue
        m, measured = fitted
        ref, src = _render_pair(scene, pose_ref, motion.src_pose(pose_ref, m), noise, rng)
        return ref, src, np.linalg.inv(ref.pose) @ src.pose, measured
    raise SyntheticError(f"sample_pair: could not reach overlap {overlap} +/- {tol} in {max_attempts} attempts")
