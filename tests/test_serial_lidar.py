"""Serial LiDAR decoders and source against independent references.

* CRC-8 (LD06): the datasheet's table entries and its sample packet (CRC 0x50), and a bitwise CRC
  written here from the polynomial; CRC-32 (Unitree L2): zlib against a bitwise transcription of
  the SDK's ``crc32()`` and the standard check value 0xCBF43926.
* Packets are built byte by byte here with ``struct`` (not with the decoders' code); points are
  compared with closed forms (polar -> xy for the LD06; |p| = range when the L2's axis offsets are
  zero) and with a naive per-point loop transcribing the SDK's ``parseFromPacketToPointCloud``.
* Streams with garbage, corrupted CRCs, bad tails, truncated packets and arbitrary chunking must
  yield every valid packet exactly once; the source runs on real pseudo-terminals (os.openpty +
  pyserial) with an unplug / replug in the middle.
"""

from __future__ import annotations

import math
import os
import struct
import threading
import time
import tty
import zlib

import numpy as np
import pytest

from dinoreg_edge.devices.lidar import (
    LD06Decoder,
    LidarError,
    SerialLidarSource,
    UnitreeL2Decoder,
    crc8_ldrobot,
)
from dinoreg_edge.devices.lidar.ldrobot import crc8_table
from dinoreg_edge.errors import InputError

serial = pytest.importorskip("serial", reason="pyserial is not installed (pip install pyserial)")

# The LD06 / LD19 datasheet sample packet (also in LDROBOT's documentation), CRC 0x50.
DATASHEET_PACKET = bytes.fromhex(
    "542C6808AB7EE000E4DC00E2D900E5D500E3D300E4D000E9CD00E4CA00E2C700E9C500E5C200E5C000E5BE823A1A50"
)
# First / last entries of the datasheet's CrcTable (ldlidar_stl_ros2 lipkg.cpp has the same table).
DATASHEET_TABLE_HEAD = [0x00, 0x4D, 0x9A, 0xD7, 0x79, 0x34, 0xE3, 0xAE, 0xF2, 0xBF, 0x68, 0x25, 0x8B, 0xC6, 0x11, 0x5C]
DATASHEET_TABLE_TAIL = [0x06, 0x4B, 0x9C, 0xD1, 0x7F, 0x32, 0xE5, 0xA8]


# ---------------------------------------------------------------------------------------------- builders
def crc8_bitwise(data: bytes) -> int:
    """CRC-8, polynomial x^8 + x^6 + x^3 + x^2 + 1 (0x4D), MSB first, init 0 -- bit by bit."""
    crc = 0
    for byte in data:
        crc ^= byte
        for _ in range(8):
            crc = ((crc << 1) ^ 0x4D) & 0xFF if crc & 0x80 else (crc << 1) & 0xFF
    return crc


def crc32_sdk(buf: bytes) -> int:
    """Transcription of unitree_lidar_utilities.h crc32()."""
    crc = 0xFFFFFFFF
    for b in buf:
        crc ^= b
        for _ in range(8):
            crc = (crc >> 1) ^ 0xEDB88320 if crc & 1 else crc >> 1
    return (~crc) & 0xFFFFFFFF


def ld06_packet(start_cdeg: int, end_cdeg: int, dists, intens, speed: int = 3600, stamp_ms: int = 0) -> bytes:
    body = bytes([0x54, 0x2C]) + struct.pack("<HH", speed, start_cdeg)
    for d, i in zip(dists, intens):
        body += struct.pack("<HB", int(d), int(i))
    body += struct.pack("<HH", end_cdeg, stamp_ms)
    assert len(body) == 46
    return body + bytes([crc8_bitwise(body)])


def ld06_truth(start_cdeg: int, end_cdeg: int, dists, intens, clockwise: bool = True):
    """Expected (points, intensities, angles) of one LD06 packet, from the datasheet formulas."""
    span = (end_cdeg - start_cdeg) % 36000
    ang = [((start_cdeg + span * k / 11.0) % 36000) / 100.0 for k in range(12)]
    pts, its = [], []
    for a, d, i in zip(ang, dists, intens):
        if d == 0:
            continue
        t, d = math.radians(a), float(d)
        pts.append([d / 1000 * math.cos(t), (-1.0 if clockwise else 1.0) * d / 1000 * math.sin(t), 0.0])
        its.append(float(i))
    return np.array(pts, np.float32).reshape(-1, 3), np.array(its, np.float32), np.radians(ang)


class LD06Stream:
    """A rotating LD06: 10 Hz, 4500 points/s -> 0.8 degree per point, 12 points per packet."""

    def __init__(self, seed: int, start_cdeg: int = 0, zero_fraction: float = 0.05) -> None:
        self.rng = np.random.default_rng(seed)
        self.angle = start_cdeg
        self.zero_fraction = zero_fraction
        self.stamp = 0

    def next(self):
        start = self.angle % 36000
        end = (start + 11 * 80) % 36000
        d = self.rng.integers(100, 8000, 12)
        d[self.rng.random(12) < self.zero_fraction] = 0
        i = self.rng.integers(0, 256, 12)
        self.angle = (start + 12 * 80) % 36000
        self.stamp = (self.stamp + 3) % 30000
        pkt = ld06_packet(start, end, d, i, stamp_ms=self.stamp)
        return pkt, ld06_truth(start, end, d, i)


def corrupt(pkt: bytes, rng: np.random.Generator, lo: int = 2, hi: int | None = None) -> bytes:
    """Flip bits in one byte of pkt[lo:hi] (the CRC-covered payload) so that the CRC fails."""
    b = bytearray(pkt)
    k = int(rng.integers(lo, len(b) - 1 if hi is None else hi))
    b[k] ^= int(rng.integers(1, 256))
    return bytes(b)


def garbage(rng: np.random.Generator, n: int, with_fake_headers: bool = True) -> bytes:
    g = bytearray(rng.integers(0, 256, n, dtype=np.uint8).tobytes())
    if with_fake_headers and n >= 6:
        k = int(rng.integers(0, n - 4))
        g[k : k + 2] = b"\x54\x2c"  # a header that leads nowhere
    return bytes(g)


L2_STATE = (1000, 2000, 0.1, 0.0, 0.0, 40.0, 30.0, 5.0, 38.0)


def l2_point_packet(
    seq: int,
    calib,
    line,
    ranges,
    intens,
    point_num: int = 300,
    sec: int = 1700000000,
    nsec: int = 5000,
    crc_scope: str = "data",
) -> bytes:
    payload = struct.pack("<4I", seq, 1020, sec, nsec)
    payload += struct.pack("<2I7f", *L2_STATE)
    payload += struct.pack("<8f", *calib)
    payload += struct.pack("<8fI", *line, point_num)
    payload += struct.pack("<300H", *[int(r) for r in ranges]) + bytes(int(i) for i in intens)
    assert len(payload) == 1020
    head = b"\x55\xaa\x05\x0a" + struct.pack("<II", 102, 1044)
    crc = crc32_sdk(payload if crc_scope == "data" else head + payload)
    return head + payload + struct.pack("<II", crc, 0) + b"\x00\x00" + b"\x00\xff"


def l2_imu_packet(seq: int) -> bytes:
    payload = struct.pack("<4I", seq, 56, 1700000000, 0) + struct.pack("<10f", 1, 0, 0, 0, 0.1, 0.2, 0.3, 0, 0, 9.81)
    head = b"\x55\xaa\x05\x0a" + struct.pack("<II", 104, 80)
    return head + payload + struct.pack("<II", crc32_sdk(payload), 0) + b"\x00\x00\x00\xff"


def f32(v: float) -> float:
    return struct.unpack("<f", struct.pack("<f", v))[0]


def l2_reference(calib, line, ranges, intens, point_num=300, rmin=0.0, rmax=100.0):
    """Naive per-point loop following the SDK's parseFromPacketToPointCloud (float64)."""
    a, b, tb, ab, beta, xi, rbias, rscale = [f32(v) for v in calib]
    h0, hstep, _period, pmin, pmax, amin, ainc, tinc = [f32(v) for v in line]
    alpha, theta = amin + ab, h0 + tb
    pts, its = [], []
    for j in range(min(point_num, 300)):
        if ranges[j] >= 1:
            r = rscale * (ranges[j] + rbias)
            if pmin <= r <= pmax and rmin <= r <= rmax:
                A = (-math.cos(beta) * math.sin(xi) + math.sin(beta) * math.cos(xi) * math.sin(alpha)) * r + b
                B = math.cos(alpha) * math.cos(xi) * r
                C = (math.sin(beta) * math.sin(xi) + math.cos(beta) * math.cos(xi) * math.sin(alpha)) * r
                pts.append(
                    [math.cos(theta) * A - math.sin(theta) * B, math.sin(theta) * A + math.cos(theta) * B, C + a]
                )
                its.append(intens[j])
        alpha += ainc
        theta += hstep
    return np.array(pts).reshape(-1, 3), np.array(its, np.float32)


class L2Stream:
    def __init__(self, seed: int, zero_axis: bool = False) -> None:
        self.rng = np.random.default_rng(seed)
        self.seq = 0
        self.theta = 0.0
        self.calib = (
            (0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.001)
            if zero_axis
            else (0.0075, 0.012, 2.0769, 0.0396, 0.015708, 0.00545, 3.0, 0.001)
        )

    def next(self):
        rng = self.rng
        line = (self.theta, math.pi / 15000, 0.004623, 0.05, 30.0, -math.pi / 2, math.pi / 300, 0.0023115 / 300)
        self.theta = (self.theta + 300 * math.pi / 15000) % (2 * math.pi)
        ranges = rng.integers(20, 40000, 300)
        ranges[rng.random(300) < 0.05] = 0
        intens = rng.integers(0, 256, 300)
        pkt = l2_point_packet(self.seq, self.calib, line, ranges, intens)
        self.seq += 1
        return pkt, l2_reference(self.calib, line, ranges, intens)


def chunks(data: bytes, rng: np.random.Generator, hi: int = 120):
    i = 0
    while i < len(data):
        n = int(rng.integers(1, hi))
        yield data[i : i + n]
        i += n


# ---------------------------------------------------------------------------------------------- CRCs
def test_crc8_table_matches_datasheet():
    table = crc8_table()
    assert list(table[:16]) == DATASHEET_TABLE_HEAD
    assert list(table[-8:]) == DATASHEET_TABLE_TAIL
    rng = np.random.default_rng(0)
    for n in (0, 1, 46, 300):
        data = rng.integers(0, 256, n, dtype=np.uint8).tobytes()
        assert crc8_ldrobot(data) == crc8_bitwise(data)


def test_crc8_datasheet_sample_packet():
    assert crc8_ldrobot(DATASHEET_PACKET[:46]) == 0x50 == DATASHEET_PACKET[46]
    dec = LD06Decoder()
    (pkt,) = dec.feed(DATASHEET_PACKET)
    assert pkt.raw["speed_deg_s"] == 0x0868 == 2152
    assert pkt.raw["start_angle_deg"] == pytest.approx(324.27)
    assert pkt.raw["end_angle_deg"] == pytest.approx(334.70)
    assert pkt.raw["timestamp_ms"] == 0x1A3A
    assert list(pkt.raw["distances_mm"][[0, 1, 11]]) == [0xE0, 0xDC, 0xC0]
    assert list(pkt.raw["intensities"][[0, 1, 11]]) == [0xE4, 0xE2, 0xE5]
    # points: polar -> cartesian with the datasheet angles (clockwise)
    pts, its, _ = ld06_truth(32427, 33470, pkt.raw["distances_mm"], pkt.raw["intensities"])
    np.testing.assert_allclose(pkt.points, pts, atol=1e-6)
    np.testing.assert_array_equal(pkt.intensities, its)
    bad = bytearray(DATASHEET_PACKET)
    bad[10] ^= 0x01
    assert dec.feed(bytes(bad)) == [] and dec.bad_crc == 1


def test_crc32_is_the_sdk_crc():
    assert crc32_sdk(b"123456789") == 0xCBF43926 == zlib.crc32(b"123456789")
    rng = np.random.default_rng(1)
    data = rng.integers(0, 256, 1020, dtype=np.uint8).tobytes()
    assert crc32_sdk(data) == zlib.crc32(data)


# ---------------------------------------------------------------------------------------------- LD06
def test_ld06_points_angle_wrap_and_direction():
    d = [1000] * 12
    i = list(range(12))
    pkt_bytes = ld06_packet(35500, 380, d, i)  # 355.00 -> 3.80 degrees: wraps past 360
    (pkt,) = LD06Decoder().feed(pkt_bytes)
    pts, its, ang = ld06_truth(35500, 380, d, i)
    np.testing.assert_allclose(pkt.points, pts, atol=1e-6)
    np.testing.assert_allclose(pkt.scan_angles, ang, atol=1e-12)
    assert pkt.scan_angles[0] > 6.1 and pkt.scan_angles[-1] < 0.1  # wrapped inside the packet
    # 90 degrees clockwise is the sensor's right: y < 0 (x forward, y left, z up)
    (p90,) = LD06Decoder().feed(ld06_packet(9000, 9000 + 880, [2000] * 12, [0] * 12))
    assert p90.points[0] == pytest.approx([0.0, -2.0, 0.0], abs=1e-6)
    (p90m,) = LD06Decoder(clockwise=False).feed(ld06_packet(9000, 9000 + 880, [2000] * 12, [0] * 12))
    assert p90m.points[0] == pytest.approx([0.0, 2.0, 0.0], abs=1e-6)
    # distance 0 = no return: dropped from points, flagged in valid
    (p0,) = LD06Decoder().feed(ld06_packet(0, 880, [0, 500] + [700] * 10, [9] * 12))
    assert len(p0.points) == 11 and not p0.valid[0] and p0.valid[1:].all()


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_ld06_resync_every_valid_packet_once(seed):
    rng = np.random.default_rng(seed)
    gen = LD06Stream(seed)
    stream, truth, n_bad = b"", [], 0
    for _k in range(120):
        pkt, tr = gen.next()
        r = rng.random()
        if r < 0.15:
            stream += corrupt(pkt, rng)  # bad CRC: must not swallow its neighbours
            n_bad += 1
            continue
        if r < 0.25:
            stream += garbage(rng, int(rng.integers(1, 60)))
        elif r < 0.30:
            stream += pkt[: int(rng.integers(1, 46))]  # truncated packet right before a valid one
        elif r < 0.35:
            stream += b"\x54"  # a lone header byte right before the real header
        stream += pkt
        truth.append(tr)
    dec = LD06Decoder()
    got = []
    for c in chunks(stream, rng, hi=int(rng.integers(2, 100))):
        got += dec.feed(c)
    assert len(got) == len(truth)
    for p, (pts, its, _) in zip(got, truth):
        np.testing.assert_allclose(p.points, pts, atol=1e-6)
        np.testing.assert_array_equal(p.intensities, its)
    assert dec.bad_crc >= n_bad
    assert dec.packets == len(truth)
    # byte accounting: every byte is either in a valid packet, discarded, or still buffered
    assert dec.packets * 47 + dec.discarded_bytes + dec.buffered == len(stream)


def test_ld06_one_byte_at_a_time_and_dropped_packet_estimate():
    gen = LD06Stream(5, zero_fraction=0.0)
    pkts = [gen.next() for _ in range(10)]
    stream = b"".join(p for k, (p, _) in enumerate(pkts) if k not in (4, 5))  # the link lost 2 packets
    dec = LD06Decoder()
    got = [p for b in stream for p in dec.feed(bytes([b]))]
    assert len(got) == 8 and dec.dropped_packets == 2
    assert [p.dropped_before for p in got] == [0, 0, 0, 0, 2, 0, 0, 0]


# ---------------------------------------------------------------------------------------------- Unitree L2
def test_l2_point_packet_matches_sdk_loop():
    gen = L2Stream(3)
    for _ in range(3):
        pkt, (ref_pts, ref_its) = gen.next()
        (p,) = UnitreeL2Decoder().feed(pkt)
        assert p.seq == gen.seq - 1 and p.sensor_time == pytest.approx(1700000000 + 5000e-9)
        assert len(p.points) == len(ref_pts) > 150
        np.testing.assert_allclose(p.points, ref_pts, atol=2e-5)
        np.testing.assert_array_equal(p.intensities, ref_its)


def test_l2_zero_axis_offsets_give_range_norm():
    # With a_axis_dist = b_axis_dist = 0 the SDK model is a rotation of (0, r cos a, r sin a) for any
    # beta, xi, theta: |p| must equal the range.
    rng = np.random.default_rng(4)
    calib = (0.0, 0.0, 0.7, 0.03, 0.2, -0.1, 2.0, 0.001)
    line = (1.0, 0.001, 0.004, 0.0, 100.0, -1.2, math.pi / 300, 1e-5)
    ranges = rng.integers(1, 60000, 300)
    (p,) = UnitreeL2Decoder().feed(l2_point_packet(0, calib, line, ranges, np.zeros(300)))
    expected = f32(0.001) * (ranges.astype(np.float64) + 2.0)
    np.testing.assert_allclose(np.linalg.norm(p.points.astype(np.float64), axis=1), expected, rtol=1e-6)


def test_l2_range_limits_point_num_and_crc_scope():
    calib = (0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.001)
    line = (0.0, 0.0, 0.004, 1.0, 10.0, 0.0, 0.01, 1e-5)
    ranges = np.array([500, 2000, 20000, 0, 5000] + [3000] * 295)
    (p,) = UnitreeL2Decoder(max_range_m=4.0).feed(
        l2_point_packet(0, calib, line, ranges, np.arange(300) % 256, point_num=5)
    )
    # only 2.0 m passes: 0.5 < range_min, 20 > range_max, 0 invalid, 5.0 > user max; point_num = 5
    np.testing.assert_allclose(np.linalg.norm(p.points, axis=1), [2.0], rtol=1e-6)
    assert p.intensities.tolist() == [1.0]
    pkt_hd = l2_point_packet(0, calib, line, ranges, np.zeros(300), crc_scope="header+data")
    assert UnitreeL2Decoder().feed(pkt_hd) == []
    assert len(UnitreeL2Decoder(crc_scope="header+data").feed(pkt_hd)) == 1
    with pytest.raises(ValueError, match="crc_scope"):
        UnitreeL2Decoder(crc_scope="tail")


def test_l2_2d_packet():
    # Lidar2DPointData (type 103, 5536 bytes): x = 0, y = r cos(alpha), z = r sin(alpha) + a_axis_dist
    rng = np.random.default_rng(6)
    ranges = rng.integers(100, 9000, 1800)
    ranges[::7] = 0
    alpha0, dalpha = -math.pi / 2, math.pi / 1800
    payload = struct.pack("<4I", 9, 5512, 1700000001, 0) + struct.pack("<2I7f", *L2_STATE)
    payload += struct.pack("<8f", 0.02, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.001)
    payload += struct.pack("<6fI", 0.1, 0.0, 100.0, alpha0, dalpha, 1e-5, 1800)
    payload += struct.pack("<1800H", *ranges.tolist()) + bytes(1800)
    assert len(payload) == 5512
    pkt = b"\x55\xaa\x05\x0a" + struct.pack("<II", 103, 5536) + payload
    pkt += struct.pack("<II", crc32_sdk(payload), 0) + b"\x00\x00\x00\xff"
    (p,) = UnitreeL2Decoder().feed(pkt)
    keep = ranges >= 1
    r = f32(0.001) * ranges[keep]
    a = f32(alpha0) + np.arange(1800)[keep] * f32(dalpha)
    ref = np.stack([np.zeros_like(r), r * np.cos(a), r * np.sin(a) + f32(0.02)], axis=1)
    np.testing.assert_allclose(p.points, ref, atol=2e-5)
    assert p.seq == 9 and p.raw["packet_type"] == 103


@pytest.mark.parametrize("seed", [0, 1])
def test_l2_resync_every_valid_packet_once(seed):
    rng = np.random.default_rng(seed)
    gen = L2Stream(seed + 10)
    stream, truth, n_bad_crc = b"", [], 0
    imu_seq = 0
    for _k in range(40):
        pkt, tr = gen.next()
        r = rng.random()
        if r < 0.15:
            stream += corrupt(pkt, rng, 12, 1032)
            n_bad_crc += 1
            continue
        if r < 0.2:
            bad = bytearray(pkt)
            bad[-1] = 0x00  # wrong tail: rejected before the CRC
            stream += bytes(bad)
            continue
        if r < 0.35:
            g = bytearray(garbage(rng, int(rng.integers(1, 200)), with_fake_headers=False))
            g[:4] = b"\x55\xaa\x05\x0a"  # a header with a nonsense type / size
            stream += bytes(g)
        elif r < 0.45:
            stream += pkt[: int(rng.integers(1, 1043))]  # truncated
        if rng.random() < 0.3:
            stream += l2_imu_packet(imu_seq)
            imu_seq += 1
        stream += pkt
        truth.append(tr)
    dec = UnitreeL2Decoder()
    got = []
    for c in chunks(stream, rng, hi=700):
        got += dec.feed(c)
    assert len(got) == len(truth)
    for p, (pts, its) in zip(got, truth):
        np.testing.assert_allclose(p.points, pts, atol=2e-5)
        np.testing.assert_array_equal(p.intensities, its)
    assert dec.other_packets.get(104, 0) == imu_seq and dec.last_imu["linear_acceleration"][2] == pytest.approx(9.81)
    assert dec.bad_crc >= n_bad_crc


def test_l2_sequence_gaps():
    gen = L2Stream(7)
    pkts = [gen.next()[0] for _ in range(8)]
    dec = UnitreeL2Decoder()
    got = dec.feed(b"".join(p for k, p in enumerate(pkts) if k != 3))
    assert [p.dropped_before for p in got] == [0, 0, 0, 1, 0, 0, 0]
    # a shared counter (IMU packet taking a seq number between two point packets) is not a loss
    dec2 = UnitreeL2Decoder()
    gen2 = L2Stream(8)
    p0 = gen2.next()[0]
    gen2.seq += 1
    p2 = gen2.next()[0]
    got2 = dec2.feed(p0 + l2_imu_packet(1) + p2)
    assert [p.dropped_before for p in got2] == [0, 0]


# ---------------------------------------------------------------------------------------------- frames
class FakePort:
    """An in-memory serial port: returns the given chunks, then fails like an unplugged adapter."""

    def __init__(self, chunks_: list[bytes]) -> None:
        self._chunks = list(chunks_)
        self.closed = False

    @property
    def in_waiting(self) -> int:
        if not self._chunks:
            raise serial.SerialException("device disconnected")
        return len(self._chunks[0])

    def read(self, n: int) -> bytes:
        if not self._chunks:
            raise serial.SerialException("device disconnected")
        c = self._chunks[0]
        out, rest = c[:n], c[n:]
        if rest:
            self._chunks[0] = rest
        else:
            self._chunks.pop(0)
        return out

    def close(self) -> None:
        self.closed = True


def port_sequence(ports: list[FakePort]):
    it = iter(ports)

    def factory():
        try:
            return next(it)
        except StopIteration:
            raise serial.SerialException("no such port") from None

    return factory


def collect(src) -> list:
    frames = []
    with pytest.raises(LidarError, match="did not come back"):
        for f in src:
            frames.append(f)
    return frames


def test_revolution_frames_and_partial_frame_on_unplug():
    gen = LD06Stream(11, start_cdeg=20000)
    rng = np.random.default_rng(11)
    # 1st connection: starts mid-turn (200 deg), 3 full turns, then unplugged in the middle of a turn.
    n1 = 15 + 3 * 75 // 2 + 20
    seg1 = [gen.next() for _ in range(n1)]
    gen2 = LD06Stream(12, start_cdeg=5000)
    seg2 = [gen2.next() for _ in range(130)]  # 50 deg + 1248 deg: 2 full turns

    def turns(seg):
        """Ground-truth full turns (cut at the angle wrap, first partial turn dropped)."""
        pts = np.concatenate([t[1][0] for t in seg])
        ang = np.concatenate([t[1][2] for t in seg])
        valid = np.concatenate([np.frombuffer(p, np.uint8, 36, 6).reshape(12, 3)[:, :2].any(axis=1) for p, _ in seg])
        wraps = np.flatnonzero(np.diff(ang) < -math.pi) + 1
        cum = np.concatenate([[0], np.cumsum(valid)])
        return [pts[cum[a] : cum[b]] for a, b in zip(wraps[:-1], wraps[1:])]

    ports = [FakePort(list(chunks(b"".join(p for p, _ in seg), rng, 90))) for seg in (seg1, seg2)]
    src = SerialLidarSource(
        port_factory=port_sequence(ports), decoder="ld06", initial_backoff_s=0.0, max_reconnect_attempts=3
    )
    frames = collect(src)
    expected = turns(seg1) + turns(seg2)
    assert len(frames) == len(expected) == 3 + 2
    for f, e in zip(frames, expected):
        np.testing.assert_allclose(f.points, e, atol=1e-6)
        ang = np.mod(np.arctan2(-f.points[:, 1], f.points[:, 0]), 2 * math.pi)
        assert ang[0] < math.radians(5.0) and ang[-1] > math.radians(355.0)  # a whole turn
    assert [f.index for f in frames] == list(range(5))
    assert src.reconnects == 1
    assert src.dropped_frames == 2  # the turn cut by each unplug
    assert ports[0].closed and ports[1].closed


def test_points_and_period_policies():
    gen = LD06Stream(13, zero_fraction=0.0)
    data = b"".join(gen.next()[0] for _ in range(10))  # 120 points
    src = SerialLidarSource(
        port_factory=port_sequence([FakePort([data])]),
        points_per_frame=50,
        initial_backoff_s=0.0,
        max_reconnect_attempts=1,
    )
    frames = collect(src)
    assert [len(f.points) for f in frames] == [50, 50]
    assert src.dropped_frames == 1  # the last 20 points never made a frame

    ticks = iter(np.arange(0, 100, 0.1))
    data = b"".join(gen.next()[0] for _ in range(10))
    src = SerialLidarSource(
        port_factory=port_sequence([FakePort([data[k : k + 47] for k in range(0, len(data), 47)])]),
        frame_period_s=0.35,
        initial_backoff_s=0.0,
        max_reconnect_attempts=1,
        clock=lambda: float(next(ticks)),
    )
    frames = collect(src)
    assert [f.meta["n_packets"] for f in frames] == [4, 4]  # one packet per 0.1 s tick


def test_bad_arguments_raise_input_errors():
    with pytest.raises(InputError, match="port"):
        SerialLidarSource()
    with pytest.raises(LidarError, match="at most one"):
        SerialLidarSource("/dev/null", points_per_frame=10, packets_per_frame=2)
    with pytest.raises(LidarError, match="unknown LiDAR protocol"):
        SerialLidarSource("/dev/null", decoder="velodyne")
    with pytest.raises(LidarError, match="cannot open"):
        SerialLidarSource("/dev/does-not-exist-ttyUSB9").open()


# ---------------------------------------------------------------------------------------------- pty
class PtyLink:
    """A plug-able pseudo-terminal: the source opens the slave with pyserial, we write the master."""

    def __init__(self, baudrate: int) -> None:
        self.baudrate = baudrate
        self.master: int | None = None
        self.slave: int | None = None
        self.path: str | None = None
        self.opened = threading.Event()
        self.opens = 0

    def plug(self) -> None:
        m, s = os.openpty()
        tty.setraw(s)  # byte-exact from the first byte (pyserial also sets raw mode on open)
        self.opened.clear()
        self.master, self.slave = m, s
        self.path = os.ttyname(s)

    def unplug(self) -> None:
        self.path = None
        os.close(self.master)
        os.close(self.slave)
        self.master = self.slave = None

    def factory(self):
        path = self.path
        if path is None:
            raise serial.SerialException("unplugged")
        ser = serial.Serial(path, self.baudrate, timeout=0.02)
        self.opens += 1
        self.opened.set()
        return ser

    def write(self, data: bytes, rng: np.random.Generator, hi: int) -> None:
        for c in chunks(data, rng, hi):
            os.write(self.master, c)
            if rng.random() < 0.1:
                time.sleep(0.0005)


def wait_for(cond, timeout: float = 10.0) -> None:
    t0 = time.monotonic()
    while not cond():
        if time.monotonic() - t0 > timeout:
            raise AssertionError("timed out waiting for the source")
        time.sleep(0.002)


def run_pty_session(decoder, phases: list[bytes], baudrate: int, seed: int, hi: int):
    """Write each phase on a fresh pty (unplug/replug between), return (frames, source, errors)."""
    link = PtyLink(baudrate)
    link.plug()
    rng = np.random.default_rng(seed)
    src = SerialLidarSource(
        port_factory=link.factory,
        decoder=decoder,
        packets_per_frame=1,
        initial_backoff_s=0.005,
        max_backoff_s=0.05,
        max_reconnect_attempts=20,
        idle_timeout_s=5.0,
    )
    errors: list[BaseException] = []

    def emulator():
        try:
            written = 0
            for k, data in enumerate(phases):
                if k:
                    link.unplug()
                    time.sleep(0.05)  # the source fails to reopen a few times (backoff path)
                    link.plug()
                assert link.opened.wait(10), "the source never opened the port"
                link.write(data, rng, hi)
                written += len(data)
                wait_for(lambda: src.bytes_received >= written)  # noqa: B023 (called within this iteration)
            link.unplug()  # for good: the source gives up after max_reconnect_attempts
        except BaseException as exc:  # noqa: BLE001 - reported by the test
            errors.append(exc)

    th = threading.Thread(target=emulator, daemon=True)
    th.start()
    frames = collect(src)
    th.join(10)
    assert not errors, errors
    return frames, src, link


def test_pty_ld06_garbage_bad_crc_split_and_replug():
    rng = np.random.default_rng(21)
    gen = LD06Stream(21)
    phases, truth, n_bad = [], [], 0
    for phase in range(2):
        data = b""
        for _k in range(60):
            pkt, tr = gen.next()
            if rng.random() < 0.12:
                data += corrupt(pkt, rng)
                n_bad += 1
                continue
            if rng.random() < 0.2:
                data += garbage(rng, int(rng.integers(1, 40)))
            data += pkt
            truth.append(tr)
        if phase == 0:
            data += gen.next()[0][:30]  # unplugged in the middle of a packet
        phases.append(data)
    frames, src, link = run_pty_session("ld06", phases, 230400, seed=22, hi=64)
    assert len(frames) == len(truth)
    for f, (pts, its, _) in zip(frames, truth):
        np.testing.assert_allclose(f.points, pts, atol=1e-6)
        np.testing.assert_array_equal(f.meta["intensities"], its)
    st = src.stats()
    assert st["reconnects"] == 1 and link.opens == 2
    assert st["decoder_bad_crc"] >= n_bad and st["decoder_discarded_bytes"] >= 30
    assert st["dropped_frames"] == 0 and st["bad_frames"] == 0
    assert st["bytes_received"] == sum(len(p) for p in phases)


def test_pty_unitree_l2_with_imu_garbage_bad_crc_and_replug():
    rng = np.random.default_rng(31)
    gen = L2Stream(31)
    phases, truth, n_bad, imu = [], [], 0, 0
    for phase in range(2):
        data = b""
        for _k in range(12):
            pkt, tr = gen.next()
            if rng.random() < 0.2:
                data += corrupt(pkt, rng, 12, 1032)
                n_bad += 1
                continue
            if rng.random() < 0.3:
                data += garbage(rng, int(rng.integers(1, 100)), with_fake_headers=False)
            if rng.random() < 0.5:
                data += l2_imu_packet(imu)
                imu += 1
            data += pkt
            truth.append(tr)
        if phase == 0:
            data += gen.next()[0][:500]
        phases.append(data)
    frames, src, _ = run_pty_session("unitree_l2", phases, 4_000_000, seed=32, hi=1500)
    assert len(frames) == len(truth)
    for f, (pts, its) in zip(frames, truth):
        np.testing.assert_allclose(f.points, pts, atol=2e-5)
        np.testing.assert_array_equal(f.meta["intensities"], its)
        assert f.meta["decoder"] == "unitree_l2" and f.meta["sensor_time"] == pytest.approx(1.7e9)
    st = src.stats()
    assert st["reconnects"] == 1 and st["decoder_bad_crc"] >= n_bad
    assert src.decoder.other_packets.get(104, 0) == imu
