"""The stream's keyframe policy (pure, plain values) and the stream session's keyframe / world-pose
bookkeeping with a fake stream registrar (no bundle, no I/O)."""

from __future__ import annotations

from dataclasses import FrozenInstanceError
from types import SimpleNamespace

import numpy as np
import pytest

from dinoreg_edge.app.deploy_config import KeyframeConfig
from dinoreg_edge.app.run_outputs import tum_line
from dinoreg_edge.app.run_stats import RunStats
from dinoreg_edge.app.stream_session import StreamSession
from dinoreg_edge.runtime.stream_tracker import KeyframePolicy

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


class _FakeStream:
    """A StreamRegistrar stand-in: each registration result is scripted."""

    tracking = "off"

    def __init__(self, results):
        self.results = list(results)
        self.pins, self.added, self.pairs, self.priors = [], [], [], []
        self.registrar = SimpleNamespace(
            prepare_rgbd=lambda color, depth, K, lazy=False: ("prepared", float(depth.mean()))
        )

    def add_prepared(self, key, prepared):
        self.added.append(key)

    def pin(self, key):
        self.pins.append(key)

    @property
    def frames(self):
        return set(self.added)

    def register(self, ref, src, T_prior=None, model=True):
        self.pairs.append((ref, src))
        self.priors.append(None if T_prior is None else float(T_prior[0, 3]))
        return self.results.pop(0)


def _result(ok, inliers, dx, first_model_scale=None):
    T = np.eye(4)
    T[0, 3] = dx
    return SimpleNamespace(
        ok=ok,
        status="ok" if ok else "failed",
        reason="" if ok else "too few inliers",
        inliers=inliers,
        confidence=0.5 if ok else 0.0,
        T=T,
        timings_ms={"fine": 1.234},
        tracked=False,
        tracking=None,
        model_scale=1.5,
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
    stream = _FakeStream(
        [
            _result(True, 100, 0.1),
            _result(True, 10, 0.2, first_model_scale=2.0),
            _result(True, 100, 0.1),
            _result(False, 0, 9.0),
            _result(True, 100, 0.5),
        ]
    )
    stats = RunStats()
    session = StreamSession(stream, POLICY, stats, latency_budget_ms=1e9)
    poses = []
    records = [session.process(_frame(i), lambda ts, T: poses.append((ts, T[0, 3]))) for i in range(6)]
    assert [r["status"] for r in records] == ["keyframe", "ok", "ok", "ok", "failed", "ok"]
    # frame 2 is weak (10 inliers) -> new keyframe; frame 4 fails -> holds frame 3's pose and re-anchors
    assert stream.pairs == [(0, 1), (0, 2), (2, 3), (2, 4), (4, 5)]
    assert stream.pins == [0, 2, 4]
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
    stream = _FakeStream([_result(True, 100, 0.1)])
    stats = RunStats()
    session = StreamSession(stream, POLICY, stats, latency_budget_ms=0.0)  # every frame is over budget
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
    seen = []
    stream = _FakeStream([])
    stream.registrar = SimpleNamespace(prepare_rgbd=lambda color, depth, K, lazy=False: seen.append(K))
    K = np.diag([500.0, 500.0, 1.0])
    StreamSession(stream, POLICY, RunStats(), 1e9, calibration=SimpleNamespace(camera=SimpleNamespace(K=K))).process(
        _frame(0), lambda ts, T: None
    )
    assert seen[0] is K


def test_tum_line_format():
    T = np.eye(4)
    T[:3, 3] = [1, 2, 3]
    assert tum_line(1.5, T) == "1.500000 1.000000 2.000000 3.000000 0.00000000 0.00000000 0.00000000 1.00000000\n"


def test_tracker_moves_the_keyframe_to_the_last_frame_when_tracking_refuses_a_prediction():
    from dinoreg_edge.runtime.stream_tracker import StreamTracker

    def tracked(dx, overlap=0.9):
        r = _result(True, 5000, dx)
        r.confidence, r.tracked, r.tracking = overlap, True, {"accepted": True}
        return r

    refused = SimpleNamespace(
        ok=False,
        status="failed",
        reason="tracking refused the predicted pose: overlap",
        inliers=0,
        confidence=0.0,
        T=np.eye(4),
        timings_ms={},
        tracked=False,
        tracking={"accepted": False, "reason": "overlap"},
    )
    stream = _FakeStream([tracked(0.1), tracked(0.2), refused, tracked(0.1)])
    stream.tracking = "icp"
    calls = []
    register = stream.register

    def spy(ref, src, T_prior=None, model=True):
        calls.append((ref, src, model))
        return register(ref, src, T_prior, model)

    stream.register = spy
    tracker = StreamTracker(stream, KeyframePolicy(30, 0.05, 30, 0.5))
    steps = [tracker.step(i, ("frame", i)) for i in range(4)]
    # frame 1 is tracked against key 0 with the model allowed (the last frame is the keyframe); frame 2
    # too; frame 3 first against key 0 without the model, refused, then against frame 2 (model allowed)
    assert calls == [(0, 1, True), (0, 2, False), (0, 3, False), (2, 3, True)]
    assert [s.rekeyed for s in steps] == [False, False, False, True]
    assert steps[3].keyframe == 2 and stream.pins[-1] == 2
    assert [round(float(s.T_world[0, 3]), 6) for s in steps] == [0.0, 0.1, 0.2, 0.3]
