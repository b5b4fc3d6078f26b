"""A stream's poses: the keyframe, the world pose of each frame and the motion prior. Pure bookkeeping
over a :class:`~dinoreg_edge.runtime.pipeline.StreamRegistrar` (no I/O), shared by ``run`` and ``profile``.

World poses: the first frame is the world origin and the first keyframe; a registered frame's pose is
the keyframe's pose times its registration; a failed one holds the last pose (tracking lost) and, as
the :class:`KeyframePolicy` asks, re-anchors there as the new keyframe.

Motion prior (for tracking, :mod:`runtime.tracking`): constant velocity,
``T_world_pred = T_last @ inv(T_prev) @ T_last`` from the last two registered frames, or the last
pose when only one is known, expressed against the keyframe.

When tracking refuses a prediction against an older keyframe, the last registered frame becomes the
keyframe (it is still in the stream cache, and its pose is known) and the frame is tracked against
it; only when that fails too does the model register it. A keyframe is thus kept as long as frames
track against it, and each hop is as short as tracking needs (fewer hops: less drift).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np

from dinoreg_edge.core.transforms import invert_transform
from dinoreg_edge.runtime.pipeline import PreparedFrame, RegistrationResult, StreamRegistrar


@dataclass(frozen=True)
class KeyframePolicy:
    """When a registered frame becomes the new keyframe (``deploy.yaml``'s ``keyframe`` section,
    :meth:`from_config`; the defaults live there)."""

    min_inliers: int  # fewer inliers against the keyframe -> new keyframe
    min_confidence: float  # inlier ratio (an overlap proxy)
    max_interval: int  # frames after which a new keyframe is taken anyway
    min_tracked_overlap: float = 0.7  # a tracked frame overlapping the keyframe less -> new keyframe

    @classmethod
    def from_config(cls, config: Any) -> KeyframePolicy:
        """From an object with the four fields (``app.deploy_config.KeyframeConfig``)."""
        return cls(config.min_inliers, config.min_confidence, config.max_interval, config.min_tracked_overlap)

    def new_keyframe(
        self, ok: bool, inliers: int, confidence: float, since_keyframe: int, tracked: bool = False
    ) -> bool:
        """Whether the frame just registered against the keyframe becomes the next keyframe: when the
        registration failed, is weak (too few inliers, too low an inlier ratio; for a tracked frame,
        ``confidence`` is its overlap with the keyframe, against ``min_tracked_overlap``), or the
        keyframe is ``max_interval`` frames old (``since_keyframe`` counts this frame)."""
        weak = (
            confidence < self.min_tracked_overlap
            if tracked
            else (inliers < self.min_inliers or confidence < self.min_confidence)
        )
        return not ok or weak or since_keyframe >= self.max_interval


@dataclass
class TrackStep:
    """One frame's outcome: its world pose (4, 4), the registration (None for the first frame), the
    keyframe it was registered against, whether it became the keyframe, and whether the keyframe
    moved to the last registered frame first (``rekeyed``)."""

    T_world: np.ndarray
    result: RegistrationResult | None
    keyframe: Any
    new_keyframe: bool
    rekeyed: bool = False


class StreamTracker:
    """Registers each added frame against the current keyframe and keeps the world poses."""

    def __init__(self, stream: StreamRegistrar, policy: KeyframePolicy) -> None:
        self.stream, self.policy = stream, policy
        self.key_id: Any = None
        self.T_world_key = np.eye(4)
        self.since_key = 0
        self._registered: list[np.ndarray] = []  # world poses of the last two registered frames
        self._last_id: Any = None  # the last registered frame (or the keyframe)

    def _take_keyframe(self, key_id: Any, T_world: np.ndarray) -> None:
        self.key_id, self.T_world_key, self.since_key = key_id, T_world, 0
        self.stream.pin(key_id)

    def prior(self) -> np.ndarray | None:
        """The predicted pose (4, 4) of the next frame against the keyframe (None before any frame)."""
        if not self._registered:
            return None
        last = self._registered[-1]
        predicted = last if len(self._registered) < 2 else last @ invert_transform(self._registered[-2]) @ last
        return invert_transform(self.T_world_key) @ predicted

    def step(self, key_id: Any, frame: PreparedFrame) -> TrackStep:
        """Add ``frame`` under ``key_id`` and register it against the keyframe."""
        self.stream.add_prepared(key_id, frame)
        if self.key_id is None:
            self._take_keyframe(key_id, np.eye(4))
            self._registered, self._last_id = [np.eye(4)], key_id
            return TrackStep(np.eye(4), None, key_id, True)
        prior = self.prior()
        hop = (
            prior is not None
            and self.stream.tracking != "off"
            and self._last_id != self.key_id
            and self._last_id in self.stream.frames
        )
        result = self.stream.register(self.key_id, key_id, prior, model=not hop)
        rekeyed = False
        if hop and not result.ok:  # re-anchor at the last registered frame and track against it
            self._take_keyframe(self._last_id, self._registered[-1])
            result, rekeyed = self.stream.register(self.key_id, key_id, self.prior()), True
        self.since_key += 1
        keyframe = self.key_id
        if result.ok:
            T_world = self.T_world_key @ result.T
            self._registered = (self._registered + [T_world])[-2:]
            self._last_id = key_id
        else:  # tracking lost: hold the last pose and re-anchor here; the motion is unknown now
            T_world = self._registered[-1] if self._registered else self.T_world_key
            self._registered, self._last_id = [T_world], key_id
        new = self.policy.new_keyframe(result.ok, result.inliers, result.confidence, self.since_key, result.tracked)
        if new:
            self._take_keyframe(key_id, T_world)
        return TrackStep(T_world, result, keyframe, new, rekeyed)
