"""Camera placement in a scene: free-space bounds, random unobstructed views and smooth trajectories."""

from __future__ import annotations

import math
from typing import TYPE_CHECKING

import numpy as np

from dinoreg_edge.devices.synthetic.camera import default_intrinsics, look_at
from dinoreg_edge.devices.synthetic.validation import SyntheticError

if TYPE_CHECKING:
    from dinoreg_edge.devices.synthetic.scene import SyntheticScene


def free_box(room_size: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(lo, hi) world corners of where a camera may stand: 0.5 m from the walls, 0.9-1.9 m high."""
    L = room_size
    lo = np.array([0.5, 0.5, 0.9])
    hi = np.array([L[0] - 0.5, L[1] - 0.5, min(1.9, L[2] - 0.4)])
    return lo, hi


def view_ok(scene: SyntheticScene, pose: np.ndarray, min_median: float = 0.8) -> bool:
    """A cheap 40x30 depth preview: reject views blocked by something close."""
    K = default_intrinsics(40, 30)
    d = scene.render_depth(pose, K, 40, 30)
    v = d[d > 0]
    return v.size > 0.9 * d.size and float(np.median(v)) >= min_median and float(np.mean(v < 0.4)) < 0.1


def random_pose(
    scene: SyntheticScene, rng: np.random.Generator | None = None, clearance: float = 0.3, max_tries: int = 2000
) -> np.ndarray:
    """See :meth:`SyntheticScene.random_pose`."""
    rng = np.random.default_rng([scene.seed, 1]) if rng is None else rng
    lo, hi = free_box(scene.layout.room_size)
    L = scene.layout.room_size
    objects = scene.layout.objects()
    for _ in range(max_tries):
        p = rng.uniform(lo, hi)
        if not scene.is_free(p, clearance):
            continue
        if objects and rng.random() < 0.75:
            prim = objects[int(rng.integers(len(objects)))]
            c = prim.corners().mean(axis=0)
        else:
            c = rng.uniform([0, 0, 0.2], [L[0], L[1], min(1.8, L[2])])
        target = c + rng.normal(0, 0.2, 3)
        f = target - p
        dist = np.linalg.norm(f)
        if dist < 0.8 or not (-0.8 < f[2] / dist < 0.3):
            continue
        pose = look_at(p, target, roll=float(rng.uniform(-0.08, 0.08)))
        if view_ok(scene, pose):
            return pose
    raise SyntheticError(f"random_pose: no free, unobstructed camera pose found in {max_tries} tries")


def smooth_trajectory(
    scene: SyntheticScene,
    num_frames: int,
    fps: float = 30.0,
    rng: np.random.Generator | None = None,
    linear_speed: float = 0.25,
    angular_speed: float = 20.0,
    clearance: float = 0.25,
    max_tries: int = 200,
) -> np.ndarray:
    """See :meth:`SyntheticScene.smooth_trajectory`."""
    if num_frames < 1:
        raise SyntheticError(f"num_frames must be >= 1, got {num_frames}")
    if not fps > 0:
        raise SyntheticError(f"fps must be > 0, got {fps}")
    rng = np.random.default_rng([scene.seed, 3]) if rng is None else rng
    lo, hi = free_box(scene.layout.room_size)
    tsec = np.arange(num_frames) / float(fps)
    for attempt in range(max_tries):
        shrink = 0.97**attempt
        centre = rng.uniform(lo, hi)
        amp = np.minimum(centre - lo, hi - centre) * rng.uniform(0.5, 1.0, 3) * shrink
        amp = np.maximum(amp, 1e-3)
        freq = linear_speed / (2 * math.pi * np.maximum(amp, 0.05)) * rng.uniform(0.4, 0.7, 3)
        phase = rng.uniform(0, 2 * math.pi, 3)
        pos = centre + amp * np.sin(2 * math.pi * freq * tsec[:, None] + phase)
        if not all(scene.is_free(p, clearance) for p in pos):
            continue
        yaw0 = rng.uniform(0, 2 * math.pi)
        spin = math.radians(angular_speed) * (1 if rng.random() < 0.5 else -1)
        wob = rng.uniform(0, 2 * math.pi, 3)
        yaw = yaw0 + spin * tsec + 0.2 * np.sin(0.4 * tsec + wob[0])
        roll = math.radians(3.0) * np.sin(0.7 * tsec + wob[2])
        L = scene.layout.room_size
        poses = np.empty((num_frames, 4, 4))
        for i in range(num_frames):
            c, sn = math.cos(yaw[i]), math.sin(yaw[i])
            # Gaze at furniture height near the wall ahead (where the furniture stands), so the
            # view tilts down more when that wall is close instead of staring at bare wall.
            with np.errstate(divide="ignore"):
                exits = [
                    (L[0] - pos[i, 0]) / c if c > 0 else -pos[i, 0] / c if c < 0 else np.inf,
                    (L[1] - pos[i, 1]) / sn if sn > 0 else -pos[i, 1] / sn if sn < 0 else np.inf,
                ]
            reach = max(min(exits) - 0.6, 0.6)
            z_target = 0.7 + 0.25 * math.sin(0.5 * tsec[i] + wob[1])
            pitch = min(max(math.atan2(z_target - pos[i, 2], reach), math.radians(-60)), math.radians(5))
            f = np.array([math.cos(pitch) * c, math.cos(pitch) * sn, math.sin(pitch)])
            poses[i] = look_at(pos[i], pos[i] + f, roll=float(roll[i]))
        return poses
    raise SyntheticError(f"smooth_trajectory: no collision-free path found in {max_tries} tries")
