"""Learnable Sinkhorn, ground-truth patch targets and the DINOReg / GeoTransformer losses.

Every check compares against something independent: closed-form marginals, a plain (non-log)
Sinkhorn scaling in numpy, naive Python loops for the patch overlaps and the circle loss, and
hand-computed label sets for the point-matching loss.
"""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from dinoreg_edge.model.losses import (
    DINORegLoss,
    LossInputError,
    OverlapAwareCircleLoss,
    PointMatchingLoss,
    point_matching_labels,
)
from dinoreg_edge.model.sinkhorn import LearnableLogOptimalTransport, SinkhornInputError
from dinoreg_edge.model.targets import (
    TargetInputError,
    get_node_correspondences,
    sample_node_correspondences,
)


@pytest.fixture(autouse=True, scope="module")
def _single_thread():
    """These tensors are tiny: one intra-op thread avoids thread-pool overhead on a busy 2-core box."""
    previous = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(previous)


# --------------------------------------------------------------------------------------------
# helpers


def _random_rotation(rng: np.random.Generator) -> np.ndarray:
    q, r = np.linalg.qr(rng.normal(size=(3, 3)))
    q = q * np.sign(np.diag(r))
    if np.linalg.det(q) < 0:
        q[:, 0] = -q[:, 0]
    return q


def _random_transform(rng: np.random.Generator) -> np.ndarray:
    t = np.eye(4)
    t[:3, :3] = _random_rotation(rng)
    t[:3, 3] = rng.uniform(-1.0, 1.0, size=3)
    return t


def _sinkhorn_case(seed: int = 0, b: int = 3, k: int = 12, l: int = 15, scale: float = 1.5):
    gen = torch.Generator().manual_seed(seed)
    scores = torch.randn(b, k, l, generator=gen) * scale
    row_masks = torch.ones(b, k, dtype=torch.bool)
    col_masks = torch.ones(b, l, dtype=torch.bool)
    row_masks[0, 8:] = False  # padded tail
    row_masks[2, [1, 4]] = False  # holes
    col_masks[1, 10:] = False
    col_masks[2, [0, 7, 14]] = False
    return scores, row_masks, col_masks


def _expected_marginals(row_masks: torch.Tensor, col_masks: torch.Tensor):
    """GeoTransformer's mu / nu (probability space, before the -norm shift), in float64."""
    rm = row_masks.numpy()
    cm = col_masks.numpy()
    nr = rm.sum(1).astype(np.float64)
    nc = cm.sum(1).astype(np.float64)
    total = nr + nc
    mu = np.concatenate([rm / total[:, None], (nc / total)[:, None]], axis=1)
    nu = np.concatenate([cm / total[:, None], (nr / total)[:, None]], axis=1)
    return mu, nu, total


def _numpy_sinkhorn(scores, row_masks, col_masks, alpha, num_iterations):
    """Plain (non-log) Sinkhorn scaling on the dustbin-padded kernel, float64. Returns P (B, K+1, L+1)."""
    scores = np.asarray(scores, dtype=np.float64)
    b, k, l = scores.shape
    mu, nu, _ = _expected_marginals(row_masks, col_masks)
    rm = np.concatenate([row_masks.numpy(), np.ones((b, 1), bool)], axis=1)
    cm = np.concatenate([col_masks.numpy(), np.ones((b, 1), bool)], axis=1)
    plans = np.zeros((b, k + 1, l + 1))
    for i in range(b):
        padded = np.full((k + 1, l + 1), float(alpha))
        padded[:k, :l] = scores[i]
        kernel = np.exp(padded) * (rm[i][:, None] & cm[i][None, :])
        a = np.ones(k + 1)
        c = np.ones(l + 1)
        for _ in range(num_iterations):
            kc = kernel @ c
            a = np.divide(mu[i], kc, out=np.zeros_like(kc), where=kc > 0)
            ka = kernel.T @ a
            c = np.divide(nu[i], ka, out=np.zeros_like(ka), where=ka > 0)
        plans[i] = a[:, None] * kernel * c[None, :]
    return plans


# --------------------------------------------------------------------------------------------
# (a) Sinkhorn


def test_sinkhorn_marginals_match_geotransformer_definition():
    scores, row_masks, col_masks = _sinkhorn_case()
    ot = LearnableLogOptimalTransport(num_iterations=100)
    out = ot(scores, row_masks, col_masks).detach()
    assert out.shape == (3, 13, 16)
    assert torch.isfinite(out).all()

    mu, nu, total = _expected_marginals(row_masks, col_masks)
    # exp(output + norm) = exp(output) / (n_r + n_c) has row/col sums exp(log_mu) / exp(log_nu).
    plan = np.exp(out.double().numpy()) / total[:, None, None]
    row_err = np.abs(plan.sum(2) - mu).max()
    col_err = np.abs(plan.sum(1) - nu).max()
    assert row_err <= 1e-4, row_err
    assert col_err <= 1e-4, col_err

    # The same statement in exp(output) units: valid rows/cols carry 1, dustbins n_c / n_r.
    probs = np.exp(out.double().numpy())
    nr = row_masks.sum(1).double().numpy()
    nc = col_masks.sum(1).double().numpy()
    for i in range(3):
        rows = probs[i].sum(1)
        cols = probs[i].sum(0)
        rm = row_masks[i].numpy()
        cm = col_masks[i].numpy()
        assert np.abs(rows[:-1][rm] - 1.0).max() <= 1e-4
        assert np.abs(cols[:-1][cm] - 1.0).max() <= 1e-4
        assert abs(rows[-1] - nc[i]) <= 1e-4 * nc[i]
        assert abs(cols[-1] - nr[i]) <= 1e-4 * nr[i]
        # Invalid rows/columns carry no mass at all.
        assert np.abs(probs[i][:-1][~rm]).max(initial=0.0) == 0.0
        assert np.abs(probs[i][:, :-1][:, ~cm]).max(initial=0.0) == 0.0


def test_sinkhorn_matches_plain_numpy_scaling():
    scores, row_masks, col_masks = _sinkhorn_case(seed=1)
    ot = LearnableLogOptimalTransport(num_iterations=100)
    with torch.no_grad():
        ot.alpha.fill_(0.7)
    _, _, total = _expected_marginals(row_masks, col_masks)
    reference = _numpy_sinkhorn(scores.numpy(), row_masks, col_masks, 0.7, 100)

    out32 = ot(scores, row_masks, col_masks).detach().double().numpy()
    err32 = np.abs(np.exp(out32) / total[:, None, None] - reference).max()
    assert err32 <= 1e-4, err32

    ot64 = LearnableLogOptimalTransport(num_iterations=100).double()
    with torch.no_grad():
        ot64.alpha.fill_(0.7)
    out64 = ot64(scores.double(), row_masks, col_masks).detach().numpy()
    err64 = np.abs(np.exp(out64) / total[:, None, None] - reference).max()
    assert err64 <= 1e-10, err64


@pytest.mark.parametrize("scale", [1.5, 15.0, 75.0])
def test_sinkhorn_scaling_form_matches_log_domain_and_numpy(scale):
    # the exported bundle runs forward_scaling; it must give the log-domain iterates, also for score
    # ranges (75: about +-250) where an unstabilised exp-domain Sinkhorn overflows float32
    scores, row_masks, col_masks = _sinkhorn_case(seed=6, scale=scale)
    ot = LearnableLogOptimalTransport(num_iterations=100)
    with torch.no_grad():
        ot.alpha.fill_(0.9)
        log_domain = ot(scores, row_masks, col_masks).double().numpy()
        scaling = ot.forward_scaling(scores, row_masks, col_masks).double().numpy()
    assert np.isfinite(scaling).all()
    valid = log_domain > -1e6
    assert np.array_equal(valid, scaling > -1e6)  # the same cells masked
    assert (scaling[~valid] < -1e11).all()
    prob_err = np.abs(np.exp(scaling[valid]) - np.exp(log_domain[valid])).max()
    assert prob_err <= 1e-4, prob_err
    if scale <= 15.0:  # the float64 numpy reference itself underflows beyond this
        _, _, total = _expected_marginals(row_masks, col_masks)
        reference = _numpy_sinkhorn(scores.numpy(), row_masks, col_masks, 0.9, 100)
        err = np.abs(np.exp(scaling) / total[:, None, None] - reference).max()
        assert err <= 1e-4, err


def test_sinkhorn_scaling_form_exports_and_matches_in_onnx_runtime(tmp_path):
    ort = pytest.importorskip("onnxruntime")

    class Scaling(torch.nn.Module):
        def __init__(self, ot):
            super().__init__()
            self.ot = ot

        def forward(self, scores, row_masks, col_masks):
            return self.ot.forward_scaling(scores, row_masks, col_masks)

    ot = LearnableLogOptimalTransport(num_iterations=100).eval()
    with torch.no_grad():
        ot.alpha.fill_(1.3)
    scores, row_masks, col_masks = _sinkhorn_case(seed=7)
    path = tmp_path / "scaling.onnx"
    torch.onnx.export(
        Scaling(ot),
        (scores, row_masks, col_masks),
        str(path),
        dynamo=False,
        opset_version=17,
        input_names=["scores", "row_masks", "col_masks"],
        output_names=["log_probs"],
        dynamic_axes={"scores": {0: "B", 1: "K", 2: "L"}, "row_masks": {0: "B", 1: "K"}, "col_masks": {0: "B", 1: "L"}},
    )
    session = ort.InferenceSession(str(path), providers=["CPUExecutionProvider"])
    s2, rm2, cm2 = _sinkhorn_case(seed=8, b=4, k=9, l=20, scale=3.0)
    got = session.run(None, {"scores": s2.numpy(), "row_masks": rm2.numpy(), "col_masks": cm2.numpy()})[0]
    with torch.no_grad():
        want = ot(s2, rm2, cm2).numpy()  # the log-domain form
    valid = want > -1e6
    assert got.shape == (4, 10, 21)
    assert np.abs(got - want)[valid].max() <= 1e-4


def test_sinkhorn_finite_with_masks_and_grad_reaches_alpha():
    scores, row_masks, col_masks = _sinkhorn_case(seed=2)
    scores.requires_grad_(True)
    ot = LearnableLogOptimalTransport(num_iterations=100)
    out = ot(scores, row_masks, col_masks)
    assert torch.isfinite(out).all()
    # A loss on valid entries only, as the fine NLL does.
    valid = torch.zeros_like(out, dtype=torch.bool)
    valid[:, :-1, :-1] = row_masks.unsqueeze(2) & col_masks.unsqueeze(1)
    loss = -out[valid].mean() - out[:, :-1, -1][row_masks].mean()
    loss.backward()
    assert ot.alpha.grad is not None and torch.isfinite(ot.alpha.grad) and ot.alpha.grad.abs() > 0
    assert torch.isfinite(scores.grad).all()


def test_sinkhorn_default_masks_and_bad_input():
    scores, _, _ = _sinkhorn_case(seed=3)
    ot = LearnableLogOptimalTransport(num_iterations=20)
    full = ot(scores, torch.ones(3, 12, dtype=torch.bool), torch.ones(3, 15, dtype=torch.bool))
    assert torch.equal(ot(scores), full)
    with pytest.raises(SinkhornInputError, match="row_masks"):
        ot(scores, torch.ones(3, 11, dtype=torch.bool), torch.ones(3, 15, dtype=torch.bool))
    with pytest.raises(SinkhornInputError, match="bool"):
        ot(scores, torch.ones(3, 12), torch.ones(3, 15))
    with pytest.raises(SinkhornInputError, match=r"\(B, K, L\)"):
        ot(scores[0])
    with pytest.raises(ValueError):
        LearnableLogOptimalTransport(num_iterations=0)


def test_sinkhorn_onnx_export_dynamic_shapes_and_ort_parity(tmp_path):
    onnx = pytest.importorskip("onnx")
    ort = pytest.importorskip("onnxruntime")
    ot = LearnableLogOptimalTransport(num_iterations=100).eval()
    with torch.no_grad():
        ot.alpha.fill_(1.3)
    scores, row_masks, col_masks = _sinkhorn_case(seed=4)
    path = tmp_path / "sinkhorn.onnx"
    # The legacy TorchScript exporter (dynamo=False): the dynamo exporter needs onnxscript.
    torch.onnx.export(
        ot,
        (scores, row_masks, col_masks),
        str(path),
        dynamo=False,
        opset_version=17,
        input_names=["scores", "row_masks", "col_masks"],
        output_names=["log_probs"],
        dynamic_axes={
            "scores": {0: "B", 1: "K", 2: "L"},
            "row_masks": {0: "B", 1: "K"},
            "col_masks": {0: "B", 1: "L"},
            "log_probs": {0: "B", 1: "K1", 2: "L1"},
        },
    )
    onnx.checker.check_model(onnx.load(str(path)))
    session = ort.InferenceSession(str(path), providers=["CPUExecutionProvider"])

    # Shapes different from the traced ones, with masks.
    gen = torch.Generator().manual_seed(5)
    s2 = torch.randn(2, 9, 20, generator=gen) * 2.0
    rm2 = torch.ones(2, 9, dtype=torch.bool)
    cm2 = torch.ones(2, 20, dtype=torch.bool)
    rm2[1, 6:] = False
    cm2[0, :5] = False
    got = session.run(None, {"scores": s2.numpy(), "row_masks": rm2.numpy(), "col_masks": cm2.numpy()})[0]
    want = ot(s2, rm2, cm2).detach().numpy()
    assert got.shape == (2, 10, 21)
    valid = (
        np.concatenate([rm2.numpy(), np.ones((2, 1), bool)], 1)[:, :, None]
        & np.concatenate([cm2.numpy(), np.ones((2, 1), bool)], 1)[:, None, :]
    )
    err = np.abs(got - want)[valid].max()
    assert err <= 1e-4, err
    assert (got[~valid] < -1e11).all() and np.isfinite(got).all()


# --------------------------------------------------------------------------------------------
# (b) targets


def _naive_overlaps(ref_nodes, src_nodes, ref_knn, src_knn, transform, radius, ref_masks, src_masks, ref_km, src_km):
    """Brute-force patch overlaps over *all* node pairs (no sphere pre-filter), float64."""
    rot, trans = transform[:3, :3], transform[:3, 3]
    src_knn = src_knn @ rot.T + trans
    out = {}
    for i in range(len(ref_nodes)):
        for j in range(len(src_nodes)):
            if not (ref_masks[i] and src_masks[j]):
                continue
            ref_pts = [p for p, ok in zip(ref_knn[i], ref_km[i]) if ok]
            src_pts = [q for q, ok in zip(src_knn[j], src_km[j]) if ok]
            if not ref_pts or not src_pts:
                continue
            ref_hit = sum(any(math.dist(p, q) < radius for q in src_pts) for p in ref_pts)
            src_hit = sum(any(math.dist(p, q) < radius for p in ref_pts) for q in src_pts)
            overlap = 0.5 * (ref_hit / len(ref_pts) + src_hit / len(src_pts))
            if overlap > 0:
                out[(i, j)] = overlap
    return out


def _patch_case(seed: int = 0):
    rng = np.random.default_rng(seed)
    n, m, k, radius = 8, 9, 12, 0.05
    transform = _random_transform(rng)
    ref_nodes = rng.uniform(-0.4, 0.4, size=(n, 3))
    ref_knn = ref_nodes[:, None, :] + rng.normal(scale=0.06, size=(n, k, 3))
    # src patches 0..5: copies of ref patches moved into the src frame with jitter comparable to
    # the radius (partial overlaps); 6, 7: random; 8: 10 m away (disjoint bounding spheres).
    inv = np.linalg.inv(transform)
    src_knn_ref = np.empty((m, k, 3))
    src_knn_ref[:6] = ref_knn[:6] + rng.normal(scale=0.035, size=(6, k, 3))
    src_knn_ref[6:8] = rng.uniform(-0.4, 0.4, size=(2, 1, 3)) + rng.normal(scale=0.06, size=(2, k, 3))
    src_knn_ref[8] = np.array([10.0, 0.0, 0.0]) + rng.normal(scale=0.06, size=(k, 3))
    src_knn = src_knn_ref @ inv[:3, :3].T + inv[:3, 3]
    src_nodes = src_knn.mean(axis=1)
    ref_km = rng.random((n, k)) > 0.25
    src_km = rng.random((m, k)) > 0.25
    ref_km[3] = False  # an empty patch: must produce no correspondence
    ref_masks = np.ones(n, bool)
    src_masks = np.ones(m, bool)
    ref_masks[5] = False  # an invalid superpoint
    return ref_nodes, src_nodes, ref_knn, src_knn, transform, radius, ref_masks, src_masks, ref_km, src_km


@pytest.mark.parametrize("dtype", [torch.float64, torch.float32])
def test_node_correspondences_match_brute_force(dtype):
    case = _patch_case(seed=0)
    naive = _naive_overlaps(*case)
    ref_nodes, src_nodes, ref_knn, src_knn, transform, radius, ref_masks, src_masks, ref_km, src_km = case
    t = lambda a: torch.as_tensor(a, dtype=dtype)  # noqa: E731
    indices, overlaps = get_node_correspondences(
        t(ref_nodes),
        t(src_nodes),
        t(ref_knn),
        t(src_knn),
        t(transform),
        radius,
        ref_masks=torch.as_tensor(ref_masks),
        src_masks=torch.as_tensor(src_masks),
        ref_knn_masks=torch.as_tensor(ref_km),
        src_knn_masks=torch.as_tensor(src_km),
    )
    assert indices.dtype == torch.int64 and indices.shape[1] == 2
    got = {(int(i), int(j)): float(o) for (i, j), o in zip(indices, overlaps)}
    assert len(naive) >= 5, "the case should contain several overlapping pairs"
    assert 0 < min(naive.values()) and min(naive.values()) < 0.9, "want partial overlaps too"
    assert set(got) == set(naive)
    err = max(abs(got[key] - naive[key]) for key in naive)
    assert err <= 1e-6, err
    # Invalid superpoint, empty patch and the far-away patch never appear.
    assert not any(i in (3, 5) or j == 8 for i, j in got)


def test_node_correspondences_sphere_prefilter_rejects_disjoint_pairs():
    # Two patches whose bounding spheres (radius 0.1) are 0.25 m apart plus one touching pair.
    offsets = np.array([[0.1, 0, 0], [-0.1, 0, 0], [0, 0.1, 0], [0, -0.1, 0]])
    ref_nodes = np.array([[0.0, 0, 0], [2.0, 0, 0]])
    ref_knn = ref_nodes[:, None, :] + offsets[None]
    src_nodes = np.array([[0.45, 0, 0], [2.22, 0, 0]])  # gaps 0.25 and 0.02 (< radius)
    src_knn = src_nodes[:, None, :] + offsets[None]
    indices, overlaps = get_node_correspondences(
        torch.tensor(ref_nodes),
        torch.tensor(src_nodes),
        torch.tensor(ref_knn),
        torch.tensor(src_knn),
        torch.eye(4, dtype=torch.float64),
        0.05,
    )
    assert indices.tolist() == [[1, 1]]
    # One point of each 4-point patch is within 0.05 of the other: overlap (1/4 + 1/4) / 2.
    assert overlaps.tolist() == pytest.approx([0.25], abs=1e-12)


def test_node_correspondences_bad_input():
    with pytest.raises(TargetInputError, match="ref_knn_points"):
        get_node_correspondences(
            torch.zeros(3, 3), torch.zeros(2, 3), torch.zeros(4, 5, 3), torch.zeros(2, 5, 3), torch.eye(4), 0.05
        )
    with pytest.raises(TargetInputError, match="transform"):
        get_node_correspondences(
            torch.zeros(3, 3), torch.zeros(2, 3), torch.zeros(3, 5, 3), torch.zeros(2, 5, 3), torch.eye(3), 0.05
        )


def test_sample_node_correspondences_is_seeded_subset():
    gen = torch.Generator().manual_seed(0)
    indices = torch.stack([torch.arange(300), torch.arange(300).flip(0)], dim=1)
    overlaps = torch.rand(300, generator=gen)
    ref_a, src_a, ov_a = sample_node_correspondences(
        indices, overlaps, num_targets=128, overlap_threshold=0.1, generator=torch.Generator().manual_seed(7)
    )
    ref_b, src_b, ov_b = sample_node_correspondences(
        indices, overlaps, num_targets=128, overlap_threshold=0.1, generator=torch.Generator().manual_seed(7)
    )
    ref_c, _, _ = sample_node_correspondences(
        indices, overlaps, num_targets=128, overlap_threshold=0.1, generator=torch.Generator().manual_seed(8)
    )
    assert torch.equal(ref_a, ref_b) and torch.equal(src_a, src_b) and torch.equal(ov_a, ov_b)
    assert not torch.equal(ref_a, ref_c)
    assert len(ref_a) == 128 and len(set(ref_a.tolist())) == 128
    assert (ov_a > 0.1).all()
    assert torch.equal(src_a, 299 - ref_a) and torch.equal(ov_a, overlaps[ref_a])
    # Fewer eligible pairs than targets: all of them, in order.
    ref_d, _, ov_d = sample_node_correspondences(indices[:20], overlaps[:20], num_targets=128)
    assert torch.equal(ref_d, torch.nonzero(overlaps[:20] > 0.1).squeeze(1))


# --------------------------------------------------------------------------------------------
# (c) circle loss


def _naive_circle_loss(ref, src, corr, corr_ov, pm=0.1, nm=1.4, po=0.1, no=1.4, ls=24.0, pov=0.1):
    """Loop-by-loop GeoTransformer overlap-aware circle loss in float64."""
    ref = ref / np.linalg.norm(ref, axis=1, keepdims=True)
    src = src / np.linalg.norm(src, axis=1, keepdims=True)
    n, m = len(ref), len(src)
    ov = np.zeros((n, m))
    for (i, j), o in zip(corr, corr_ov):
        ov[i, j] = o

    def lse(xs):
        top = max(xs)
        return top + math.log(sum(math.exp(x - top) for x in xs))

    def anchor(dists, ovs):
        pos = [o > pov for o in ovs]
        neg = [o == 0 for o in ovs]
        if not any(pos) or not any(neg):
            return None
        pos_terms, neg_terms = [], []
        for d, o, p, q in zip(dists, ovs, pos, neg):
            wp = max(0.0, d - po) * math.sqrt(o) if p else 0.0
            wn = max(0.0, no - d) if q else 0.0
            pos_terms.append(ls * (d - pm) * wp)
            neg_terms.append(ls * (nm - d) * wn)
        z = lse(pos_terms) + lse(neg_terms)
        return math.log1p(math.exp(z)) / ls if z < 30 else (z + math.log1p(math.exp(-z))) / ls

    dist = np.array([[math.sqrt(max(0.0, 2 - 2 * float(a @ b))) for b in src] for a in ref])
    rows = [r for r in (anchor(dist[i], ov[i]) for i in range(n)) if r is not None]
    cols = [c for c in (anchor(dist[:, j], ov[:, j]) for j in range(m)) if c is not None]
    return 0.5 * (np.mean(rows) + np.mean(cols))


def _coarse_case(seed=0, n=10, m=12, c=8):
    gen = torch.Generator().manual_seed(seed)
    ref = torch.randn(n, c, generator=gen, dtype=torch.float64)
    src = torch.randn(m, c, generator=gen, dtype=torch.float64)
    corr = torch.tensor([[0, 0], [1, 1], [2, 2], [3, 5], [4, 4], [5, 3], [6, 7], [0, 1], [7, 6], [8, 8]])
    corr_ov = torch.tensor([0.8, 0.5, 0.3, 0.6, 0.05, 0.9, 0.2, 0.15, 0.4, 0.08], dtype=torch.float64)
    return ref, src, corr, corr_ov


def test_circle_loss_matches_naive_loop():
    ref, src, corr, corr_ov = _coarse_case()
    loss = OverlapAwareCircleLoss()(ref, src, corr, corr_ov)
    want = _naive_circle_loss(ref.numpy(), src.numpy(), corr.numpy(), corr_ov.numpy())
    assert abs(float(loss) - want) <= 1e-10, (float(loss), want)
    # Scale-invariant in the features: they are L2-normalised first.
    loss_scaled = OverlapAwareCircleLoss()(3.0 * ref, 0.5 * src, corr, corr_ov)
    assert abs(float(loss_scaled) - want) <= 1e-10


def test_circle_loss_ideal_features_closed_form_and_much_smaller_than_random():
    n, extra, c = 8, 4, 16
    basis = torch.eye(c, dtype=torch.float64)
    ref = basis[:n].clone().requires_grad_(True)
    # src 0..7 identical to their ref partner (positives), 8..11 opposed to ref 0..3 (pure negatives).
    src = torch.cat([basis[:n], -basis[:extra]]).clone().requires_grad_(True)
    corr = torch.stack([torch.arange(n), torch.arange(n)], 1)
    corr_ov = torch.full((n,), 0.6, dtype=torch.float64)
    loss_fn = OverlapAwareCircleLoss()
    ideal = loss_fn(ref, src, corr, corr_ov)
    # All weights vanish (d = 0 < 0.1 for positives, d >= sqrt(2) > 1.4 for negatives), so each
    # logsumexp is log(#entries): rows log(1 + 12^2)/24, columns log(1 + 8^2)/24.
    m = n + extra
    closed = (math.log(1 + m**2) + math.log(1 + n**2)) / (2 * 24)
    assert abs(float(ideal.detach()) - closed) <= 1e-12
    ideal.backward()
    assert torch.isfinite(ref.grad).all() and torch.isfinite(src.grad).all()

    gen = torch.Generator().manual_seed(0)
    rnd_ref = torch.randn(n, c, generator=gen, dtype=torch.float64, requires_grad=True)
    rnd_src = torch.randn(m, c, generator=gen, dtype=torch.float64, requires_grad=True)
    random_loss = loss_fn(rnd_ref, rnd_src, corr, corr_ov)
    random_loss.backward()
    assert torch.isfinite(rnd_ref.grad).all() and torch.isfinite(rnd_src.grad).all()
    assert float(ideal.detach()) < 0.25 * float(random_loss.detach()), (
        float(ideal.detach()),
        float(random_loss.detach()),
    )


def test_circle_loss_optimisation_halves_loss():
    torch.manual_seed(0)
    n, m, c = 16, 20, 32
    gen = torch.Generator().manual_seed(1)
    ref = torch.randn(n, c, generator=gen).requires_grad_(True)
    src = torch.randn(m, c, generator=gen).requires_grad_(True)
    perm = torch.randperm(m, generator=gen)[:n]
    corr = torch.stack([torch.arange(n), perm], 1)
    corr_ov = torch.rand(n, generator=gen) * 0.8 + 0.15
    loss_fn = OverlapAwareCircleLoss()
    opt = torch.optim.Adam([ref, src], lr=0.05)
    initial = float(loss_fn(ref, src, corr, corr_ov))
    for _ in range(100):
        opt.zero_grad()
        loss = loss_fn(ref, src, corr, corr_ov)
        loss.backward()
        opt.step()
    final = float(loss_fn(ref, src, corr, corr_ov))
    assert final < 0.5 * initial, (initial, final)


def test_circle_loss_node_masks_and_degenerate_cases():
    ref, src, corr, corr_ov = _coarse_case(seed=3)
    loss_fn = OverlapAwareCircleLoss()
    # Masking out nodes equals deleting them (indices remapped) from the problem.
    ref_masks = torch.ones(10, dtype=torch.bool)
    ref_masks[9] = False
    src_masks = torch.ones(12, dtype=torch.bool)
    src_masks[[10, 11]] = False
    masked = loss_fn(ref, src, corr, corr_ov, ref_masks=ref_masks, src_masks=src_masks)
    keep = (corr[:, 0] < 9) & (corr[:, 1] < 10)
    deleted = loss_fn(ref[:9], src[:10], corr[keep], corr_ov[keep])
    assert abs(float(masked) - float(deleted)) <= 1e-12
    # No positives at all: zero loss instead of NaN, still differentiable.
    feats = ref.clone().requires_grad_(True)
    empty = loss_fn(feats, src, corr[:0], corr_ov[:0])
    assert float(empty) == 0.0
    empty.backward()
    with pytest.raises(LossInputError, match="gt_corr_overlaps"):
        loss_fn(ref, src, corr, corr_ov[:3])


# --------------------------------------------------------------------------------------------
# point matching loss


def _rot_z(deg):
    a = math.radians(deg)
    return np.array([[math.cos(a), -math.sin(a), 0], [math.sin(a), math.cos(a), 0], [0, 0, 1]])


def test_point_matching_loss_hand_computed():
    transform = np.eye(4)
    transform[:3, :3] = _rot_z(90.0)
    transform[:3, 3] = [1.0, 2.0, 3.0]
    # Desired positions in the ref frame, then moved into the src frame with T^-1.
    ref_points = np.array([[0.0, 0, 0], [1.0, 0, 0]])
    src_in_ref = np.array([[0.01, 0, 0], [5.0, 5, 5], [1.0, 0, 0]])
    inv = np.linalg.inv(transform)
    src_points = src_in_ref @ inv[:3, :3].T + inv[:3, 3]
    ref_masks = torch.tensor([[True, True]])
    src_masks = torch.tensor([[True, True, False]])  # src 2 would match ref 1 but is padding
    args = (
        torch.tensor(ref_points[None], dtype=torch.float32),
        torch.tensor(src_points[None], dtype=torch.float32),
        ref_masks,
        src_masks,
        torch.tensor(transform, dtype=torch.float32),
    )
    labels = point_matching_labels(*args, positive_radius=0.05)
    # (0, 0) true match; ref 1 unmatched -> (1, L=3); src 1 unmatched -> (K=2, 1).
    assert torch.nonzero(labels[0]).tolist() == [[0, 0], [1, 3], [2, 1]]
    log_probs = -0.1 * torch.arange(12, dtype=torch.float32).reshape(1, 3, 4)
    loss = PointMatchingLoss(positive_radius=0.05)(log_probs, *args)
    assert abs(float(loss) - (0.0 + 0.7 + 0.9) / 3) <= 1e-6


def _fine_case(seed=0, b=4, k=10):
    rng = np.random.default_rng(seed)
    transform = _random_transform(rng)
    ref = rng.uniform(-0.1, 0.1, size=(b, k, 3))
    src_in_ref = ref + rng.normal(scale=0.04, size=(b, k, 3))
    src_in_ref = src_in_ref[:, rng.permutation(k)]
    inv = np.linalg.inv(transform)
    src = src_in_ref @ inv[:3, :3].T + inv[:3, 3]
    ref_masks = torch.as_tensor(rng.random((b, k)) > 0.2)
    src_masks = torch.as_tensor(rng.random((b, k)) > 0.2)
    f = lambda a: torch.as_tensor(a, dtype=torch.float32)  # noqa: E731
    return f(ref), f(src), ref_masks, src_masks, f(transform)


def test_point_matching_loss_perfect_and_uniform():
    ref, src, ref_masks, src_masks, transform = _fine_case()
    k = ref.shape[1]
    loss_fn = PointMatchingLoss()
    labels = point_matching_labels(ref, src, ref_masks, src_masks, transform, 0.05)
    n_gt = int(labels[:, :-1, :-1].sum())
    assert n_gt > 5 and int(labels[:, :-1, -1].sum()) > 0, "want both matches and slack labels"
    perfect = torch.where(labels, torch.zeros(()), torch.full((), -1e4))
    assert float(loss_fn(perfect, ref, src, ref_masks, src_masks, transform)) == 0.0
    uniform = torch.full((ref.shape[0], k + 1, k + 1), -math.log(k + 1))
    got = float(loss_fn(uniform, ref, src, ref_masks, src_masks, transform))
    assert abs(got - math.log(k + 1)) <= 1e-6
    with pytest.raises(LossInputError, match="src_knn_points"):
        loss_fn(uniform, ref, src[:, :-1], ref_masks, src_masks, transform)


def test_dinoreg_loss_combines_terms_with_sinkhorn_output():
    ref_c, src_c, corr, corr_ov = _coarse_case(seed=5)
    ref, src, ref_masks, src_masks, transform = _fine_case(seed=6)
    ot = LearnableLogOptimalTransport(num_iterations=100)
    gen = torch.Generator().manual_seed(0)
    feats_r = torch.randn(*ref.shape[:2], 16, generator=gen)
    feats_s = torch.randn(*src.shape[:2], 16, generator=gen)
    log_probs = ot(feats_r @ feats_s.transpose(1, 2) / 4.0, ref_masks, src_masks)
    terms = DINORegLoss(weight_coarse=0.5, weight_fine=2.0)(
        ref_c.float(), src_c.float(), corr, corr_ov.float(), log_probs, ref, src, ref_masks, src_masks, transform
    )
    coarse = OverlapAwareCircleLoss()(ref_c.float(), src_c.float(), corr, corr_ov.float())
    fine = PointMatchingLoss()(log_probs, ref, src, ref_masks, src_masks, transform)
    assert set(terms) == {"loss", "coarse_loss", "fine_loss"}
    assert torch.allclose(terms["coarse_loss"], coarse) and torch.allclose(terms["fine_loss"], fine)
    assert torch.allclose(terms["loss"], 0.5 * coarse + 2.0 * fine)
    assert float(fine) > 0
    terms["loss"].backward()
    assert torch.isfinite(ot.alpha.grad) and ot.alpha.grad.abs() > 0
