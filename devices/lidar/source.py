"""Live LiDAR frames from a serial port (pyserial): bytes -> protocol decoder -> packets -> frames.

Reads whatever bytes the port has, feeds them to a :class:`PacketDecoder` (LD06 / LD19, Unitree L2
or your own) and cuts the packet stream into :class:`~dinoreg_edge.devices.base.Frame` objects
carrying ``points`` (N, 3) float32 metres in the LiDAR frame and ``meta["intensities"]`` (N,).

Frame policies (give at most one; otherwise the decoder's default applies):

* revolution (LD06 default): one frame per 360-degree turn, cut at the point where the scan angle
  wraps. The partial turn before the first wrap after each (re)connect is skipped, so every frame
  is a full turn.
* ``packets_per_frame=n`` (Unitree L2 default 18, like the Unitree ROS driver's cloud_scan_num).
* ``points_per_frame=n``: exactly n valid points per frame (packets are split to fit).
* ``frame_period_s=t``: all packets received within t seconds (host clock).

Timestamps: ``Frame.timestamp`` is the host ``time.monotonic()`` when the frame's first packet was
decoded -- the same clock (CLOCK_MONOTONIC) depthai stamps OAK frames with on Linux. The sensor's
own clock is kept in ``meta["sensor_time"]``.

Unplugging: a read error (``serial.SerialException`` / ``OSError``) or no bytes for
``idle_timeout_s`` closes the port, throws away the partial frame (counted in ``dropped_frames``)
and the decoder's partial packet, and reopens the port with exponential backoff
(``initial_backoff_s`` doubling up to ``max_backoff_s``). Packet-level counters (bad CRCs,
discarded bytes, lost packets) are in :meth:`SerialLidarSource.stats`.

Wrong baud rate: bytes that keep arriving for :data:`NO_PACKET_WARN_S` without one valid packet (what
a port at another rate, or a sensor of another protocol, sends) are logged as a warning naming the
port's rate and the supported sensors' rates, repeated at most every :data:`NO_PACKET_REPEAT_S`.
"""

from __future__ import annotations

import logging
import math
import time
from collections.abc import Callable, Iterator
from typing import Any

import numpy as np
from pydantic import StrictBool, StrictBytes, StrictFloat, StrictInt, StrictStr

from dinoreg_edge.devices.base import Frame, FrameSource, SourceOptions, reconnect_with_backoff
from dinoreg_edge.devices.lidar.ldrobot import LD06Decoder
from dinoreg_edge.devices.lidar.packets import LidarPacket, PacketDecoder
from dinoreg_edge.devices.lidar.unitree import UnitreeL2Decoder
from dinoreg_edge.errors import InputError

__all__ = ["LidarError", "SerialLidarSource", "make_decoder"]

log = logging.getLogger("dinoreg_edge.devices")

_DECODERS: dict[str, Callable[[], PacketDecoder]] = {
    "ld06": LD06Decoder,
    "ld19": LD06Decoder,
    "ldrobot": LD06Decoder,
    "unitree_l2": UnitreeL2Decoder,
    "l2": UnitreeL2Decoder,
}


#: Seconds of bytes without one valid packet before the source says so: an LD06 sends ~450 packets a
#: second and the L2 hundreds, so a few seconds of undecodable bytes is a wrong baud rate or
#: protocol, not a burst of line noise.
NO_PACKET_WARN_S = 3.0
#: The warning is repeated at most this often (a port left at the wrong rate for hours would
#: otherwise fill the log with it).
NO_PACKET_REPEAT_S = 60.0


def _supported_rates() -> str:
    """'ld06 / ld19 / ldrobot 230400, unitree_l2 / l2 4000000': each protocol's names and baud rate."""
    names: dict[Callable[[], PacketDecoder], list[str]] = {}
    for name, factory in _DECODERS.items():
        names.setdefault(factory, []).append(name)
    return ", ".join(f"{' / '.join(n)} {getattr(f, 'default_baudrate', '?')}" for f, n in names.items())


class LidarError(InputError):
    """The serial LiDAR cannot be opened or was lost for good."""


def make_decoder(name: str) -> PacketDecoder:
    """A new decoder by protocol name (``ld06``, ``ld19``, ``unitree_l2``)."""
    key = str(name).strip().lower()
    if key not in _DECODERS:
        raise LidarError(f"decoder: unknown LiDAR protocol {name!r}; expected one of {sorted(_DECODERS)}")
    return _DECODERS[key]()


class _FrameAssembler:
    """Accumulates packets into frames according to one policy (see the module docstring)."""

    def __init__(self, mode: str, value: float) -> None:
        self.mode = mode
        self.value = value
        self._started = mode != "revolution"
        self._prev_angle: float | None = None
        self._clear()

    def _clear(self) -> None:
        self._pts: list[np.ndarray] = []
        self._inten: list[np.ndarray] = []
        self._n_points = 0
        self._n_packets = 0
        self._dropped = 0
        self._host_t0: float | None = None
        self._sensor_t0: float | None = None

    @property
    def has_partial(self) -> bool:
        return self._n_packets > 0

    def reset(self) -> bool:
        """Forget the partial frame (after a disconnect); True if it held a started frame."""
        lost = self._started and self._n_packets > 0
        self._clear()
        self._prev_angle = None
        self._started = self.mode != "revolution"
        return lost

    def _append(
        self,
        pts: np.ndarray,
        inten: np.ndarray,
        pkt: LidarPacket,
        now: float,
        count_packet: bool,
        count_dropped: bool = True,
    ) -> None:
        if self._host_t0 is None:
            self._host_t0 = now
            self._sensor_t0 = pkt.sensor_time
        if len(pts):
            self._pts.append(pts)
            self._inten.append(inten)
            self._n_points += len(pts)
        if count_packet:
            self._n_packets += 1
            if count_dropped:
                self._dropped += pkt.dropped_before

    def _emit(self, kind: str) -> dict[str, Any]:
        pts = np.concatenate(self._pts) if self._pts else np.zeros((0, 3), np.float32)
        inten = np.concatenate(self._inten) if self._inten else np.zeros(0, np.float32)
        out = {
            "points": pts.astype(np.float32, copy=False),
            "intensities": inten.astype(np.float32, copy=False),
            "host_time": self._host_t0,
            "sensor_time": self._sensor_t0,
            "n_packets": self._n_packets,
            "dropped_packets": self._dropped,
            "kind": kind,
        }
        self._clear()
        return out

    def add(self, pkt: LidarPacket, now: float) -> list[dict[str, Any]]:
        """Add one packet; return the frames it completes."""
        if self.mode == "revolution":
            return self._add_revolution(pkt, now)
        done: list[dict[str, Any]] = []
        if self.mode == "period" and self._host_t0 is not None and now - self._host_t0 >= self.value:
            done.append(self._emit(pkt.kind))
        if self.mode == "points":
            pts, inten = pkt.points, pkt.intensities
            first = True
            while True:
                room = int(self.value) - self._n_points
                self._append(pts[:room], inten[:room], pkt, now, count_packet=first)
                first = False
                pts, inten = pts[room:], inten[room:]
                if self._n_points < self.value:
                    break
                done.append(self._emit(pkt.kind))
                if not len(pts):
                    break
            return done
        self._append(pkt.points, pkt.intensities, pkt, now, count_packet=True)
        if self.mode == "packets" and self._n_packets >= self.value:
            done.append(self._emit(pkt.kind))
        return done

    def _add_revolution(self, pkt: LidarPacket, now: float) -> list[dict[str, Any]]:
        if pkt.scan_angles is None or pkt.valid is None:
            raise LidarError(
                f"frame policy 'revolution' needs packets with scan angles; the {pkt.kind!r} decoder "
                "has none: give packets_per_frame, points_per_frame or frame_period_s"
            )
        angles = np.asarray(pkt.scan_angles, dtype=np.float64)
        seq = angles if self._prev_angle is None else np.concatenate([[self._prev_angle], angles])
        drops = np.flatnonzero(np.diff(seq) < -math.pi)
        self._prev_angle = float(angles[-1])
        if not len(drops):
            self._append(pkt.points, pkt.intensities, pkt, now, count_packet=True)
            return []
        # Index (into this packet's returns) of the first return after the wrap.
        wrap = int(drops[0]) + (0 if len(seq) > len(angles) else 1)
        n_before = int(np.count_nonzero(pkt.valid[:wrap]))
        done: list[dict[str, Any]] = []
        self._append(pkt.points[:n_before], pkt.intensities[:n_before], pkt, now, count_packet=wrap > 0)
        if self._started:
            done.append(self._emit(pkt.kind))
        else:
            self._clear()  # the turn in progress at (re)connect is incomplete
            self._started = True
        # A packet split by the wrap counts in both frames; its loss estimate only in the first.
        self._append(
            pkt.points[n_before:], pkt.intensities[n_before:], pkt, now, count_packet=True, count_dropped=wrap == 0
        )
        return done


class SerialLidarOptions(SourceOptions):
    """``source.options`` of ``serial_lidar`` (``T_cam_lidar``: the 4x4 matrix as rows; a port factory,
    a decoder object, the clock and sleep are for code only)."""

    port: StrictStr | None = None
    baudrate: StrictInt | None = None
    decoder: StrictStr = "ld06"
    points_per_frame: StrictInt | None = None
    packets_per_frame: StrictInt | None = None
    frame_period_s: StrictFloat | None = None
    timeout: StrictFloat = 0.05
    idle_timeout_s: StrictFloat = 2.0
    reconnect: StrictBool = True
    initial_backoff_s: StrictFloat = 0.25
    max_backoff_s: StrictFloat = 8.0
    max_reconnect_attempts: StrictInt | None = None
    min_points: StrictInt = 1
    T_cam_lidar: list[list[StrictFloat]] | None = None
    on_open_write: StrictBytes | None = None  # YAML !!binary
    read_size: StrictInt = 4096


class SerialLidarSource(FrameSource):
    """LiDAR frames from a serial port.

    Args:
        port: serial device (``/dev/ttyUSB0``); may be None when ``port_factory`` is given.
        baudrate: bits per second; default: the decoder's (LD06 230400, Unitree L2 4000000).
        decoder: a :class:`PacketDecoder` or a protocol name (``"ld06"``, ``"ld19"``, ``"unitree_l2"``).
        points_per_frame, packets_per_frame, frame_period_s: frame policy (at most one; see the
            module docstring).
        timeout: pyserial read timeout in seconds (how long one read waits for the first byte).
        idle_timeout_s: no bytes for this long counts as a lost device.
        reconnect: reopen the port after it is lost; otherwise raise :class:`LidarError`.
        initial_backoff_s, max_backoff_s: reconnect delays (doubling).
        max_reconnect_attempts: consecutive failed reopen attempts before :class:`LidarError`
            (None: keep trying).
        port_factory: ``() -> serial-like`` (``read(n)``, ``in_waiting``, ``close()``, optional
            ``write``) used instead of ``serial.Serial(port, baudrate, timeout=timeout)``.
        min_points: frames with fewer valid points are skipped (counted in ``bad_frames``).
        T_cam_lidar: (4, 4) LiDAR -> camera transform put on every frame, or None.
        on_open_write: bytes written after every (re)open (e.g. a start-rotation command).
    """

    name = "serial-lidar"

    def __init__(
        self,
        port: str | None = None,
        baudrate: int | None = None,
        decoder: PacketDecoder | str = "ld06",
        *,
        points_per_frame: int | None = None,
        packets_per_frame: int | None = None,
        frame_period_s: float | None = None,
        timeout: float = 0.05,
        idle_timeout_s: float = 2.0,
        reconnect: bool = True,
        initial_backoff_s: float = 0.25,
        max_backoff_s: float = 8.0,
        max_reconnect_attempts: int | None = None,
        port_factory: Callable[[], Any] | None = None,
        min_points: int = 1,
        T_cam_lidar: np.ndarray | None = None,
        on_open_write: bytes | None = None,
        read_size: int = 4096,
        clock: Callable[[], float] = time.monotonic,
        sleep: Callable[[float], None] = time.sleep,
    ) -> None:
        super().__init__()
        if port is None and port_factory is None:
            raise LidarError("port: give a serial device path (e.g. /dev/ttyUSB0) or a port_factory")
        self.decoder: PacketDecoder = make_decoder(decoder) if isinstance(decoder, str) else decoder
        if not callable(getattr(self.decoder, "feed", None)):
            raise LidarError(f"decoder: expected a PacketDecoder with feed(bytes), got {decoder!r}")
        self.port = port
        # pyserial would only refuse a bad rate at open, with a bare ValueError
        if baudrate is not None and (
            isinstance(baudrate, bool) or not isinstance(baudrate, (int, np.integer)) or baudrate <= 0
        ):
            raise LidarError(f"baudrate: expected a positive integer (bits per second), got {baudrate!r}")
        self.baudrate = int(baudrate if baudrate is not None else getattr(self.decoder, "default_baudrate", 115200))
        self.timeout = float(timeout)
        self.idle_timeout_s = float(idle_timeout_s)
        self.reconnect = bool(reconnect)
        if initial_backoff_s < 0 or max_backoff_s < 0:
            raise LidarError("initial_backoff_s / max_backoff_s: must be >= 0")
        self.initial_backoff_s = float(initial_backoff_s)
        self.max_backoff_s = float(max_backoff_s)
        self.max_reconnect_attempts = max_reconnect_attempts
        self.min_points = int(min_points)
        self.T_cam_lidar = None if T_cam_lidar is None else np.asarray(T_cam_lidar, dtype=np.float64)
        if self.T_cam_lidar is not None and self.T_cam_lidar.shape != (4, 4):
            raise LidarError(f"T_cam_lidar: expected a (4, 4) matrix, got shape {self.T_cam_lidar.shape}")
        self.on_open_write = on_open_write
        self.read_size = int(read_size)
        self._clock = clock
        self._sleep = sleep
        self._port_factory = port_factory or self._default_port_factory
        self._assembler = _FrameAssembler(*self._frame_policy(points_per_frame, packets_per_frame, frame_period_s))
        self._ser: Any = None
        self._index = 0
        self.reconnects = 0
        self.bytes_received = 0
        self._packets_seen, self._bytes_at_packet = 0, 0
        self._last_packet = self._last_warned = None  # host times (clock) of the last packet / warning
        self.name = f"serial-lidar[{getattr(self.decoder, 'name', 'custom')}]"

    # ------------------------------------------------------------------ configuration
    def _frame_policy(self, points: int | None, packets: int | None, period: float | None) -> tuple[str, float]:
        given = [(m, v) for m, v in (("points", points), ("packets", packets), ("period", period)) if v is not None]
        if len(given) > 1:
            raise LidarError(
                "frame policy: give at most one of points_per_frame, packets_per_frame, frame_period_s, "
                f"got {', '.join(m for m, _ in given)}"
            )
        if given:
            mode, value = given[0]
            if not value > 0:
                raise LidarError(f"frame policy: {mode} per frame must be positive, got {value!r}")
            return mode, float(value)
        default = getattr(self.decoder, "default_frame", None)
        if default is None:
            raise LidarError(
                f"frame policy: decoder {getattr(self.decoder, 'name', self.decoder)!r} has no default; "
                "give points_per_frame, packets_per_frame or frame_period_s"
            )
        return default[0], float(default[1])

    def _default_port_factory(self) -> Any:
        try:
            import serial  # pyserial
        except ImportError as exc:
            raise LidarError("pyserial is not installed: pip install pyserial (or dinoreg-edge[devices])") from exc
        return serial.Serial(self.port, self.baudrate, timeout=self.timeout)

    # ------------------------------------------------------------------ lifecycle
    def _open_port(self) -> None:
        ser = self._port_factory()
        if self.on_open_write:
            ser.write(self.on_open_write)
        self._ser = ser
        self._last_data = self._last_packet = self._clock()
        self._bytes_at_packet = self.bytes_received

    def _open(self) -> None:
        try:
            self._open_port()
        except OSError as exc:  # serial.SerialException derives from OSError
            raise LidarError(f"{self.port or 'port_factory'}: cannot open the LiDAR serial port: {exc}") from exc

    def _close_port(self) -> None:
        ser, self._ser = self._ser, None
        if ser is not None:
            try:
                ser.close()
            except OSError:  # already gone
                pass

    def _close(self) -> None:
        self._close_port()

    def stats(self) -> dict[str, int]:
        out = super().stats()
        out.update({f"decoder_{k}": v for k, v in self.decoder.stats().items()})
        out["reconnects"] = self.reconnects
        out["bytes_received"] = self.bytes_received
        return out

    # ------------------------------------------------------------------ reading
    def _read(self) -> bytes:
        ser = self._ser
        waiting = ser.in_waiting
        return ser.read(max(1, min(int(waiting or 0), self.read_size)))

    def _lost(self, why: str) -> None:
        """The port is gone: drop partial state, then reopen with backoff (or raise)."""
        log.warning("%s: LiDAR link lost (%s)", self.name, why)
        self._close_port()
        if self._assembler.reset():
            self.dropped_frames += 1
        self.decoder.reset()
        if not self.reconnect:
            raise LidarError(f"{self.port or 'port_factory'}: LiDAR link lost ({why}) and reconnect is disabled")
        attempts = reconnect_with_backoff(
            self._open_port,
            (OSError,),
            lambda n, exc: LidarError(
                f"{self.port or 'port_factory'}: LiDAR did not come back after {n} attempts (last error: {exc})"
            ),
            self.initial_backoff_s,
            self.max_backoff_s,
            self.max_reconnect_attempts,
            self._sleep,
            self.name,
        )
        self.reconnects += 1
        log.info("%s: reconnected after %d attempt(s)", self.name, attempts)

    def _frames(self) -> Iterator[Frame]:
        while True:
            if self._ser is None:  # closed by a failed reconnect that raised, or by close()
                self._lost("port closed")
            try:
                data = self._read()
            except OSError as exc:
                self._lost(f"{type(exc).__name__}: {exc}")
                continue
            now = self._clock()
            if not data:
                if now - self._last_data > self.idle_timeout_s:
                    self._lost(f"no data for {self.idle_timeout_s:g} s")
                continue
            self._last_data = now
            self.bytes_received += len(data)
            packets = self.decoder.feed(data)
            self._check_decoding(now)
            for pkt in packets:
                for done in self._assembler.add(pkt, now):
                    frame = self._make_frame(done)
                    if frame is not None:
                        yield frame

    def _check_decoding(self, now: float) -> None:
        """Warn when bytes keep coming but no packet decodes (see NO_PACKET_WARN_S)."""
        packets = getattr(self.decoder, "packets", None)  # a custom decoder may not count them
        if packets is None or packets != self._packets_seen:
            self._packets_seen, self._last_packet, self._bytes_at_packet = packets, now, self.bytes_received
            return
        if now - self._last_packet < NO_PACKET_WARN_S:
            return
        if self._last_warned is not None and now - self._last_warned < NO_PACKET_REPEAT_S:
            return
        self._last_warned = now
        log.warning(
            "%s: %d bytes in %.0f s but no packet decoded: wrong baud rate or protocol? This port runs at %d "
            "baud as %s; the supported LiDARs' rates: %s",
            self.name,
            self.bytes_received - self._bytes_at_packet,
            now - self._last_packet,
            self.baudrate,
            getattr(self.decoder, "name", "custom"),
            _supported_rates(),
        )

    def _make_frame(self, done: dict[str, Any]) -> Frame | None:
        pts = done["points"]
        if len(pts) < self.min_points:
            self.skip_bad(f"frame after {self._index}", f"only {len(pts)} valid points (min_points={self.min_points})")
            return None
        frame = Frame(
            index=self._index,
            timestamp=float(done["host_time"]),
            points=pts,
            T_cam_lidar=None if self.T_cam_lidar is None else self.T_cam_lidar.copy(),
            source=str(self.port or self.name),
            meta={
                "intensities": done["intensities"],
                "sensor_time": done["sensor_time"],
                "n_packets": done["n_packets"],
                "dropped_packets": done["dropped_packets"],
                "decoder": done["kind"],
            },
        )
        self._index += 1
        return frame
