"""Intel RealSense (pyrealsense2) RGB-D source: depth aligned to the colour stream.

Pipeline: ``rs.pipeline()`` with a ``rs.config()`` enabling ``depth`` (z16) and ``color`` (bgr8) at
the same size and rate (optionally ``enable_device(serial)``); ``rs.align(rs.stream.color)``
resamples every depth frame onto the colour pixel grid; the depth unit comes from the device
(``first_depth_sensor().get_depth_scale()``, metres per z16 unit, 0.001 on D4xx); the camera from
the colour stream profile's intrinsics (fx, fy, ppx, ppy, model, coeffs).

Frames: ``color`` (H, W, 3) uint8 BGR, ``depth`` (H, W) float32 metres (0 = invalid), ``timestamp``
= colour frame timestamp / 1000 in seconds (librealsense's clock, see ``meta["timestamp_domain"]``;
global time by default, i.e. host-synchronised, not ``time.monotonic()``).

Distortion models: ``none`` -> no distortion; ``brown_conrady`` -> OpenCV plumb_bob (coefficient
order k1, k2, p1, p2, k3, as documented by librealsense); ``kannala_brandt4`` -> equidistant (k1..k4).
``inverse_brown_conrady`` / ``modified_brown_conrady`` are librealsense variants (D4xx colour reports
inverse Brown-Conrady, usually with all coefficients zero): zero coefficients map exactly; non-zero
ones are mapped to plumb_bob with a logged warning (an approximation). ``ftheta`` is refused.

pyrealsense2 is optional: without it, constructing the source raises :class:`RealSenseError`
(an :class:`~dinoreg_edge.errors.InputError`) saying how to install it.
"""

from __future__ import annotations

import logging
import time
from collections.abc import Callable, Iterator
from typing import Any

import numpy as np
from pydantic import StrictBool, StrictFloat, StrictInt, StrictStr

from dinoreg_edge.calib.camera import Camera
from dinoreg_edge.devices.base import Frame, FrameSource, SourceOptions, reconnect_with_backoff
from dinoreg_edge.errors import InputError

__all__ = ["RealSenseError", "RealSenseSource", "camera_from_rs_intrinsics"]

log = logging.getLogger("dinoreg_edge.devices")

INSTALL_MESSAGE = (
    "pyrealsense2 is not installed: pip install pyrealsense2 (wheels for x86_64 / arm64 Linux, Windows, "
    "macOS); on Jetson build librealsense with -DBUILD_PYTHON_BINDINGS=ON"
)


class RealSenseError(InputError):
    """pyrealsense2 missing, no camera, or unusable data from it."""


def _import_rs() -> Any:
    try:
        import pyrealsense2 as rs
    except ImportError as exc:
        raise RealSenseError(INSTALL_MESSAGE) from exc
    return rs


def _enum_name(value: Any) -> str:
    """``rs.distortion.brown_conrady`` / ``"distortion.brown_conrady"`` / ``"brown_conrady"`` -> ``brown_conrady``."""
    name = getattr(value, "name", None)
    return str(name if name is not None else value).split(".")[-1].strip().lower()


def camera_from_rs_intrinsics(intr: Any, name: str = "realsense_color") -> Camera:
    """``rs.intrinsics`` (width, height, fx, fy, ppx, ppy, model, coeffs) -> :class:`Camera`."""
    try:
        K = np.array([[float(intr.fx), 0.0, float(intr.ppx)], [0.0, float(intr.fy), float(intr.ppy)], [0.0, 0.0, 1.0]])
        size = (int(intr.width), int(intr.height))
        coeffs = np.asarray(list(intr.coeffs), dtype=np.float64)
    except (AttributeError, TypeError, ValueError) as exc:
        raise RealSenseError(
            f"intrinsics: expected rs.intrinsics with fx, fy, ppx, ppy, width, height, coeffs ({exc})"
        ) from None
    model = _enum_name(intr.model)
    if model == "none" or not np.any(coeffs):
        return Camera(K, size, name=name)
    if model == "brown_conrady":
        return Camera(K, size, distortion=coeffs[:5], distortion_model="plumb_bob", name=name)
    if model == "kannala_brandt4":
        return Camera(K, size, distortion=coeffs[:4], distortion_model="equidistant", name=name)
    if model in ("inverse_brown_conrady", "modified_brown_conrady"):
        log.warning("realsense: %s distortion %s approximated by OpenCV plumb_bob", model, coeffs.tolist())
        return Camera(K, size, distortion=coeffs[:5], distortion_model="plumb_bob", name=name)
    raise RealSenseError(f"intrinsics: distortion model {model!r} is not supported")


def _convert(
    color_frame: Any,
    depth_frame: Any,
    depth_scale: float,
    camera: Camera | None = None,
    *,
    index: int = 0,
    source: str = "realsense",
) -> Frame:
    """Aligned librealsense colour / depth frames (duck-typed: ``get_data()``, ``get_timestamp()`` in
    ms, ``get_frame_number()``) -> :class:`Frame` with depth in metres."""
    color = np.asanyarray(color_frame.get_data())
    depth_raw = np.asanyarray(depth_frame.get_data())
    if color.ndim != 3 or color.shape[2] != 3 or color.dtype != np.uint8:
        raise RealSenseError(f"color: expected an (H, W, 3) uint8 bgr8 image, got {color.dtype} {color.shape}")
    if depth_raw.ndim != 2 or depth_raw.dtype != np.uint16:
        raise RealSenseError(f"depth: expected an (H, W) uint16 z16 image, got {depth_raw.dtype} {depth_raw.shape}")
    if depth_raw.shape != color.shape[:2]:
        raise RealSenseError(f"depth: {depth_raw.shape} is not aligned to the colour image {color.shape[:2]}")
    if camera is not None and camera.image_hw != color.shape[:2]:
        raise RealSenseError(
            f"color: {color.shape[1]}x{color.shape[0]} image but the camera is {camera.width}x{camera.height}"
        )
    if not (depth_scale > 0):
        raise RealSenseError(f"depth_scale: expected a positive number of metres per unit, got {depth_scale!r}")
    depth = (depth_raw.astype(np.float64) * float(depth_scale)).astype(np.float32)
    meta: dict[str, Any] = {
        "frame_number": int(color_frame.get_frame_number()),
        "depth_scale": float(depth_scale),
        "depth_timestamp": float(depth_frame.get_timestamp()) / 1000.0,
    }
    domain = getattr(color_frame, "get_frame_timestamp_domain", None)
    if domain is not None:
        meta["timestamp_domain"] = _enum_name(domain())
    return Frame(
        index=index,
        timestamp=float(color_frame.get_timestamp()) / 1000.0,
        color=np.array(color),
        depth=depth,
        camera=camera,
        source=source,
        meta=meta,
    )


class RealSenseOptions(SourceOptions):
    """``source.options`` of ``realsense`` (``rs_module`` and ``sleep`` are for code only)."""

    width: StrictInt = 640
    height: StrictInt = 480
    fps: StrictInt = 30
    serial: StrictStr | None = None
    timeout_ms: StrictInt = 5000
    reconnect: StrictBool = True
    initial_backoff_s: StrictFloat = 0.5
    max_backoff_s: StrictFloat = 8.0
    max_reconnect_attempts: StrictInt | None = None


class RealSenseSource(FrameSource):
    """RGB-D frames from an Intel RealSense camera (D4xx, L515, ...).

    Args:
        width, height, fps: colour and depth stream mode (both streams use it; D4xx supports 640x480 @ 30).
        serial: camera serial number (None: the first camera).
        timeout_ms: ``wait_for_frames`` timeout; a timeout counts as a lost camera.
        reconnect, initial_backoff_s, max_backoff_s, max_reconnect_attempts: as :class:`~dinoreg_edge.devices.oak.OakSource`.
        rs_module: the pyrealsense2 module (tests pass a fake); default ``import pyrealsense2``.
    """

    name = "realsense"

    def __init__(
        self,
        width: int = 640,
        height: int = 480,
        fps: int = 30,
        serial: str | None = None,
        *,
        timeout_ms: int = 5000,
        reconnect: bool = True,
        initial_backoff_s: float = 0.5,
        max_backoff_s: float = 8.0,
        max_reconnect_attempts: int | None = None,
        rs_module: Any = None,
        sleep: Callable[[float], None] = time.sleep,
    ) -> None:
        super().__init__()
        for what, v in (("width", width), ("height", height), ("fps", fps)):
            if isinstance(v, bool) or not isinstance(v, (int, np.integer)) or v <= 0:
                raise RealSenseError(f"{what}: expected a positive integer, got {v!r}")
        self.rs = rs_module if rs_module is not None else _import_rs()
        self.width, self.height, self.fps = int(width), int(height), int(fps)
        self.serial = serial
        self.timeout_ms = int(timeout_ms)
        self.reconnect = bool(reconnect)
        self.initial_backoff_s = float(initial_backoff_s)
        self.max_backoff_s = float(max_backoff_s)
        self.max_reconnect_attempts = max_reconnect_attempts
        self._sleep = sleep
        self._pipeline: Any = None
        self._align: Any = None
        self.depth_scale = 0.0
        self.camera: Camera | None = None
        self.reconnects = 0
        self._index = 0
        self._last_number: int | None = None

    def _start(self) -> None:
        rs = self.rs
        pipeline = rs.pipeline()
        config = rs.config()
        if self.serial:
            config.enable_device(str(self.serial))
        config.enable_stream(rs.stream.depth, self.width, self.height, rs.format.z16, self.fps)
        config.enable_stream(rs.stream.color, self.width, self.height, rs.format.bgr8, self.fps)
        profile = pipeline.start(config)
        try:
            self.depth_scale = float(profile.get_device().first_depth_sensor().get_depth_scale())
            intr = profile.get_stream(rs.stream.color).as_video_stream_profile().get_intrinsics()
            self.camera = camera_from_rs_intrinsics(intr)
        except BaseException:
            pipeline.stop()
            raise
        self._align = rs.align(rs.stream.color)
        self._pipeline = pipeline
        self._last_number = None

    def _open(self) -> None:
        try:
            self._start()
        except RuntimeError as exc:  # librealsense: "No device connected", "Couldn't resolve requests"
            raise RealSenseError(
                f"realsense: cannot start {self.width}x{self.height}@{self.fps} colour+depth"
                f"{' on ' + self.serial if self.serial else ''}: {exc}"
            ) from exc

    def _stop(self) -> None:
        pipeline, self._pipeline = self._pipeline, None
        if pipeline is not None:
            try:
                pipeline.stop()
            except RuntimeError as exc:
                log.debug("realsense: stop failed: %s", exc)

    def _close(self) -> None:
        self._stop()

    def stats(self) -> dict[str, int]:
        out = super().stats()
        out["reconnects"] = self.reconnects
        return out

    def _lost(self, why: str) -> None:
        log.warning("realsense: camera lost (%s)", why)
        self._stop()
        if not self.reconnect:
            raise RealSenseError(f"realsense: camera lost ({why}) and reconnect is disabled")
        reconnect_with_backoff(
            self._start,
            (RuntimeError,),
            lambda n, exc: RealSenseError(f"realsense: camera did not come back after {n} attempts ({exc})"),
            self.initial_backoff_s,
            self.max_backoff_s,
            self.max_reconnect_attempts,
            self._sleep,
            "realsense",
        )
        self.reconnects += 1

    def _frames(self) -> Iterator[Frame]:
        while True:
            if self._pipeline is None:
                self._lost("not started")
            try:
                frames = self._pipeline.wait_for_frames(self.timeout_ms)
                aligned = self._align.process(frames)
            except RuntimeError as exc:  # "Frame didn't arrive within 5000", device removed
                self._lost(str(exc))
                continue
            color, depth = aligned.get_color_frame(), aligned.get_depth_frame()
            if not color or not depth:
                self.skip_bad(f"frame {self._index}", "colour or depth missing after alignment")
                continue
            number = int(color.get_frame_number())
            if self._last_number is not None and number > self._last_number + 1:
                self.dropped_frames += number - self._last_number - 1
            self._last_number = number
            try:
                frame = _convert(
                    color,
                    depth,
                    self.depth_scale,
                    self.camera,
                    index=self._index,
                    source=f"realsense:{self.serial}" if self.serial else "realsense",
                )
            except RealSenseError as exc:
                self.skip_bad(f"frame {self._index}", str(exc))
                continue
            self._index += 1
            yield frame
