"""KPConv ops, blocks, normalisation and the KPConv-FPN backbone against naive references."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import torch

from dinoreg_edge.core.depth import depth_to_points
from dinoreg_edge.core.voxel import voxel_subsample
from dinoreg_edge.model import kpconv as kp
from dinoreg_edge.model.backbone import (
    INDOOR_BACKBONE,
    OUTDOOR_BACKBONE,
    BackboneConfig,
    KPConvFPN,
    pyramid_to_tensors,
)
from dinoreg_edge.model.kpconv import (
    GroupNorm,
    KPConv,
    ResidualBlock,
    make_kernel_points,
    maxpool,
    nearest_upsample,
    segment_group_norm,
)
from dinoreg_edge.runtime.geometry.config import INDOOR_PYRAMID, OUTDOOR_PYRAMID, PyramidConfig
from dinoreg_edge.runtime.geometry.pyramid import build_pyramid

torch.set_num_threads(2)

DATA = Path(__file__).resolve().parents[2] / "shared" / "data"
KITCHEN = DATA / "redkitchen"
K_KITCHEN = np.array([[585.0, 0.0, 320.0], [0.0, 585.0, 240.0], [0.0, 0.0, 1.0]])


# ------------------------------------------------------------------------------------------------
# Independent references
# ------------------------------------------------------------------------------------------------


def brute_radius_neighbors(queries: np.ndarray, supports: np.ndarray, radius: float, limit: int) -> np.ndarray:
    """(Q, limit) indices of supports within radius, nearest first, shadow = len(supports)."""
    out = np.full((len(queries), limit), len(supports), dtype=np.int64)
    for i, q in enumerate(queries):
        d = np.linalg.norm(supports - q, axis=1)
        inside = np.nonzero(d <= radius)[0]
        inside = inside[np.argsort(d[inside], kind="stable")][:limit]
        out[i, : len(inside)] = inside
    return out


def naive_kpconv(feats, q_points, s_points, nbrs, kernel, weights, sigma, bias=None):
    """Loop over queries, neighbours and kernel points (float64 numpy)."""
    n_s = len(s_points)
    out = np.zeros((len(q_points), weights.shape[2]))
    for i, q in enumerate(q_points):
        acc = np.zeros(weights.shape[2])
        count = 0
        for j in nbrs[i]:
            if j == n_s:  # shadow neighbour: point at infinity, zero feature
                continue
            f = feats[j]
            if f.sum() > 0:
                count += 1
            for k in range(len(kernel)):
                w = max(0.0, 1.0 - np.linalg.norm(s_points[j] - q - kernel[k]) / sigma)
                acc += w * (f @ weights[k])
        out[i] = acc / max(count, 1)
        if bias is not None:
            out[i] += bias
    return out


def naive_group_norm(x: np.ndarray, groups: int, weight: np.ndarray, bias: np.ndarray, eps: float = 1e-5):
    """GroupNorm of (N, C) over all N points, loop over groups (float64)."""
    n, c = x.shape
    g = c // groups
    y = np.empty_like(x)
    for k in range(groups):
        block = x[:, k * g : (k + 1) * g]
        y[:, k * g : (k + 1) * g] = (block - block.mean()) / np.sqrt(block.var() + eps)
    return y * weight + bias


def naive_maxpool(feats: np.ndarray, nbrs: np.ndarray) -> np.ndarray:
    out = np.empty((len(nbrs), feats.shape[1]))
    for i, row in enumerate(nbrs):
        rows = [feats[j] if j < len(feats) else np.zeros(feats.shape[1]) for j in row]
        out[i] = np.max(np.stack(rows), axis=0)
    return out


def leaky(x: np.ndarray) -> np.ndarray:
    return np.where(x > 0, x, 0.1 * x)


def np_(t: torch.Tensor) -> np.ndarray:
    return t.detach().double().numpy()


def small_cloud(seed: int, n: int = 80) -> np.ndarray:
    return np.random.default_rng(seed).uniform(0.0, 1.0, size=(n, 3))


def kitchen_cloud(frame: int, voxel: float) -> np.ndarray:
    cv2 = pytest.importorskip("cv2")
    path = KITCHEN / f"frame-{frame:06d}.depth.png"
    if not path.exists():
        pytest.skip(f"real RGB-D data not found at {path} (see shared/data/README.md)")
    depth = cv2.imread(str(path), cv2.IMREAD_UNCHANGED).astype(np.float32) / 1000.0
    return voxel_subsample(depth_to_points(depth, K_KITCHEN), voxel)


# ------------------------------------------------------------------------------------------------
# (f) kernel points
# ------------------------------------------------------------------------------------------------


def test_kernel_points_centre_inside_deterministic():
    radius = 0.0625
    pts = make_kernel_points(15, radius)
    assert pts.shape == (15, 3) and pts.dtype == np.float32
    assert np.all(pts[0] == 0.0)  # fixed centre, exactly at the origin
    r = np.linalg.norm(pts, axis=1)
    assert r.max() < radius  # all strictly inside the KPConv radius
    assert np.isclose(r[1:].mean(), 0.66 * radius, rtol=1e-5)  # KPConv's 0.66 ratio
    # Well spread: the repulsion leaves no two kernel points close together (GeoTransformer's
    # shipped 15-point disposition has a minimum separation of 0.589 of the radius).
    d = np.linalg.norm(pts[:, None] - pts[None], axis=-1) + np.eye(15)
    assert d.min() > 0.55 * radius
    # Deterministic, also after clearing the cache (re-running the optimiser).
    kp._unit_kernel_points.cache_clear()
    assert np.array_equal(make_kernel_points(15, radius), pts)
    assert not np.array_equal(make_kernel_points(15, radius, seed=1), pts)
    kp._unit_kernel_points.cache_clear()  # leave no seed-1 entry behind
    assert np.array_equal(make_kernel_points(1, radius), np.zeros((1, 3), np.float32))


def test_kernel_points_are_a_buffer():
    conv = KPConv(4, 8, 15, radius=0.1, sigma=0.08)
    assert "kernel_points" in dict(conv.named_buffers())
    assert "kernel_points" in conv.state_dict()
    assert torch.allclose(conv.kernel_points, torch.from_numpy(make_kernel_points(15, 0.1)))


@pytest.mark.parametrize("args", [(0, 1.0), (15, 0.0), (15, -1.0)])
def test_kernel_points_bad_input(args):
    with pytest.raises(ValueError):
        make_kernel_points(*args)


# ------------------------------------------------------------------------------------------------
# (a) KPConv vs naive loop
# ------------------------------------------------------------------------------------------------


def _kpconv_case(dtype: torch.dtype):
    s_points = small_cloud(0)
    q_points = s_points[::3]
    radius, sigma, limit = 0.3, 0.25, 10
    nbrs = brute_radius_neighbors(q_points, s_points, radius, limit)
    rng = np.random.default_rng(1)
    feats = rng.normal(size=(len(s_points), 4))  # mixed signs: exercises the "sum > 0" count
    torch.manual_seed(0)
    conv = KPConv(4, 5, 15, radius, sigma, bias=True).to(dtype)
    with torch.no_grad():
        conv.bias.normal_()
        out = conv(
            torch.tensor(feats, dtype=dtype),
            torch.tensor(q_points, dtype=dtype),
            torch.tensor(s_points, dtype=dtype),
            torch.from_numpy(nbrs),
        )
    ref = naive_kpconv(
        feats, q_points, s_points, nbrs, np_(conv.kernel_points), np_(conv.weights), sigma, np_(conv.bias)
    )
    return nbrs, len(s_points), np_(out), ref


@pytest.mark.parametrize("dtype,tol", [(torch.float64, 1e-10), (torch.float32, 1e-5)])
def test_kpconv_matches_naive_loop(dtype, tol):
    nbrs, n_s, out, ref = _kpconv_case(dtype)
    # The case must exercise both shadow padding and truncation at the neighbour limit.
    assert (nbrs == n_s).any() and (nbrs != n_s).all(axis=1).any()
    assert np.abs(ref).max() > 0.1  # non-trivial influences
    err = np.abs(out - ref).max()
    print(f"KPConv vs naive loop ({dtype}): max abs err {err:.3g}")
    assert err <= tol


def test_kpconv_shadow_only_row_is_bias():
    conv = KPConv(3, 2, 15, 0.1, 0.08, bias=True)
    with torch.no_grad():
        conv.bias.copy_(torch.tensor([1.5, -2.0]))
        out = conv(torch.ones(4, 3), torch.zeros(1, 3), torch.rand(4, 3), torch.full((1, 5), 4))
    assert torch.equal(out, conv.bias.detach().unsqueeze(0))


def test_kpconv_bad_shapes():
    conv = KPConv(3, 2, 15, 0.1, 0.08)
    with pytest.raises(ValueError, match="s_feats"):
        conv(torch.ones(4, 2), torch.zeros(1, 3), torch.rand(4, 3), torch.zeros(1, 5, dtype=torch.long))
    with pytest.raises(ValueError, match="neighbor_indices"):
        conv(torch.ones(4, 3), torch.zeros(2, 3), torch.rand(4, 3), torch.zeros(1, 5, dtype=torch.long))


# ------------------------------------------------------------------------------------------------
# (b) strided ResidualBlock, (c) nearest upsampling
# ------------------------------------------------------------------------------------------------


def test_maxpool_matches_naive():
    s_points = small_cloud(2)
    nbrs = brute_radius_neighbors(s_points[::4], s_points, 0.25, 8)
    feats = np.random.default_rng(3).normal(size=(len(s_points), 6))
    out = maxpool(torch.from_numpy(feats), torch.from_numpy(nbrs))
    assert np.array_equal(out.numpy(), naive_maxpool(feats, nbrs))


def test_strided_residual_block_matches_naive():
    s_points = small_cloud(4, n=90)
    q_points = voxel_subsample(s_points.astype(np.float32), 0.3).astype(np.float64)
    radius, sigma = 0.3, 0.25
    sub = brute_radius_neighbors(q_points, s_points, radius, 12)
    assert (sub == len(s_points)).any()
    feats = np.random.default_rng(5).normal(size=(len(s_points), 8))
    torch.manual_seed(1)
    block = ResidualBlock(8, 16, 15, radius, sigma, group_norm=2, strided=True).double()
    with torch.no_grad():  # non-trivial affine GroupNorm parameters
        for m in block.modules():
            if isinstance(m, torch.nn.GroupNorm):
                m.weight.uniform_(0.5, 1.5)
                m.bias.normal_(0, 0.1)
        out = block(
            torch.from_numpy(feats), torch.from_numpy(q_points), torch.from_numpy(s_points), torch.from_numpy(sub)
        )

    def unary(m, x, relu):
        y = naive_group_norm(
            x @ np_(m.mlp.weight).T + np_(m.mlp.bias), m.norm.num_groups, np_(m.norm.norm.weight), np_(m.norm.norm.bias)
        )
        return leaky(y) if relu else y

    x = unary(block.unary1, feats, True)
    c = block.KPConv
    x = naive_kpconv(x, q_points, s_points, sub, np_(c.kernel_points), np_(c.weights), sigma, np_(c.bias))
    x = leaky(naive_group_norm(x, 2, np_(block.norm_conv.norm.weight), np_(block.norm_conv.norm.bias)))
    x = unary(block.unary2, x, False)
    shortcut = unary(block.unary_shortcut, naive_maxpool(feats, sub), False)
    ref = leaky(x + shortcut)
    err = np.abs(out.numpy() - ref).max()
    print(f"strided ResidualBlock vs naive: max abs err {err:.3g}")
    assert err <= 1e-10


def test_nearest_upsample_matches_naive():
    coarse = small_cloud(6, n=20)
    fine = np.concatenate([small_cloud(7, n=50), [[5.0, 5.0, 5.0]]])  # last point: no coarse neighbour
    up = brute_radius_neighbors(fine, coarse, 0.4, 6)
    assert up[-1, 0] == len(coarse)
    feats = np.random.default_rng(8).normal(size=(len(coarse), 7))
    out = nearest_upsample(torch.from_numpy(feats), torch.from_numpy(up)).numpy()
    ref = np.zeros((len(fine), 7))
    for i in range(len(fine)):
        d = np.linalg.norm(coarse - fine[i], axis=1)
        if d.min() <= 0.4:
            ref[i] = feats[np.argmin(d)]
    assert np.array_equal(out, ref)


# ------------------------------------------------------------------------------------------------
# (d) normalisation modes
# ------------------------------------------------------------------------------------------------


def test_group_norm_pair_equals_torch_and_naive():
    torch.manual_seed(2)
    x = torch.randn(37, 12, dtype=torch.float64) * 3 + 1
    norm = GroupNorm(4, 12, mode="pair").double()
    with torch.no_grad():
        norm.norm.weight.uniform_(0.5, 1.5)
        norm.norm.bias.normal_()
    ref_t = torch.nn.GroupNorm(4, 12).double()
    ref_t.load_state_dict(norm.norm.state_dict())
    lengths = torch.tensor([20, 17])
    out = norm(x, lengths)  # 'pair' ignores lengths
    assert torch.allclose(out, ref_t(x.t().unsqueeze(0)).squeeze(0).t(), atol=1e-12)
    ref_n = naive_group_norm(x.numpy(), 4, np_(norm.norm.weight), np_(norm.norm.bias))
    assert np.abs(out.detach().numpy() - ref_n).max() < 1e-10


def test_group_norm_frame_per_cloud_and_export_path():
    torch.manual_seed(3)
    x = torch.randn(50, 8)
    x[30:] = x[30:] * 4 + 2  # second cloud with different statistics
    lengths = torch.tensor([30, 20])
    norm = GroupNorm(2, 8, mode="frame")
    with torch.no_grad():
        norm.norm.weight.uniform_(0.5, 1.5)
        norm.norm.bias.normal_()
    out = norm(x, lengths)
    assert torch.allclose(out[:30], norm(x[:30]), atol=1e-6)  # each cloud as if alone
    assert torch.allclose(out[30:], norm(x[30:]), atol=1e-6)
    pair = GroupNorm(2, 8, mode="pair")
    pair.load_state_dict(norm.state_dict())
    assert (pair(x, lengths) - out).abs().max() > 0.1  # shared statistics differ from per-cloud ones
    # The export path (closed form with a membership mask) agrees with the eager split.
    seg = segment_group_norm(x, lengths, 2, norm.norm.weight, norm.norm.bias)
    err = (seg - out).abs().max().item()
    assert err < 1e-5, err
    one = segment_group_norm(x, torch.tensor([50]), 2, norm.norm.weight, norm.norm.bias)
    assert torch.allclose(one, pair(x), atol=1e-5)
    with pytest.raises(ValueError, match="sum to"):
        norm(x, torch.tensor([30, 10]))


def test_group_norm_bad_config():
    with pytest.raises(ValueError, match="divisor"):
        GroupNorm(32, 48)
    with pytest.raises(ValueError, match="mode"):
        GroupNorm(2, 8, mode="batch")


# ------------------------------------------------------------------------------------------------
# Backbone
# ------------------------------------------------------------------------------------------------

SMALL_VOXEL = 0.06
SMALL_PYRAMID = PyramidConfig(
    num_stages=4, voxel_size=SMALL_VOXEL, init_radius=2.5 * SMALL_VOXEL, neighbor_limits=(38, 36, 36, 38)
)


def _small_backbone(mode: str) -> KPConvFPN:
    torch.manual_seed(0)
    cfg = BackboneConfig(
        num_stages=4,
        init_dim=16,
        group_norm=8,
        init_radius=2.5 * SMALL_VOXEL,
        init_sigma=2.0 * SMALL_VOXEL,
        norm_mode=mode,
    )
    return KPConvFPN(cfg).eval()


def _run(net: KPConvFPN, clouds: list[np.ndarray], config: PyramidConfig):
    pyr = build_pyramid(clouds, config)
    t = pyramid_to_tensors(pyr)
    with torch.no_grad():
        coarse, fine = net(torch.ones(t["points"][0].shape[0], 1), **t)
    return pyr, coarse, fine


def test_frame_mode_is_partner_independent():
    a, b, c = (kitchen_cloud(i, SMALL_VOXEL) for i in (0, 25, 50))
    stacks = {"AB": [a, b], "AC": [a, c], "CA": [c, a], "A": [a]}
    runs = {"frame": ("AB", "AC", "CA", "A"), "pair": ("AB", "AC", "A")}
    results = {}
    for mode, names in runs.items():
        net = _small_backbone(mode)
        for name in names:
            clouds = stacks[name]
            pyr, coarse, fine = _run(net, clouds, SMALL_PYRAMID)
            pos = next(i for i, cl in enumerate(clouds) if cl is a)
            results[mode, name] = (coarse[pyr.cloud_slice(3, pos)], fine[pyr.cloud_slice(1, pos)])

    def diff(x, y):
        return max((x[k] - y[k]).abs().max().item() for k in (0, 1))

    diffs = {
        f"{mode}/{other}": diff(results[mode, "AB"], results[mode, other])
        for mode, names in runs.items()
        for other in names[1:]
    }
    print("cloud A features, max abs diff vs stacked with B:", {k: f"{v:.3g}" for k, v in diffs.items()})
    # float32 rounding only: a lone cloud runs other kernel shapes than a stacked pair (3.8e-6 measured
    # with torch 2.16), five orders of magnitude below the partner leak of shared statistics
    for other in ("AC", "CA", "A"):
        assert diffs[f"frame/{other}"] <= 1e-5
    # GeoTransformer's shared statistics leak the partner into cloud A's features.
    assert diffs["pair/AC"] > 1e-3 and diffs["pair/A"] > 1e-3
    # One cloud: the two modes coincide.
    assert diff(results["frame", "A"], results["pair", "A"]) <= 1e-6


def test_indoor_backbone_real_frame():
    points = kitchen_cloud(0, INDOOR_PYRAMID.voxel_size)
    torch.manual_seed(0)
    net = KPConvFPN(INDOOR_BACKBONE).eval()
    assert (net.coarse_dim, net.fine_dim) == (1024, 256)
    pyr, coarse, fine = _run(net, [points], INDOOR_PYRAMID)
    sizes = [p.shape[0] for p in pyr.points]
    print(f"indoor pyramid sizes {sizes}")
    assert coarse.shape == (sizes[3], 1024) and fine.shape == (sizes[1], 256)
    assert torch.isfinite(coarse).all() and torch.isfinite(fine).all()
    assert coarse.std() > 0.1 and fine.std() > 0.01


def test_outdoor_backbone_synthetic_scan():
    rng = np.random.default_rng(0)
    # Outdoor-scale scene: 80 m x 80 m ground with a little relief, walls and poles.
    ground = np.column_stack([rng.uniform(-40, 40, (1500, 2)), rng.normal(0, 0.05, 1500)])
    wall = np.column_stack([rng.uniform(-30, 30, 800), np.full(800, 12.0), rng.uniform(0, 4, 800)])
    poles = np.concatenate(
        [np.column_stack([np.full(100, x), np.full(100, -8.0), np.linspace(0, 6, 100)]) for x in range(-30, 31, 10)]
    )
    cloud = voxel_subsample(np.concatenate([ground, wall, poles]).astype(np.float32), OUTDOOR_PYRAMID.voxel_size)
    torch.manual_seed(0)
    net = KPConvFPN(OUTDOOR_BACKBONE).eval()  # GeoTransformer's KITTI layout, full width
    assert (net.coarse_dim, net.fine_dim) == (2048, 256)
    assert net.encoder5_3.KPConv.radius == pytest.approx(4.25 * 0.3 * 16)
    assert net.encoder5_1.KPConv.radius == pytest.approx(4.25 * 0.3 * 8)  # strided: finer stage's radius
    pyr, coarse, fine = _run(net, [cloud, cloud[::2]], OUTDOOR_PYRAMID)
    sizes = [p.shape[0] for p in pyr.points]
    print(f"outdoor pyramid sizes {sizes}")
    assert coarse.shape == (sizes[4], 2048) and fine.shape == (sizes[1], 256)
    assert torch.isfinite(coarse).all() and torch.isfinite(fine).all()


def test_state_dict_names_follow_geotransformer():
    net = _small_backbone("pair")
    keys = set(net.state_dict())
    for k in (
        "encoder1_1.KPConv.weights",
        "encoder1_1.KPConv.kernel_points",
        "encoder1_1.norm.norm.weight",
        "encoder1_2.unary1.mlp.weight",
        "encoder2_2.unary_shortcut.mlp.weight",
        "encoder4_3.norm_conv.norm.weight",
        "decoder3.mlp.weight",
        "decoder3.norm.norm.weight",
        "decoder2.mlp.weight",
    ):
        assert k in keys, k
    assert not any(k.startswith("decoder4") for k in keys)


def test_backbone_config_validation():
    with pytest.raises(ValueError, match="group_norm=32 does not divide"):
        BackboneConfig(init_dim=16, group_norm=32)
    BackboneConfig(init_dim=16, group_norm=8)
    BackboneConfig(init_dim=32, group_norm=16)
    with pytest.raises(ValueError, match="norm_mode"):
        BackboneConfig(norm_mode="batch")
    with pytest.raises(ValueError, match="num_stages"):
        BackboneConfig(num_stages=2)
    with pytest.raises(ValueError, match="init_radius"):
        BackboneConfig(init_radius=0.0)
    assert BackboneConfig.from_dict(INDOOR_BACKBONE.to_dict()) == INDOOR_BACKBONE
    with pytest.raises(ValueError, match="unknown keys"):
        BackboneConfig.from_dict({"num_stages": 4, "voxel": 1})


def test_backbone_rejects_mismatched_pyramid():
    net = _small_backbone("pair")
    pyr = build_pyramid(
        [small_cloud(9, 300).astype(np.float32) * 3],
        PyramidConfig(5, SMALL_VOXEL, 2.5 * SMALL_VOXEL, (20, 20, 20, 20, 20)),
    )
    t = pyramid_to_tensors(pyr)
    with pytest.raises(ValueError, match="expected 4 'points'"):
        net(torch.ones(t["points"][0].shape[0], 1), **t)
