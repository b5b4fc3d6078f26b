"""Crash-safe recorder: round trip through ThreeDMatchSource, refusal rules, simulated crash states, and
a real SIGKILL of a recording subprocess (repeated) followed by resume.
"""

from __future__ import annotations

import os
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from dinoreg_edge.calib.camera import Camera
from dinoreg_edge.calib.formats import read_3dmatch_intrinsics, read_ros_camera_info
from dinoreg_edge.devices.base import Frame
from dinoreg_edge.devices.recorder import Recorder, RecorderError, depth_to_mm
from dinoreg_edge.devices.replay import ThreeDMatchSource, read_timestamps_file
from dinoreg_edge.devices.synthetic import SensorNoise, SyntheticSource
from dinoreg_edge.errors import InputError

ROOT = Path(__file__).resolve().parents[1]
REDKITCHEN = Path(__file__).resolve().parents[2] / "shared" / "data" / "redkitchen"
W, H = 160, 120
KILL_SEED, KILL_FPS = 7, 30.0
ROUNDS = 5  # SIGKILL rounds (each about 0.8 s: interpreter start, scene build, a few frames)


def _assert_same_frame(replayed: Frame, expected: Frame, exact_color: bool = True) -> None:
    if exact_color:
        np.testing.assert_array_equal(replayed.color, expected.color)
    valid = (expected.depth > 0) & (expected.depth <= 65.534)
    np.testing.assert_array_equal(replayed.depth > 0, valid)
    assert np.abs(replayed.depth[valid] - expected.depth[valid]).max() <= 0.0005 + 1e-6  # within 1 mm
    np.testing.assert_array_equal(replayed.pose, expected.pose)
    assert replayed.timestamp == expected.timestamp


def test_record_synthetic_and_replay_round_trip(tmp_path):
    src = SyntheticSource(num_frames=6, seed=5, fps=15.0, noise=SensorNoise(), width=W, height=H)
    expected = list(src)
    out = tmp_path / "rec"
    with Recorder(out) as rec:
        assert rec.record(src, max_frames=5) == 5
        assert rec.num_frames == 5 and rec.next_index == 5
    replay = ThreeDMatchSource(out)
    frames = list(replay)
    assert replay.bad_frames == 0 and [f.index for f in frames] == [0, 1, 2, 3, 4]
    for f, e in zip(frames, expected):
        _assert_same_frame(f, e)
    # calibration: the YAML keeps size / name, the 3DMatch text keeps K
    assert frames[0].camera == src.camera
    assert read_ros_camera_info(out / "calibration.yaml") == src.camera
    np.testing.assert_array_equal(read_3dmatch_intrinsics(out / "camera-intrinsics.txt", (W, H)).K, src.K)
    assert not [n for n in os.listdir(out) if n.startswith(".tmp-")]
    # resume appends after the last frame, never touching the old ones
    before = {n: (out / n).read_bytes() for n in os.listdir(out) if n.startswith("frame-")}
    with Recorder(out) as rec:
        assert rec.next_index == 5
        rec.write(expected[5])
    assert all((out / n).read_bytes() == b for n, b in before.items())
    frames = list(ThreeDMatchSource(out))
    assert [f.index for f in frames] == list(range(6))
    _assert_same_frame(frames[5], expected[5])


def test_jpg_option_and_distorted_camera(tmp_path):
    cam = Camera(
        K=[[150.0, 0, 80], [0, 151, 60], [0, 0, 1]],
        image_size=(W, H),
        distortion=[0.1, -0.05, 0.001, 0.002, 0.01],
        name="cam",
    )
    rng = np.random.default_rng(0)
    color = _smooth_image(rng)
    depth = rng.uniform(0.5, 4.0, (H, W)).astype(np.float32)
    frame = Frame(index=0, timestamp=3.25, color=color, depth=depth, camera=cam)
    with Recorder(tmp_path / "rec", color_format="jpg", jpg_quality=98) as rec:
        rec.write(frame)
    assert (tmp_path / "rec" / "frame-000000.color.jpg").is_file()
    assert not (tmp_path / "rec" / "frame-000000.pose.txt").exists()  # no pose, no pose file
    f = next(iter(ThreeDMatchSource(tmp_path / "rec")))
    assert f.camera == cam and f.camera.is_distorted  # read from calibration.yaml
    assert f.pose is None and f.timestamp == 3.25
    assert np.abs(f.color.astype(int) - color).mean() < 3.0
    assert np.abs(f.depth - depth).max() <= 0.0005 + 1e-6


def _smooth_image(rng: np.random.Generator) -> np.ndarray:
    """(H, W, 3) uint8 low-frequency content (what JPEG keeps well)."""
    import cv2

    small = rng.integers(0, 255, (H // 10, W // 10, 3), dtype=np.uint8)
    return cv2.resize(small, (W, H), interpolation=cv2.INTER_LINEAR)


def test_depth_to_mm_clipping():
    d = np.array([[0.0, -1.0, np.nan, np.inf], [0.0004, 0.0006, 1.2344, 65.534], [65.5344, 65.5346, 70.0, 1e9]])
    np.testing.assert_array_equal(depth_to_mm(d), [[0, 0, 0, 0], [0, 1, 1234, 65534], [65534, 0, 0, 0]])
    assert depth_to_mm(d).dtype == np.uint16


def test_refusals(tmp_path):
    src = SyntheticSource(num_frames=2, seed=1, width=W, height=H)
    out = tmp_path / "rec"
    with Recorder(out) as rec:
        rec.record(src)
        with pytest.raises(RecorderError, match="LiDAR"):
            rec.write(Frame(index=0, timestamp=0.0, points=np.zeros((5, 3), np.float32)))
        other = src.camera.replace(K=np.diag([100.0, 100.0, 1.0]) + [[0, 0, 79], [0, 0, 59], [0, 0, 0]])
        with pytest.raises(RecorderError, match="camera"):
            rec.write(Frame(index=9, timestamp=1.0, color=None, depth=np.ones((H, W), np.float32), camera=other))
        with pytest.raises(RecorderError, match="another recorder"):
            Recorder(out).open()
    with pytest.raises(RecorderError, match="resume=True"):
        Recorder(out, resume=False).open()
    with pytest.raises(RecorderError, match="cannot resume"):
        Recorder(out, camera=other).open()
    assert issubclass(RecorderError, InputError)
    # a dataset folder (frame files, no timestamps.txt) is never modified
    if REDKITCHEN.exists():
        ds = tmp_path / "dataset"
        ds.mkdir()
        for s in ("color.jpg", "depth.png", "pose.txt"):
            shutil.copy(REDKITCHEN / f"frame-000000.{s}", ds)
        before = sorted(os.listdir(ds))
        with pytest.raises(RecorderError, match="refusing"):
            Recorder(ds).open()
        assert sorted(os.listdir(ds)) == before


def test_resume_cleans_simulated_crash_states(tmp_path):
    src = SyntheticSource(num_frames=5, seed=2, width=W, height=H)
    expected = list(src)
    out = tmp_path / "rec"
    with Recorder(out) as rec:
        rec.record(src, max_frames=3)
    # What a crash in the middle of frame 3 can leave behind:
    (out / "frame-000003.color.png").write_bytes((out / "frame-000000.color.png").read_bytes())
    (out / ".tmp-frame-000003.depth.png").write_bytes(b"\x89PNG partial")
    (out / "frame-000007.pose.txt").write_text("stale\n")
    with open(out / "timestamps.txt", "ab") as f:
        f.write(b"3 0.1")  # torn commit line: no newline
    replay = ThreeDMatchSource(out)
    assert [f.index for f in replay] == [0, 1, 2] and replay.bad_frames == 0
    with Recorder(out) as rec:
        assert sorted(rec.cleaned[1:]) == [
            ".tmp-frame-000003.depth.png",
            "frame-000003.color.png",
            "frame-000007.pose.txt",
        ]
        assert rec.cleaned[0].startswith("timestamps.txt")
        assert rec.next_index == 3
        for e in expected[3:]:
            rec.write(e)
    frames = list(ThreeDMatchSource(out))
    assert [f.index for f in frames] == [0, 1, 2, 3, 4]
    for f, e in zip(frames, expected):
        _assert_same_frame(f, e)
    assert (out / "timestamps.txt").read_text().count("\n") == 6  # header + 5 complete lines


_CHILD = """
import sys

from dinoreg_edge.devices.recorder import Recorder
from dinoreg_edge.devices.synthetic import SyntheticSource
src = SyntheticSource(num_frames={n}, seed={seed}, fps={fps}, width={w}, height={h})
with Recorder(sys.argv[1]) as rec:
    print("start", rec.next_index, flush=True)
    for i in range(rec.next_index, {n}):
        rec.write(src.frame(i))  # frame i of the sequence becomes recorded frame i
"""


def _committed(folder: Path) -> int:
    path = folder / "timestamps.txt"
    return len(read_timestamps_file(path)) if path.is_file() else 0


def _check_folder(folder: Path, reference: SyntheticSource, cache: dict[int, Frame]) -> int:
    replay = ThreeDMatchSource(folder)
    frames = list(replay)
    assert replay.bad_frames == 0, "a listed frame was incomplete"
    assert [f.index for f in frames] == list(range(len(frames)))
    for f in frames:
        assert round(f.timestamp * KILL_FPS) == f.index  # numbering continued across resumes
        if f.index not in cache:
            cache[f.index] = reference.frame(f.index)
        _assert_same_frame(f, cache[f.index])
    return len(frames)


def test_sigkill_mid_recording_then_resume(tmp_path):
    n_total = 400
    out = tmp_path / "rec"
    code = _CHILD.format(n=n_total, seed=KILL_SEED, fps=KILL_FPS, w=W, h=H)
    reference = SyntheticSource(num_frames=n_total, seed=KILL_SEED, fps=KILL_FPS, width=W, height=H)
    cache: dict[int, Frame] = {}
    rng = np.random.default_rng(0)
    partial_seen = 0
    for _round in range(ROUNDS):
        before = _committed(out)
        target = before + int(rng.integers(3, 9))
        proc = subprocess.Popen(
            [sys.executable, "-c", code, str(out)], cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.PIPE
        )
        try:
            deadline = time.monotonic() + 30.0
            while _committed(out) < target:
                assert proc.poll() is None, proc.stderr.read().decode()
                assert time.monotonic() < deadline, "recorder subprocess made no progress"
                time.sleep(0.002)
            # A random delay of up to about one frame period lands the kill anywhere in the next
            # frame: while rendering, between its file writes, or around its commit line.
            time.sleep(float(rng.uniform(0.0, 0.02)))
            os.kill(proc.pid, signal.SIGKILL)
            proc.wait(timeout=10)
        finally:
            if proc.poll() is None:
                proc.kill()
                proc.wait()
        assert proc.returncode == -signal.SIGKILL
        assert proc.stdout.read().decode().split() == ["start", str(before)]
        names = os.listdir(out)
        committed = {n for n, _ in read_timestamps_file(out / "timestamps.txt")}
        partial_seen += any(
            n.startswith(".tmp-") or (n.startswith("frame-") and int(n[6:12]) not in committed) for n in names
        )
        count = _check_folder(out, reference, cache)
        assert count >= target
    # resume in-process: continues numbering after the last complete frame, then everything replays
    with Recorder(out) as rec:
        start = rec.next_index
        assert start == count
        for i in range(start, start + 3):
            rec.write(reference.frame(i))
    assert _check_folder(out, reference, cache) == start + 3
    assert not [n for n in os.listdir(out) if n.startswith(".tmp-")]
    print(f"sigkill test: {start + 3} frames, a kill left a partial frame behind in {partial_seen}/{ROUNDS} rounds")


def test_depth_only_frames_and_missing_calibration(tmp_path):
    cam = Camera(K=[[100.0, 0, 79.5], [0, 100, 59.5], [0, 0, 1]], image_size=(W, H))
    depth = np.full((H, W), 2.5, np.float32)
    out = tmp_path / "rec"
    with Recorder(out, camera=cam) as rec:
        assert (out / "calibration.yaml").is_file()  # written at open when the camera is known
        rec.write(Frame(index=0, timestamp=0.0, depth=depth))
        rec.write(Frame(index=1, timestamp=0.1, depth=depth, color=np.zeros((H, W, 3), np.uint8), camera=cam))
    frames = list(ThreeDMatchSource(out))
    assert [f.color is None for f in frames] == [True, False] and frames[0].camera == cam
    np.testing.assert_allclose(frames[0].depth, 2.5)
    (out / "calibration.yaml").unlink()
    with pytest.raises(RecorderError, match="calibration.yaml"):
        Recorder(out).open()
