"""One stream of frames: :meth:`StreamRegistrar.register_frame` (docs/design.md, "The stream").

Each frame goes through the same named steps: prepare it (lazily when tracking is on: only what
tracking needs), keep it in the stream's cache, register it against the keyframe (tracking first:
verify the predicted motion by ICP; the model only when that fails), then update the world poses and
the keyframe. ``run``, ``profile --stream`` and ``bench trajectory`` only loop over this object.

World poses: the first frame is the world origin and the first keyframe; a registered frame's pose is
the keyframe's pose times its registration; a failed one holds the last pose (tracking lost) and, as
the :class:`KeyframePolicy` asks, re-anchors there as the new keyframe.

Motion prior (for tracking, :mod:`runtime.tracking`): constant velocity,
``T_world_pred = T_last @ inv(T_prev) @ T_last`` from the last two registered frames, or the last
pose when only one is known, expressed against the keyframe.

When tracking refuses a prediction against an older keyframe, the last registered frame becomes the
keyframe (it is still in the cache, and its pose is known) and the frame is tracked against it; only
when that fails too does the model register it. A keyframe is thus kept as long as frames track
against it, and each hop is as short as tracking needs (fewer hops: less drift).
"""

from __future__ import annotations

import itertools
from collections.abc import Hashable
from dataclasses import dataclass
from typing import Any

import numpy as np

from dinoreg_edge.core.transforms import invert_transform
from dinoreg_edge.errors import InputError
from dinoreg_edge.runtime.frames import FrameInput, PreparedFrame, RgbdInput
from dinoreg_edge.runtime.pipeline import Registrar
from dinoreg_edge.runtime.result import FrameStages, RegistrationResult
from dinoreg_edge.runtime.settings import TrackingMode, parse_mode
from dinoreg_edge.runtime.stage_timer import StageTimer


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


@dataclass(frozen=True)
class StreamStep:
    """One frame's outcome.

    Attributes:
        key: the frame's key in the stream.
        T_world: (4, 4) its world pose (camera -> world of the first frame).
        result: its registration against the keyframe (None for the stream's first frame).
        keyframe: the key of the keyframe it was registered against (its own for the first frame).
        new_keyframe: whether it became the keyframe.
        rekeyed: whether the keyframe moved to the last registered frame first (a refused prediction).
        frame: the prepared frame (its stage timings, its model stages if they ran).
    """

    key: Any
    T_world: np.ndarray
    result: RegistrationResult | None
    keyframe: Any
    new_keyframe: bool
    rekeyed: bool = False
    frame: PreparedFrame | None = None


class StreamRegistrar:
    """Registers each frame of a stream against its keyframe and keeps the world poses.

    Args:
        registrar: the :class:`Registrar` (its settings' ``tracking`` mode, unless ``tracking`` is given).
        policy: when a frame becomes the keyframe.
        capacity: frames kept in the cache (the keyframe is always kept); at least 2.
        tracking: override of the registrar's tracking mode ('icp' or 'off').
    """

    def __init__(
        self,
        registrar: Registrar,
        policy: KeyframePolicy,
        capacity: int = 3,
        tracking: TrackingMode | str | None = None,
    ) -> None:
        self.registrar, self.policy = registrar, policy
        self.capacity = max(2, int(capacity))
        self.tracking = parse_mode("tracking", registrar.settings.tracking if tracking is None else tracking)
        self.frames: dict[Any, PreparedFrame] = {}  # the cache, oldest first
        self.key_id: Any = None
        self.T_world_key = np.eye(4)
        self.since_key = 0
        self._registered: list[np.ndarray] = []  # world poses of the last two registered frames
        self._last_id: Any = None  # the last registered frame (or the keyframe)
        self._keys = itertools.count()

    @property
    def tracks(self) -> bool:
        return self.tracking is TrackingMode.ICP

    def register_frame(self, inputs: FrameInput, key: Hashable | None = None) -> StreamStep:
        """One frame in (``key``: its name in the stream, default a counter): its world pose out.

        The result's timings hold this frame's own stages, the pair's, and any of the keyframe's
        stages that ran in this call (a lazily prepared keyframe's model stages).
        """
        key = next(self._keys) if key is None else key
        frame = self._prepare(inputs)
        self._store(key, frame)
        if self.key_id is None:
            return self._first_frame(key, frame)
        result, rekeyed = self._register_against_keyframe(key)
        return self._update_poses(key, frame, result, rekeyed)

    # ------------------------------------------------------------------ steps
    def _prepare(self, inputs: FrameInput) -> PreparedFrame:
        """The frame prepared lazily (what tracking needs) when tracking may spare the model its stages."""
        lazy = self.tracks and isinstance(inputs, RgbdInput) and inputs.T_color_depth is None
        return self.registrar.prepare(inputs, lazy=lazy)

    def _store(self, key: Any, frame: PreparedFrame) -> None:
        """Cache ``frame``; drop the oldest frame that is neither the keyframe nor this one when full."""
        self.frames[key] = frame
        while len(self.frames) > self.capacity:
            victim = next(k for k in self.frames if k != self.key_id and k != key)
            del self.frames[victim]

    def _first_frame(self, key: Any, frame: PreparedFrame) -> StreamStep:
        self._take_keyframe(key, np.eye(4))
        self._registered, self._last_id = [np.eye(4)], key
        return StreamStep(key, np.eye(4), None, key, True, frame=frame)

    def _register_against_keyframe(self, key: Any) -> tuple[RegistrationResult, bool]:
        """The frame against the keyframe: tracked from the motion prior when tracking is on; a refused
        prediction against an older keyframe moves the keyframe to the last registered frame and
        tries again there (the model allowed); else the model registers it."""
        prior = self.prior()
        hop = prior is not None and self.tracks and self._last_id != self.key_id and self._last_id in self.frames
        result = self.register_pair(self.key_id, key, prior, model=not hop)
        if not (hop and not result.ok):
            return result, False
        self._take_keyframe(self._last_id, self._registered[-1])
        return self.register_pair(self.key_id, key, self.prior()), True

    def _update_poses(self, key: Any, frame: PreparedFrame, result: RegistrationResult, rekeyed: bool) -> StreamStep:
        """The frame's world pose, the motion history and the keyframe after its registration."""
        self.since_key += 1
        keyframe = self.key_id
        if result.ok:
            T_world = self.T_world_key @ result.T
            self._registered = (self._registered + [T_world])[-2:]
        else:  # tracking lost: hold the last pose and re-anchor here; the motion is unknown now
            T_world = self._registered[-1] if self._registered else self.T_world_key
            self._registered = [T_world]
        self._last_id = key
        new = self.policy.new_keyframe(result.ok, result.inliers, result.confidence, self.since_key, result.tracked)
        if new:
            self._take_keyframe(key, T_world)
        return StreamStep(key, T_world, result, keyframe, new, rekeyed, frame)

    def _take_keyframe(self, key: Any, T_world: np.ndarray) -> None:
        self.key_id, self.T_world_key, self.since_key = key, T_world, 0

    # ------------------------------------------------------------------ pair and prior
    def prior(self) -> np.ndarray | None:
        """The predicted pose (4, 4) of the next frame against the keyframe (None before any frame)."""
        if not self._registered:
            return None
        last = self._registered[-1]
        predicted = last if len(self._registered) < 2 else last @ invert_transform(self._registered[-2]) @ last
        return invert_transform(self.T_world_key) @ predicted

    def register_pair(
        self, ref_key: Any, src_key: Any, T_prior: np.ndarray | None = None, model: bool = True
    ) -> RegistrationResult:
        """Cached ``src`` against cached ``ref``: by tracking from ``T_prior`` (4, 4, src -> ref) when
        tracking is on and a prior is given, else (or when tracking refuses the prediction) by the
        model; with ``model=False`` a refused prediction comes back ``failed`` (its reason says why).

        The result reports the source frame's stages and those of the reference run in this call.
        """
        try:
            ref, src = self.frames[ref_key], self.frames[src_key]
        except KeyError as exc:
            raise InputError(f"frame {exc.args[0]!r} is not in the stream cache") from None
        ref_mark, timer, outcome = ref.timer.mark(), StageTimer(), None
        if self.tracks and T_prior is not None and ref.icp_cloud is not None and src.icp_cloud is not None:
            with timer.stage("tracking"):  # with the keyframe's ICP target, built once
                outcome = self.registrar.track(ref, src, T_prior)
            if outcome.accepted:
                result = RegistrationResult.from_tracking(outcome, timer.ms)
                return result.with_timings(FrameStages(ref.timer.since(ref_mark), src.timer.ms))
            if not model:
                result = RegistrationResult.failed(f"tracking refused the predicted pose: {outcome.reason}")
                return result.with_timings(FrameStages({}, src.timer.ms), timer.ms, outcome.to_json())
        result = self.registrar.register(ref, src)
        frames = FrameStages(ref.timer.since(ref_mark), src.timer.ms)
        return result.with_timings(frames, timer.ms, None if outcome is None else outcome.to_json())
