"""The synthetic scene: a procedurally furnished, textured room rendered by a numpy ray caster.

Building a scene draws its layout (:mod:`.layout`) and textures (:mod:`.atlas`) from one seeded
generator; rendering casts rays (:mod:`.raycast`), shades the hits (:mod:`.shading`) and adds
optional sensor noise (:mod:`.noise`). Camera placement and trajectories are in :mod:`.poses`,
pairs with a requested overlap in :mod:`.pairs`.
"""

from __future__ import annotations

import numpy as np

from dinoreg_edge.devices.synthetic import pairs, poses
from dinoreg_edge.devices.synthetic.atlas import build_textures
from dinoreg_edge.devices.synthetic.camera import default_intrinsics
from dinoreg_edge.devices.synthetic.frame import SyntheticFrame
from dinoreg_edge.devices.synthetic.layout import random_layout
from dinoreg_edge.devices.synthetic.noise import SensorNoise, apply_sensor_noise
from dinoreg_edge.devices.synthetic.raycast import cast
from dinoreg_edge.devices.synthetic.shading import shade
from dinoreg_edge.devices.synthetic.shapes import RoomLayout
from dinoreg_edge.devices.synthetic.validation import SyntheticError, check_K, check_pose, vec3


class SyntheticScene:
    """A procedurally furnished, textured room and a numpy ray caster for it.

    Args:
        seed: drives layout and textures (``numpy.random.default_rng(seed)``); same seed, same scene.
        width, height: image size in pixels (default 640 x 480, Kinect).
        K: (3, 3) intrinsics; default fx = fy = 585, cx = 320, cy = 240 rescaled to width x height.
        scale: multiplies the image size (and rescales K) for faster, lower-resolution rendering.
        layout: explicit geometry instead of a random one (textures still come from ``seed``).
        texel: texture resolution in metres per texel (smaller = sharper, more memory).
        max_depth: depth beyond this (metres) is reported as 0.
        num_furniture: (min, max) number of floor-standing furniture boxes of a random layout.
    """

    def __init__(
        self,
        seed: int = 0,
        width: int = 640,
        height: int = 480,
        K: np.ndarray | None = None,
        scale: float = 1.0,
        layout: RoomLayout | None = None,
        texel: float = 0.008,
        max_depth: float = 10.0,
        num_furniture: tuple[int, int] = (5, 9),
    ) -> None:
        if int(width) < 1 or int(height) < 1:
            raise SyntheticError(f"image size must be positive, got {width}x{height}")
        if not (scale > 0):
            raise SyntheticError(f"scale must be > 0, got {scale}")
        if not (texel > 0):
            raise SyntheticError(f"texel must be > 0 metres, got {texel}")
        if not (max_depth > 0):
            raise SyntheticError(f"max_depth must be > 0 metres, got {max_depth}")
        self.seed = int(seed)
        K0 = default_intrinsics(int(width), int(height)) if K is None else check_K(K)
        self.width, self.height = max(1, int(round(width * scale))), max(1, int(round(height * scale)))
        sx, sy = self.width / int(width), self.height / int(height)
        self.K = np.array(
            [
                [K0[0, 0] * sx, K0[0, 1] * sx, (K0[0, 2] + 0.5) * sx - 0.5],
                [0.0, K0[1, 1] * sy, (K0[1, 2] + 0.5) * sy - 0.5],
                [0.0, 0.0, 1.0],
            ]
        )
        self.max_depth = float(max_depth)
        rng = np.random.default_rng(self.seed)
        self.layout = random_layout(rng, num_furniture) if layout is None else layout
        self._atlas, self._room_faces, self._prims = build_textures(self.layout, rng, texel)
        self._ray_cache: dict[tuple, tuple[np.ndarray, np.ndarray]] = {}

    # --- rays ---------------------------------------------------------------------------------

    def _rays(self, K: np.ndarray, width: int, height: int) -> tuple[np.ndarray, np.ndarray]:
        """Normalised image coordinates: a (W,) = (u - cx) / fx, b (H,) = (v - cy) / fy (float32)."""
        key = (width, height, *K.ravel().tolist())
        if key not in self._ray_cache:
            a = ((np.arange(width) - K[0, 2]) / K[0, 0]).astype(np.float32)
            b = ((np.arange(height) - K[1, 2]) / K[1, 1]).astype(np.float32)
            if len(self._ray_cache) > 8:
                self._ray_cache.clear()
            self._ray_cache[key] = (a, b)
        return self._ray_cache[key]

    def _cast(self, pose: np.ndarray, K: np.ndarray, width: int, height: int) -> tuple[np.ndarray, np.ndarray]:
        """Nearest hit per pixel: t (H, W) float32 = camera z of the hit (rays have d_cam.z = 1),
        and primitive id (H, W) int16 (-1 = room, k = self._prims[k])."""
        return cast(self.layout.room_size, self._prims, pose, K, *self._rays(K, width, height))

    # --- public rendering ---------------------------------------------------------------------

    def render_depth(
        self, pose: np.ndarray, K: np.ndarray | None = None, width: int | None = None, height: int | None = None
    ) -> np.ndarray:
        """Noise-free (H, W) float32 depth in metres (0 beyond ``max_depth``) for a camera-to-world
        ``pose`` (4, 4); K / size default to the scene's camera. Cheaper than :meth:`render`."""
        pose = check_pose(pose)
        K = self.K if K is None else check_K(K)
        w = self.width if width is None else int(width)
        h = self.height if height is None else int(height)
        t, _ = self._cast(pose, K, w, h)
        return np.where(t <= self.max_depth, t, 0.0).astype(np.float32)

    def render(
        self,
        pose: np.ndarray,
        noise: SensorNoise | None = None,
        rng: np.random.Generator | None = None,
        index: int = 0,
        timestamp: float = 0.0,
    ) -> SyntheticFrame:
        """Render the scene from a camera-to-world ``pose`` (4, 4) with the scene's camera.

        Returns a :class:`SyntheticFrame` (BGR uint8 colour, float32 metre depth, K, pose). Noise-
        free unless ``noise`` is given; its draws come from ``rng`` (default: a generator seeded by
        the scene seed, so repeated calls give the same noise).
        """
        pose = check_pose(pose)
        K, W, H = self.K, self.width, self.height
        t, ids = self._cast(pose, K, W, H)
        color = shade(pose, t, ids, *self._rays(K, W, H), self.layout.room, self._room_faces, self._prims, self._atlas)
        depth = np.where(t <= self.max_depth, t, 0.0).astype(np.float32)
        if noise is not None:
            if rng is None:
                rng = np.random.default_rng([self.seed, 0x5EED])
            depth, color = apply_sensor_noise(depth, color, K, noise, rng)
        return SyntheticFrame(
            color=color, depth=depth, K=K.copy(), pose=pose.copy(), timestamp=float(timestamp), index=int(index)
        )

    # --- camera placement ---------------------------------------------------------------------

    def clearance(self, position: np.ndarray) -> float:
        """Distance (metres) from a world point to the nearest wall, floor, ceiling or object."""
        p = vec3(position, "position")
        L = self.layout.room_size
        d = min(float(np.min(p)), float(np.min(L - p)))
        for prim in self.layout.objects():
            d = min(d, prim.distance(p))
        return d

    def is_free(self, position: np.ndarray, clearance: float = 0.3) -> bool:
        """True when ``position`` is inside the room, at least ``clearance`` metres from everything."""
        return self.clearance(position) >= clearance

    def random_pose(
        self, rng: np.random.Generator | None = None, clearance: float = 0.3, max_tries: int = 2000
    ) -> np.ndarray:
        """(4, 4) camera-to-world pose inside the room (free of objects by ``clearance`` m, height
        0.9-1.9 m, 0.5 m from the walls) looking at furniture (75 %) or a wall / floor point, with a
        small random roll; views with a median depth under 0.8 m are redrawn. ``rng`` defaults to a
        generator seeded by the scene seed (so repeated calls without it give the same pose)."""
        return poses.random_pose(self, rng, clearance, max_tries)

    # --- pairs with controlled overlap --------------------------------------------------------

    def sample_pair(
        self,
        overlap: float,
        rng: np.random.Generator | None = None,
        tol: float = 0.03,
        noise: SensorNoise | None = None,
        voxel: float = 0.025,
        radius: float = 0.0375,
        max_attempts: int = 30,
        search_width: int = 160,
    ) -> tuple[SyntheticFrame, SyntheticFrame, np.ndarray, float]:
        """Two views whose overlap (:func:`compute_overlap`, src -> ref) is ``overlap`` +/- ``tol``.

        The src camera is the ref camera moved by ``m`` times a random motion: an orbit about a
        point on the ref optical axis (30-100 % of the median depth away; 60-150 deg, axis mostly
        vertical), an extra rotation (5-40 deg, little roll) and a translation (0.1-0.8 m); the
        src camera must stay 0.25 m clear of everything. ``m`` in [0, 1] is bisected on cheap low-
        resolution depth (``search_width`` pixels wide) for a goal corrected by the full-vs-low
        resolution bias, until the full-resolution overlap is within ``tol``; a new ref pose and
        motion are drawn when that fails (SyntheticError after ``max_attempts``). The ref pose comes
        from :meth:`random_pose`; ``rng`` defaults to a generator seeded by the scene seed.
        Overlaps from about 0.1 to 0.9 are reachable.

        Returns:
            ref, src frames (indices 0, 1; timestamps 0 s and 1 s), ``T_src_to_ref`` (4, 4)
            = inv(ref.pose) @ src.pose, and the measured overlap, computed on the noise-free full-
            resolution depth (equal to ``compute_overlap(ref.depth, src.depth, K, T)`` without noise).
        """
        return pairs.sample_pair(self, overlap, rng, tol, noise, voxel, radius, max_attempts, search_width)

    # --- trajectories -------------------------------------------------------------------------

    def smooth_trajectory(
        self,
        num_frames: int,
        fps: float = 30.0,
        rng: np.random.Generator | None = None,
        linear_speed: float = 0.25,
        angular_speed: float = 20.0,
        clearance: float = 0.25,
        max_tries: int = 200,
    ) -> np.ndarray:
        """(num_frames, 4, 4) camera-to-world poses along a smooth path sampled at ``fps``.

        The position follows a Lissajous-like curve inside the free part of the room (peak speed
        about ``linear_speed`` m/s); the camera pans at about ``angular_speed`` deg/s, tilted to look
        at furniture height near the wall ahead, like a person scanning the room. Every pose keeps
        ``clearance`` metres from walls and objects (the curve is redrawn, smaller, until it does).
        """
        return poses.smooth_trajectory(self, num_frames, fps, rng, linear_speed, angular_speed, clearance, max_tries)
