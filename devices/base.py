"""The frame-source interface every device adapter and replay reader implements.

A source is a context manager and an iterator of :class:`Frame`. It never raises on one bad frame:
it logs it, counts it in ``bad_frames`` and goes on; frames the device itself lost (timestamps
skipping, queue overflow) are counted in ``dropped_frames``.
"""

from __future__ import annotations

import abc
import logging
import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from pydantic import BaseModel, ConfigDict

from dinoreg_edge.calib.camera import Camera

log = logging.getLogger("dinoreg_edge.devices")


class SourceOptions(BaseModel):
    """The ``source.options`` a source type accepts from ``deploy.yaml``, typed (a subclass per source
    type, named by its :class:`~dinoreg_edge.devices.registry.SourceType`). Only keywords that a
    YAML file can give are fields; each field's default is the constructor's (tests check both). Ints
    and booleans are ``Strict*``: ``true`` is not 1 and ``"yes"`` is not a boolean. Value ranges stay
    the constructor's to check, with its own messages."""

    model_config = ConfigDict(extra="forbid")


@dataclass
class Frame:
    """One sensor frame.

    Attributes:
        index: running frame number within the source (0-based).
        timestamp: seconds (device or recording clock).
        color: (H, W, 3) uint8 BGR, or None.
        depth: (H, W) float32 metres on the colour pixel grid (0 = invalid), or None.
        points: (N, 3) float32 LiDAR points in the LiDAR frame (metres), or None.
        camera: calibration of the colour (and depth) pixel grid, or None.
        T_cam_lidar: (4, 4) LiDAR -> camera transform for LiDAR frames, or None.
        pose: (4, 4) ground-truth sensor-to-world pose (camera for RGB-D, LiDAR for LiDAR frames) or None.
        source: where it came from (file path, device id) for logs.
        meta: anything else (intensities, raw file names, ...).
    """

    index: int
    timestamp: float
    color: np.ndarray | None = None
    depth: np.ndarray | None = None
    points: np.ndarray | None = None
    camera: Camera | None = None
    T_cam_lidar: np.ndarray | None = None
    pose: np.ndarray | None = None
    source: str = ""
    meta: dict[str, Any] = field(default_factory=dict)

    @property
    def is_rgbd(self) -> bool:
        return self.depth is not None

    @property
    def is_lidar(self) -> bool:
        return self.points is not None


class FrameSource(abc.ABC):
    """Base class of frame sources: ``with source: for frame in source: ...``.

    Subclasses implement :meth:`_open`, :meth:`_frames` and optionally :meth:`_close`.
    """

    name: str = "source"

    def __init__(self) -> None:
        self.dropped_frames = 0  # frames the device / recording lost
        self.bad_frames = 0  # frames that arrived but could not be decoded (logged and skipped)
        self._opened = False

    # -- lifecycle
    def open(self) -> FrameSource:
        if not self._opened:
            self._open()
            self._opened = True
        return self

    def close(self) -> None:
        if self._opened:
            try:
                self._close()
            finally:
                self._opened = False

    def __enter__(self) -> FrameSource:
        return self.open()

    def __exit__(self, *exc: object) -> None:
        self.close()

    def __iter__(self) -> Iterator[Frame]:
        self.open()
        return self._frames()

    # -- for subclasses
    def _open(self) -> None:  # noqa: B027 (optional hook)
        """Acquire the device / check the recording (raise InputError with a clear message)."""

    def _close(self) -> None:  # noqa: B027 (optional hook)
        """Release the device."""

    @abc.abstractmethod
    def _frames(self) -> Iterator[Frame]:
        """Yield frames; call :meth:`skip_bad` for a frame that cannot be decoded."""

    def skip_bad(self, what: str, why: str, index: int | None = None) -> None:
        """Log and count one undecodable frame (``index``: the one it would have had, where the source
        numbers frames whether or not they decode, as a replay does; None for a frame never numbered)."""
        self.bad_frames += 1
        log.warning("%s: skipping %s: %s", self.name, what, why)

    def stats(self) -> dict[str, int]:
        return {"dropped_frames": self.dropped_frames, "bad_frames": self.bad_frames}


def reconnect_with_backoff(
    connect: Callable[[], None],
    errors: tuple[type[BaseException], ...],
    give_up: Callable[[int, BaseException], BaseException],
    initial_backoff_s: float,
    max_backoff_s: float,
    max_attempts: int | None = None,
    sleep: Callable[[float], None] = time.sleep,
    name: str = "device",
) -> int:
    """Call ``connect`` until it succeeds, sleeping with exponential backoff between tries.

    Args:
        connect: reopens the device; raises one of ``errors`` while it is still gone.
        give_up: builds the exception raised after ``max_attempts`` failed tries
            (``give_up(attempts, last_error)``); None attempts means try forever.
        initial_backoff_s, max_backoff_s: first delay and the cap (the delay doubles per failure).

    Returns:
        the number of attempts it took.
    """
    delay, attempts = initial_backoff_s, 0
    while True:
        sleep(delay)
        attempts += 1
        try:
            connect()
        except errors as exc:
            log.info("%s: reconnect attempt %d failed: %s", name, attempts, exc)
            if max_attempts is not None and attempts >= max_attempts:
                raise give_up(attempts, exc) from exc
            delay = min(max(delay * 2, 1e-3), max_backoff_s)
            continue
        return attempts
