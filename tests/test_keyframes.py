"""The stream's keyframe policy (pure, plain values) and the stream session's keyframe / world-pose
bookkeeping with a fake stream registrar (no bundle, no I/O)."""

from __future__ import annotations

import dataclasses
from dataclasses import FrozenInstanceError
from types import SimpleNamespace

import numpy as np
import pytest

from dinoreg_edge.app.deploy_config import KeyframeConfig
from dinoreg_edge.app.run_outputs import tum_line
from dinoreg_edge.app.run_stats import RunStats
from dinoreg_edge.app.stream_session import StreamSession
from dinoreg_edge.runtime.frames import PreparedFrame
from dinoreg_edge.runtime.result import RegistrationResult
from dinoreg_edge.runtime.stream import KeyframePolicy, StreamRegistrar

POLICY = KeyframePolicy(min_inliers=30, min_confidence=0.05, max_interval=5)


def test_policy_from_config_copies_the_thresholds():
    policy = KeyframePolicy.from_config(KeyframeConfig(min_inliers=12, min_confidence=0.2, max_interval=7))
    assert policy == KeyframePolicy(12, 0.2, 7)
    assert KeyframePolicy.from_config(KeyframeConfig()) == KeyframePolicy(30, 0.05, 30)
    with pytest.raises(FrozenInstanceError):
        policy.min_inliers = 3


@pytest.mark.parametrize(
    "ok, inliers, confidence, since, expected",
    [
        (True, 100, 0.5, 1, False),  # strong registration, fresh keyframe: keep it
        (True, 30, 0.05, 4, False),  # exactly at the thresholds is still good
        (False, 100, 0.5, 1, True),  # failed registration: re-anchor
        (True, 29, 0.5, 1, True),  # too few inliers
        (True, 100, 0.049, 1, True),  # inlier ratio too low
        (True, 100, 0.5, 5, True),  # keyframe max_interval frames old
        (True, 100, 0.5, 6, True),
    ],
)
def test_policy_decides_from_plain_values(ok, inliers, confidence, since, expected):
    assert POLICY.new_keyframe(ok, inliers, confidence, since) is expected


class _FakeRegistrar:
    """A Registrar stand-in for the real StreamRegistrar: frames are prepared as their inputs only."""

    def __init__(self, tracking="off"):
        self.settings = SimpleNamespace(tracking=tracking)
        self.seen_K = []

    def prepare(self, inputs, lazy=False):
        self.seen_K.append(inputs.K)
        return PreparedFrame(inputs)


def _stream(results, tracking="off", policy=POLICY):
    """A real StreamRegistrar whose pair registrations are scripted (``results`` in order); it records
    each pair (ref key, src key, model allowed), each prior asked for and each keyframe taken."""
    stream = StreamRegistrar(_FakeRegistrar(tracking), policy, capacity=3)
    stream.pairs, stream.priors, stream.keyframes = [], [], []
    results = list(results)
    prior, take = stream.prior, stream._take_keyframe

    def register_pair(ref, src, T_prior=None, model=True):
        stream.pairs.append((ref, src, model))
        return results.pop(0)

    def spy_prior():
        value = prior()
        stream.priors.append(None if value is None else float(value[0, 3]))
        return value

    def spy_take(key, T_world):
        stream.keyframes.append(key)
        take(key, T_world)

    stream.register_pair, stream.prior, stream._take_keyframe = register_pair, spy_prior, spy_take
    return stream


def _result(ok, inliers, dx, first_model_scale=None):
    T = np.eye(4)
    T[0, 3] = dx
    failed = RegistrationResult.failed("" if ok else "too few inliers", pair_ms={"fine": 1.234}, model_scale=1.5)
    return dataclasses.replace(
        failed,
        status="ok" if ok else "failed",
        T=T if ok else np.eye(4),
        inliers=inliers,
        confidence=0.5 if ok else 0.0,
        first_model_scale=first_model_scale,
    )


def _frame(i, camera=True, depth=1.0):
    return SimpleNamespace(
        index=i,
        timestamp=0.1 * i,
        is_rgbd=True,
        color=np.zeros((2, 2, 3), np.uint8),
        depth=np.full((2, 2), depth, np.float32),
        camera=SimpleNamespace(K=np.eye(3)) if camera else None,
    )


def test_session_chains_poses_through_keyframes_and_holds_the_pose_when_lost():
    stream = _stream(
        [
            _result(True, 100, 0.1),
            _result(True, 10, 0.2, first_model_scale=2.0),
            _result(True, 100, 0.1),
            _result(False, 0, 9.0),
            _result(True, 100, 0.5),
        ]
    )
    stats = RunStats()
    session = StreamSession(stream, stats, latency_budget_ms=1e9)
    poses = []
    records = [session.process(_frame(i), lambda ts, T: poses.append((ts, T[0, 3]))) for i in range(6)]
    assert [r["status"] for r in records] == ["keyframe", "ok", "ok", "ok", "failed", "ok"]
    # frame 2 is weak (10 inliers) -> new keyframe; frame 4 fails -> holds frame 3's pose and re-anchors
    assert stream.pairs == [(0, 1, True), (0, 2, True), (2, 3, True), (2, 4, True), (4, 5, True)]
    assert stream.keyframes == [0, 2, 4]
    assert [r.get("new_keyframe", False) for r in records] == [False, False, True, False, True, False]
    assert [round(x, 6) for _, x in poses] == [0.0, 0.1, 0.2, 0.3, 0.3, 0.8]
    assert [ts for ts, _ in poses] == pytest.approx([0.1 * i for i in range(6)])
    assert (stats.frames_in, stats.processed, stats.registered, stats.failed, stats.keyframes) == (6, 6, 4, 1, 3)
    assert list(records[1]) == [
        "index",
        "timestamp",
        "status",
        "reason",
        "keyframe",
        "method",
        "inliers",
        "confidence",
        "T_key",
        "timings_ms",
        "model_scale",
        "latency_ms",
    ]
    assert records[1]["method"] == "model" and records[1]["model_scale"] == 1.5
    # a pair registered again at a finer scale after ICP refused the coarse estimate says which it tried first
    assert records[2]["first_model_scale"] == 2.0 and "first_model_scale" not in records[3]
    # constant-velocity prior against the keyframe: world x 0, 0.1 -> 0.2 (key 0); after the new keyframe at
    # frame 2 (x 0.2): 0.3 - 0.2; frame 4 failed: the motion is unknown, so the last pose (key 4) -> 0
    assert stream.priors == [
        pytest.approx(0.0),
        pytest.approx(0.2),
        pytest.approx(0.1),
        pytest.approx(0.2),
        pytest.approx(0.0),
    ]
    assert records[1]["timings_ms"] == {"fine": 1.23} and records[1]["T_key"][0][3] == 0.1


def test_session_counts_and_skips_a_bad_frame_and_an_error():
    stream = _stream([_result(True, 100, 0.1)])
    stats = RunStats()
    session = StreamSession(stream, stats, latency_budget_ms=0.0)  # every frame is over budget
    poses = []
    skipped = session.process(_frame(0, camera=False), lambda ts, T: poses.append(ts))
    assert skipped["status"] == "skipped" and "no camera calibration" in skipped["reason"]
    assert session.process(_frame(1), lambda ts, T: poses.append(ts))["status"] == "keyframe"

    def broken(ts, T):
        raise OSError("disk full")

    error = session.process(_frame(2), broken)
    assert error["status"] == "error" and error["reason"] == "OSError: disk full"
    assert (stats.frames_in, stats.processed, stats.bad_frames, stats.errors, stats.over_budget) == (3, 1, 1, 1, 3)
    assert poses == [pytest.approx(0.1)] and "latency_ms" in error


def test_session_uses_the_deploy_calibration_over_the_frame_camera():
    stream = _stream([])
    K = np.diag([500.0, 500.0, 1.0])
    calibration = SimpleNamespace(camera_for=lambda size: SimpleNamespace(K=K))
    StreamSession(stream, RunStats(), 1e9, calibration=calibration).process(_frame(0), lambda ts, T: None)
    assert stream.registrar.seen_K[0] is K


def test_tum_line_format():
    T = np.eye(4)
    T[:3, 3] = [1, 2, 3]
    assert tum_line(1.5, T) == "1.500000 1.000000 2.000000 3.000000 0.00000000 0.00000000 0.00000000 1.00000000\n"


def test_stream_moves_the_keyframe_to_the_last_frame_when_tracking_refuses_a_prediction():
    from dinoreg_edge.runtime.frames import RgbdInput

    def tracked(dx, overlap=0.9):
        return dataclasses.replace(_result(True, 5000, dx), confidence=overlap, tracking={"accepted": True})

    refused = dataclasses.replace(
        RegistrationResult.failed("tracking refused the predicted pose: overlap"),
        tracking={"accepted": False, "reason": "overlap"},
    )
    stream = _stream(
        [tracked(0.1), tracked(0.2), refused, tracked(0.1)], tracking="icp", policy=KeyframePolicy(30, 0.05, 30, 0.5)
    )
    frame = RgbdInput(None, np.ones((2, 2), np.float32), np.eye(3))
    steps = [stream.register_frame(frame, key=i) for i in range(4)]
    # frame 1 is tracked against key 0 with the model allowed (the last frame is the keyframe); frame 2
    # too; frame 3 first against key 0 without the model, refused, then against frame 2 (model allowed)
    assert stream.pairs == [(0, 1, True), (0, 2, False), (0, 3, False), (2, 3, True)]
    assert [s.rekeyed for s in steps] == [False, False, False, True]
    assert steps[3].keyframe == 2 and stream.keyframes[-1] == 2
    assert [round(float(s.T_world[0, 3]), 6) for s in steps] == [0.0, 0.1, 0.2, 0.3]
