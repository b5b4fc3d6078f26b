"""Tests of the visual-geometric transformer (model/transformer.py).

References are independent of the implementation: explicit block-diagonal rotation matrices built
with torch.block_diag, naive numpy loops for distances / k-NN triplet angles, scipy rotations for
rigid invariance, and hand-written per-pair score loops.
"""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch
from scipy.spatial.transform import Rotation

from dinoreg_edge.model.transformer import (
    CloudPositions,
    GeometricStructureEmbedding,
    MixedPositionalEmbedding,
    MixedSelfAttention,
    SinusoidalEmbedding,
    TransformerInputError,
    VisualGeometricTransformer,
    apply_rotary,
    rotary_cos_sin,
    self_attention_scores,
)

torch.set_num_threads(2)


def _rot_matrix(angles: torch.Tensor) -> torch.Tensor:
    """Eq. rope: block-diagonal of 2x2 [[cos, -sin], [sin, cos]] for angles (m,) -> (2m, 2m) float64."""
    blocks = [
        torch.tensor([[math.cos(a), -math.sin(a)], [math.sin(a), math.cos(a)]], dtype=torch.float64)
        for a in angles.double().tolist()
    ]
    return torch.block_diag(*blocks)


def _cloud(n: int, seed: int, scale: float = 2.0) -> torch.Tensor:
    g = torch.Generator().manual_seed(seed)
    return torch.rand(n, 3, generator=g) * scale


def _inputs(n: int, m: int, cin: int, seed: int):
    g = torch.Generator().manual_seed(seed)
    return dict(
        ref_points=torch.rand(n, 3, generator=g) * 2.0,
        src_points=torch.rand(m, 3, generator=g) * 2.0,
        ref_feats=torch.randn(n, cin, generator=g),
        src_feats=torch.randn(m, cin, generator=g),
        ref_uv=torch.rand(n, 2, generator=g),
        src_uv=torch.rand(m, 2, generator=g),
    )


# ---------------------------------------------------------------------------------------------
# Sinusoid and rotary primitives
# ---------------------------------------------------------------------------------------------


def test_sinusoidal_embedding_matches_closed_form():
    d = 16
    x = torch.tensor([0.0, 0.3, 1.7, 12.5])
    emb = SinusoidalEmbedding(d)(x).numpy()
    div = np.exp(np.arange(0, d, 2) * (-np.log(10000.0) / d))
    ref = np.zeros((4, d))
    ref[:, 0::2] = np.sin(x.numpy()[:, None] * div)
    ref[:, 1::2] = np.cos(x.numpy()[:, None] * div)
    assert np.abs(emb - ref).max() < 1e-5
    with pytest.raises(TransformerInputError):
        SinusoidalEmbedding(7)


def test_apply_rotary_equals_block_diagonal_matrices():
    g = torch.Generator().manual_seed(0)
    x = torch.randn(6, 16, generator=g, dtype=torch.float64)
    angles = torch.randn(6, 8, generator=g, dtype=torch.float64) * 3.0
    cos, sin = rotary_cos_sin(angles)
    got = apply_rotary(x, cos, sin)
    ref = torch.stack([_rot_matrix(angles[i]) @ x[i] for i in range(6)])
    err = (got - ref).abs().max().item()
    print(f"apply_rotary vs block-diag R(p): max abs diff {err:.2e}")
    assert err < 1e-12
    # Rotating the full D-vector with D/2 angles == rotating each head's slice with its own angles.
    heads = [
        apply_rotary(x[:, h * 4 : (h + 1) * 4], cos[:, h * 2 : (h + 1) * 2], sin[:, h * 2 : (h + 1) * 2])
        for h in range(4)
    ]
    assert torch.allclose(torch.cat(heads, dim=1), got, atol=1e-12)
    with pytest.raises(TransformerInputError):
        apply_rotary(x, cos[:, :3], sin[:, :3])


def _random_score_inputs(seed: int, h: int = 4, n: int = 7, hd: int = 16):
    g = torch.Generator().manual_seed(seed)
    q = torch.randn(h, n, hd, generator=g, dtype=torch.float64)
    k = torch.randn(h, n, hd, generator=g, dtype=torch.float64)
    r = torch.randn(h, n, n, hd, generator=g, dtype=torch.float64)
    p = torch.randn(h, n, hd // 2, generator=g, dtype=torch.float64) * 3.0
    pp = torch.randn(h, n, hd // 2, generator=g, dtype=torch.float64) * 3.0
    return g, q, k, r, p, pp


def _scores(q, k, r, p, pp):
    return self_attention_scores(q, k, r, *rotary_cos_sin(p), *rotary_cos_sin(pp))


def test_self_attention_scores_match_explicit_matrices():
    _, q, k, r, p, pp = _random_score_inputs(1, h=2, n=4, hd=8)
    got = _scores(q, k, r, p, pp)
    ref = torch.zeros(2, 4, 4, dtype=torch.float64)
    for h in range(2):
        for i in range(4):
            for j in range(4):
                qk = (_rot_matrix(p[h, i]) @ q[h, i]) @ (_rot_matrix(p[h, j]) @ k[h, j])
                qr = (_rot_matrix(pp[h, i]) @ q[h, i]) @ (_rot_matrix(pp[h, j]) @ r[h, i, j])
                ref[h, i, j] = (qk + qr) / math.sqrt(8)
    assert (got - ref).abs().max().item() < 1e-12
    # Without tables it is GeoTransformer's (q.k + q.r) / sqrt(hd).
    plain = self_attention_scores(q, k, r)
    geo = (torch.einsum("hnc,hmc->hnm", q, k) + torch.einsum("hnc,hnmc->hnm", q, r)) / math.sqrt(8)
    assert (plain - geo).abs().max().item() < 1e-12


def test_rotary_scores_depend_only_on_relative_angles():
    g, q, k, r, p, pp = _random_score_inputs(2)
    base = _scores(q, k, r, p, pp)
    c = torch.randn(4, 1, 8, generator=g, dtype=torch.float64) * 5.0  # same shift for every position
    c2 = torch.randn(4, 1, 8, generator=g, dtype=torch.float64) * 5.0
    shifted = _scores(q, k, r, p + c, pp + c2)
    diff_common = (shifted - base).abs().max().item()
    noise = torch.randn(p.shape, generator=g, dtype=torch.float64) * 0.5  # differs per position
    diff_p = (_scores(q, k, r, p + noise, pp) - base).abs().max().item()
    diff_pp = (_scores(q, k, r, p, pp + noise) - base).abs().max().item()
    print(f"common shift: {diff_common:.2e}; non-common on p: {diff_p:.3f}, on p': {diff_pp:.3f}")
    assert diff_common <= 1e-5
    assert diff_p > 1e-2 and diff_pp > 1e-2
    # float32 as the model runs it
    f = lambda t: t.float()  # noqa: E731
    d32 = (_scores(f(q), f(k), f(r), f(p + c), f(pp + c2)) - _scores(f(q), f(k), f(r), f(p), f(pp))).abs().max().item()
    print(f"common shift float32: {d32:.2e}")
    assert d32 <= 1e-5 * max(1.0, base.abs().max().item())


# ---------------------------------------------------------------------------------------------
# Geometric structure embedding
# ---------------------------------------------------------------------------------------------


def _naive_indices(pts: np.ndarray, k: int, sigma_d: float, sigma_a: float):
    n = len(pts)
    d = np.zeros((n, n))
    a = np.zeros((n, n, k))
    for i in range(n):
        dist_i = np.array([np.linalg.norm(pts[j] - pts[i]) for j in range(n)])
        order = [j for j in np.argsort(dist_i, kind="stable") if j != i][:k]
        for j in range(n):
            d[i, j] = dist_i[j] / sigma_d
            for t, nb in enumerate(order):
                u = pts[nb] - pts[i]
                w = pts[j] - pts[i]
                ang = math.atan2(np.linalg.norm(np.cross(u, w)), float(np.dot(u, w)))
                a[i, j, t] = math.degrees(ang) / sigma_a
    return d, a


def _naive_r(emb: GeometricStructureEmbedding, d: np.ndarray, a: np.ndarray) -> np.ndarray:
    dim = emb.hidden_dim
    div = np.exp(np.arange(0, dim, 2) * (-np.log(10000.0) / dim))

    def sinus(x):
        out = np.zeros(x.shape + (dim,))
        out[..., 0::2] = np.sin(x[..., None] * div)
        out[..., 1::2] = np.cos(x[..., None] * div)
        return out

    wd, bd = emb.proj_d.weight.detach().double().numpy(), emb.proj_d.bias.detach().double().numpy()
    wa, ba = emb.proj_a.weight.detach().double().numpy(), emb.proj_a.bias.detach().double().numpy()
    r = sinus(d) @ wd.T + bd
    if a.shape[-1]:
        r = r + (sinus(a) @ wa.T + ba).max(axis=2)
    return r


def test_geometric_indices_and_embedding_match_naive_loops():
    torch.manual_seed(0)
    emb = GeometricStructureEmbedding(32, sigma_d=0.2, sigma_a=15.0, angle_k=3)
    pts = _cloud(12, seed=3)
    d_idx, a_idx = emb.geometric_indices(pts)
    d_ref, a_ref = _naive_indices(pts.double().numpy(), 3, 0.2, 15.0)
    err_d = np.abs(d_idx.numpy() - d_ref).max()
    err_a = np.abs(a_idx.numpy() - a_ref).max()
    with torch.no_grad():
        r = emb.structure_embedding(pts).double().numpy()
    err_r = np.abs(r - _naive_r(emb, d_ref, a_ref)).max()
    print(f"naive loop: d_idx {err_d:.2e}, a_idx {err_a:.2e} (deg/sigma_a), r_ij {err_r:.2e}")
    assert err_d < 1e-5 and err_a < 1e-4 and err_r < 1e-4
    # r_hat is the shared projection W^R LeakyReLU(r)
    with torch.no_grad():
        r_hat = emb(pts)
        ref_hat = emb.proj_r(torch.nn.functional.leaky_relu(emb.structure_embedding(pts), 0.1))
    assert torch.allclose(r_hat, ref_hat, atol=1e-6)


def test_geometric_embedding_invariant_to_rigid_transform():
    torch.manual_seed(0)
    emb = GeometricStructureEmbedding(64, sigma_d=0.2, sigma_a=15.0, angle_k=3)
    pts = _cloud(80, seed=4)
    rot = torch.from_numpy(Rotation.random(random_state=7).as_matrix()).float()
    moved = pts @ rot.T + torch.tensor([1.5, -2.0, 0.7])
    with torch.no_grad():
        r0, r1 = emb.structure_embedding(pts), emb.structure_embedding(moved)
        h0, h1 = emb(pts), emb(moved)
    err, err_hat = (r0 - r1).abs().max().item(), (h0 - h1).abs().max().item()
    print(f"rigid transform: r_ij max abs diff {err:.2e}, r_hat {err_hat:.2e} (|r| max {r0.abs().max():.2f})")
    assert err <= 1e-4 and err_hat <= 1e-4
    # It is not trivially constant: a non-rigid change (scaling) moves it.
    with torch.no_grad():
        assert (emb.structure_embedding(pts * 1.3) - r0).abs().max().item() > 1e-2


@pytest.mark.parametrize("n", [1, 2, 3, 4])
def test_geometric_embedding_small_clouds(n):
    emb = GeometricStructureEmbedding(16, sigma_d=0.2, sigma_a=15.0, angle_k=3)
    pts = _cloud(n, seed=5)
    d_idx, a_idx = emb.geometric_indices(pts)
    assert a_idx.shape == (n, n, min(3, n - 1))
    with torch.no_grad():
        r = emb.structure_embedding(pts)
    assert r.shape == (n, n, 16) and torch.isfinite(r).all()
    if n > 1:
        d_ref, a_ref = _naive_indices(pts.double().numpy(), min(3, n - 1), 0.2, 15.0)
        assert np.abs(a_idx.numpy() - a_ref).max() < 1e-4


def test_geometric_embedding_rejects_bad_clouds():
    emb = GeometricStructureEmbedding(16, sigma_d=0.2, sigma_a=15.0, angle_k=3)
    with pytest.raises(TransformerInputError, match="at least 1 point"):
        emb(torch.zeros(0, 3))
    with pytest.raises(TransformerInputError, match="3 columns"):
        emb(torch.zeros(5, 2))
    with pytest.raises(TransformerInputError, match="NaN"):
        emb(torch.full((5, 3), float("nan")))


# ---------------------------------------------------------------------------------------------
# Layers and the whole transformer
# ---------------------------------------------------------------------------------------------


def test_rotated_projection_equals_rotating_the_projected_embedding():
    """The key rotation folded into W^R (and the bias kept apart) is the same embedding as
    R(p'_j) applied to r_hat_ij, the paper's definition, per pair and head."""
    torch.manual_seed(2)
    d, h, n = 16, 2, 9
    model = VisualGeometricTransformer(d, hidden_dim=d, output_dim=d, num_heads=h, blocks=("self",), mlp_hidden=8)
    pts, uv = _cloud(n, seed=4), torch.rand(n, 2)
    with torch.no_grad():
        _, pp = model.positional(uv)
        geo, bias = model.embedding.rotated_projection(pts, torch.cos(pp), torch.sin(pp), h)
        r_hat = model.embedding(pts).double()
    assert geo.shape == (h, n, n, d // h) and bias.shape == (h, n, d // h)
    hd = d // h
    for hh in range(h):
        c, a = slice(hh * hd, (hh + 1) * hd), slice(hh * hd // 2, (hh + 1) * hd // 2)
        for i in range(n):
            for j in range(n):
                want = _rot_matrix(pp[j, a].double()) @ r_hat[i, j, c]
                assert torch.allclose((geo[hh, i, j] + bias[hh, j]).double(), want, atol=1e-5)


def test_self_attention_layer_matches_naive_per_pair_computation():
    torch.manual_seed(0)
    d, h, n = 16, 2, 6
    model = VisualGeometricTransformer(d, hidden_dim=d, output_dim=d, num_heads=h, blocks=("self",), mlp_hidden=8)
    layer = model.layers[0]
    pts, uv = _cloud(n, seed=6), torch.rand(n, 2)
    x = torch.randn(n, d)
    with torch.no_grad():
        got = layer(x, model.encode_positions(pts, uv)).double()
        r_hat = model.embedding(pts).double()  # (N, N, D)
        p, pp = (t.double() for t in model.positional(uv))  # (N, D/2)
        W = lambda lin: (lin.weight.double(), lin.bias.double())  # noqa: E731
        (wq, bq), (wk, bk), (wv, bv) = W(layer.proj_q), W(layer.proj_k), W(layer.proj_v)
        xd = x.double()
        q, k, v = xd @ wq.T + bq, xd @ wk.T + bk, xd @ wv.T + bv
        hd = d // h
        out = torch.zeros(n, d, dtype=torch.float64)
        for hh in range(h):
            c, a = slice(hh * hd, (hh + 1) * hd), slice(hh * hd // 2, (hh + 1) * hd // 2)
            e = torch.zeros(n, n, dtype=torch.float64)
            for i in range(n):
                for j in range(n):
                    qk = (_rot_matrix(p[i, a]) @ q[i, c]) @ (_rot_matrix(p[j, a]) @ k[j, c])
                    qr = (_rot_matrix(pp[i, a]) @ q[i, c]) @ (_rot_matrix(pp[j, a]) @ r_hat[i, j, c])
                    e[i, j] = (qk + qr) / math.sqrt(hd)
            out[:, c] = torch.softmax(e, dim=1) @ v[:, c]
        lin, ln1 = W(layer.linear), layer.norm
        y = torch.nn.functional.layer_norm(xd + out @ lin[0].T + lin[1], (d,), ln1.weight.double(), ln1.bias.double())
        ff = layer.output
        z = torch.relu(y @ ff.expand.weight.double().T + ff.expand.bias.double())
        z = z @ ff.squeeze.weight.double().T + ff.squeeze.bias.double()
        ref = torch.nn.functional.layer_norm(y + z, (d,), ff.norm.weight.double(), ff.norm.bias.double())
    err = (got - ref).abs().max().item()
    print(f"MixedSelfAttention vs naive per-pair loop: {err:.2e}")
    assert err < 1e-5


def test_mixed_with_zero_angles_equals_geometric():
    torch.manual_seed(0)
    mixed = VisualGeometricTransformer(32, hidden_dim=32, output_dim=24, num_heads=4, pe="mixed")
    for mlp in (mixed.positional.mlp_p, mixed.positional.mlp_pp):
        torch.nn.init.zeros_(mlp[-1].weight)
        torch.nn.init.zeros_(mlp[-1].bias)
    geo = VisualGeometricTransformer(32, hidden_dim=32, output_dim=24, num_heads=4, pe="geometric")
    missing = geo.load_state_dict(mixed.state_dict(), strict=False)
    assert not missing.missing_keys
    x = _inputs(20, 15, 32, seed=8)
    with torch.no_grad():
        a = mixed(**x)
        b = geo(**{k: v for k, v in x.items() if not k.endswith("uv")})
    assert max((a[0] - b[0]).abs().max().item(), (a[1] - b[1]).abs().max().item()) < 1e-5
    # ...and non-zero angles do change the result (so the rotary path is live).
    torch.nn.init.normal_(mixed.positional.mlp_p[-1].weight)
    with torch.no_grad():
        assert (mixed(**x)[0] - a[0]).abs().max().item() > 1e-3


def test_cross_block_updates_src_from_updated_ref():
    torch.manual_seed(0)
    model = VisualGeometricTransformer(16, hidden_dim=16, output_dim=16, num_heads=2, blocks=("cross",), pe="none")
    x = _inputs(9, 7, 16, seed=9)
    with torch.no_grad():
        ref_out, src_out = model(**x)
        cross = model.layers[0]
        ref = model.in_proj(x["ref_feats"])
        src = model.in_proj(x["src_feats"])
        ref1 = cross(ref, src)
        src1 = cross(src, ref1)
        src_parallel = cross(src, ref)
    assert torch.allclose(ref_out, model.out_proj(ref1), atol=1e-6)
    assert torch.allclose(src_out, model.out_proj(src1), atol=1e-6)
    assert not torch.allclose(src_out, model.out_proj(src_parallel), atol=1e-4)


# The standard preset (hidden 256) for DINOReg's own mode; the fallback modes at a smaller width so the
# file stays fast on 2 cores (the O(N^2 k D^2) angle embedding dominates the run time).
@pytest.mark.parametrize(
    "pe, overrides",
    [
        ("mixed", {}),
        ("geometric", {"hidden_dim": 64, "output_dim": 48}),
        ("none", {"hidden_dim": 64, "output_dim": 48}),
    ],
)
def test_transformer_runs_with_finite_gradients(pe, overrides):
    torch.manual_seed(0)
    model = VisualGeometricTransformer.from_preset("standard", input_dim=64, pe=pe, **overrides)
    x = _inputs(300, 250, 64, seed=10)
    ref_out, src_out = model(**x)
    dout = overrides.get("output_dim", 256)
    assert ref_out.shape == (300, dout) and src_out.shape == (250, dout)
    (ref_out.square().mean() + src_out.square().mean()).backward()
    grads = {n: p.grad for n, p in model.named_parameters()}
    assert all(g is not None and torch.isfinite(g).all() for g in grads.values()), [
        n for n, g in grads.items() if g is None
    ]
    if pe == "mixed":
        assert grads["positional.mlp_pp.2.weight"].abs().sum() > 0
        assert grads["positional.mlp_p.2.weight"].abs().sum() > 0
    if pe != "none":
        assert grads["embedding.proj_r.weight"].abs().sum() > 0
        assert grads["embedding.proj_a.weight"].abs().sum() > 0
    print(
        f"pe={pe}: ref {tuple(ref_out.shape)} src {tuple(src_out.shape)}, "
        f"grad norm {torch.sqrt(sum((g.double() ** 2).sum() for g in grads.values())).item():.3g}"
    )


def test_ref_output_is_permutation_equivariant():
    torch.manual_seed(0)
    model = VisualGeometricTransformer.from_preset("standard", input_dim=64).eval()
    x = _inputs(120, 100, 64, seed=11)
    perm = torch.randperm(120, generator=torch.Generator().manual_seed(12))
    xp = dict(x, ref_points=x["ref_points"][perm], ref_feats=x["ref_feats"][perm], ref_uv=x["ref_uv"][perm])
    with torch.no_grad():
        r0, s0 = model(**x)
        r1, s1 = model(**xp)
    err_r, err_s = (r1 - r0[perm]).abs().max().item(), (s1 - s0).abs().max().item()
    print(f"permutation: ref max abs diff {err_r:.2e}, src {err_s:.2e} (|out| max {r0.abs().max():.2f})")
    assert err_r < 1e-4 and err_s < 1e-4


def test_encode_positions_cache_matches_forward_and_checks_inputs():
    torch.manual_seed(0)
    model = VisualGeometricTransformer(32, hidden_dim=32, output_dim=32, num_heads=4)
    x = _inputs(25, 20, 32, seed=13)
    with torch.no_grad():
        direct = model(**x)
        rp = model.encode_positions(x["ref_points"], x["ref_uv"])
        sp = model.encode_positions(x["src_points"], x["src_uv"])
        cached = model.forward_encoded(x["ref_feats"], x["src_feats"], rp, sp)
    assert isinstance(rp, CloudPositions) and rp.geo.shape == (4, 25, 25, 8) and rp.cos_p.shape == (4, 25, 4)
    assert torch.equal(direct[0], cached[0]) and torch.equal(direct[1], cached[1])

    with pytest.raises(TransformerInputError, match="needs uv"):
        model.encode_positions(x["ref_points"])
    with pytest.raises(TransformerInputError, match="normalised"):
        model.encode_positions(x["ref_points"], x["ref_uv"] * 640)
    with pytest.raises(TransformerInputError, match="rows"):
        model.encode_positions(x["ref_points"], x["src_uv"])
    with pytest.raises(TransformerInputError, match="32 columns"):
        model.forward_encoded(x["ref_feats"][:, :5], x["src_feats"], rp, sp)
    with pytest.raises(TransformerInputError, match="dtype"):
        model.forward_encoded(x["ref_feats"].double(), x["src_feats"], rp, sp)
    with torch.no_grad():  # float64 coordinates (numpy's default) are accepted and cast
        rp64 = model.encode_positions(x["ref_points"].double(), x["ref_uv"].double())
    assert torch.allclose(rp64.geo, rp.geo, atol=1e-6)
    geo_model = VisualGeometricTransformer(32, hidden_dim=32, output_dim=32, num_heads=4, pe="geometric")
    with pytest.raises(TransformerInputError, match="pe="):
        geo_model.forward_encoded(x["ref_feats"], x["src_feats"], rp, sp)
    with pytest.raises(TransformerInputError):
        VisualGeometricTransformer(32, hidden_dim=30, num_heads=4)
    with pytest.raises(TransformerInputError):
        VisualGeometricTransformer(32, blocks=("self", "decoder"))
    with pytest.raises(TransformerInputError):
        MixedSelfAttention(32, 4, pe="rope")
    with pytest.raises(TransformerInputError, match="even"):
        MixedPositionalEmbedding(12, 4)  # head_dim 3: rotary pairs impossible
    MixedPositionalEmbedding(24, 4)  # head_dim 6 is fine: the check is not over-strict


def test_key_masks_ignore_padding():
    torch.manual_seed(0)
    model = VisualGeometricTransformer(32, hidden_dim=32, output_dim=32, num_heads=4)
    x = _inputs(30, 25, 32, seed=14)
    pad = 5
    g = torch.Generator().manual_seed(15)
    # Padding points far away: never a k-NN reference of a real point, so real rows must not change.
    xp = dict(
        x,
        ref_points=torch.cat([x["ref_points"], 100.0 + torch.rand(pad, 3, generator=g)]),
        ref_feats=torch.cat([x["ref_feats"], torch.randn(pad, 32, generator=g) * 10]),
        ref_uv=torch.cat([x["ref_uv"], torch.full((pad, 2), 0.5)]),
    )
    mask = torch.zeros(30 + pad, dtype=torch.bool)
    mask[30:] = True
    with torch.no_grad():
        r0, s0 = model(**x)
        r1, s1 = model(**xp, ref_masks=mask)
        r2, s2 = model(**xp)
    err = max((r1[:30] - r0).abs().max().item(), (s1 - s0).abs().max().item())
    print(f"masked padding: max abs diff {err:.2e}")
    assert err < 1e-5
    assert (s2 - s0).abs().max().item() > 1e-3  # unmasked padding does leak in
    with pytest.raises(TransformerInputError, match="every point"):
        model(**xp, ref_masks=torch.ones(30 + pad, dtype=torch.bool))
