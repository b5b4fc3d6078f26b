"""LDROBOT LD06 / LD19 (and STL-19P, same frame) 2-D LiDAR serial protocol decoder.

Packet (47 bytes, little-endian), as in the LD06 / LD19 development manuals and LDROBOT's own
driver (github.com/ldrobotSensorTeam/ldlidar_stl_ros2, ``ldlidar_driver/src/dataprocess/lipkg.cpp``)::

    offset size  field
    0      1     header      0x54
    1      1     VerLen      0x2C  (top 3 bits reserved, low 5 bits = 12 points per packet)
    2      2     speed       degrees per second (10 Hz scan = 3600)
    4      2     start angle 0.01 degree
    6      36    12 x (distance uint16 mm, intensity uint8)
    42     2     end angle   0.01 degree
    44     2     timestamp   ms, counts up to 30000 and restarts
    46     1     CRC-8 over bytes 0..45

CRC-8: polynomial 0x4D, initial value 0, no reflection, no final XOR (the datasheet's ``CrcTable``
begins 0x00, 0x4d, 0x9a, 0xd7, ...; check vector: the datasheet's sample packet
``54 2C 68 08 AB 7E ... BE 82 3A 1A`` has CRC 0x50).

Angles: the 12 points are spread evenly from the start to the end angle (the end angle may have
wrapped past 360 degrees). The LD06 angle grows CLOCKWISE seen from above, zero straight ahead
(LDROBOT's driver mirrors it, ``laser_scan_dir = true``, to publish a counter-clockwise ROS scan).

Sensor frame used for the points (right-handed, REP-103 style): x forward (angle 0), y to the
left, z up (out of the top of the sensor), metres::

    x = d cos(theta),  y = -d sin(theta),  z = 0      (theta = clockwise datasheet angle)

Pass ``clockwise=False`` for a sensor mounted upside down (then y = +d sin(theta)).

Plausibility (the CRC-8 lets about 1 in 256 corrupted packets through): besides the CRC, a packet
must agree with the datasheets (LD06 / LD19 development manuals: ranging 0.02-12 m, scan frequency
5-13 Hz, 4500 measurements per second, timestamp counting to at most 30000 ms), or it is refused and
counted in ``bad_packets``:

* start and end angle below 360 degrees, the 12 points spanning at most ``max_span_deg``;
* speed within :data:`LD06_SPEED_DEG_S` (5-13 Hz with a 20 % margin for the motor regulation);
* span consistent with the speed: 11 point steps at 1000-10000 measurements per second (4500 Hz
  in the datasheets; the development manual's own sample packet implies ~2300 Hz, the rate of
  LDROBOT's older scanners, so the band is wide);
* timestamp at most 30000 ms.

Returns farther than ``max_range_m`` (default 12 m, the datasheet range) are dropped from the
points and counted in ``rejected_points``: a corrupted distance field is most often far beyond it.
"""

from __future__ import annotations

import numpy as np

from dinoreg_edge.devices.lidar.packets import LidarPacket, ParseStatus, StreamDecoder

__all__ = ["LD06_MAX_RANGE_M", "LD06_PACKET_SIZE", "LD06_SPEED_DEG_S", "LD06Decoder", "crc8_ldrobot", "crc8_table"]

LD06_HEADER = 0x54
LD06_VERLEN = 0x2C
LD06_PACKET_SIZE = 47
LD06_POINTS = 12
_CRC_POLY = 0x4D
#: Datasheet ranging limit in metres (LD06 / LD19: 0.02-12 m).
LD06_MAX_RANGE_M = 12.0
#: Accepted speed field, degrees per second: the datasheet's 5-13 Hz scan frequency, +-20 %.
LD06_SPEED_DEG_S = (0.8 * 5 * 360, 1.2 * 13 * 360)
#: Accepted measurement rate implied by speed and span, per second (datasheet: 4500).
LD06_MEASUREMENT_HZ = (1000.0, 10000.0)
#: Largest timestamp in ms (the counter restarts after 30000).
LD06_MAX_TIMESTAMP_MS = 30000


def crc8_table(poly: int = _CRC_POLY) -> tuple[int, ...]:
    """The 256-entry MSB-first CRC-8 table of ``poly`` (LDROBOT: 0x4D)."""
    table = []
    for byte in range(256):
        crc = byte
        for _ in range(8):
            crc = ((crc << 1) ^ poly) & 0xFF if crc & 0x80 else (crc << 1) & 0xFF
        table.append(crc)
    return tuple(table)


_TABLE = crc8_table()


def crc8_ldrobot(data: bytes | bytearray | memoryview) -> int:
    """LDROBOT CRC-8 (poly 0x4D, init 0, no reflection) of ``data``."""
    crc = 0
    table = _TABLE
    for b in data:
        crc = table[crc ^ b]
    return crc


# Per-point structured view of bytes 6..41: (distance uint16 LE, intensity uint8).
_POINT_DTYPE = np.dtype([("distance", "<u2"), ("intensity", "u1")])


class LD06Decoder(StreamDecoder):
    """Decoder for the LD06 / LD19 47-byte packets (see the module docstring).

    Args:
        clockwise: the sensor's angle direction seen from the +z side of the sensor frame.
        min_range_m: returns closer than this (and distance 0 = no return) are dropped.
        max_span_deg: a packet whose 12 points span more than this is rejected as a false
            synchronisation (a real LD06 packet spans about 8.8 degrees at 10 Hz; the CRC-8 alone
            lets 1 in 256 random candidates through).
        max_range_m: returns farther than this are dropped as implausible and counted in
            ``rejected_points`` (default: the datasheet's 12 m).
    """

    name = "ld06"
    default_baudrate = 230400
    header = bytes([LD06_HEADER, LD06_VERLEN])
    default_frame = ("revolution", 1)  # one frame per 360-degree turn

    def __init__(
        self,
        clockwise: bool = True,
        min_range_m: float = 0.0,
        max_span_deg: float = 30.0,
        max_range_m: float = LD06_MAX_RANGE_M,
    ) -> None:
        super().__init__()
        self.clockwise = bool(clockwise)
        self.min_range_m = float(min_range_m)
        self.max_range_m = float(max_range_m)
        self.max_span = int(round(max_span_deg * 100))
        self._prev_end: int | None = None
        self._prev_step: float | None = None

    def _reset_state(self) -> None:
        self._prev_end = None
        self._prev_step = None

    def _parse_at(self, buf: bytearray, pos: int) -> tuple[ParseStatus, int, LidarPacket | None]:
        if len(buf) - pos < LD06_PACKET_SIZE:
            return ParseStatus.NEED_MORE, 0, None
        pkt = bytes(buf[pos : pos + LD06_PACKET_SIZE])
        if crc8_ldrobot(pkt[:46]) != pkt[46]:
            self.bad_crc += 1
            return ParseStatus.BAD, 0, None
        speed = pkt[2] | (pkt[3] << 8)
        start = pkt[4] | (pkt[5] << 8)
        end = pkt[42] | (pkt[43] << 8)
        stamp_ms = pkt[44] | (pkt[45] << 8)
        span = (end - start) % 36000
        if start >= 36000 or end >= 36000 or span > self.max_span or not self._plausible(speed, span, stamp_ms):
            self.bad_packets += 1
            return ParseStatus.BAD, 0, None

        step = span / (LD06_POINTS - 1)  # 0.01 degree per point
        dropped = 0
        if self._prev_end is not None:
            gap = (start - self._prev_end) % 36000
            ref_step = step if step > 0 else (self._prev_step or 0.0)
            # gap ~ one point step between consecutive packets; a negative gap (overlap) wraps
            # to ~36000 and is not a loss.
            if ref_step > 0 and gap < 18000:
                dropped = max(0, int(round((gap - ref_step) / (LD06_POINTS * ref_step))))
        self._prev_end = end
        self._prev_step = step

        raw_pts = np.frombuffer(pkt, dtype=_POINT_DTYPE, count=LD06_POINTS, offset=6)
        dist_m = raw_pts["distance"].astype(np.float64) / 1000.0
        inten = raw_pts["intensity"].astype(np.float32)
        angles_deg = (start + step * np.arange(LD06_POINTS)) / 100.0
        angles_deg = np.mod(angles_deg, 360.0)
        theta = np.deg2rad(angles_deg)
        sign = -1.0 if self.clockwise else 1.0
        valid = (raw_pts["distance"] > 0) & (dist_m >= self.min_range_m)
        too_far = valid & (dist_m > self.max_range_m)
        self.rejected_points += int(too_far.sum())
        valid &= ~too_far
        pts = np.stack([dist_m * np.cos(theta), sign * dist_m * np.sin(theta), np.zeros(LD06_POINTS)], axis=1)[
            valid
        ].astype(np.float32)
        packet = LidarPacket(
            points=pts,
            intensities=inten[valid],
            sensor_time=stamp_ms / 1000.0,
            seq=None,
            scan_angles=theta,
            valid=valid,
            dropped_before=dropped,
            kind=self.name,
            raw={
                "speed_deg_s": speed,
                "start_angle_deg": start / 100.0,
                "end_angle_deg": end / 100.0,
                "timestamp_ms": stamp_ms,
                "distances_mm": raw_pts["distance"].copy(),
                "intensities": raw_pts["intensity"].copy(),
            },
        )
        return ParseStatus.OK, LD06_PACKET_SIZE, packet

    @staticmethod
    def _plausible(speed: int, span: int, stamp_ms: int) -> bool:
        """Speed (deg/s), span (0.01 deg) and timestamp (ms) agree with the datasheets (module docstring)."""
        if not LD06_SPEED_DEG_S[0] <= speed <= LD06_SPEED_DEG_S[1] or stamp_ms > LD06_MAX_TIMESTAMP_MS:
            return False
        # 11 steps between the 12 points: span [deg] = 11 * speed [deg/s] / rate [1/s].
        span_deg = span / 100.0
        return 11.0 * speed / LD06_MEASUREMENT_HZ[1] <= span_deg <= 11.0 * speed / LD06_MEASUREMENT_HZ[0]

    @staticmethod
    def scan_rate_hz(packet: LidarPacket) -> float:
        """Rotation rate from the packet's speed field (speed / 360)."""
        return float(packet.raw.get("speed_deg_s", 0)) / 360.0
