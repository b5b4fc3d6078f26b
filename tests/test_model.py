"""The assembled DINOReg model on real redkitchen pairs: forward, training step, per-frame
normalisation, checkpoints and bad input."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
import torch
from realdata import load_rgbd

from dinoreg_edge.errors import GeometryError, InputError
from dinoreg_edge.model.checkpoint import load_model, save_model
from dinoreg_edge.model.config import build_preset
from dinoreg_edge.model.dinoreg import build_model
from dinoreg_edge.model.inputs import frame_from_rgbd

torch.set_num_threads(2)


def _pair(scan, cfg, i=0, j=20):
    c0, d0, K, p0 = load_rgbd(scan, i)
    c1, d1, _, p1 = load_rgbd(scan, j)
    return frame_from_rgbd(c0, d0, K, cfg), frame_from_rgbd(c1, d1, K, cfg), np.linalg.inv(p0) @ p1


def test_standard_forward_on_real_pair(redkitchen):
    cfg = build_preset("standard")
    model = build_model(cfg, seed=0)
    ref, src, T = _pair(redkitchen, cfg)
    with torch.no_grad():
        out = model(ref, src, transform=T)
    n, m = ref.geometry.num_superpoints, src.geometry.num_superpoints
    assert out.ref_feats_c.shape == (n, 256) and out.src_feats_c.shape == (m, 256)
    assert torch.allclose(out.ref_feats_c.norm(dim=1), torch.ones(n), atol=1e-5)
    assert len(out.ref_node_corr) == min(256, n * m)
    assert out.matching_log_probs.shape == (len(out.ref_node_corr), 65, 65)
    assert torch.isfinite(out.matching_log_probs).all()
    assert out.registration is not None and out.transform.shape == (4, 4)
    R = out.transform[:3, :3]
    assert np.allclose(R @ R.T, np.eye(3), atol=1e-6)
    # ground-truth patch overlaps exist for this 20-frame gap
    assert out.gt_node_corr_indices.shape[0] > 50
    assert set(out.timings_ms) >= {"visual", "geometric", "fusion", "transformer", "fine_matching"}


def test_training_step_backpropagates_into_every_module(redkitchen):
    cfg = build_preset("tiny")
    model = build_model(cfg, seed=1).train()
    ref, src, T = _pair(redkitchen, cfg, 0, 10)
    gen = torch.Generator().manual_seed(0)
    out = model(ref, src, transform=T, train=True, generator=gen)
    losses = model.loss(out, T)
    losses["loss"].backward()
    for name in ("vit", "backbone", "fusion", "transformer"):
        grads = [p.grad for p in getattr(model, name).parameters() if p.requires_grad]
        assert any(g is not None and g.abs().sum() > 0 for g in grads), name
    assert model.optimal_transport.alpha.grad is not None
    assert np.isfinite(losses["coarse_loss"].item()) and np.isfinite(losses["fine_loss"].item())


def test_per_frame_normalisation_makes_features_partner_independent(redkitchen):
    cfg = build_preset("tiny")
    frame = lambda i: frame_from_rgbd(*load_rgbd(redkitchen, i)[:3], cfg)  # noqa: E731
    a, b, c = frame(0), frame(30), frame(60)
    model = build_model(cfg, seed=2)
    with torch.no_grad():
        ab = model.encode_geometry([a, b])[0]
        ac = model.encode_geometry([a, c])[0]
    assert torch.equal(ab[0], ac[0]) and torch.equal(ab[1], ac[1])
    pair_cfg = dataclasses.replace(cfg, backbone=dataclasses.replace(cfg.backbone, norm_mode="pair"))
    pair_model = build_model(pair_cfg, seed=2)
    with torch.no_grad():
        ab = pair_model.encode_geometry([a, b])[0]
        ac = pair_model.encode_geometry([a, c])[0]
    assert (ab[0] - ac[0]).abs().max() > 1e-3  # GeoTransformer's shared statistics depend on the partner


def test_checkpoint_round_trip_and_key_report(tmp_path, redkitchen):
    cfg = build_preset("tiny")
    model = build_model(cfg, seed=3)
    path = tmp_path / "tiny.pt"
    save_model(path, model, extra={"note": "test"})
    loaded, report = load_model(path)
    assert report.clean and report.loaded == len(model.state_dict())
    for (k, v), (k2, v2) in zip(model.state_dict().items(), loaded.state_dict().items()):
        assert k == k2 and torch.equal(v, v2)
    # a mis-shaped and an unexpected key are named in the report
    sd = model.state_dict()
    sd["fusion.window_proj.weight"] = torch.zeros(3, 3)
    sd["extra.weight"] = torch.zeros(1)
    torch.save({"state_dict": sd}, tmp_path / "bad.pt")
    with pytest.raises(InputError, match="fusion.window_proj.weight"):
        load_model(tmp_path / "bad.pt", preset="tiny")
    _, report = load_model(tmp_path / "bad.pt", preset="tiny", strict=False)
    assert "extra.weight" in report.unexpected
    assert report.mis_shaped[0][0] == "fusion.window_proj.weight"
    assert "mis-shaped" in str(report)
    with pytest.raises(InputError, match="not found"):
        load_model(tmp_path / "missing.pt")
    (tmp_path / "garbage.pt").write_bytes(b"not a checkpoint")
    with pytest.raises(InputError, match="weights_only"):
        load_model(tmp_path / "garbage.pt")


def test_bad_input_gives_clear_errors(redkitchen):
    cfg = build_preset("tiny")
    color, depth, K, _ = load_rgbd(redkitchen, 0)
    with pytest.raises(GeometryError, match="no valid pixel"):
        frame_from_rgbd(color, np.zeros_like(depth), K, cfg)
    with pytest.raises(GeometryError, match="no valid pixel"):
        frame_from_rgbd(color, np.full_like(depth, np.nan), K, cfg)
    small = np.zeros_like(depth)
    small[200:204, 300:304] = 1.0  # a 4x4 patch of depth: a handful of points, 1 superpoint
    with pytest.raises(GeometryError, match="superpoints"):
        frame_from_rgbd(color, small, K, cfg)
    with pytest.raises(InputError, match="smaller than one 14x14 patch"):
        frame_from_rgbd(color[:10, :10], depth[:10, :10], K, cfg)
    with pytest.raises(InputError, match="share one pixel grid"):
        frame_from_rgbd(color[:240], depth, K, cfg)
    bad_K = K.copy()
    bad_K[0, 2] = np.nan
    with pytest.raises(InputError, match="NaN"):
        frame_from_rgbd(color, depth, bad_K, cfg)
    from dinoreg_edge.runtime.geometry.pyramid import build_pyramid

    pts = np.random.default_rng(0).normal(size=(500, 3)).astype(np.float32)
    pts[3] = np.nan
    with pytest.raises(GeometryError, match="NaN"):
        build_pyramid([pts], cfg.pyramid)
