"""Poses of a recording without ground truth (adapt/site_poses.py): tracking, loop closures, pose graph.

The optimisation on constructed graphs with a known answer (a drifting chain closed by a right loop
comes back near the truth; a wrong loop is dropped by the line process and moves nothing), the loop
candidates' rule, and the whole chain on a synthetic recording with exact poses (which it never reads).
"""

from __future__ import annotations

import numpy as np
import pytest

from dinoreg_edge.adapt.site_poses import (
    PoseEdge,
    SitePoseSettings,
    _Track,
    estimate_site_poses,
    loop_candidates,
    optimise,
    tum_lines,
)
from dinoreg_edge.core.transforms import invert_transform
from dinoreg_edge.data.locations import MODELS_DIR


def _pose(x: float, y: float, yaw_deg: float) -> np.ndarray:
    c, s = np.cos(np.radians(yaw_deg)), np.sin(np.radians(yaw_deg))
    T = np.eye(4)
    T[:3, :3] = [[c, 0, s], [0, 1, 0], [-s, 0, c]]  # about the camera's y axis (up)
    T[:3, 3] = [x, y, 0.0]
    return T


def _circle(n: int) -> list[np.ndarray]:
    """n camera poses on a 1 m circle, turning a full 360 deg."""
    return [_pose(np.cos(2 * np.pi * k / n), np.sin(2 * np.pi * k / n), 360.0 * k / n) for k in range(n)]


def _edge(truth: list[np.ndarray], i: int, j: int, loop: bool, error: np.ndarray | None = None) -> PoseEdge:
    """The edge i -> j (points of frame i into frame j), with an error applied on the source side."""
    T = invert_transform(truth[j]) @ truth[i]
    return PoseEdge(i, j, T if error is None else T @ error, np.eye(6) * 1e4, loop)


def _track(truth: list[np.ndarray], edges: list[PoseEdge], tracked: list[np.ndarray]) -> _Track:
    t = _Track()
    t.keys = list(range(len(truth)))
    t.stamps = [0.1 * k for k in t.keys]
    t.tracked, t.truth, t.edges = tracked, truth, edges
    return t


def _chain(edges: list[PoseEdge], n: int) -> list[np.ndarray]:
    """World poses composed along the odometry edges k -> k - 1."""
    poses = [np.eye(4)]
    by_source = {e.source: e for e in edges if not e.loop}
    for k in range(1, n):
        poses.append(poses[-1] @ by_source[k].T)
    return poses


def _position_error(poses: np.ndarray, truth: list[np.ndarray]) -> float:
    anchored = [invert_transform(truth[0]) @ T for T in truth]
    return float(np.max([np.linalg.norm(a[:3, 3] - b[:3, 3]) for a, b in zip(poses, anchored)]))


def test_a_right_loop_closes_the_drift_of_the_chain() -> None:
    truth = _circle(12)
    bias = _pose(0.005, 0.0, 0.2)  # every odometry edge 5 mm and 0.2 deg off: the chain drifts
    odometry = [_edge(truth, k, k - 1, False, bias) for k in range(1, 12)]
    tracked = _chain(odometry, 12)
    before = _position_error(np.array(tracked), truth)
    poses, kept, connected = optimise(_track(truth, odometry, tracked), [_edge(truth, 11, 0, True)], SitePoseSettings())
    assert kept == 1 and connected.all()
    assert _position_error(poses, truth) < 0.5 * before
    np.testing.assert_allclose(poses[0], np.eye(4), atol=1e-9)  # the first frame is the world frame


def test_a_wrong_loop_is_pruned_and_moves_nothing() -> None:
    truth = _circle(12)
    odometry = [_edge(truth, k, k - 1, False) for k in range(1, 12)]  # exact
    tracked = _chain(odometry, 12)
    wrong = _edge(truth, 11, 0, True, _pose(1.0, 0.0, 40.0))  # 1 m and 40 deg off
    poses, kept, _ = optimise(_track(truth, odometry, tracked), [wrong], SitePoseSettings())
    assert kept == 0
    assert _position_error(poses, truth) < 1e-3


def test_frames_without_a_chain_to_the_first_are_left_out() -> None:
    truth = _circle(6)
    edges = [_edge(truth, 1, 0, False), _edge(truth, 2, 1, False), _edge(truth, 4, 3, False), _edge(truth, 5, 4, False)]
    _, _, connected = optimise(_track(truth, edges, truth), [], SitePoseSettings())
    assert connected.tolist() == [True, True, True, False, False, False]


def test_loop_candidates_are_far_apart_in_time_and_near_in_space() -> None:
    t = _Track()
    t.keys = [0, 10, 40, 45, 80]
    t.tracked = [_pose(0, 0, 0), _pose(5, 0, 0), _pose(0.3, 0, 10), _pose(0.2, 0, 120), _pose(0.1, 0, 0)]
    t.keyframes = dict.fromkeys(t.keys)
    pairs = loop_candidates(t, SitePoseSettings(min_loop_gap=30, max_loops_per_keyframe=2))
    # 40 sees what 0 saw; 45 looks the other way; 80 is near 0 and 40 (10 and 45 too far or turned)
    assert pairs == [(0, 40), (0, 80), (40, 80)]


def test_a_synthetic_recording_gets_its_poses_back_without_reading_them() -> None:
    from dinoreg_edge.app.deploy_config import KeyframeConfig
    from dinoreg_edge.devices.synthetic.source import SyntheticSource
    from dinoreg_edge.runtime.pipeline import Registrar
    from dinoreg_edge.runtime.stream import KeyframePolicy

    bundle = MODELS_DIR / "default-int8"
    if not (bundle / "manifest.json").is_file():
        pytest.skip("models/default-int8 is not in this checkout")
    with SyntheticSource(num_frames=40, seed=3, width=320, height=240) as source:
        frames = list(source)
    truth = [f.pose for f in frames]
    for f in frames:
        f.pose = None  # the chain must not see them
    registrar = Registrar(bundle, threads=2)
    poses = estimate_site_poses(
        frames, registrar, KeyframePolicy.from_config(KeyframeConfig()), SitePoseSettings(min_loop_gap=10)
    )
    assert len(poses.keys) == 40 and poses.errors() is None  # no ground truth given
    assert poses.summary()["loops_registered"] >= 1
    assert _position_error(poses.poses, truth) < 0.01
    lines = tum_lines(poses)
    assert len(lines) == 40 and len(lines[0].split()) == 8


def test_bench_site_poses_hides_the_recordings_poses_and_reports_its_ate(tmp_path) -> None:
    """`dinoreg-edge bench site-poses` on 40 frames of the rendered living room (exact poses)."""
    from realdata import DATA, require

    from dinoreg_edge.bench.site_poses import site_poses_report

    folder = require(DATA / "icl-livingroom-kt2")
    out = tmp_path / "traj.txt"
    report = site_poses_report(folder, (0, 40), trajectory_out=out, json_out=tmp_path / "r.json")
    assert report["frames"] == 40 and report["frames_with_pose"] == 40 and report["failed_frames"] == 0
    assert report["errors"]["optimised"]["ate_rmse_m"] < 0.01
    assert len(out.read_text().splitlines()) == 40
