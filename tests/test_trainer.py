"""Trainer: exact resume, overfitting one pair, augmentation geometry, the ``train`` command."""

from __future__ import annotations

import dataclasses
import json

import numpy as np
import pytest
import torch
from realdata import REDKITCHEN, load_rgbd, require
from typer.testing import CliRunner

from dinoreg_edge.cli import app
from dinoreg_edge.model.augment import Augmentation, augment_pair, move_geometry, random_rotation
from dinoreg_edge.model.config import build_preset
from dinoreg_edge.model.dinoreg import build_model
from dinoreg_edge.model.inputs import frame_from_rgbd
from dinoreg_edge.model.train_data import TrainingPair
from dinoreg_edge.model.trainer import TrainConfig, Trainer, evaluate_pairs, plot_history
from dinoreg_edge.runtime.geometry.config import PyramidConfig


def _micro_config():
    """The tiny preset cut down (1 ViT block, one self/cross pair, 30 Sinkhorn iterations) for speed."""
    cfg = build_preset("tiny")
    return dataclasses.replace(
        cfg,
        vit=dataclasses.replace(cfg.vit, depth=1),
        transformer=dataclasses.replace(cfg.transformer, blocks=("self", "cross")),
        matching=dataclasses.replace(cfg.matching, sinkhorn_iterations=30),
    )


@pytest.fixture(scope="module")
def kitchen_pairs():
    require(REDKITCHEN)
    cfg = _micro_config()
    frames = {}
    for i in (0, 20, 40):
        color, depth, K, pose = load_rgbd(REDKITCHEN, i)
        frames[i] = (frame_from_rgbd(color, depth, K, cfg), pose)
    pairs = [
        TrainingPair(frames[a][0], frames[b][0], np.linalg.inv(frames[a][1]) @ frames[b][1], f"k:{a}-{b}", "scan")
        for a, b in ((0, 20), (20, 40))
    ]
    return cfg, pairs


def _max_difference(a: dict, b: dict) -> float:
    assert a.keys() == b.keys()
    return max(float((a[k].float() - b[k].float()).abs().max()) for k in a)


@pytest.fixture
def deterministic_torch():
    """Bitwise-reproducible CPU kernels (PyTorch's default multi-threaded scatter-add backward is not:
    two identical 2-thread runs differ by ~3e-6 after two steps, which Adam then amplifies)."""
    torch.use_deterministic_algorithms(True)
    yield
    torch.use_deterministic_algorithms(False)


def test_resume_reproduces_the_uninterrupted_run(kitchen_pairs, tmp_path, deterministic_torch):
    torch.set_num_threads(2)
    cfg, pairs = kitchen_pairs
    tc = TrainConfig(steps=4, lr=1e-3, checkpoint_every=2, validate_every=0, seed=3)
    straight = Trainer(build_model(cfg, seed=1), pairs, tc, tmp_path / "a")
    straight.run()

    first = Trainer(build_model(cfg, seed=1), pairs, tc, tmp_path / "b")
    first.run(steps=2)
    assert (tmp_path / "b" / "last.pt").is_file()
    resumed = Trainer(build_model(cfg, seed=99), pairs, tc, tmp_path / "b")  # different init: load must replace it
    resumed.load(tmp_path / "b" / "last.pt")
    assert resumed.step == 2 and resumed.history == first.history
    resumed.run()

    assert resumed.step == straight.step == 4
    strip = lambda rows: [{k: v for k, v in r.items() if k != "ms"} for r in rows]  # noqa: E731
    assert strip(straight.history) == strip(resumed.history)  # same pairs, losses, gradient norms
    assert _max_difference(straight.model.state_dict(), resumed.model.state_dict()) == 0.0
    sa, sb = straight.optimizer.state_dict()["state"], resumed.optimizer.state_dict()["state"]
    assert sa.keys() == sb.keys()
    assert all(torch.equal(sa[k][m], sb[k][m]) for k in sa for m in ("step", "exp_avg", "exp_avg_sq"))
    # the check can fail: a run with another seed ends elsewhere
    other = Trainer(build_model(cfg, seed=1), pairs, dataclasses.replace(tc, seed=4), tmp_path / "c")
    other.run()
    assert _max_difference(straight.model.state_dict(), other.model.state_dict()) > 1e-4


def _coarse_micro_config():
    """The micro config at 5 cm voxels (~100 superpoints, ~1.2k fine points) and 64 fine targets: 0.5 s a step."""
    cfg = _micro_config()
    pyramid = PyramidConfig(4, 0.05, 2.5 * 0.05, cfg.pyramid.neighbor_limits)
    return dataclasses.replace(
        cfg,
        pyramid=pyramid,
        backbone=dataclasses.replace(cfg.backbone, init_radius=pyramid.init_radius, init_sigma=2 * pyramid.voxel_size),
        loss=dataclasses.replace(cfg.loss, num_targets=64),
    )


def test_tiny_run_overfits_one_pair(tmp_path):
    require(REDKITCHEN)
    torch.set_num_threads(2)
    cfg = _coarse_micro_config()
    (c0, d0, K, p0), (c1, d1, _, p1) = load_rgbd(REDKITCHEN, 0), load_rgbd(REDKITCHEN, 20)
    pair = TrainingPair(
        frame_from_rgbd(c0, d0, K, cfg), frame_from_rgbd(c1, d1, K, cfg), np.linalg.inv(p0) @ p1, "k:0-20", "scan"
    )
    tc = TrainConfig(
        steps=80,
        lr=2e-3,
        lr_decay=1.0,
        checkpoint_every=1000,
        validate_every=0,
        seed=0,
        augmentation=Augmentation(0.0, 0.0, 0.0),
    )
    trainer = Trainer(build_model(cfg, seed=0), [pair], tc, tmp_path)
    trainer.run()
    losses = [r["loss"] for r in trainer.history]
    start, end = np.mean(losses[:3]), np.mean(losses[-3:])
    print(
        f"overfit one pair: loss {start:.3f} -> {end:.3f} ({100 * (1 - end / start):.0f} % lower) in {len(losses)} steps"
    )
    assert end < 0.5 * start
    png = plot_history(trainer.history, [{"step": 80, "PIR": 0.5, "IR": 0.4, "RR": 1.0}], tmp_path / "loss.png")
    assert png.stat().st_size > 10_000


def test_evaluate_pairs_reports_bins(kitchen_pairs):
    cfg, pairs = kitchen_pairs
    pairs = [dataclasses.replace(pairs[0], overlap=0.5), dataclasses.replace(pairs[1], overlap=0.2)]
    with torch.no_grad():
        metrics = evaluate_pairs(build_model(cfg, seed=0), pairs)
    assert metrics["n"] == 2 and metrics["3DMatch"]["n"] == 1 and metrics["3DLoMatch"]["n"] == 1
    assert 0.0 <= metrics["PIR"] <= 1.0 and 0.0 <= metrics["RR"] <= 1.0


def test_rigid_augmentation_keeps_ground_truth_consistent(kitchen_pairs):
    _, pairs = kitchen_pairs
    pair = pairs[0]
    rng = np.random.default_rng(0)
    ref, src, T = augment_pair(pair.ref, pair.src, pair.T, rng, Augmentation(30.0, 0.0, 0.0))
    # the moved src points land where the original ones did under the original T
    before = pair.src.geometry.superpoints.astype(np.float64) @ pair.T[:3, :3].T + pair.T[:3, 3]
    after = src.geometry.superpoints.astype(np.float64) @ T[:3, :3].T + T[:3, 3]
    assert np.abs(before - after).max() < 1e-4
    assert np.abs(src.geometry.superpoints - pair.src.geometry.superpoints).max() > 1e-3  # it did move
    # distances (hence radius neighbourhoods) are preserved at every stage
    p0, p1 = pair.src.geometry.pyramid.points[0], src.geometry.pyramid.points[0]
    d0 = np.linalg.norm(p0[:200, None] - p0[None, :200], axis=-1)
    d1 = np.linalg.norm(p1[:200, None] - p1[None, :200], axis=-1)
    assert np.abs(d0 - d1).max() < 1e-4
    assert src.geometry.fine_points is src.geometry.pyramid.points[1]
    R = random_rotation(np.random.default_rng(1), 20.0)
    assert np.allclose(R @ R.T, np.eye(3), atol=1e-12) and np.isclose(np.linalg.det(R), 1.0)
    angle = np.degrees(np.arccos(np.clip((np.trace(R) - 1) / 2, -1, 1)))
    assert angle <= 20.0 + 1e-9
    moved = move_geometry(pair.ref.geometry, np.eye(3), np.zeros(3))
    assert np.array_equal(moved.superpoints, pair.ref.geometry.superpoints)


def _write_pairs(path, frames):
    poses = {i: np.loadtxt(REDKITCHEN / f"frame-{i:06d}.pose.txt") for f in frames for i in f}
    K = np.loadtxt(REDKITCHEN / "camera-intrinsics.txt").tolist()
    doc = {
        "K": K,
        "depth_scale": 1000.0,
        "pairs": [
            {
                "ref": {"color": f"frame-{a:06d}.color.jpg", "depth": f"frame-{a:06d}.depth.png"},
                "src": {"color": f"frame-{b:06d}.color.jpg", "depth": f"frame-{b:06d}.depth.png"},
                "T": (np.linalg.inv(poses[a]) @ poses[b]).tolist(),
                "overlap": ov,
                "scene": "redkitchen",
                "ref_index": a,
                "src_index": b,
            }
            for (a, b), ov in zip(frames, (0.5, 0.2))
        ],
    }
    path.write_text(json.dumps(doc))
    return path


def test_train_command_runs_resumes_and_refuses_overwrite(tmp_path):
    require(REDKITCHEN)
    pairs = _write_pairs(tmp_path / "pairs.json", [(0, 20), (20, 40)])
    out = tmp_path / "run"
    args = [
        "train",
        "--out",
        str(out),
        "--pairs",
        str(pairs),
        "--root",
        str(REDKITCHEN),
        "--val-pairs",
        str(pairs),
        "--val-count",
        "2",
        "--validate-every",
        "2",
        "--checkpoint-every",
        "1",
    ]
    runner = CliRunner()
    r = runner.invoke(app, args + ["--steps", "2"])
    assert r.exit_code == 0, r.output
    rows = [json.loads(line) for line in (out / "history.jsonl").read_text().splitlines()]
    assert [r["kind"] for r in rows] == ["step", "step", "validation"]
    assert (out / "loss.png").is_file() and (out / "best.pt").is_file()
    r = runner.invoke(app, args + ["--steps", "3"])
    assert r.exit_code == 2 and "--resume" in r.output
    r = runner.invoke(app, args + ["--steps", "3", "--resume"])
    assert r.exit_code == 0, r.output
    steps = [
        json.loads(line)["step"]
        for line in (out / "history.jsonl").read_text().splitlines()
        if json.loads(line)["kind"] == "step"
    ]
    assert steps == [0, 1, 2]
    r = runner.invoke(app, ["train", "--out", str(tmp_path / "x")])
    assert r.exit_code == 2 and "nothing to train on" in r.output

    # --init: a new run (step 0, fresh optimizer) from the weights of the first run's last.pt; with a
    # zero learning rate one step leaves those weights exactly as they were
    import torch

    tuned = tmp_path / "tuned"
    init_args = [
        "train",
        "--out",
        str(tuned),
        "--pairs",
        str(pairs),
        "--root",
        str(REDKITCHEN),
        "--steps",
        "1",
        "--lr",
        "0",
        "--checkpoint-every",
        "1",
        "--init",
        str(out / "last.pt"),
    ]
    r = runner.invoke(app, init_args)
    assert r.exit_code == 0, r.output
    start = torch.load(out / "last.pt", weights_only=True)
    after = torch.load(tuned / "last.pt", weights_only=True)
    assert after["extra"]["train"]["step"] == 1 and after["config"] == start["config"]
    assert all(torch.equal(after["state_dict"][k], v) for k, v in start["state_dict"].items())
    r = runner.invoke(app, init_args[:-2] + ["--resume", "--init", str(out / "last.pt")])
    assert r.exit_code == 2 and "give one" in r.output


def test_release_checkpoint_is_half_size_and_loads_as_float32(tmp_path):
    from dinoreg_edge.model.checkpoint import load_model, read_checkpoint
    from dinoreg_edge.model.release import write_release

    cfg = _micro_config()
    model = build_model(cfg, seed=0)
    frame = TrainingPair(None, None, np.eye(4), "unused", "scan")  # the trainer only needs a non-empty list
    trainer = Trainer(model, [frame], TrainConfig(), tmp_path)
    trainer.history = [
        {"step": i, "loss": 3.0 - i / 100, "coarse_loss": 1.0, "fine_loss": 2.0 - i / 100} for i in range(200)
    ]
    trainer.step = 200
    trainer.validation = [{"step": 200, "PIR": 0.3, "IR": 0.2, "RR": 0.5}]
    full = trainer.save(tmp_path / "last.pt")
    release = write_release(full, tmp_path / "release.pt")
    assert release.stat().st_size < 0.55 * full.stat().st_size  # half-precision weights (no optimizer state yet)
    extra = read_checkpoint(release)["extra"]
    assert extra["weights_dtype"] == "float16" and extra["training"]["steps"] == 200
    assert extra["training"]["validation"][0]["RR"] == 0.5
    assert abs(extra["training"]["loss_last"]["loss"] - (3.0 - 149.5 / 100)) < 1e-9
    loaded, report = load_model(release)
    assert report.clean
    for (name, a), (_, b) in zip(model.state_dict().items(), loaded.state_dict().items()):
        assert b.dtype == a.dtype, name  # float32 again after loading
        expected = a.half().to(a.dtype) if a.is_floating_point() else a
        assert torch.equal(b, expected), name
    # the command line writes the same file: `dinoreg-edge release CHECKPOINT OUT`
    from typer.testing import CliRunner

    from dinoreg_edge.cli import app

    ran = CliRunner().invoke(app, ["release", str(full), str(tmp_path / "cli.pt")])
    assert ran.exit_code == 0 and ran.stdout.startswith(f"wrote {tmp_path / 'cli.pt'}"), ran.output
    assert read_checkpoint(tmp_path / "cli.pt")["extra"] == extra
    bad = CliRunner().invoke(app, ["release", str(tmp_path / "absent.pt"), str(tmp_path / "x.pt")])
    assert bad.exit_code == 2 and bad.stderr.startswith("error: ") and len(bad.stderr.splitlines()) == 1, bad.output
    # the older form, `python -m dinoreg_edge.model.release`, names the command
    import os
    import subprocess
    import sys

    old = [sys.executable, "-m", "dinoreg_edge.model.release", str(full), str(tmp_path / "old.pt")]
    done = subprocess.run(old, capture_output=True, text=True, env=os.environ, timeout=300)
    assert done.returncode == 2 and "dinoreg-edge release CHECKPOINT OUT" in done.stderr
    assert not (tmp_path / "old.pt").exists()


def test_frozen_vit_stays_put_while_the_rest_trains(kitchen_pairs, tmp_path):
    cfg, pairs = kitchen_pairs
    model = build_model(cfg, seed=0)
    vit_before = {k: v.clone() for k, v in model.vit.state_dict().items()}
    backbone_before = {k: v.clone() for k, v in model.backbone.state_dict().items()}
    trainer = Trainer(model, pairs[:1], TrainConfig(steps=1, lr=1e-3, validate_every=0, freeze_vit=True), tmp_path)
    trainer.run()
    assert all(torch.equal(vit_before[k], v) for k, v in model.vit.state_dict().items())
    assert not all(torch.equal(backbone_before[k], v) for k, v in model.backbone.state_dict().items())
    assert all(not p.requires_grad for p in model.vit.parameters())


def test_compact_views_train_exactly_as_the_full_ones_in_half_the_index_memory(
    kitchen_pairs, tmp_path, deterministic_torch
):
    """Training frames keep their pyramid tables as int32 (model/train_data.compact_view): the same
    indices, so two steps on compacted pairs end with the same losses and weights, bit for bit."""
    from dinoreg_edge.model.train_data import compact_view

    torch.set_num_threads(2)
    cfg, pairs = kitchen_pairs
    compact = [dataclasses.replace(p, ref=compact_view(p.ref), src=compact_view(p.src)) for p in pairs]

    def table_bytes(frame) -> int:
        pyramid = frame.geometry.pyramid
        return sum(a.nbytes for stage in (pyramid.neighbors, pyramid.subsampling, pyramid.upsampling) for a in stage)

    assert table_bytes(compact[0].ref) * 2 == table_bytes(pairs[0].ref)
    assert all(
        np.array_equal(a, b) and b.dtype == np.int32
        for a, b in zip(pairs[0].ref.geometry.pyramid.neighbors, compact[0].ref.geometry.pyramid.neighbors)
    )
    tc = TrainConfig(steps=2, lr=1e-3, checkpoint_every=2, validate_every=0, seed=3)
    full = Trainer(build_model(cfg, seed=1), pairs, tc, tmp_path / "full")
    full.run()
    small = Trainer(build_model(cfg, seed=1), compact, tc, tmp_path / "compact")
    small.run()
    strip = lambda rows: [{k: v for k, v in r.items() if k != "ms"} for r in rows]  # noqa: E731
    assert strip(full.history) == strip(small.history)
    assert _max_difference(full.model.state_dict(), small.model.state_dict()) == 0.0
