"""A run's frames through the stream: the source's frame in, one ``frames.jsonl`` record out.

:meth:`StreamSession.process` turns one frame into one ``frames.jsonl`` record and (unless the frame is
bad) one trajectory pose. A bad frame (an ``InputError``) is counted and skipped, any other error is
counted and logged; the stream goes on either way, except when an output cannot be written
(:class:`~dinoreg_edge.app.run_outputs.OutputError`: the recording, on a full disk), which stops it.
The record of a dropped frame names the cause (``dropped``: ``bad_frame`` or ``error``).
"""

from __future__ import annotations

import logging
import time
import traceback
from collections.abc import Callable
from typing import Any

import numpy as np

from dinoreg_edge.app.run_outputs import OutputError
from dinoreg_edge.app.run_stats import RunStats
from dinoreg_edge.errors import InputError
from dinoreg_edge.runtime.frames import FrameInput, LidarInput, RgbdInput
from dinoreg_edge.runtime.stream import StreamRegistrar, StreamStep

log = logging.getLogger("dinoreg_edge.app.run")

# frames.jsonl's name for where a pose came from (RegistrationResult.method): the model is "model"
RECORD_METHODS = {"learned": "model", "tracked": "tracked", "classical": "classical"}


class StreamSession:
    """Feeds each frame of a source to a :class:`~dinoreg_edge.runtime.stream.StreamRegistrar`
    (``stream``, which owns the keyframes, tracking and world poses) and turns its outcome into one
    ``frames.jsonl`` record and the run's counts. ``calibration`` (deploy.yaml's, an
    :class:`~dinoreg_edge.runtime.intrinsics.ImageCalibration`) replaces each frame's own camera,
    matched to the frame's image size: a frame it cannot be for is a bad frame.
    """

    def __init__(
        self,
        stream: StreamRegistrar,
        stats: RunStats,
        latency_budget_ms: float,
        calibration: Any = None,
        recorder: Any = None,
    ) -> None:
        self.stream = stream
        self.stats, self.latency_budget_ms = stats, latency_budget_ms
        self.calibration, self.recorder = calibration, recorder

    def process(self, frame: Any, write_pose: Callable[[float, np.ndarray], None]) -> dict[str, Any]:
        """One frame in: its record out (``write_pose(timestamp, T_world)`` is called for a good frame)."""
        stats = self.stats
        stats.frames_in += 1
        t0 = time.perf_counter()
        record: dict[str, Any] = {"index": int(frame.index), "timestamp": float(frame.timestamp)}
        try:
            write_pose(frame.timestamp, self._track(frame, record))
            stats.processed += 1
        except OutputError:
            raise  # the outputs are gone: the run stops (and undoes this frame's counts)
        except InputError as exc:
            stats.bad_frames += 1
            record.update(status="skipped", reason=str(exc), dropped="bad_frame")
            log.warning("frame %s skipped: %s", frame.index, exc)
        except Exception as exc:  # a stream never dies on one frame; the log keeps the details
            stats.errors += 1
            record.update(status="error", reason=f"{type(exc).__name__}: {exc}", dropped="error")
            log.error("frame %s failed:\n%s", frame.index, traceback.format_exc())
        latency = (time.perf_counter() - t0) * 1e3
        record["latency_ms"] = round(latency, 2)
        stats.latency_ms_sum += latency
        stats.latency_ms_max = max(stats.latency_ms_max, latency)
        if latency > self.latency_budget_ms:
            stats.over_budget += 1
        return record

    def _record(self, frame: Any) -> None:
        """Write the frame to the recording, if one is kept (a full disk stops the stream)."""
        if self.recorder is None or not frame.is_rgbd:
            return
        try:
            self.recorder.write(frame)
        except OSError as exc:  # disk full: the recorder keeps its folder consistent, the stream stops
            raise OutputError(f"recording {getattr(self.recorder, 'folder', '')}: {exc.strerror or exc}") from None

    def _inputs(self, frame: Any) -> FrameInput:
        """The source's frame as the runtime's input, with deploy.yaml's calibration where it has one
        (matched to the frame's image size: scaled for a uniform resize, else the frame is bad)."""
        calibration, camera = self.calibration, frame.camera
        if calibration is not None:
            image = frame.color if frame.color is not None else frame.depth
            camera = calibration.camera_for(None if image is None else (image.shape[1], image.shape[0]))
        if camera is None:
            raise InputError("frame has no camera calibration (set 'calibration' in deploy.yaml)")
        if frame.is_rgbd:
            return RgbdInput(frame.color, frame.depth, camera.K)
        T_cl = getattr(calibration, "T_cam_lidar", None)
        T_cl = T_cl if T_cl is not None else frame.T_cam_lidar
        return LidarInput(frame.color, frame.points, camera.K, T_cl, (camera.height, camera.width))

    def _track(self, frame: Any, record: dict[str, Any]) -> np.ndarray:
        """The frame's world pose; fills the record's registration fields."""
        self._record(frame)
        step = self.stream.register_frame(self._inputs(frame), key=frame.index)
        self._fill_record(record, step)
        return step.T_world

    def _fill_record(self, record: dict[str, Any], step: StreamStep) -> None:
        """The record's registration fields and the run's counts for one frame's outcome."""
        result = step.result
        if result is None:
            record.update(status="keyframe", keyframe=int(step.keyframe))
        else:
            record.update(
                status=result.status,
                reason=result.reason,
                keyframe=int(step.keyframe),
                method=RECORD_METHODS.get(result.method, result.method),
                inliers=int(result.inliers),
                confidence=round(result.confidence, 4),
                T_key=np.round(result.T, 6).tolist(),
                timings_ms={k: round(v, 2) for k, v in result.timings_ms.items()},
            )
            if result.tracking is not None and not result.tracked:
                record["tracking_refused"] = result.tracking["reason"]
            if not result.tracked:
                record["model_scale"] = float(result.model_scale)
                if result.first_model_scale is not None:
                    record["first_model_scale"] = float(result.first_model_scale)
            if result.ok:
                self.stats.registered += 1
                self.stats.tracked += int(result.tracked)
            else:
                self.stats.failed += 1
            if step.new_keyframe:
                record["new_keyframe"] = True
        if step.new_keyframe:
            self.stats.keyframes += 1
