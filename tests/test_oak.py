"""OakSource against the real depthai 3.x library, without a device.

* ``_convert`` on real ``dai.ImgFrame`` messages (BGR888i / NV12 colour, RAW16 millimetre depth).
* ``_intrinsics`` against ``Camera.scaled`` / ``Camera.cropped`` (independent pixel-centre maths),
  with a duck-typed handler and with a real ``dai.CalibrationHandler``; ``ImgTransformation`` too.
* The disconnect path: a device factory handing out host-only ``dai.Pipeline(False)`` sessions (a
  ThreadedHostNode producing ImgFrames -> host Sync node -> output queue, then ``stopPipeline``),
  pure-Python queues raising depthai's X_LINK RuntimeError, failed reconnects and queue timeouts.
* ``build_rgbd_pipeline`` wiring on a recording stand-in whose every called method must exist on
  the real depthai node classes (device nodes cannot be created without a device).
"""

from __future__ import annotations

import datetime
import logging
import sys
import time
from types import SimpleNamespace

import numpy as np
import pytest

from dinoreg_edge.calib.camera import Camera
from dinoreg_edge.devices import oak
from dinoreg_edge.devices.oak import OakError, OakSession, OakSource, _convert, _intrinsics
from dinoreg_edge.errors import InputError

dai = pytest.importorskip("depthai", reason="depthai is not installed (pip install 'depthai>=3')")
if int(dai.__version__.split(".")[0]) < 3:  # pragma: no cover
    pytest.skip(f"depthai {dai.__version__} is not 3.x", allow_module_level=True)

CAM_A = dai.CameraBoardSocket.CAM_A


def td(s: float) -> datetime.timedelta:
    return datetime.timedelta(seconds=s)


def color_frame(img: np.ndarray, ts: float, seq: int, kind=None) -> dai.ImgFrame:
    f = dai.ImgFrame()
    f.setCvFrame(img, kind or dai.ImgFrame.Type.BGR888i)
    f.setTimestamp(td(ts))
    f.setSequenceNum(seq)
    return f


def depth_frame(mm: np.ndarray, ts: float, seq: int) -> dai.ImgFrame:
    f = dai.ImgFrame()
    f.setFrame(mm)
    f.setType(dai.ImgFrame.Type.RAW16)
    f.setWidth(mm.shape[1])
    f.setHeight(mm.shape[0])
    f.setTimestamp(td(ts))
    f.setSequenceNum(seq)
    return f


# ---------------------------------------------------------------------------------------------- convert
def test_convert_real_imgframes():
    rng = np.random.default_rng(0)
    bgr = rng.integers(0, 256, (40, 64, 3), dtype=np.uint8)
    mm = rng.integers(0, 12000, (40, 64), dtype=np.uint16)
    mm[:3] = 0
    cam = Camera(np.array([[50.0, 0, 31.5], [0, 50.0, 19.5], [0, 0, 1]]), (64, 40))
    f = _convert(color_frame(bgr, 12.25, 7), depth_frame(mm, 12.26, 7), cam, index=3, source="oak:x")
    assert f.index == 3 and f.timestamp == pytest.approx(12.25) and f.source == "oak:x"
    np.testing.assert_array_equal(f.color, bgr)
    assert f.depth.dtype == np.float32 and f.depth.shape == (40, 64)
    np.testing.assert_array_equal(f.depth, (mm.astype(np.float64) / 1000.0).astype(np.float32))  # correctly rounded
    assert (f.depth[:3] == 0).all()
    assert f.camera is cam and f.is_rgbd
    assert f.meta["sequence_num"] == 7 and f.meta["sync_skew_s"] == pytest.approx(0.01)


def test_convert_nv12_colour_and_bad_inputs():
    rng = np.random.default_rng(1)
    bgr = np.repeat(np.repeat(rng.integers(0, 256, (20, 32, 3), dtype=np.uint8), 2, 0), 2, 1)
    mm = np.full((40, 64), 1500, np.uint16)
    f = _convert(color_frame(bgr, 1.0, 0, dai.ImgFrame.Type.NV12), depth_frame(mm, 1.0, 0))
    assert f.color.shape == (40, 64, 3) and f.color.dtype == np.uint8
    assert np.abs(f.color.astype(int) - bgr).mean() < 12  # YUV 4:2:0 round trip
    assert np.all(f.depth == np.float32(1.5))
    with pytest.raises(OakError, match="not aligned"):
        _convert(color_frame(bgr, 1.0, 0), depth_frame(np.zeros((20, 32), np.uint16), 1.0, 0))
    grey = dai.ImgFrame()
    grey.setCvFrame(np.zeros((40, 64), np.uint8), dai.ImgFrame.Type.GRAY8)
    with pytest.raises(OakError, match="uint16 millimetres"):
        _convert(color_frame(bgr, 1.0, 0), grey)
    cam = Camera(np.array([[50.0, 0, 31.5], [0, 50.0, 19.5], [0, 0, 1]]), (64, 48))
    with pytest.raises(InputError, match="camera is 64x48"):
        _convert(color_frame(bgr, 1.0, 0), depth_frame(mm, 1.0, 0), cam)


# ---------------------------------------------------------------------------------------------- intrinsics
class FakeCalibration:
    """Duck-typed CalibrationHandler: depthai's documented resize (K' = S K about the corner; with
    keepAspectRatio the larger scale and a centred crop), written here independently."""

    def __init__(self, K, size, coeffs=(0.1, -0.05, 0.001, 0.002, 0.01), model="Perspective"):
        self.K = np.asarray(K, float)
        self.size = size
        self.coeffs = list(coeffs) + [0.0] * (14 - len(coeffs))
        self.model = model

    def getCameraIntrinsics(self, socket, resizeWidth=-1, resizeHeight=-1, keepAspectRatio=True):
        if resizeWidth == -1:
            return self.K.tolist()
        w0, h0 = self.size
        sx, sy = resizeWidth / w0, resizeHeight / h0
        if keepAspectRatio:
            sx = sy = max(sx, sy)
        K = np.diag([sx, sy, 1.0]) @ self.K
        K[0, 2] -= (w0 * sx - resizeWidth) / 2
        K[1, 2] -= (h0 * sy - resizeHeight) / 2
        return K.tolist()

    def getDistortionCoefficients(self, socket):
        return self.coeffs

    def getDistortionModel(self, socket):
        return SimpleNamespace(name=self.model)


K_1280 = np.array([[800.0, 0.0, 641.3], [0.0, 805.0, 398.7], [0.0, 0.0, 1.0]])


def test_intrinsics_fake_handler_equals_camera_scaled():
    calib = FakeCalibration(K_1280, (1280, 800))
    native = Camera(K_1280, (1280, 800))
    for w, h in [(640, 400), (320, 200), (1280, 800), (64, 40)]:
        cam = _intrinsics(calib, CAM_A, (w, h))
        np.testing.assert_allclose(cam.K, native.scaled(w, h).K, atol=1e-9)
        assert cam.image_size == (w, h) and not cam.is_distorted
    # centre crop to 16:9 after scaling to 640x400: Camera.scaled(...).cropped(...)
    cam = _intrinsics(calib, CAM_A, (640, 360))
    np.testing.assert_allclose(cam.K, native.scaled(640, 400).cropped(0, 20, 640, 360).K, atol=1e-9)
    # depthai's own matrix differs by (s - 1) / 2 px in the principal point
    raw = np.asarray(calib.getCameraIntrinsics(CAM_A, 640, 400))
    assert cam.cx - raw[0, 2] == pytest.approx(0.5 * 0.5 - 0.5)
    dist = _intrinsics(calib, CAM_A, (640, 400), undistorted=False)
    assert dist.distortion_model == "plumb_bob"
    np.testing.assert_allclose(dist.distortion, [0.1, -0.05, 0.001, 0.002, 0.01])
    fish = _intrinsics(
        FakeCalibration(K_1280, (1280, 800), (0.1, 0.01, 0.0, 0.001), "Fisheye"), CAM_A, (640, 400), undistorted=False
    )
    assert fish.distortion_model == "equidistant"
    with pytest.raises(OakError, match="not supported"):
        _intrinsics(FakeCalibration(K_1280, (1280, 800), model="Equirectangular"), CAM_A, (640, 400), undistorted=False)


def test_intrinsics_real_calibration_handler():
    c = dai.CalibrationHandler()
    c.setCameraIntrinsics(CAM_A, K_1280.tolist(), 1280, 800)
    c.setDistortionCoefficients(CAM_A, [0.1, -0.05, 0.001, 0.002, 0.01] + [0.0] * 9)
    native = Camera(K_1280, (1280, 800))
    cam = _intrinsics(c, CAM_A, (640, 400))
    np.testing.assert_allclose(cam.K, native.scaled(640, 400).K, atol=1e-4)  # float32 inside depthai
    c2 = dai.CalibrationHandler()
    K_1200 = np.array([[1000.0, 0, 955.0], [0, 1000.0, 603.0], [0, 0, 1]])
    c2.setCameraIntrinsics(CAM_A, K_1200.tolist(), 1920, 1200)
    cam2 = _intrinsics(c2, CAM_A, (640, 360))  # 16:10 -> 16:9: scale 1/3, crop 20 rows top and bottom
    ref = Camera(K_1200, (1920, 1200)).scaled(640, 400).cropped(0, 20, 640, 360)
    np.testing.assert_allclose(cam2.K, ref.K, atol=1e-4)
    d = _intrinsics(c, CAM_A, (640, 400), undistorted=False)
    np.testing.assert_allclose(d.distortion, [0.1, -0.05, 0.001, 0.002, 0.01], atol=1e-7)
    with pytest.raises(OakError, match="no intrinsics"):
        _intrinsics(c, dai.CameraBoardSocket.CAM_B, (640, 400))


def test_intrinsics_from_img_transformation():
    t = dai.ImgTransformation(1280, 800, K_1280.tolist())
    t.addScale(0.5, 0.5)
    cam = oak._intrinsics_from_transformation(t)
    np.testing.assert_allclose(cam.K, Camera(K_1280, (1280, 800)).scaled(640, 400).K, atol=1e-4)
    assert oak._intrinsics_from_transformation(dai.ImgFrame().getTransformation()) is None  # invalid


# ---------------------------------------------------------------------------------------------- reconnect
H, W = 40, 64
CALIB = FakeCalibration(K_1280, (1280, 800))


class Producer(dai.node.ThreadedHostNode):
    """Host node playing the device: synced colour / depth ImgFrames, then a lost link."""

    def __init__(self, seqs, session, stop_after: bool):
        super().__init__()
        self.seqs, self.session, self.stop_after = list(seqs), session, stop_after
        self.color = self.createOutput()
        self.depth = self.createOutput()

    def run(self):
        for s in self.seqs:
            if not self.isRunning():
                return
            ts = 100.0 * self.session + s / 15.0
            self.color.send(color_frame(np.full((H, W, 3), 10 * self.session + s, np.uint8), ts, s))
            self.depth.send(depth_frame(np.full((H, W), 1000 + s, np.uint16), ts + 0.002, s))
            time.sleep(0.002)
        if self.stop_after:
            time.sleep(0.05)
            self.stopPipeline()  # the queue closes: MessageQueue.QueueException on the host


def host_session(seqs, session, stop_after=True) -> OakSession:
    p = dai.Pipeline(False)
    prod = p.create(Producer, seqs, session, stop_after)
    sync = p.create(dai.node.Sync)
    sync.setRunOnHost(True)
    sync.setSyncThreshold(td(0.02))
    prod.color.link(sync.inputs["color"])
    prod.depth.link(sync.inputs["depth"])
    q = sync.out.createOutputQueue(16, True)
    p.start()
    return OakSession(q, CALIB, f"host{session}", close=p.stop)


class XLinkQueue:
    """Pure-Python queue: a few groups, then the RuntimeError depthai raises when the cable goes."""

    def __init__(self, seqs, session):
        self.groups = [
            {
                "color": color_frame(np.full((H, W, 3), 10 * session + s, np.uint8), 100.0 * session + s / 15, s),
                "depth": depth_frame(np.full((H, W), 1000 + s, np.uint16), 100.0 * session + s / 15, s),
            }
            for s in seqs
        ]

    def get(self, timeout):
        if not self.groups:
            raise RuntimeError(
                "Communication exception - possible device error/misconfiguration. "
                "Original message 'Couldn't read data from stream: 'color' (X_LINK_ERROR)'"
            )
        return self.groups.pop(0)


def test_reconnect_after_disconnects_failed_attempts_and_timeouts():
    plan = [
        lambda: host_session([0, 1, 2, 4, 5], 1),  # seq 3 lost on the device
        lambda: (_ for _ in ()).throw(RuntimeError("No available devices")),
        lambda: OakSession(XLinkQueue([0, 1, 2], 2), CALIB, "xlink2"),
        lambda: host_session([0, 1, 2], 3, stop_after=False),  # then silence: queue timeouts
        lambda: (_ for _ in ()).throw(RuntimeError("No available devices")),
        lambda: (_ for _ in ()).throw(RuntimeError("No available devices")),
    ]
    opened = []

    def factory(src):
        assert isinstance(src, OakSource)
        s = plan.pop(0)()
        opened.append(s)
        return s

    delays = []

    def sleep(d):
        delays.append(d)
        time.sleep(min(d, 0.01))

    src = OakSource(
        W,
        H,
        fps=15,
        device_factory=factory,
        initial_backoff_s=0.01,
        max_backoff_s=0.015,
        max_reconnect_attempts=2,
        frame_timeout_s=0.5,
        sleep=sleep,
    )
    frames = []
    with pytest.raises(OakError, match="did not come back after 2 attempts"):
        for f in src:
            frames.append(f)
    expect = [(1, s) for s in (0, 1, 2, 4, 5)] + [(2, s) for s in (0, 1, 2)] + [(3, s) for s in (0, 1, 2)]
    assert [(int(f.timestamp // 100), f.meta["sequence_num"]) for f in frames] == expect
    for f, (sess, s) in zip(frames, expect):
        assert (f.color == 10 * sess + s).all()
        assert np.all(f.depth == np.float32((1000 + s) / 1000))
        assert f.timestamp == pytest.approx(100.0 * sess + s / 15.0)
        np.testing.assert_allclose(f.camera.K, Camera(K_1280, (1280, 800)).scaled(W, H).K)
    assert [f.index for f in frames] == list(range(len(expect)))
    assert src.reconnects == 2 and src.dropped_frames == 1 and src.bad_frames == 0
    assert delays == [0.01, 0.015, 0.01, 0.01, 0.015]  # doubling, capped at max_backoff_s
    src.close()


def test_no_reconnect_raises_and_bad_frames_are_skipped():
    q = XLinkQueue([0, 1, 2], 1)
    q.groups[1]["depth"] = depth_frame(np.zeros((10, 10), np.uint16), 0.0, 1)  # not aligned: a bad frame
    src = OakSource(W, H, device_factory=lambda s: OakSession(q, CALIB), reconnect=False)
    frames = []
    with pytest.raises(OakError, match="reconnect is disabled"):
        for f in src:
            frames.append(f)
    assert [f.meta["sequence_num"] for f in frames] == [0, 2] and src.bad_frames == 1


def test_frame_transformation_is_checked(caplog):
    q = XLinkQueue([0], 1)
    # the device says its output camera has fx = 45 (the calibration says 40)
    q.groups[0]["color"].setTransformation(dai.ImgTransformation(W, H, [[45.0, 0, 31.5], [0, 45.0, 19.5], [0, 0, 1]]))
    src = OakSource(W, H, device_factory=lambda s: OakSession(q, CALIB), reconnect=False, intrinsics="frame")
    with caplog.at_level(logging.WARNING, logger="dinoreg_edge.devices"):
        with pytest.raises(OakError, match="reconnect is disabled"):
            list(src)
    assert "differ from the frame's own" in caplog.text
    assert src.camera.fx == pytest.approx(45.0)


def test_open_errors_and_missing_depthai(monkeypatch):
    def no_device(src):
        raise RuntimeError("No available devices")

    with pytest.raises(OakError, match="cannot open the device"):
        OakSource(device_factory=no_device).open()
    with pytest.raises(OakError, match="width"):
        OakSource(width=0)
    monkeypatch.setitem(sys.modules, "depthai", None)  # import depthai -> ImportError
    with pytest.raises(OakError, match="pip install"):
        oak._import_depthai()
    with pytest.raises(OakError, match="depthai is not installed"):
        OakSource().open()  # the default factory needs depthai


# ---------------------------------------------------------------------------------------------- wiring
class _Graph:
    def __init__(self):
        self.links, self.calls, self.queue = [], {}, None


class _Port:
    def __init__(self, graph, name):
        self.g, self.name = graph, name

    def link(self, other):
        self.g.links.append((self.name, other.name))

    def createOutputQueue(self, maxSize, blocking):
        self.g.queue = (self.name, maxSize, blocking)
        return "queue"


class _Inputs:
    def __init__(self, graph, node):
        self.g, self.node = graph, node

    def __getitem__(self, key):
        return _Port(self.g, f"{self.node}.inputs[{key}]")


_PORTS = {
    "StereoDepth": {"depth", "inputAlignTo", "left", "right"},
    "Sync": {"out"},
    "ImageAlign": {"input", "inputAlignTo", "outputAligned"},
}


class _Node:
    def __init__(self, graph, kind):
        self.g, self.kind, self.label = graph, kind, kind

    def __getattr__(self, name):
        if name.startswith("__"):
            raise AttributeError(name)
        if name == "inputs":
            return _Inputs(self.g, self.label)
        if name in _PORTS.get(self.kind, ()):
            return _Port(self.g, f"{self.label}.{name}")

        def method(*args, **kwargs):
            self.g.calls.setdefault(self.kind, set()).add(name)
            if name == "build" and self.kind == "Camera":
                self.label = f"Camera[{args[0].name}]"
            if name == "requestOutput":
                return _Port(self.g, f"{self.label}.requestOutput{args[0]}")
            return self

        return method


class _Pipeline:
    def __init__(self, graph):
        self.g = graph

    def create(self, kind):
        return _Node(self.g, kind.kind)


def _fake_dai():
    node = SimpleNamespace(
        **{
            k: SimpleNamespace(kind=k, PresetMode=dai.node.StereoDepth.PresetMode)
            for k in ("Camera", "StereoDepth", "Sync", "ImageAlign")
        }
    )
    return SimpleNamespace(
        node=node,
        ImgFrame=dai.ImgFrame,
        ImgResizeMode=dai.ImgResizeMode,
        CameraBoardSocket=dai.CameraBoardSocket,
        Platform=dai.Platform,
    )


@pytest.mark.parametrize("platform", ["RVC2", "RVC4"])
def test_build_rgbd_pipeline_wiring_uses_real_api(platform):
    g = _Graph()
    q = oak.build_rgbd_pipeline(
        _fake_dai(), _Pipeline(g), 640, 400, 15, CAM_A, platform=getattr(dai.Platform, platform)
    )
    assert q == "queue" and g.queue == ("Sync.out", 4, False)
    color = "Camera[CAM_A].requestOutput(640, 400)"
    links = set(g.links)
    assert (color, "Sync.inputs[color]") in links
    assert ("Camera[CAM_B].requestOutput(640, 400)", "StereoDepth.left") not in links  # passed to build()
    if platform == "RVC2":
        assert {(color, "StereoDepth.inputAlignTo"), ("StereoDepth.depth", "Sync.inputs[depth]")} <= links
    else:
        assert {
            ("StereoDepth.depth", "ImageAlign.input"),
            (color, "ImageAlign.inputAlignTo"),
            ("ImageAlign.outputAligned", "Sync.inputs[depth]"),
        } <= links
    for kind, names in g.calls.items():  # every call exists in the installed depthai
        missing = [n for n in names if not hasattr(getattr(dai.node, kind), n)]
        assert not missing, (kind, missing)
    for kind, ports in _PORTS.items():
        assert all(hasattr(getattr(dai.node, kind), p) for p in ports), kind
    assert "enableUndistortion" in dai.node.Camera.requestOutput.__doc__
    for name in ("readCalibration", "getPlatform", "getDeviceId", "close"):
        assert hasattr(dai.Device, name)
    assert hasattr(dai.Node.Output, "createOutputQueue") and hasattr(dai.Pipeline, "start")
