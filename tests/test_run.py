"""The streaming `run` loop: deploy.yaml validation, outputs, bad frames, latest-frame policy, SIGINT."""

from __future__ import annotations

import json
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np
import pytest
import yaml

from dinoreg_edge.app.deploy_config import load_deploy_config
from dinoreg_edge.app.run import LatestFrameFeeder, run_stream
from dinoreg_edge.devices.base import Frame, FrameSource
from dinoreg_edge.errors import InputError

ROOT = Path(__file__).resolve().parents[1]


def _write(tmp_path: Path, bundle: Path, **overrides) -> Path:
    cfg = {
        "bundle": str(bundle),
        "source": {"type": "synthetic", "options": {"num_frames": 6, "seed": 3, "width": 160, "height": 120}},
        "outputs": {"dir": str(tmp_path / "out")},
    }
    cfg.update(overrides)
    path = tmp_path / "deploy.yaml"
    path.write_text(yaml.safe_dump(cfg))
    return path


def test_unquoted_off_turns_the_acceptance_rule_off(tmp_path):
    """YAML reads `acceptance: off` as false; it means "off", not an error."""
    config = load_deploy_config(_write(tmp_path, tmp_path, runtime={"acceptance": False}))
    assert config.runtime.acceptance == "off"


def test_unquoted_off_turns_tracking_off_and_a_wrong_mode_is_named(tmp_path):
    config = load_deploy_config(_write(tmp_path, tmp_path, runtime={"tracking": False}))
    assert config.runtime.tracking == "off"
    with pytest.raises(InputError, match="runtime.tracking"):
        load_deploy_config(_write(tmp_path, tmp_path, runtime={"tracking": "kalman"}))
    with pytest.raises(InputError, match="keyframe.min_tracked_overlap"):
        load_deploy_config(_write(tmp_path, tmp_path, keyframe={"min_tracked_overlap": 1.5}))


def test_repo_deploy_yaml_is_valid():
    config = load_deploy_config(ROOT / "deploy.yaml")
    assert config.source.type == "synthetic" and config.runtime.threads == 2
    assert config.runtime.refine == "icp" and config.runtime.acceptance == "bundle"
    assert config.runtime.tracking == "icp" and config.keyframe.min_tracked_overlap == 0.7


@pytest.mark.parametrize(
    "patch, field",
    [
        ({"source": {"type": "webcam"}}, "source.type"),
        ({"runtime": {"threads": 0}}, "runtime.threads"),
        ({"runtime": {"thread": 2}}, "runtime.thread"),
        ({"runtime": {"refine": "ransac"}}, "runtime.refine"),
        ({"runtime": {"acceptance": "on"}}, "runtime.acceptance"),
        ({"keyframe": {"min_confidence": 2}}, "keyframe.min_confidence"),
    ],
)
def test_deploy_errors_name_the_field(tmp_path, patch, field):
    path = _write(tmp_path, tmp_path, **patch)
    with pytest.raises(InputError, match=field.replace(".", r"\.")):
        load_deploy_config(path)


def test_run_on_synthetic_writes_complete_outputs(tmp_path, tiny_bundle):
    bundle, _ = tiny_bundle
    summary = run_stream(load_deploy_config(_write(tmp_path, bundle)), say=lambda m: None)
    out = tmp_path / "out"
    traj = (out / "trajectory.txt").read_text().splitlines()
    frames = [json.loads(line) for line in (out / "frames.jsonl").read_text().splitlines()]
    assert summary["frames_in"] == 6 and summary["processed"] == 6 and len(traj) == 6 and len(frames) == 6
    assert frames[0]["status"] == "keyframe"
    assert all(len(line.split()) == 8 for line in traj)
    q = np.array([list(map(float, line.split()[4:])) for line in traj])
    assert np.allclose(np.linalg.norm(q, axis=1), 1.0, atol=1e-6)
    assert json.loads((out / "summary.json").read_text())["processed"] == 6
    # --max-frames stops early
    summary = run_stream(load_deploy_config(_write(tmp_path, bundle)), max_frames=3, say=lambda m: None)
    assert summary["frames_in"] == 3


class _FlakySource(FrameSource):
    """Real synthetic frames with an undecodable one (all-zero depth) in the middle."""

    name = "flaky"

    def __init__(self) -> None:
        super().__init__()
        from dinoreg_edge.devices.synthetic import SyntheticSource

        self.inner = SyntheticSource(num_frames=4, seed=1, width=160, height=120)

    def _frames(self):
        for i, f in enumerate(self.inner):
            if i == 2:
                f = Frame(
                    index=f.index, timestamp=f.timestamp, color=f.color, depth=np.zeros_like(f.depth), camera=f.camera
                )
            yield f


def test_a_bad_frame_is_counted_and_skipped(tmp_path, tiny_bundle, monkeypatch):
    bundle, _ = tiny_bundle
    import dinoreg_edge.app.run as run_mod

    monkeypatch.setattr(run_mod, "make_source", lambda config: _FlakySource())
    summary = run_stream(load_deploy_config(_write(tmp_path, bundle)), say=lambda m: None)
    frames = [json.loads(x) for x in (tmp_path / "out" / "frames.jsonl").read_text().splitlines()]
    assert summary["bad_frames"] == 1 and summary["processed"] == 3
    assert frames[2]["status"] == "skipped" and "no valid pixel" in frames[2]["reason"]


class _FastSource(FrameSource):
    name = "fast"

    def _frames(self):
        for i in range(50):
            time.sleep(0.002)
            yield Frame(index=i, timestamp=i * 0.002)


def test_latest_frame_feeder_drops_stale_frames_and_counts_them():
    stop = threading.Event()
    feeder = LatestFrameFeeder(_FastSource(), stop)
    seen = []
    for frame in feeder:
        seen.append(frame.index)
        time.sleep(0.02)  # a consumer ten times slower than the source
    assert seen[-1] == 49 and seen == sorted(seen)
    assert feeder.skipped == 50 - len(seen) and feeder.skipped > 20


def test_sigint_stops_cleanly_and_flushes(tmp_path, tiny_bundle):
    bundle, _ = tiny_bundle
    path = _write(
        tmp_path,
        bundle,
        source={"type": "synthetic", "options": {"num_frames": 10000, "seed": 2, "width": 160, "height": 120}},
    )
    proc = subprocess.Popen(
        [sys.executable, "-m", "dinoreg_edge.cli", "run", str(path), "--json"],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
        cwd=tmp_path,
    )
    traj = tmp_path / "out" / "trajectory.txt"
    deadline = time.time() + 120
    while time.time() < deadline and (not traj.exists() or len(traj.read_text().splitlines()) < 3):
        time.sleep(0.2)
    proc.send_signal(signal.SIGINT)
    stdout, stderr = proc.communicate(timeout=60)
    assert proc.returncode == 0, stderr
    summary = json.loads(stdout)
    assert summary["stopped_by"] == "SIGINT" and summary["processed"] >= 3
    lines = traj.read_text().splitlines()
    assert len(lines) == summary["processed"] and all(len(x.split()) == 8 for x in lines)
