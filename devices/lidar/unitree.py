"""Unitree 4D LiDAR L2 serial (UART) protocol decoder.

Source of the layout: the Unitree L2 SDK ``unilidar_sdk2`` (Unitree Robotics), headers
``unitree_lidar_sdk/include/unitree_lidar_protocol.h`` (packet structs, type ids, frame header and
tail) and ``unitree_lidar_sdk/include/unitree_lidar_utilities.h`` (``crc32`` and
``parseFromPacketToPointCloud``, the packet -> XYZ model). Read here from public copies of that SDK
(e.g. github.com/jcfurey/unilidar_sdk2, which also asserts the struct sizes quoted below with
``static_assert``); the SDK's own packet parser ships only as a pre-built library.

Every packet: FrameHeader (12 bytes) + payload + FrameTail (12 bytes), little-endian, packed
(all fields naturally aligned, no padding)::

    FrameHeader: uint8 header[4] = 55 AA 05 0A; uint32 packet_type; uint32 packet_size (whole packet)
    FrameTail:   uint32 crc32; uint32 msg_type_check; uint8 reserve[2]; uint8 tail[2] = 00 FF

    type 102 LidarPointDataPacket   1044 bytes   (one scan line of up to 300 returns)
    type 103 Lidar2DPointDataPacket 5536 bytes   (2-D mode, up to 1800 returns)
    type 104 LidarImuDataPacket       80 bytes
    type 100/101/105..109 user command / ACK / version / time stamp / work mode / IP / MAC

    LidarPointData (1020 bytes, payload of type 102), byte offsets inside the packet:
      12 DataInfo {uint32 seq; uint32 payload_size; uint32 sec; uint32 nsec}
      28 LidarInsideState {uint32 sys_rotation_period, com_rotation_period; float dirty_index,
         packet_lost_up, packet_lost_down, apd_temperature, apd_voltage, laser_voltage,
         imu_temperature}
      64 LidarCalibParam {float a_axis_dist [m], b_axis_dist [m], theta_angle_bias [rad],
         alpha_angle_bias [rad], beta_angle [rad], xi_angle [rad], range_bias [mm], range_scale}
      96 float com_horizontal_angle_start, com_horizontal_angle_step, scan_period [s],
         range_min [m], range_max [m], angle_min [rad], angle_increment [rad], time_increment [s]
     128 uint32 point_num
     132 uint16 ranges[300] [mm];  732 uint8 intensities[300]

CRC: standard CRC-32 (reflected polynomial 0xEDB88320, init and final XOR 0xFFFFFFFF; the SDK's
``crc32()``; equal to ``zlib.crc32``). What it covers is NOT stated precisely in the SDK headers
(the FrameTail comment says "crc check of head and data"); two independent open-source L2 parsers
(GonzagaRobotics/unilidar2_modern_sdk ``decoding.cpp`` with zlib, chernyee/unitree_lidar3d_uart_raw
``parser.c``) compute it over the PAYLOAD only, bytes [12, packet_size - 12). That is the default
here; ``crc_scope="header+data"`` checks bytes [0, packet_size - 12) instead. This could not be
confirmed against a real device.

Points (SDK ``parseFromPacketToPointCloud``), for return j with raw range r_j >= 1:
    r = range_scale * (r_j + range_bias)      (kept if within the packet's and the user's range limits)
    alpha = angle_min + alpha_angle_bias + j * angle_increment
    theta = com_horizontal_angle_start + theta_angle_bias + j * com_horizontal_angle_step
    A = (-cos(beta) sin(xi) + sin(beta) cos(xi) sin(alpha)) r + b_axis_dist
    B = cos(alpha) cos(xi) r
    C = (sin(beta) sin(xi) + cos(beta) cos(xi) sin(alpha)) r
    x = cos(theta) A - sin(theta) B,  y = sin(theta) A + cos(theta) B,  z = C + a_axis_dist
(the SDK accumulates alpha and theta in float32; here they are computed in float64). The points are
in the SDK's L2 sensor frame, metres.

Plausibility: a CRC-valid point packet is still refused (counted in ``bad_packets``) when a field of
the model above is NaN / inf, ``point_num`` exceeds the packet's capacity, ``range_scale`` is not
positive, the range limits are not 0 <= range_min <= range_max, an axis offset exceeds
:data:`L2_MAX_AXIS_OFFSET_M`, or an angle field (radians) lies beyond one turn (|angle| <= 2 pi,
and the returns of one packet, point_num * |step|, span at most one turn). Points that still come
out non-finite (float32 overflow) are dropped and counted in ``rejected_points``. Ranges are limited
by the packet's own range_min / range_max and the user's limits (the datasheet's 0.05-30 m is quoted
at 90 % reflectivity, not a hard limit of the range field).
"""

from __future__ import annotations

import struct
import zlib

import numpy as np

from dinoreg_edge.devices.lidar.packets import LidarPacket, ParseStatus, StreamDecoder

__all__ = [
    "L2_HEADER",
    "L2_PACKET_SIZES",
    "UnitreeL2Decoder",
    "l2_implausible_fields",
    "l2_packet",
    "l2_point_dtype",
    "l2_start_rotation_command",
    "l2_points_from_fields",
]

L2_HEADER = bytes([0x55, 0xAA, 0x05, 0x0A])
L2_TAIL = bytes([0x00, 0xFF])
HEADER_SIZE = 12
TAIL_SIZE = 12

TYPE_USER_CMD = 100
TYPE_ACK = 101
TYPE_POINT = 102
TYPE_POINT_2D = 103
TYPE_IMU = 104
TYPE_VERSION = 105
TYPE_TIME_STAMP = 106
TYPE_WORK_MODE = 107
TYPE_IP_CONFIG = 108
TYPE_MAC_CONFIG = 109

#: packet_type -> packet_size (bytes, header and tail included), from the SDK structs.
L2_PACKET_SIZES = {
    TYPE_USER_CMD: 32,
    TYPE_ACK: 40,
    TYPE_POINT: 1044,
    TYPE_POINT_2D: 5536,
    TYPE_IMU: 80,
    TYPE_VERSION: 104,
    TYPE_TIME_STAMP: 32,
    TYPE_WORK_MODE: 28,
    TYPE_IP_CONFIG: 44,
    TYPE_MAC_CONFIG: 32,
}
_DATAINFO_TYPES = (TYPE_POINT, TYPE_POINT_2D, TYPE_IMU)
#: Largest |a_axis_dist|, |b_axis_dist| in metres: the offsets between the L2's rotation axes lie
#: inside its housing (centimetres; the SDK's example values are ~0.01 m).
L2_MAX_AXIS_OFFSET_M = 0.5
_TWO_PI = 2.0 * np.pi
_ANGLE_FIELDS = ("theta_angle_bias", "alpha_angle_bias", "beta_angle", "xi_angle", "angle_min")
USER_CMD_STANDBY_TYPE = 2  # SDK: cmd_value 0 = start rotation, 1 = standby

_COMMON = [
    ("seq", "<u4"),
    ("payload_size", "<u4"),
    ("sec", "<u4"),
    ("nsec", "<u4"),
    ("sys_rotation_period", "<u4"),
    ("com_rotation_period", "<u4"),
    ("dirty_index", "<f4"),
    ("packet_lost_up", "<f4"),
    ("packet_lost_down", "<f4"),
    ("apd_temperature", "<f4"),
    ("apd_voltage", "<f4"),
    ("laser_voltage", "<f4"),
    ("imu_temperature", "<f4"),
    ("a_axis_dist", "<f4"),
    ("b_axis_dist", "<f4"),
    ("theta_angle_bias", "<f4"),
    ("alpha_angle_bias", "<f4"),
    ("beta_angle", "<f4"),
    ("xi_angle", "<f4"),
    ("range_bias", "<f4"),
    ("range_scale", "<f4"),
]
_COMMON_STATE_END = [name for name, _ in _COMMON].index("a_axis_dist")  # fields before it: DataInfo, state


def l2_point_dtype(two_d: bool = False) -> np.dtype:
    """numpy dtype of the LidarPointData (3-D, 1020 bytes) or Lidar2DPointData (5512 bytes) payload."""
    if two_d:
        line = [
            ("scan_period", "<f4"),
            ("range_min", "<f4"),
            ("range_max", "<f4"),
            ("angle_min", "<f4"),
            ("angle_increment", "<f4"),
            ("time_increment", "<f4"),
            ("point_num", "<u4"),
            ("ranges", "<u2", (1800,)),
            ("intensities", "u1", (1800,)),
        ]
    else:
        line = [
            ("com_horizontal_angle_start", "<f4"),
            ("com_horizontal_angle_step", "<f4"),
            ("scan_period", "<f4"),
            ("range_min", "<f4"),
            ("range_max", "<f4"),
            ("angle_min", "<f4"),
            ("angle_increment", "<f4"),
            ("time_increment", "<f4"),
            ("point_num", "<u4"),
            ("ranges", "<u2", (300,)),
            ("intensities", "u1", (300,)),
        ]
    return np.dtype(_COMMON + line)


_DT3 = l2_point_dtype(False)
_DT2 = l2_point_dtype(True)
assert _DT3.itemsize == 1020 and _DT2.itemsize == 5512  # the SDK's struct sizes


def l2_implausible_fields(f: np.void) -> str | None:
    """Why a decoded L2 point payload cannot be real (see the module docstring), or None if it can."""
    two_d = "com_horizontal_angle_start" not in f.dtype.names
    cap = 1800 if two_d else 300
    # The float fields of the point model and the timing (the LidarInsideState health fields are not used).
    names = [name for name in f.dtype.names[_COMMON_STATE_END:] if f.dtype[name].kind == "f"]
    bad = [name for name in names if not np.isfinite(f[name])]
    if bad:
        return f"non-finite fields {bad}"
    if int(f["point_num"]) > cap:
        return f"point_num {int(f['point_num'])} > {cap}"
    if not float(f["range_scale"]) > 0:
        return f"range_scale {float(f['range_scale'])!r} <= 0"
    if not 0.0 <= float(f["range_min"]) <= float(f["range_max"]):
        return f"range limits [{float(f['range_min'])!r}, {float(f['range_max'])!r}]"
    for name in ("a_axis_dist", "b_axis_dist"):
        if abs(float(f[name])) > L2_MAX_AXIS_OFFSET_M:
            return f"{name} {float(f[name])!r} m"
    n = int(f["point_num"])
    angles = _ANGLE_FIELDS if two_d else (*_ANGLE_FIELDS, "com_horizontal_angle_start")
    steps = ("angle_increment",) if two_d else ("angle_increment", "com_horizontal_angle_step")
    for name in angles:
        if abs(float(f[name])) > _TWO_PI:
            return f"{name} {float(f[name])!r} rad"
    for name in steps:
        if abs(float(f[name])) * n > _TWO_PI:
            return f"{name} {float(f[name])!r} rad over {n} returns"
    return None


def l2_points_from_fields(
    f: np.void, min_range_m: float = 0.0, max_range_m: float = 100.0
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Points of one decoded L2 point payload (a record of :func:`l2_point_dtype`).

    Returns:
        points (M, 3) float32 metres, intensities (M,) float32, point times (M,) float32 seconds
        relative to the packet stamp. Non-finite points are left out.
    """
    return _l2_points(f, min_range_m, max_range_m)[:3]


def _l2_points(f: np.void, min_range_m: float, max_range_m: float) -> tuple[np.ndarray, np.ndarray, np.ndarray, int]:
    """:func:`l2_points_from_fields` and the number of in-range points dropped as non-finite."""
    two_d = "com_horizontal_angle_start" not in f.dtype.names
    cap = 1800 if two_d else 300
    n = min(int(f["point_num"]), cap)
    j = np.arange(n, dtype=np.float64)
    raw = f["ranges"][:n].astype(np.float64)
    r = float(f["range_scale"]) * (raw + float(f["range_bias"]))
    keep = (raw >= 1) & (r >= float(f["range_min"])) & (r <= float(f["range_max"]))
    keep &= (r >= min_range_m) & (r <= max_range_m)
    alpha = float(f["angle_min"]) + float(f["alpha_angle_bias"]) + j * float(f["angle_increment"])
    sa, ca = np.sin(alpha), np.cos(alpha)
    a_dist = float(f["a_axis_dist"])
    if two_d:
        pts = np.stack([np.zeros(n), ca * r, sa * r + a_dist], axis=1)
    else:
        beta, xi = float(f["beta_angle"]), float(f["xi_angle"])
        sb, cb, sx, cx = np.sin(beta), np.cos(beta), np.sin(xi), np.cos(xi)
        theta = (
            float(f["com_horizontal_angle_start"])
            + float(f["theta_angle_bias"])
            + j * float(f["com_horizontal_angle_step"])
        )
        st, ct = np.sin(theta), np.cos(theta)
        A = (-cb * sx + sb * cx * sa) * r + float(f["b_axis_dist"])
        B = ca * cx * r
        C = (sb * sx + cb * cx * sa) * r
        pts = np.stack([ct * A - st * B, st * A + ct * B, C + a_dist], axis=1)
    inten = f["intensities"][:n].astype(np.float32)
    with np.errstate(over="ignore", invalid="ignore"):
        times = (j * float(f["time_increment"])).astype(np.float32)
        pts32 = pts.astype(np.float32)
        finite = np.isfinite(pts32).all(axis=1) & np.isfinite(times)
    rejected = int((keep & ~finite).sum())
    keep &= finite
    return pts32[keep], inten[keep], times[keep], rejected


def l2_packet(ptype: int, payload: bytes, crc_scope: str = "data") -> bytes:
    """Frame ``payload`` as an L2 packet (header, payload, tail with CRC-32; see the module docstring)."""
    size = HEADER_SIZE + len(payload) + TAIL_SIZE
    head = L2_HEADER + struct.pack("<II", ptype, size)
    crc = zlib.crc32(payload if crc_scope == "data" else head + payload)
    return head + payload + struct.pack("<II", crc, 0) + b"\x00\x00" + L2_TAIL


def l2_start_rotation_command() -> bytes:
    """The user command packet (type 100) that starts the rotation (the SDK's ``startLidarRotation``).

    Built from the SDK structs (LidarUserCtrlCmd {cmd_type = 2 standby, cmd_value = 0 start}); not
    verified on a device. The L2 must already be in serial work mode (work-mode bit 3) to talk UART.
    """
    return l2_packet(TYPE_USER_CMD, struct.pack("<II", USER_CMD_STANDBY_TYPE, 0))


class UnitreeL2Decoder(StreamDecoder):
    """Decoder for Unitree L2 UART packets (see the module docstring for the layout and its sources).

    Point packets (types 102 and 103) become :class:`LidarPacket`; IMU and the other known packet
    types are checked and consumed (counted in ``other_packets``; the latest IMU sample is kept in
    ``last_imu``). Unknown types or sizes, a wrong tail or a CRC mismatch fail the candidate and the
    search resumes one byte later.

    Args:
        min_range_m, max_range_m: user range limits in metres (the SDK's defaults 0 and 100).
        crc_scope: ``"data"`` (payload only, default) or ``"header+data"``.
    """

    name = "unitree_l2"
    default_baudrate = 4_000_000  # the L2's UART rate (SDK serial example)
    header = L2_HEADER
    default_frame = ("packets", 18)  # the Unitree ROS driver's cloud_scan_num

    def __init__(self, min_range_m: float = 0.0, max_range_m: float = 100.0, crc_scope: str = "data") -> None:
        super().__init__()
        if crc_scope not in ("data", "header+data"):
            raise ValueError(f"crc_scope: expected 'data' or 'header+data', got {crc_scope!r}")
        self.crc_scope = crc_scope
        self.min_range_m = float(min_range_m)
        self.max_range_m = float(max_range_m)
        self.other_packets: dict[int, int] = {}
        self.last_imu: dict[str, object] | None = None
        self._reset_state()

    def _reset_state(self) -> None:
        self._last_seq: dict[int, int] = {}
        self._count_at_last: dict[int, int] = {}
        self._datainfo_count = 0

    def stats(self) -> dict[str, int]:
        out = super().stats()
        out["other_packets"] = sum(self.other_packets.values())
        return out

    def _parse_at(self, buf: bytearray, pos: int) -> tuple[ParseStatus, int, LidarPacket | None]:
        if len(buf) - pos < HEADER_SIZE:
            return ParseStatus.NEED_MORE, 0, None
        ptype, size = struct.unpack_from("<II", buf, pos + 4)
        if L2_PACKET_SIZES.get(ptype) != size:
            self.bad_packets += 1
            return ParseStatus.BAD, 0, None
        if len(buf) - pos < size:
            return ParseStatus.NEED_MORE, 0, None
        end = pos + size
        if buf[end - 2 : end] != L2_TAIL:
            self.bad_packets += 1
            return ParseStatus.BAD, 0, None
        crc_start = pos + HEADER_SIZE if self.crc_scope == "data" else pos
        (crc_stored,) = struct.unpack_from("<I", buf, end - TAIL_SIZE)
        if zlib.crc32(memoryview(buf)[crc_start : end - TAIL_SIZE]) != crc_stored:
            self.bad_crc += 1
            return ParseStatus.BAD, 0, None

        payload = bytes(buf[pos + HEADER_SIZE : end - TAIL_SIZE])
        rec = None
        if ptype in (TYPE_POINT, TYPE_POINT_2D):
            rec = np.frombuffer(payload, dtype=_DT2 if ptype == TYPE_POINT_2D else _DT3, count=1)[0]
            if l2_implausible_fields(rec) is not None:
                # Refused before its seq is recorded: the next packet then counts it as lost.
                self.bad_packets += 1
                return ParseStatus.BAD, 0, None
        dropped = 0
        if ptype in _DATAINFO_TYPES:
            seq = struct.unpack_from("<I", payload, 0)[0]
            dropped = self._sequence_gap(ptype, seq)
        if ptype not in (TYPE_POINT, TYPE_POINT_2D):
            self.other_packets[ptype] = self.other_packets.get(ptype, 0) + 1
            if ptype == TYPE_IMU:
                v = struct.unpack_from("<4I10f", payload, 0)
                self.last_imu = {
                    "seq": v[0],
                    "stamp": v[2] + v[3] * 1e-9,
                    "quaternion": v[4:8],
                    "angular_velocity": v[8:11],
                    "linear_acceleration": v[11:14],
                }
            return ParseStatus.OK, size, None

        pts, inten, times, rejected = _l2_points(rec, self.min_range_m, self.max_range_m)
        self.rejected_points += rejected
        packet = LidarPacket(
            points=pts,
            intensities=inten,
            sensor_time=int(rec["sec"]) + int(rec["nsec"]) * 1e-9,
            seq=int(rec["seq"]),
            scan_angles=None,
            dropped_before=dropped,
            kind=self.name,
            raw={
                "packet_type": ptype,
                "point_num": int(rec["point_num"]),
                "scan_period": float(rec["scan_period"]),
                "point_times": times,
                "dirty_index": float(rec["dirty_index"]),
                "apd_temperature": float(rec["apd_temperature"]),
            },
        )
        return ParseStatus.OK, size, packet

    def _sequence_gap(self, ptype: int, seq: int) -> int:
        """Packets lost before this one, estimated from DataInfo.seq.

        The SDK only says the seq is "consecutively increasing"; whether point and IMU packets
        share one counter is not documented. A gap is therefore reduced by the number of other
        DataInfo packets received in between, so that a shared counter never reads as a loss
        (with separate counters a loss next to IMU packets can be under-counted).
        """
        self._datainfo_count += 1
        dropped = 0
        last = self._last_seq.get(ptype)
        if last is not None:
            delta = (seq - last) % (1 << 32)
            if 0 < delta < (1 << 31):
                others = self._datainfo_count - 1 - self._count_at_last[ptype]
                dropped = max(0, delta - 1 - others)
        self._last_seq[ptype] = seq
        self._count_at_last[ptype] = self._datainfo_count
        return dropped
