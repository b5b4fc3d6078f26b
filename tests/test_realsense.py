"""RealSenseSource without a camera: the missing-library message, the conversion and intrinsics
mapping on duck-typed librealsense objects, and the whole source on a fake pyrealsense2 module
(stream configuration, alignment call, depth scale, frame-number gaps, reconnect after the
"Frame didn't arrive" RuntimeError librealsense raises on a timeout / unplug)."""

from __future__ import annotations

import sys
from types import SimpleNamespace

import numpy as np
import pytest

from dinoreg_edge.calib.camera import Camera
from dinoreg_edge.devices import realsense
from dinoreg_edge.devices.realsense import (
    INSTALL_MESSAGE,
    RealSenseError,
    RealSenseSource,
    _convert,
    camera_from_rs_intrinsics,
)
from dinoreg_edge.errors import InputError


def test_missing_pyrealsense2_message(monkeypatch):
    monkeypatch.setitem(sys.modules, "pyrealsense2", None)  # import -> ImportError
    with pytest.raises(InputError, match="pyrealsense2 is not installed: pip install pyrealsense2"):
        RealSenseSource()
    assert "pip install pyrealsense2" in INSTALL_MESSAGE


class FakeFrame:
    def __init__(self, data, number, ts_ms):
        self.data, self.number, self.ts = data, number, ts_ms

    def get_data(self):
        return memoryview(np.ascontiguousarray(self.data))  # like rs.BufData: a buffer, not an ndarray

    def get_frame_number(self):
        return self.number

    def get_timestamp(self):
        return self.ts

    def get_frame_timestamp_domain(self):
        return "timestamp_domain.global_time"

    def __bool__(self):
        return True


def intr(model="brown_conrady", coeffs=(0.1, -0.2, 0.001, 0.002, 0.05), w=64, h=48):
    return SimpleNamespace(
        width=w, height=h, fx=60.0, fy=61.0, ppx=w / 2 - 0.8, ppy=h / 2 - 0.1, model=model, coeffs=list(coeffs)
    )


def test_convert_fake_frames():
    rng = np.random.default_rng(0)
    bgr = rng.integers(0, 256, (48, 64, 3), dtype=np.uint8)
    z16 = rng.integers(0, 65535, (48, 64), dtype=np.uint16)
    cam = camera_from_rs_intrinsics(intr())
    f = _convert(FakeFrame(bgr, 41, 1234.5), FakeFrame(z16, 41, 1234.0), 0.00025, cam, index=2)
    np.testing.assert_array_equal(f.color, bgr)
    np.testing.assert_allclose(f.depth, z16 * 0.00025, rtol=1e-7)
    assert f.depth.dtype == np.float32 and f.timestamp == pytest.approx(1.2345) and f.index == 2
    assert f.meta["frame_number"] == 41 and f.meta["timestamp_domain"] == "global_time"
    with pytest.raises(RealSenseError, match="not aligned"):
        _convert(FakeFrame(bgr, 1, 0), FakeFrame(z16[:10], 1, 0), 0.001)
    with pytest.raises(RealSenseError, match="uint16"):
        _convert(FakeFrame(bgr, 1, 0), FakeFrame(z16.astype(np.float32), 1, 0), 0.001)


def test_intrinsics_models():
    c = camera_from_rs_intrinsics(intr())
    np.testing.assert_array_equal(c.K, [[60.0, 0, 31.2], [0, 61.0, 23.9], [0, 0, 1]])
    assert c.image_size == (64, 48) and c.distortion_model == "plumb_bob"
    np.testing.assert_allclose(c.distortion, [0.1, -0.2, 0.001, 0.002, 0.05])
    # a point projected with the camera equals OpenCV's projectPoints with the same coefficients
    import cv2

    p = np.array([[0.1, -0.05, 1.0]])
    uv_cv, _ = cv2.projectPoints(p, np.zeros(3), np.zeros(3), c.K, np.array([0.1, -0.2, 0.001, 0.002, 0.05]))
    np.testing.assert_allclose(c.project(p)[0], uv_cv.reshape(1, 2), atol=1e-9)
    assert not camera_from_rs_intrinsics(intr("inverse_brown_conrady", [0.0] * 5)).is_distorted
    assert (
        camera_from_rs_intrinsics(intr("distortion.kannala_brandt4", [0.1, 0.01, 0.0, 0.0, 0.0])).distortion_model
        == "equidistant"
    )
    with pytest.raises(RealSenseError, match="ftheta"):
        camera_from_rs_intrinsics(intr("ftheta", [0.9, 0, 0, 0, 0]))


class FakeRS:
    """The slice of pyrealsense2 RealSenseSource uses, recording what it is asked for."""

    def __init__(self, sessions):
        self.sessions = list(sessions)  # each: list of frame numbers, or an exception to raise on start
        self.enabled, self.started, self.devices = [], 0, []
        self.stream = SimpleNamespace(depth="depth", color="color")
        self.format = SimpleNamespace(z16="z16", bgr8="bgr8")
        rs = self

        class config:
            def enable_device(self, serial):
                rs.devices.append(serial)

            def enable_stream(self, stream, w, h, fmt, fps):
                rs.enabled.append((stream, w, h, fmt, fps))

        class pipeline:
            def start(self, cfg):
                plan = rs.sessions.pop(0)
                if isinstance(plan, Exception):
                    raise plan
                rs.started += 1
                self.numbers = list(plan)
                sensor = SimpleNamespace(get_depth_scale=lambda: 0.001)
                video = SimpleNamespace(get_intrinsics=lambda: intr(w=8, h=6, coeffs=[0.0] * 5))
                return SimpleNamespace(
                    get_device=lambda: SimpleNamespace(first_depth_sensor=lambda: sensor),
                    get_stream=lambda s: SimpleNamespace(as_video_stream_profile=lambda: video),
                )

            def wait_for_frames(self, timeout_ms):
                if not self.numbers:
                    raise RuntimeError(f"Frame didn't arrive within {timeout_ms}")
                n = self.numbers.pop(0)
                col = FakeFrame(np.full((6, 8, 3), n, np.uint8), n, 1000.0 * n)
                dep = FakeFrame(np.full((6, 8), 100 * n, np.uint16), n, 1000.0 * n)
                return SimpleNamespace(color=col, depth=dep)

            def stop(self):
                pass

        class align:
            def __init__(self, to):
                assert to == "color"

            def process(self, frames):
                return SimpleNamespace(get_color_frame=lambda: frames.color, get_depth_frame=lambda: frames.depth)

        self.config, self.pipeline, self.align = config, pipeline, align


def test_source_on_fake_pyrealsense2_reconnects():
    gone = RuntimeError("No device connected")
    rs = FakeRS([[1, 2, 4], gone, [7, 8], gone, gone])
    delays = []
    src = RealSenseSource(
        8, 6, 30, serial="123", rs_module=rs, initial_backoff_s=0.01, max_reconnect_attempts=2, sleep=delays.append
    )
    frames = []
    with pytest.raises(RealSenseError, match="did not come back"):
        for f in src:
            frames.append(f)
    assert [f.meta["frame_number"] for f in frames] == [1, 2, 4, 7, 8]
    assert [float(f.depth[0, 0]) for f in frames] == pytest.approx([0.1, 0.2, 0.4, 0.7, 0.8])
    assert rs.enabled[:2] == [("depth", 8, 6, "z16", 30), ("color", 8, 6, "bgr8", 30)] and rs.devices[0] == "123"
    assert src.dropped_frames == 1 and src.reconnects == 1 and rs.started == 2
    assert isinstance(frames[0].camera, Camera) and frames[0].camera.image_size == (8, 6)
    assert delays == [0.01, 0.02, 0.01, 0.02]


def test_start_failure_is_a_clear_error():
    rs = FakeRS([RuntimeError("No device connected")])
    with pytest.raises(RealSenseError, match="cannot start 640x480@30 colour\\+depth: No device connected"):
        RealSenseSource(rs_module=rs).open()
    with pytest.raises(RealSenseError, match="width"):
        RealSenseSource(width=-1, rs_module=rs)
    assert realsense.RealSenseError.__mro__[1] is InputError
