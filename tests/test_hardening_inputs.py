"""M8 hardening: bad inputs end in one clear line (an InputError), never a hang, a traceback or a silent wrong answer.

One test (or two) per item of the issue: 5 calibration size and distortion in ``register``, 7a its
exit code on a failed result, 8 unreadable calibration files, 9 image read limits, 10 truncated
JPEGs with an end-of-image marker, 11 implausible calibration values, 17 LiDAR packet plausibility.
"""

from __future__ import annotations

import json
import math
import os
import struct
import threading
import zlib
from pathlib import Path

import cv2
import numpy as np
import pytest
from realdata import REDKITCHEN, require
from test_serial_lidar import ld06_packet
from typer.testing import CliRunner

from dinoreg_edge.calib.camera import CalibrationError, Camera, intrinsic_matrix
from dinoreg_edge.calib.extrinsics import validate_transform
from dinoreg_edge.calib.formats import load_calibration
from dinoreg_edge.cli import app
from dinoreg_edge.core.image_io import MAX_IMAGE_BYTES, ImageReadError, read_color, read_depth

ROOT = Path(__file__).resolve().parents[1]
DEFAULT_BUNDLE = ROOT / "models" / "default-int8"
# TUM fr1 colour camera (shared/data/README.md): its images are not undistorted.
TUM_K = intrinsic_matrix(517.3, 516.5, 318.6, 255.3)
TUM_D = [0.2624, -0.9531, -0.0054, 0.0026, 1.1633]


def _ros_yaml(path: Path, K: np.ndarray, size: tuple[int, int], dist=(0.0, 0.0, 0.0, 0.0, 0.0)) -> Path:
    data = ", ".join(repr(float(v)) for v in np.asarray(K).reshape(-1))
    path.write_text(
        f"image_width: {size[0]}\nimage_height: {size[1]}\n"
        f"camera_matrix: {{rows: 3, cols: 3, data: [{data}]}}\n"
        f"distortion_model: plumb_bob\n"
        f"distortion_coefficients: {{rows: 1, cols: {len(dist)}, data: {list(map(float, dist))}}}\n"
    )
    return path


def _frame_args(i: int, j: int, src_depth: str | None = None) -> list[str]:
    f = lambda k, kind: str(REDKITCHEN / f"frame-{k:06d}.{kind}")  # noqa: E731
    return [
        "--ref-color",
        f(i, "color.jpg"),
        "--ref-depth",
        f(i, "depth.png"),
        "--src-color",
        f(j, "color.jpg"),
        "--src-depth",
        src_depth or f(j, "depth.png"),
    ]


class _FakeRegistrar:
    """Stands in for runtime.pipeline.Registrar: records what ``register`` hands it."""

    seen: dict = {}
    status = "ok"

    def __init__(self, bundle, settings) -> None:
        _FakeRegistrar.acceptance = settings.acceptance
        _FakeRegistrar.model_scale = settings.model_scale

    def register_rgbd(self, rc, rd, sc, sd, K):
        from dinoreg_edge.runtime.pipeline import RegistrationResult

        _FakeRegistrar.seen = {"ref_color": rc, "ref_depth": rd, "src_color": sc, "src_depth": sd, "K": np.array(K)}
        if _FakeRegistrar.status == "failed":
            return RegistrationResult.failed("fake: nothing to register")
        ok = RegistrationResult.failed("")
        ok.status = "ok"
        return ok


def _register(monkeypatch, *args: str, status: str = "ok"):
    monkeypatch.setattr("dinoreg_edge.runtime.pipeline.Registrar", _FakeRegistrar)
    _FakeRegistrar.seen, _FakeRegistrar.status = {}, status
    return CliRunner().invoke(app, ["register", "--bundle", "unused", *args])


# ---------------------------------------------------------------------------------------------- item 5
def test_item5_calibration_is_matched_to_the_image_size(tmp_path, monkeypatch):
    from dinoreg_edge.runtime.intrinsics import camera_for_images

    # A 3DMatch txt has no size: it is for the images' size. A correct K for 4000x3000 images is accepted...
    big = tmp_path / "big.txt"
    big.write_text("3000 0 1999.5\n0 3000 1499.5\n0 0 1\n")
    cam = camera_for_images(big, (4000, 3000))
    assert cam.image_size == (4000, 3000) and cam.cx == 1999.5
    # ... and a 640x480 K for 4000x3000 images is refused instead of silently used.
    small = tmp_path / "small.txt"
    small.write_text("585 0 320\n0 585 240\n0 0 1\n")
    with pytest.raises(CalibrationError, match=r"principal point \(320, 240\).*4000x3000 images"):
        camera_for_images(small, (4000, 3000))
    # KITTI states no size either: its K does not fit 640x480 images.
    if (kitti := ROOT.parents[1] / "shared" / "data" / "kitti-object" / "calib" / "000000.txt").is_file():
        assert camera_for_images(kitti, (1242, 375)).image_size == (1242, 375)
        with pytest.raises(CalibrationError, match="640x480 images"):
            camera_for_images(kitti, (640, 480))
    # A file that states its size: a uniform resize is scaled (Camera.scaled), another size refused.
    K2 = intrinsic_matrix(1170.0, 1170.0, 640.5, 480.5)
    ros = _ros_yaml(tmp_path / "hd.yaml", K2, (1280, 960))
    np.testing.assert_allclose(camera_for_images(ros, (640, 480)).K, Camera(K2, (1280, 960)).scaled(640, 480).K)
    np.testing.assert_allclose(camera_for_images(ros, (640, 480)).K, intrinsic_matrix(585.0, 585.0, 320.0, 240.0))
    wide = _ros_yaml(tmp_path / "wide.yaml", intrinsic_matrix(585.0, 585.0, 400.0, 240.0), (800, 480))
    with pytest.raises(CalibrationError, match=r"for 800x480 images but the images are 640x480, not a resize"):
        camera_for_images(wide, (640, 480))

    # The command uses it: the K handed to the registrar is the scaled one, a wrong size is one line, exit 2.
    require(REDKITCHEN)
    result = _register(monkeypatch, *_frame_args(0, 20), "--intrinsics", str(ros))
    assert result.exit_code == 0, result.output
    np.testing.assert_allclose(_FakeRegistrar.seen["K"], intrinsic_matrix(585.0, 585.0, 320.0, 240.0))
    result = _register(monkeypatch, *_frame_args(0, 20), "--intrinsics", str(wide))
    assert result.exit_code == 2 and "Traceback" not in result.output
    assert "800x480" in result.output and len(result.output.strip().splitlines()) == 1


def test_item5_register_undistorts_colour_linearly_and_depth_nearest(tmp_path, monkeypatch):
    from dinoreg_edge.calib.undistort import undistort_rgbd

    H, W = 480, 640
    u, v = np.meshgrid(np.arange(W, dtype=np.float64), np.arange(H, dtype=np.float64))
    for cam in (
        Camera(TUM_K, (W, H), TUM_D),
        Camera(intrinsic_matrix(300.0, 300.0, 320.5, 239.5), (W, H), [0.1, 0.01, -0.001, 1e-4], "equidistant"),
    ):
        # Closed form (the camera model, not OpenCV): output pixel (u, v) shows the input at K distort(K^-1 (u, v, 1)).
        src = cam.distort_normalized(np.stack([(u.ravel() - cam.cx) / cam.fx, (v.ravel() - cam.cy) / cam.fy], axis=1))
        su = (cam.fx * src[:, 0] + cam.cx).reshape(H, W)
        sv = (cam.fy * src[:, 1] + cam.cy).reshape(H, W)
        depth = np.arange(1, H * W + 1, dtype=np.float32).reshape(H, W)  # every pixel its own value
        color = np.zeros((H, W, 3), np.uint8)
        color[..., 0] = np.round(0.3 * u)
        color[..., 1] = np.round(0.5 * v)
        out_color, out_depth, undistorted = undistort_rgbd(cam, color, depth)
        assert not undistorted.is_distorted and np.array_equal(undistorted.K, cam.K)
        # depth: exactly the nearest input pixel's value (0 outside), except at rounding ties (float32 maps)
        iu, iv = np.round(su).astype(int), np.round(sv).astype(int)
        inside = (iu >= 0) & (iu < W) & (iv >= 0) & (iv < H)
        expected = np.where(inside, depth[iv.clip(0, H - 1), iu.clip(0, W - 1)], 0)
        tie = np.minimum(np.abs(su - np.floor(su) - 0.5), np.abs(sv - np.floor(sv) - 0.5)) < 1e-3
        assert np.array_equal(out_depth[~tie], expected[~tie])
        assert set(np.unique(out_depth)) <= set(np.unique(depth)) | {0.0}  # never a blend of two depths
        # colour: bilinear, so a linear ramp comes out as the ramp at the source position
        inner = (su >= 1) & (su <= W - 2) & (sv >= 1) & (sv <= H - 2)
        assert np.abs(out_color[..., 0][inner] - 0.3 * su[inner]).max() <= 1.0
        assert np.abs(out_color[..., 1][inner] - 0.5 * sv[inner]).max() <= 1.0

    # The command undistorts both frames before registering them; the K stays the calibration's.
    require(REDKITCHEN)
    tum = _ros_yaml(tmp_path / "tum.yaml", TUM_K, (W, H), TUM_D)
    result = _register(monkeypatch, *_frame_args(0, 20), "--intrinsics", str(tum))
    assert result.exit_code == 0, result.output
    seen = _FakeRegistrar.seen
    np.testing.assert_array_equal(seen["K"], TUM_K)
    raw_depth = read_depth(REDKITCHEN / "frame-000000.depth.png")
    exp_color, exp_depth, _ = undistort_rgbd(
        Camera(TUM_K, (W, H), TUM_D), read_color(REDKITCHEN / "frame-000000.color.jpg"), raw_depth
    )
    assert np.array_equal(seen["ref_depth"], exp_depth) and np.array_equal(seen["ref_color"], exp_color)
    assert not np.array_equal(seen["ref_depth"], raw_depth)


# ---------------------------------------------------------------------------------------------- item 7a
def test_item7a_register_exits_1_when_the_result_failed(monkeypatch, tmp_path):
    require(REDKITCHEN)
    intr = str(REDKITCHEN / "camera-intrinsics.txt")
    result = _register(monkeypatch, *_frame_args(0, 20), "--intrinsics", intr, "--json", status="failed")
    assert result.exit_code == 1
    assert json.loads(result.stdout)["status"] == "failed"  # the JSON is still printed
    result = _register(monkeypatch, *_frame_args(0, 20), "--intrinsics", intr, status="failed")
    assert result.exit_code == 1 and "status: failed (fake: nothing to register)" in result.stdout
    assert _register(monkeypatch, *_frame_args(0, 20), "--intrinsics", intr).exit_code == 0
    assert _FakeRegistrar.acceptance == "bundle"  # the bundle's calibrated acceptance rule, by default
    assert _register(monkeypatch, *_frame_args(0, 20), "--intrinsics", intr, "--acceptance", "off").exit_code == 0
    assert _FakeRegistrar.acceptance == "off"
    refused = _register(monkeypatch, *_frame_args(0, 20), "--intrinsics", intr, "--acceptance", "on")
    assert refused.exit_code == 2 and "acceptance: expected one of bundle, view-rule, off, got 'on'" in refused.output

    # The real runtime: an empty source depth image gives a 'failed' result, exit 1.
    if not (DEFAULT_BUNDLE / "manifest.json").is_file():
        pytest.skip(f"{DEFAULT_BUNDLE} has no manifest.json")
    monkeypatch.undo()
    empty = tmp_path / "empty.png"
    cv2.imwrite(str(empty), np.zeros((480, 640), np.uint16))
    result = CliRunner().invoke(
        app,
        ["register", "--bundle", str(DEFAULT_BUNDLE), *_frame_args(0, 20, str(empty)), "--intrinsics", intr, "--json"],
    )
    assert result.exit_code == 1, result.output
    assert json.loads(result.stdout)["status"] == "failed"


# ---------------------------------------------------------------------------------------------- item 8
def test_item8_unreadable_calibration_files_are_one_line_errors(tmp_path, monkeypatch):
    binary = tmp_path / "camera-intrinsics.txt"
    binary.write_bytes(b"\xff\xfe\x00\x01 585 0 320\n")
    with pytest.raises(CalibrationError, match="not UTF-8 text"):
        load_calibration(binary)
    rows = tmp_path / "cv.yaml"
    rows.write_text(
        "%YAML:1.0\nimage_width: 640\nimage_height: 480\ncamera_matrix: !!opencv-matrix\n"
        "   rows: 3\n   cols: 3\n   dt: d\n   data: [ 500., 0., 320., 0., 500., 240., 0., 0. ]\n"
    )
    with pytest.raises(
        CalibrationError, match=r"cv.yaml: key 'camera_matrix': not a valid !!opencv-matrix \(rows x cols"
    ):
        load_calibration(rows)
    require(REDKITCHEN)
    for path in (binary, rows):
        result = _register(monkeypatch, *_frame_args(0, 20), "--intrinsics", str(path))
        assert result.exit_code == 2, result.output
        lines = result.output.strip().splitlines()
        assert len(lines) == 1 and lines[0].startswith("error: ") and path.name in lines[0], result.output


# ---------------------------------------------------------------------------------------------- item 9
def _png_header(width: int, height: int) -> bytes:
    def chunk(kind: bytes, body: bytes) -> bytes:
        return struct.pack(">I", len(body)) + kind + body + struct.pack(">I", zlib.crc32(kind + body))

    ihdr = struct.pack(">IIBBBBB", width, height, 16, 0, 0, 0, 0)
    return b"\x89PNG\r\n\x1a\n" + chunk(b"IHDR", ihdr) + chunk(b"IDAT", zlib.compress(b"\0" * 64)) + chunk(b"IEND", b"")


def test_item9_image_reads_refuse_special_files_and_oversized_images(tmp_path):
    # A FIFO as depth: refused at once (reading it would block until a writer came).
    fifo = tmp_path / "depth.png"
    os.mkfifo(fifo)
    outcome: list = []

    def read() -> None:
        try:
            read_depth(fifo)
        except ImageReadError as exc:
            outcome.append(str(exc))

    thread = threading.Thread(target=read, daemon=True)
    thread.start()
    thread.join(5.0)
    if thread.is_alive():  # unblock the reader before failing
        with open(fifo, "wb"):
            pass
        thread.join(5.0)
        pytest.fail("read_depth blocked on a FIFO")
    assert outcome and "FIFO" in outcome[0] and "not a regular image file" in outcome[0]
    # /dev/zero as colour: a device, refused before a byte is read.
    with pytest.raises(ImageReadError, match="/dev/zero: is a device"):
        read_color("/dev/zero")
    # A file beyond the byte limit (sparse: no disk used).
    huge = tmp_path / "huge.png"
    with open(huge, "wb") as f:
        f.truncate(MAX_IMAGE_BYTES + 1)
    with pytest.raises(ImageReadError, match="larger than the 256 MiB"):
        read_depth(huge)
    # A 200-byte PNG declaring 20000x20000 pixels: refused from its header, before decoding.
    bomb = tmp_path / "bomb.png"
    bomb.write_bytes(_png_header(20000, 20000))
    with pytest.raises(ImageReadError, match=r"20000x20000 image \(400 megapixels\) is larger than the 50"):
        read_depth(bomb)
    # A small JPEG whose frame header declares 12000x10000 (120 megapixels).
    _, enc = cv2.imencode(".jpg", np.full((16, 16, 3), 90, np.uint8))
    data = bytearray(enc.tobytes())
    sof = data.find(b"\xff\xc0")
    data[sof + 5 : sof + 9] = struct.pack(">HH", 10000, 12000)
    big_jpeg = tmp_path / "big.jpg"
    big_jpeg.write_bytes(bytes(data))
    with pytest.raises(ImageReadError, match="12000x10000 image"):
        read_color(big_jpeg)
    # Ordinary images still read.
    small = tmp_path / "ok.png"
    cv2.imwrite(str(small), np.full((4, 5), 1500, np.uint16))
    assert read_depth(small).shape == (4, 5)


# ---------------------------------------------------------------------------------------------- item 10
def test_item10_truncated_jpeg_with_an_end_marker_is_refused(tmp_path):
    require(REDKITCHEN)
    data = (REDKITCHEN / "frame-000000.color.jpg").read_bytes()
    cut = tmp_path / "cut.jpg"
    cut.write_bytes(data[: len(data) // 2] + b"\xff\xd9")  # cut in the middle, end-of-image marker appended
    with pytest.raises(
        ImageReadError, match=r"cut.jpg: truncated JPEG \(its last 16x16 block decodes to the uniform grey 128"
    ):
        read_color(cut)
    # No false alarm on the real frames.
    for k in range(0, 500, 25):
        assert read_color(REDKITCHEN / f"frame-{k:06d}.color.jpg").shape == (480, 640, 3)


# ---------------------------------------------------------------------------------------------- item 11
@pytest.mark.parametrize(
    "build, words",
    [
        (lambda: Camera(intrinsic_matrix(1e300, 500.0, 320.0, 240.0), (640, 480)), ["K", "fx=1e+300", "640x480"]),
        (lambda: Camera(intrinsic_matrix(500.0, 500.0, 320.0, 240.0, skew=1e300), (640, 480)), ["skew"]),
        (
            lambda: Camera(intrinsic_matrix(500.0, 500.0, 320.0, 240.0), (640, 480), [1e308, 0, 0, 0, 0]),
            ["distortion", "1e+308", "1000"],
        ),
        (
            lambda: Camera(intrinsic_matrix(500.0, 500.0, 320.0, 240.0), (int(1e11), 480)),
            ["image_size", "100000000000", "65535"],
        ),
        (
            lambda: validate_transform(
                np.array([[1, 0, 0, 1e300], [0, 1, 0, 0], [0, 0, 1, 0], [0, 0, 0, 1.0]]), "T_cam_lidar"
            ),
            ["T_cam_lidar", "translation", "1e+300", "1000 m"],
        ),
    ],
)
def test_item11_implausible_calibration_values_are_refused(build, words):
    with pytest.raises(CalibrationError) as info:
        build()
    for word in words:
        assert word in str(info.value), (word, str(info.value))


def test_item11_every_format_gets_the_bounds(tmp_path):
    ros = _ros_yaml(tmp_path / "ros.yaml", intrinsic_matrix(1e300, 1e300, 320.0, 240.0), (640, 480))
    with pytest.raises(CalibrationError, match=r"ros camera_info .*ros.yaml: K: focal lengths"):
        load_calibration(ros)
    (tmp_path / "kalibr.yaml").write_text(
        "cam0:\n  camera_model: pinhole\n  intrinsics: [500, 500, 320, 240]\n  distortion_model: radtan\n"
        "  distortion_coeffs: [0, 0, 0, 0]\n  resolution: [640, 480]\n"
        "  T_cam_lidar: [[1, 0, 0, 1e300], [0, 1, 0, 0], [0, 0, 1, 0], [0, 0, 0, 1]]\n"
    )
    with pytest.raises(CalibrationError, match=r"kalibr.yaml: cam0.T_cam_lidar: implausible translation"):
        load_calibration(tmp_path / "kalibr.yaml")
    # real extremes stay accepted: a wide fisheye, a long lens, a 20-megapixel sensor, a rig 30 m long
    Camera(intrinsic_matrix(200.0, 200.0, 640.0, 480.0), (1280, 960), [0.3, -0.1, 0.02, -0.003], "equidistant")
    Camera(intrinsic_matrix(60000.0, 60000.0, 2736.0, 1824.0), (5472, 3648), [-0.5, 40.0, 0.001, 0.001, -300.0])
    validate_transform(np.array([[1, 0, 0, 30.0], [0, 1, 0, 0], [0, 0, 1, 0], [0, 0, 0, 1]]))


# ---------------------------------------------------------------------------------------------- item 17
def _ld06(start: int, end: int, dists, speed: int = 3600, stamp: int = 100) -> bytes:
    """An LD06 packet with a VALID CRC-8 (as a corrupted packet that the CRC lets through has)."""
    return ld06_packet(start, end, dists, [200] * len(dists), speed, stamp)


def _l2(
    seq: int,
    calib=(0.0075, 0.012, 2.0769, 0.0396, 0.015708, 0.00545, 3.0, 0.001),
    line=(0.0, math.pi / 15000, 0.004623, 0.05, 30.0, -math.pi / 2, math.pi / 300, 1e-5),
    point_num: int = 300,
) -> bytes:
    """A Unitree L2 point packet (type 102) with a valid CRC-32 over the payload."""
    payload = struct.pack("<4I", seq, 1020, 1700000000, 0) + struct.pack("<2I7f", 1000, 2000, 0, 0, 0, 40, 30, 5, 38)
    payload += struct.pack("<8f", *calib) + struct.pack("<8fI", *line, point_num)
    payload += struct.pack("<300H", *([3000] * 300)) + bytes(300)
    head = b"\x55\xaa\x05\x0a" + struct.pack("<II", 102, 1044)
    return head + payload + struct.pack("<II", zlib.crc32(payload), 0) + b"\x00\x00\x00\xff"


def test_item17_lidar_decoders_refuse_implausible_packets_and_points():
    from dinoreg_edge.devices.lidar import LD06Decoder, UnitreeL2Decoder

    good = _ld06(1000, 1880, [1000] * 12)
    bad = [
        _ld06(1000, 1880, [1000] * 12, speed=60000),  # 167 Hz: the datasheet says 5-13 Hz
        _ld06(1000, 1880, [1000] * 12, stamp=45000),  # the timestamp restarts after 30000 ms
        _ld06(1000, 1100, [1000] * 12),  # 1 degree in 11 steps at 10 Hz = 39 600 samples/s
    ]
    dec = LD06Decoder()
    got = dec.feed(b"".join(bad) + good)
    assert len(got) == 1 and got[0].raw["start_angle_deg"] == 10.0
    assert dec.stats()["bad_packets"] >= 3
    # a return beyond the datasheet's 12 m (a corrupted distance field) is dropped and counted
    dec = LD06Decoder()
    (pkt,) = dec.feed(_ld06(1000, 1880, [1000] * 11 + [60000]))
    assert len(pkt.points) == 11 and not pkt.valid[11] and dec.stats()["rejected_points"] == 1
    assert np.linalg.norm(pkt.points, axis=1).max() < 12.0

    calib = (0.0075, 0.012, 2.0769, 0.0396, 0.015708, 0.00545, 3.0, 0.001)
    line = (0.0, math.pi / 15000, 0.004623, 0.05, 30.0, -math.pi / 2, math.pi / 300, 1e-5)
    dec = UnitreeL2Decoder()
    stream = _l2(0)
    stream += _l2(1, line=(math.nan, *line[1:]))  # NaN start angle: NaN points before
    stream += _l2(2, calib=(math.inf, *calib[1:]))  # infinite axis offset
    stream += _l2(3, calib=(*calib[:7], -0.001))  # negative range scale
    stream += _l2(4, point_num=301)  # more returns than the packet holds
    stream += _l2(5, line=(0.0, 1.0, *line[2:]))  # 300 rad of horizontal sweep in one packet
    stream += _l2(6)
    got = dec.feed(stream)
    assert [p.seq for p in got] == [0, 6] and dec.stats()["bad_packets"] == 5
    assert got[1].dropped_before == 5  # the refused packets count as lost
    assert all(np.isfinite(p.points).all() and len(p.points) == 300 for p in got)
    # finite fields whose returns still come out non-finite (point times overflowing float32): dropped, counted
    dec = UnitreeL2Decoder()
    (p,) = dec.feed(_l2(0, line=(*line[:7], 3e38)))
    assert len(p.points) == 2 and dec.stats()["rejected_points"] == 298
    assert np.isfinite(p.raw["point_times"]).all()
