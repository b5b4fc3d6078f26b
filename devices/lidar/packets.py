"""Packet types and the resynchronising byte-stream decoder base shared by the serial LiDAR protocols.

A :class:`PacketDecoder` turns an arbitrary stream of byte chunks (split anywhere, with garbage and
corrupted packets mixed in) into :class:`LidarPacket` objects. :class:`StreamDecoder` implements the
resynchronisation once for every protocol: it searches the header, asks the protocol to check one
candidate packet, and on a failed check (bad CRC, bad length, bad tail, implausible content) it
advances by ONE byte and searches again. A corrupted packet therefore never swallows the valid
packets next to it, whatever the chunk boundaries are.
"""

from __future__ import annotations

import enum
from dataclasses import dataclass, field
from typing import Any, Protocol, runtime_checkable

import numpy as np

__all__ = ["LidarPacket", "PacketDecoder", "ParseStatus", "StreamDecoder"]


@dataclass
class LidarPacket:
    """One decoded sensor packet.

    Attributes:
        points: (M, 3) float32 points in the sensor frame, metres (invalid returns removed).
        intensities: (M,) float32 return intensities (sensor units, 0..255 for LD06 and Unitree).
        sensor_time: sensor timestamp in seconds (device clock; LD06: wraps every 30 s), or None.
        seq: packet sequence number when the protocol has one, else None.
        scan_angles: (K,) float64 scan angles in radians in [0, 2 pi) of ALL K returns of the packet
            (valid or not), in measurement order, for 2-D scanners whose frames are revolutions;
            None for sensors without a single scan plane.
        valid: (K,) bool, which of the K returns were kept in ``points`` (same order); None when
            ``scan_angles`` is None.
        dropped_before: packets the decoder believes were lost just before this one (sequence or
            angle gaps).
        kind: protocol name, e.g. ``"ld06"``.
        raw: protocol fields kept for logs and debugging (speed, start/end angle, ...).
    """

    points: np.ndarray
    intensities: np.ndarray
    sensor_time: float | None = None
    seq: int | None = None
    scan_angles: np.ndarray | None = None
    valid: np.ndarray | None = None
    dropped_before: int = 0
    kind: str = ""
    raw: dict[str, Any] = field(default_factory=dict)


@runtime_checkable
class PacketDecoder(Protocol):
    """What :class:`~dinoreg_edge.devices.lidar.source.SerialLidarSource` needs from a protocol decoder.

    ``feed`` accepts any chunk of bytes (possibly empty, possibly splitting packets) and returns the
    packets completed by it. The counters are cumulative since construction.
    """

    name: str
    default_baudrate: int
    bad_crc: int  # candidate packets whose checksum failed
    discarded_bytes: int  # bytes that were not part of any valid packet
    packets: int  # valid packets decoded

    def feed(self, data: bytes) -> list[LidarPacket]: ...

    def reset(self) -> None:
        """Forget buffered bytes and sequence state (after a reconnect)."""
        ...

    def stats(self) -> dict[str, int]: ...


class ParseStatus(enum.Enum):
    OK = "ok"  # a valid packet of ``length`` bytes starts here
    NEED_MORE = "need_more"  # the candidate is incomplete: wait for more bytes
    BAD = "bad"  # not a valid packet: advance one byte and search again


class StreamDecoder:
    """Header search + one-byte resynchronisation; subclasses implement :meth:`_parse_at`.

    Subclasses set ``header`` (the fixed leading bytes) and implement
    ``_parse_at(buf, pos) -> (status, length, packet_or_None)``; a valid packet that carries no
    points (IMU, ACK, ...) returns ``(OK, length, None)`` so that its bytes are consumed.
    """

    name = "stream"
    default_baudrate = 115200
    header: bytes = b""
    #: how SerialLidarSource cuts frames when the caller gives no policy: ("revolution", 1) for
    #: 2-D scanners with ``scan_angles``, ("packets", n) for n packets per frame, or None.
    default_frame: tuple[str, int] | None = None

    def __init__(self) -> None:
        if not self.header:
            raise TypeError(f"{type(self).__name__} must define a non-empty header")
        self._buf = bytearray()
        self.bad_crc = 0
        self.bad_packets = 0  # failed length / tail / plausibility checks (not CRC)
        self.rejected_points = 0  # returns of accepted packets dropped as implausible (out of range, non-finite)
        self.discarded_bytes = 0
        self.packets = 0
        self.dropped_packets = 0  # estimated packets lost by the sensor link (sequence gaps)
        self.bytes_fed = 0

    # ------------------------------------------------------------------ public
    def feed(self, data: bytes) -> list[LidarPacket]:
        """Append ``data`` and return the packets it completes (in stream order)."""
        if data:
            self._buf += data
            self.bytes_fed += len(data)
        buf = self._buf
        out: list[LidarPacket] = []
        pos = 0
        hlen = len(self.header)
        while True:
            start = buf.find(self.header, pos)
            if start < 0:
                # Keep a possible header prefix at the very end (the header may be split).
                keep = max(pos, len(buf) - (hlen - 1))
                self.discarded_bytes += keep - pos
                pos = keep
                break
            self.discarded_bytes += start - pos
            pos = start
            status, length, packet = self._parse_at(buf, pos)
            if status is ParseStatus.NEED_MORE:
                break
            if status is ParseStatus.BAD:
                # Advance ONE byte: the real packet may start inside this failed candidate.
                pos += 1
                self.discarded_bytes += 1
                continue
            pos += length
            self.packets += 1
            if packet is not None:
                self.dropped_packets += packet.dropped_before
                out.append(packet)
        del buf[:pos]
        return out

    def reset(self) -> None:
        self.discarded_bytes += len(self._buf)
        self._buf.clear()
        self._reset_state()

    @property
    def buffered(self) -> int:
        """Bytes waiting for the rest of their packet."""
        return len(self._buf)

    def stats(self) -> dict[str, int]:
        return {
            "packets": self.packets,
            "bad_crc": self.bad_crc,
            "bad_packets": self.bad_packets,
            "rejected_points": self.rejected_points,
            "discarded_bytes": self.discarded_bytes,
            "dropped_packets": self.dropped_packets,
        }

    # ------------------------------------------------------------------ for subclasses
    def _reset_state(self) -> None:
        """Clear sequence / continuity state (called by :meth:`reset`)."""

    def _parse_at(self, buf: bytearray, pos: int) -> tuple[ParseStatus, int, LidarPacket | None]:
        raise NotImplementedError
