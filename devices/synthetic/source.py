"""A :class:`FrameSource` of synthetic frames along a smooth trajectory through one scene."""

from __future__ import annotations

from collections.abc import Iterator

import numpy as np
from pydantic import StrictBool, StrictFloat, StrictInt

from dinoreg_edge.calib.camera import Camera
from dinoreg_edge.devices.base import Frame, FrameSource, SourceOptions
from dinoreg_edge.devices.synthetic.frame import SyntheticFrame
from dinoreg_edge.devices.synthetic.noise import SensorNoise
from dinoreg_edge.devices.synthetic.scene import SyntheticScene
from dinoreg_edge.devices.synthetic.validation import SyntheticError


class SyntheticOptions(SourceOptions):
    """``source.options`` of ``synthetic`` (``noise``: a mapping of :class:`SensorNoise` fields, ``{}``
    for the defaults; ``scene`` is for code only)."""

    num_frames: StrictInt = 100
    seed: StrictInt = 0
    fps: StrictFloat = 30.0
    noise: SensorNoise | None = None
    width: StrictInt = 640
    height: StrictInt = 480
    scale: StrictFloat = 1.0
    linear_speed: StrictFloat = 0.25
    angular_speed: StrictFloat = 20.0
    realtime: StrictBool = False


class SyntheticSource(FrameSource):
    """A :class:`~dinoreg_edge.devices.base.FrameSource` of synthetic RGB-D frames along a smooth
    trajectory through one synthetic scene.

    Yields :class:`~dinoreg_edge.devices.base.Frame` objects: ``color`` (H, W, 3) uint8 BGR,
    ``depth`` (H, W) float32 metres, ``camera`` the scene's pinhole :class:`Camera` (no
    distortion), ``pose`` the (4, 4) ground-truth camera-to-world transform, ``timestamp`` i / fps
    seconds, ``source`` ``"synthetic:<seed>"``.

    Args:
        num_frames: length of the sequence.
        seed: scene seed (layout, textures) and trajectory / noise seed.
        fps: frame rate; frame i has timestamp i / fps seconds.
        noise: optional sensor noise (seeded per frame from ``seed``: iterating twice gives
            identical frames).
        scene: reuse an existing scene instead of building one from ``seed``.
        width, height, scale: camera of a scene built here (ignored with ``scene``).
        realtime: deliver frame i no earlier than i / fps seconds after the start (a live camera's pace).
        linear_speed, angular_speed: trajectory speeds (m/s, deg/s), see
            :meth:`SyntheticScene.smooth_trajectory`.

    ``open`` / ``close`` do nothing; ``dropped_frames`` and ``bad_frames`` stay 0.
    """

    name = "synthetic"

    def __init__(
        self,
        num_frames: int = 100,
        seed: int = 0,
        fps: float = 30.0,
        noise: SensorNoise | None = None,
        scene: SyntheticScene | None = None,
        width: int = 640,
        height: int = 480,
        scale: float = 1.0,
        linear_speed: float = 0.25,
        angular_speed: float = 20.0,
        realtime: bool = False,
    ) -> None:
        super().__init__()
        self.realtime = bool(realtime)  # pace frames at ``fps`` like a live camera
        self.scene = scene if scene is not None else SyntheticScene(seed, width, height, scale=scale)
        self.seed = int(seed)
        self.fps = float(fps)
        self.noise = noise
        self.num_frames = int(num_frames)
        self.poses = self.scene.smooth_trajectory(
            self.num_frames,
            self.fps,
            np.random.default_rng([self.seed, 4]),
            linear_speed=linear_speed,
            angular_speed=angular_speed,
        )
        self.camera = Camera(
            K=self.scene.K, image_size=(self.scene.width, self.scene.height), name=f"synthetic{self.seed}"
        )

    @property
    def K(self) -> np.ndarray:
        """(3, 3) intrinsics of every frame."""
        return self.scene.K

    def __len__(self) -> int:
        return self.num_frames

    def render(self, i: int) -> SyntheticFrame:
        """The raw rendered frame ``i`` (0 <= i < len): deterministic, independent of iteration order."""
        if not 0 <= i < self.num_frames:
            raise SyntheticError(f"frame index {i} out of range [0, {self.num_frames})")
        rng = np.random.default_rng([self.seed, 5, i]) if self.noise is not None else None
        return self.scene.render(self.poses[i], self.noise, rng, index=i, timestamp=i / self.fps)

    def frame(self, i: int) -> Frame:
        """Frame ``i`` as a :class:`Frame` (same content as :meth:`render`)."""
        f = self.render(i)
        return Frame(
            index=f.index,
            timestamp=f.timestamp,
            color=f.color,
            depth=f.depth,
            camera=self.camera,
            pose=f.pose,
            source=f"synthetic:{self.seed}",
        )

    def _frames(self) -> Iterator[Frame]:
        import time

        start = time.monotonic()
        for i in range(self.num_frames):
            if self.realtime:
                delay = start + i / self.fps - time.monotonic()
                if delay > 0:
                    time.sleep(delay)
            yield self.frame(i)
