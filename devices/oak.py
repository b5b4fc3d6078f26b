"""Luxonis OAK (depthai 3.x) RGB-D source: colour + stereo depth aligned to the colour camera.

Pipeline (depthai v3 API, built by :func:`build_rgbd_pipeline`)::

    Camera(CAM_A).requestOutput((W, H), BGR888i, CROP, fps, enableUndistortion) --+--> Sync["color"]
    Camera(CAM_B) / Camera(CAM_C).requestOutput(mono_size) -> StereoDepth          |
        StereoDepth.setDepthAlign(CAM_A); RVC2: colour -> StereoDepth.inputAlignTo  +--> Sync["depth"]
        RVC4 (no on-device StereoDepth alignment): StereoDepth.depth -> ImageAlign(inputAlignTo = colour)
    Sync (threshold 0.5 / fps) -> createOutputQueue()  -> host: MessageGroup {"color", "depth"}

Frames: ``color`` (H, W, 3) uint8 BGR, ``depth`` (H, W) float32 metres on the colour pixel grid
(depthai's uint16 millimetres / 1000; 0 = invalid), ``timestamp`` = ``ImgFrame.getTimestamp()``
in seconds (depthai's host-synchronised steady clock; CLOCK_MONOTONIC on Linux, the clock of
``time.monotonic()``), ``camera`` from the device calibration (see :func:`_intrinsics`).

Lost devices: depthai raises ``RuntimeError`` (X_LINK errors) or ``MessageQueue.QueueException``
(queue closed when the device or pipeline went away), or no group arrives within
``frame_timeout_s``. The source then closes the session, waits ``initial_backoff_s`` doubling up to
``max_backoff_s`` between attempts, reconnects through ``device_factory`` and goes on (counting
``reconnects``). Colour sequence-number gaps count as ``dropped_frames``.

Testable without a device: ``_convert`` and ``_intrinsics`` take duck-typed messages / calibration
handlers, and ``device_factory(source) -> OakSession`` can hand in a host-only
``dai.Pipeline(False)`` or any object with ``get(timeout_s)`` and ``close()``.
"""

from __future__ import annotations

import logging
import math
import time
from collections.abc import Callable, Iterator
from datetime import timedelta
from typing import Any, Literal

import numpy as np
from pydantic import StrictBool, StrictFloat, StrictInt, StrictStr

from dinoreg_edge.calib.camera import Camera
from dinoreg_edge.devices.base import Frame, FrameSource, SourceOptions, reconnect_with_backoff
from dinoreg_edge.errors import InputError

__all__ = [
    "OakError",
    "OakSession",
    "OakSource",
    "build_rgbd_pipeline",
    "open_oak_session",
]

log = logging.getLogger("dinoreg_edge.devices")

_INSTALL_HINT = "pip install 'depthai>=3' (or dinoreg-edge[devices])"


class OakError(InputError):
    """The OAK cannot be opened, is misconfigured, or sent data that cannot be used."""


def _import_depthai() -> Any:
    try:
        import depthai as dai
    except ImportError as exc:
        raise OakError(f"depthai is not installed: {_INSTALL_HINT}") from exc
    major = str(getattr(dai, "__version__", "0")).split(".")[0]
    if not major.isdigit() or int(major) < 3:
        raise OakError(
            f"depthai {getattr(dai, '__version__', '?')} is too old: the OAK source needs depthai 3.x ({_INSTALL_HINT})"
        )
    return dai


def _disconnect_errors() -> tuple[type[BaseException], ...]:
    """Exceptions that mean "the device / pipeline is gone" (reconnect), not "bad frame"."""
    errors: list[type[BaseException]] = [RuntimeError, ConnectionError]
    try:
        import depthai as dai

        errors.append(dai.MessageQueue.QueueException)
    except (ImportError, AttributeError):
        pass
    return tuple(errors)


def _socket(name: Any) -> Any:
    """``"CAM_A"`` -> ``dai.CameraBoardSocket.CAM_A``; anything else (or no depthai) is passed through."""
    if not isinstance(name, str):
        return name
    try:
        import depthai as dai
    except ImportError:
        return name
    try:
        return getattr(dai.CameraBoardSocket, name.strip().upper())
    except AttributeError:
        raise OakError(f"socket: unknown camera board socket {name!r}; expected CAM_A, CAM_B, ...") from None


# ---------------------------------------------------------------------------------------------- intrinsics
def _matrix(value: Any, what: str) -> np.ndarray:
    K = np.asarray(value, dtype=np.float64)
    if K.shape != (3, 3) or not np.isfinite(K).all() or K[0, 0] <= 0 or K[1, 1] <= 0:
        raise OakError(
            f"{what}: expected a 3x3 intrinsic matrix with positive focal lengths, got {np.asarray(value).tolist()}"
        )
    return K


def _to_pixel_centre_convention(K_out: np.ndarray, K_native: np.ndarray) -> np.ndarray:
    """depthai resizes K as ``S @ K - crop`` (image origin at the top-left pixel's corner); move the
    principal point to the pixel-centre convention of :meth:`Camera.scaled`: c' = c + (s - 1) / 2."""
    K = K_out.copy()
    sx = K_out[0, 0] / K_native[0, 0]
    sy = K_out[1, 1] / K_native[1, 1]
    K[0, 2] += 0.5 * sx - 0.5
    K[1, 2] += 0.5 * sy - 0.5
    return K


def _distortion(calib: Any, socket: Any) -> tuple[np.ndarray, str]:
    """(coefficients, Camera distortion model) from a CalibrationHandler-like object."""
    coeffs = np.asarray(list(calib.getDistortionCoefficients(socket)), dtype=np.float64)
    model = calib.getDistortionModel(socket) if hasattr(calib, "getDistortionModel") else "Perspective"
    name = str(getattr(model, "name", model)).split(".")[-1].lower()
    if name == "perspective":
        if coeffs.size > 8 and np.any(coeffs[8:] != 0):
            log.warning(
                "oak: ignoring thin-prism / tilt distortion terms %s (not supported by Camera)", coeffs[8:].tolist()
            )
        return coeffs[:8], "plumb_bob"
    if name == "fisheye":
        return coeffs[:4], "equidistant"
    raise OakError(f"calibration: distortion model {name!r} of {socket} is not supported (Perspective or Fisheye)")


def _intrinsics(
    calib: Any,
    socket: Any,
    size: tuple[int, int],
    *,
    undistorted: bool = True,
    keep_aspect_ratio: bool = True,
    name: str = "oak_color",
) -> Camera:
    """The colour camera of the ``size = (W, H)`` output, from the device calibration.

    ``calib`` is a ``dai.CalibrationHandler`` (``device.readCalibration()``) or anything with
    ``getCameraIntrinsics(socket[, W, H, keepAspectRatio=...])`` (and, when ``undistorted`` is
    False, ``getDistortionCoefficients`` / ``getDistortionModel``).

    Scaling convention: depthai's ``getCameraIntrinsics(socket, W, H)`` rescales the calibrated
    matrix about the image corner (K' = S K, then subtracts the centre-crop offset when
    ``keepAspectRatio`` -- the geometry of ``ImgResizeMode.CROP``). :meth:`Camera.scaled` maps image
    EDGES onto each other with pixel centres at integers (cv2.resize), i.e.
    c' = (c + 1/2) s - 1/2. Both agree on fx, fy; the principal point differs by (s - 1) / 2 pixel,
    so this function takes depthai's matrix for the requested size (which knows the crop) and
    shifts its principal point by (s - 1) / 2 with s = fx' / fx (native). For a pure rescale this
    equals ``Camera(K_native, native_size).scaled(W, H)`` exactly.

    ``undistorted``: the colour output is requested with ``enableUndistortion`` (and the aligned
    depth is undistorted too), so the returned camera has no distortion; otherwise the calibration's
    coefficients are attached (distortion does not change with resolution).
    """
    w, h = int(size[0]), int(size[1])
    try:
        K_native = _matrix(calib.getCameraIntrinsics(socket), "calibration intrinsics (native)")
        K_out = _matrix(
            calib.getCameraIntrinsics(socket, w, h, keepAspectRatio=keep_aspect_ratio),
            f"calibration intrinsics ({w}x{h})",
        )
    except RuntimeError as exc:  # depthai: "no Intrinsic matrix available for the requested cameraID"
        raise OakError(f"calibration: no intrinsics for camera {socket}: {exc}") from exc
    K = _to_pixel_centre_convention(K_out, K_native)
    if undistorted:
        return Camera(K, (w, h), name=name)
    coeffs, model = _distortion(calib, socket)
    return Camera(K, (w, h), distortion=coeffs, distortion_model=model, name=name)


def _intrinsics_from_transformation(transformation: Any, name: str = "oak_color") -> Camera | None:
    """The camera depthai reports for one frame (``ImgFrame.getTransformation()``), or None.

    Same half-pixel correction as :func:`_intrinsics` (s = fx / fx of the source sensor).
    Distortion is taken from the transformation (empty = none).
    """
    try:
        if not transformation.isValid():
            return None
        w, h = transformation.getSize()
        K_out = _matrix(transformation.getIntrinsicMatrix(), "frame intrinsics")
        K_src = _matrix(transformation.getSourceIntrinsicMatrix(), "frame source intrinsics")
        coeffs = np.asarray(list(transformation.getDistortionCoefficients()), dtype=np.float64)
        model = str(getattr(transformation.getDistortionModel(), "name", "Perspective")).lower()
    except (AttributeError, RuntimeError, OakError):
        return None
    if w <= 0 or h <= 0:
        return None
    K = _to_pixel_centre_convention(K_out, K_src)
    if coeffs.size == 0 or not np.any(coeffs):
        return Camera(K, (int(w), int(h)), name=name)
    if model == "fisheye":
        return Camera(K, (int(w), int(h)), distortion=coeffs[:4], distortion_model="equidistant", name=name)
    return Camera(K, (int(w), int(h)), distortion=coeffs[:8], distortion_model="plumb_bob", name=name)


def _cameras_differ(a: Camera, b: Camera, rel_f: float = 0.01, px: float = 2.0) -> bool:
    if a.image_size != b.image_size:
        return True
    return (
        abs(a.fx - b.fx) > rel_f * a.fx
        or abs(a.fy - b.fy) > rel_f * a.fy
        or abs(a.cx - b.cx) > px
        or abs(a.cy - b.cy) > px
    )


# ---------------------------------------------------------------------------------------------- conversion
def _seconds(td: Any) -> float:
    return float(td.total_seconds()) if hasattr(td, "total_seconds") else float(td)


def _convert(
    color_msg: Any, depth_msg: Any, camera: Camera | None = None, *, index: int = 0, source: str = "oak"
) -> Frame:
    """One synced colour / depth ``dai.ImgFrame`` pair -> :class:`Frame`.

    Colour: ``getCvFrame()`` (depthai converts NV12 / planar / RGB to interleaved BGR; grey is
    expanded to 3 channels). Depth: ``getFrame()`` must be (H, W) uint16 millimetres on the colour
    pixel grid; it becomes float32 metres with 0 = invalid. Raises :class:`OakError` on anything
    else (the source counts it as a bad frame).
    """
    import cv2

    color = np.asarray(color_msg.getCvFrame())
    if color.ndim == 2:
        color = cv2.cvtColor(color, cv2.COLOR_GRAY2BGR)
    if color.ndim != 3 or color.shape[2] != 3 or color.dtype != np.uint8:
        raise OakError(f"color: expected an (H, W, 3) uint8 BGR image, got {color.dtype} {color.shape}")
    raw = np.asarray(depth_msg.getFrame())
    if raw.ndim != 2 or raw.dtype != np.uint16:
        raise OakError(f"depth: expected (H, W) uint16 millimetres (ImgFrame RAW16), got {raw.dtype} {raw.shape}")
    if raw.shape != color.shape[:2]:
        raise OakError(
            f"depth: {raw.shape[1]}x{raw.shape[0]} is not aligned to the {color.shape[1]}x{color.shape[0]} colour "
            "image (StereoDepth must be aligned to the colour output)"
        )
    if camera is not None and camera.image_hw != color.shape[:2]:
        raise OakError(
            f"color: {color.shape[1]}x{color.shape[0]} image but the camera is {camera.width}x{camera.height}"
        )
    depth = raw.astype(np.float32) / np.float32(1000.0)
    t_color = _seconds(color_msg.getTimestamp())
    t_depth = _seconds(depth_msg.getTimestamp())
    meta = {
        "sequence_num": int(color_msg.getSequenceNum()),
        "depth_sequence_num": int(depth_msg.getSequenceNum()),
        "depth_timestamp": t_depth,
        "sync_skew_s": t_depth - t_color,
    }
    if hasattr(color_msg, "getTimestampDevice"):
        meta["device_timestamp"] = _seconds(color_msg.getTimestampDevice())
    return Frame(
        index=index,
        timestamp=t_color,
        color=np.ascontiguousarray(color),
        depth=depth,
        camera=camera,
        source=source,
        meta=meta,
    )


# ---------------------------------------------------------------------------------------------- sessions
class OakSession:
    """One live connection: a queue of synced {color, depth} message groups, the calibration, a closer.

    ``queue.get(timedelta)`` returns a ``dai.MessageGroup`` or None on timeout (depthai 3.x).
    """

    def __init__(
        self,
        queue: Any,
        calibration: Any,
        device_id: str = "",
        close: Callable[[], None] | None = None,
        color_name: str = "color",
        depth_name: str = "depth",
    ) -> None:
        self.queue = queue
        self.calibration = calibration
        self.device_id = device_id
        self._close = close
        self.color_name = color_name
        self.depth_name = depth_name

    def get(self, timeout_s: float) -> tuple[Any, Any] | None:
        group = self.queue.get(timedelta(seconds=timeout_s))
        if group is None:
            return None
        return group[self.color_name], group[self.depth_name]

    def close(self) -> None:
        if self._close is not None:
            close, self._close = self._close, None
            close()


def build_rgbd_pipeline(
    dai: Any,
    pipeline: Any,
    width: int,
    height: int,
    fps: float,
    socket: Any,
    *,
    mono_size: tuple[int, int] = (640, 400),
    preset: str = "DEFAULT",
    undistort: bool = True,
    sync_threshold_s: float | None = None,
    queue_size: int = 4,
    platform: Any = None,
) -> Any:
    """Add colour + aligned stereo depth + Sync to ``pipeline``; return the host output queue."""
    color = pipeline.create(dai.node.Camera).build(socket)
    color_out = color.requestOutput(
        (int(width), int(height)), dai.ImgFrame.Type.BGR888i, dai.ImgResizeMode.CROP, float(fps), bool(undistort)
    )
    left = pipeline.create(dai.node.Camera).build(dai.CameraBoardSocket.CAM_B)
    right = pipeline.create(dai.node.Camera).build(dai.CameraBoardSocket.CAM_C)
    try:
        mode = getattr(dai.node.StereoDepth.PresetMode, preset)
    except AttributeError:
        raise OakError(
            f"stereo_preset: unknown preset {preset!r}; expected one of {list(dai.node.StereoDepth.PresetMode.__members__)}"
        ) from None
    stereo = pipeline.create(dai.node.StereoDepth).build(
        left.requestOutput(tuple(mono_size), fps=float(fps)),
        right.requestOutput(tuple(mono_size), fps=float(fps)),
        mode,
    )
    stereo.setLeftRightCheck(True)
    stereo.setDepthAlign(socket)
    sync = pipeline.create(dai.node.Sync)
    sync.setSyncThreshold(timedelta(seconds=sync_threshold_s if sync_threshold_s else 0.5 / float(fps)))
    color_out.link(sync.inputs["color"])
    if platform is not None and platform == getattr(dai.Platform, "RVC4", object()):
        # RVC4: StereoDepth does not align on device; ImageAlign warps depth onto the colour output.
        align = pipeline.create(dai.node.ImageAlign)
        stereo.depth.link(align.input)
        color_out.link(align.inputAlignTo)
        align.outputAligned.link(sync.inputs["depth"])
    else:
        # RVC2: the colour frames tell StereoDepth the exact output geometry (crop, scale, undistortion).
        stereo.setOutputSize(int(width), int(height))
        color_out.link(stereo.inputAlignTo)
        stereo.depth.link(sync.inputs["depth"])
    return sync.out.createOutputQueue(int(queue_size), False)


def open_oak_session(source: OakSource) -> OakSession:
    """The default device factory: open the device (``device_id`` or the first one) and start the pipeline."""
    dai = _import_depthai()
    device = dai.Device(source.device_id) if source.device_id else dai.Device()
    pipeline = None
    try:
        pipeline = dai.Pipeline(device)
        queue = build_rgbd_pipeline(
            dai,
            pipeline,
            source.width,
            source.height,
            source.fps,
            _socket(source.socket),
            mono_size=source.mono_size,
            preset=source.stereo_preset,
            undistort=source.undistort,
            sync_threshold_s=source.sync_threshold_s,
            queue_size=source.queue_size,
            platform=device.getPlatform(),
        )
        calibration = device.readCalibration()
        pipeline.start()
    except BaseException:
        try:
            if pipeline is not None:
                pipeline.stop()
        finally:
            device.close()
        raise

    def close() -> None:
        try:
            pipeline.stop()
        finally:
            device.close()

    return OakSession(queue, calibration, str(device.getDeviceId()), close)


# ---------------------------------------------------------------------------------------------- source
class OakOptions(SourceOptions):
    """``source.options`` of ``oak`` (``device_factory`` and ``sleep`` are for code only)."""

    width: StrictInt = 640
    height: StrictInt = 400
    fps: StrictFloat = 15.0
    device_id: StrictStr | None = None
    reconnect: StrictBool = True
    max_backoff_s: StrictFloat = 8.0
    initial_backoff_s: StrictFloat = 0.5
    max_reconnect_attempts: StrictInt | None = None
    frame_timeout_s: StrictFloat | None = None
    socket: StrictStr = "CAM_A"
    mono_size: tuple[StrictInt, StrictInt] = (640, 400)
    stereo_preset: StrictStr = "DEFAULT"
    undistort: StrictBool = True
    intrinsics: Literal["calibration", "frame"] = "calibration"
    sync_threshold_s: StrictFloat | None = None
    queue_size: StrictInt = 4


class OakSource(FrameSource):
    """RGB-D frames from a Luxonis OAK (depthai 3.x). See the module docstring.

    Args:
        width, height: colour and depth output size in pixels (the colour sensor image is centre-cropped
            to this aspect ratio and scaled, ``ImgResizeMode.CROP``).
        fps: colour, mono and sync rate.
        device_id: device id / name / IP to open (None: the first available device).
        reconnect: reconnect after a lost device instead of raising :class:`OakError`.
        initial_backoff_s, max_backoff_s: reconnect delays (doubling up to the maximum).
        max_reconnect_attempts: consecutive failed attempts before :class:`OakError` (None: forever).
        frame_timeout_s: no synced group for this long counts as a lost device (default max(2, 10 / fps)).
        socket: colour camera board socket (``"CAM_A"`` or a ``dai.CameraBoardSocket``).
        mono_size, stereo_preset: stereo camera resolution and ``StereoDepth.PresetMode`` name.
        undistort: request an undistorted colour output (then depth and colour share an undistorted
            pinhole grid and ``camera`` has no distortion).
        intrinsics: ``"calibration"`` (default, :func:`_intrinsics`) or ``"frame"`` (what the first
            frame's ``ImgTransformation`` reports, falling back to the calibration). The two are
            compared on the first frame of every connection and a mismatch is logged.
        sync_threshold_s: Sync node threshold (default half a frame period).
        queue_size: host queue length (non-blocking: old groups are dropped when the host lags,
            and show up as sequence gaps in ``dropped_frames``).
        device_factory: ``(source) -> OakSession``; default :func:`open_oak_session`.
        sleep: the sleep function used between reconnect attempts (tests pass a fake).
    """

    name = "oak"

    def __init__(
        self,
        width: int = 640,
        height: int = 400,
        fps: float = 15.0,
        device_id: str | None = None,
        reconnect: bool = True,
        max_backoff_s: float = 8.0,
        *,
        initial_backoff_s: float = 0.5,
        max_reconnect_attempts: int | None = None,
        frame_timeout_s: float | None = None,
        socket: Any = "CAM_A",
        mono_size: tuple[int, int] = (640, 400),
        stereo_preset: str = "DEFAULT",
        undistort: bool = True,
        intrinsics: str = "calibration",
        sync_threshold_s: float | None = None,
        queue_size: int = 4,
        device_factory: Callable[[OakSource], OakSession] | None = None,
        sleep: Callable[[float], None] = time.sleep,
    ) -> None:
        super().__init__()
        for what, v in (("width", width), ("height", height)):
            if isinstance(v, bool) or not isinstance(v, (int, np.integer)) or v <= 0:
                raise OakError(f"{what}: expected a positive integer number of pixels, got {v!r}")
        if not (isinstance(fps, (int, float)) and math.isfinite(fps) and fps > 0):
            raise OakError(f"fps: expected a positive number, got {fps!r}")
        if intrinsics not in ("calibration", "frame"):
            raise OakError(f"intrinsics: expected 'calibration' or 'frame', got {intrinsics!r}")
        if initial_backoff_s < 0 or max_backoff_s < 0:
            raise OakError("initial_backoff_s / max_backoff_s: must be >= 0")
        self.width, self.height, self.fps = int(width), int(height), float(fps)
        self.device_id = device_id
        self.reconnect = bool(reconnect)
        self.initial_backoff_s = float(initial_backoff_s)
        self.max_backoff_s = float(max_backoff_s)
        self.max_reconnect_attempts = max_reconnect_attempts
        self.frame_timeout_s = float(frame_timeout_s) if frame_timeout_s is not None else max(2.0, 10.0 / self.fps)
        self.socket = socket
        self.mono_size = (int(mono_size[0]), int(mono_size[1]))
        self.stereo_preset = str(stereo_preset)
        self.undistort = bool(undistort)
        self.intrinsics = intrinsics
        self.sync_threshold_s = sync_threshold_s
        self.queue_size = int(queue_size)
        self._factory = device_factory or open_oak_session
        self._sleep = sleep
        self._session: OakSession | None = None
        self.camera: Camera | None = None
        self.reconnects = 0
        self._index = 0
        self._last_seq: int | None = None
        self._check_frame_camera = True

    # ------------------------------------------------------------------ lifecycle
    def _connect(self) -> None:
        session = self._factory(self)
        try:
            self.camera = _intrinsics(
                session.calibration, _socket(self.socket), (self.width, self.height), undistorted=self.undistort
            )
        except BaseException:
            session.close()
            raise
        self._session = session
        self._last_seq = None
        self._check_frame_camera = True
        log.info("oak: connected to %s, camera %r", session.device_id or "device", self.camera)

    def _open(self) -> None:
        try:
            self._connect()
        except _disconnect_errors() as exc:
            raise OakError(f"oak: cannot open the device {self.device_id or '(first available)'}: {exc}") from exc

    def _drop_session(self) -> None:
        session, self._session = self._session, None
        if session is not None:
            try:
                session.close()
            except Exception as exc:  # noqa: BLE001 - a dead device may fail to close; nothing to do
                log.debug("oak: closing the lost session failed: %s", exc)

    def _close(self) -> None:
        self._drop_session()

    def stats(self) -> dict[str, int]:
        out = super().stats()
        out["reconnects"] = self.reconnects
        return out

    def _lost(self, why: str) -> None:
        log.warning("oak: device lost (%s)", why)
        self._drop_session()
        if not self.reconnect:
            raise OakError(f"oak: device lost ({why}) and reconnect is disabled")
        reconnect_with_backoff(
            self._connect,
            _disconnect_errors(),
            lambda n, exc: OakError(f"oak: the device did not come back after {n} attempts (last error: {exc})"),
            self.initial_backoff_s,
            self.max_backoff_s,
            self.max_reconnect_attempts,
            self._sleep,
            "oak",
        )
        self.reconnects += 1

    # ------------------------------------------------------------------ frames
    def _frames(self) -> Iterator[Frame]:
        errors = _disconnect_errors()
        while True:
            if self._session is None:
                self._lost("no session")
            try:
                pair = self._session.get(self.frame_timeout_s)
            except errors as exc:
                self._lost(f"{type(exc).__name__}: {exc}")
                continue
            if pair is None:
                self._lost(f"no frames for {self.frame_timeout_s:g} s")
                continue
            color_msg, depth_msg = pair
            if color_msg is None or depth_msg is None:
                self.skip_bad(f"group after frame {self._index}", "colour or depth missing from the synced group")
                continue
            self._count_gap(color_msg)
            if self._check_frame_camera:
                self._check_frame_camera = False
                self._compare_frame_camera(color_msg)
            try:
                frame = _convert(
                    color_msg,
                    depth_msg,
                    self.camera,
                    index=self._index,
                    source=f"oak:{self._session.device_id}" if self._session.device_id else "oak",
                )
            except (OakError, ValueError) as exc:
                self.skip_bad(f"frame {self._index}", str(exc))
                continue
            self._index += 1
            yield frame

    def _count_gap(self, color_msg: Any) -> None:
        try:
            seq = int(color_msg.getSequenceNum())
        except (AttributeError, TypeError, ValueError):
            return
        if self._last_seq is not None and seq > self._last_seq + 1:
            self.dropped_frames += seq - self._last_seq - 1
        self._last_seq = seq

    def _compare_frame_camera(self, color_msg: Any) -> None:
        get = getattr(color_msg, "getTransformation", None)
        frame_cam = _intrinsics_from_transformation(get()) if get is not None else None
        if frame_cam is None or self.camera is None:
            return
        if _cameras_differ(self.camera, frame_cam):
            log.warning(
                "oak: calibration intrinsics %r differ from the frame's own %r%s",
                self.camera,
                frame_cam,
                "; using the frame's" if self.intrinsics == "frame" else "",
            )
        if self.intrinsics == "frame":
            self.camera = frame_cam if not self.undistort else frame_cam.replace(distortion=np.zeros(5))
