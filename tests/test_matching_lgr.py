"""Tests for runtime.matching (partition, coarse/fine matching) and runtime.lgr (Kabsch, LGR).

Every vectorised function is checked against an independent reference: brute-force numpy or plain
Python loops, scipy's Rotation.align_vectors for Kabsch, and a naive loop re-implementation of LGR.
"""

from __future__ import annotations

import time

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from dinoreg_edge.core.transforms import relative_rotation_error_deg, relative_translation_error, transform_points
from dinoreg_edge.errors import InputError
from dinoreg_edge.runtime.lgr import (
    LGRResult,
    RegistrationError,
    local_to_global_registration,
    weighted_kabsch,
)
from dinoreg_edge.runtime.matching import (
    Correspondences,
    MatchingError,
    extract_correspondences,
    point_to_node_partition,
    superpoint_matching,
)


def random_transform(rng: np.random.Generator) -> np.ndarray:
    T = np.eye(4)
    T[:3, :3] = Rotation.random(random_state=int(rng.integers(1 << 31))).as_matrix()
    T[:3, 3] = rng.uniform(-1.0, 1.0, size=3)
    return T


# --------------------------------------------------------------------------------------------------
# (c) point-to-node partition


def brute_force_partition(points, nodes, point_limit):
    d2 = ((points[:, None, :].astype(np.float64) - nodes[None, :, :]) ** 2).sum(-1)  # (N, M)
    p2n = d2.argmin(axis=1)
    m, n = nodes.shape[0], points.shape[0]
    knn = np.full((m, point_limit), n, dtype=np.int64)
    for j in range(m):
        members = np.flatnonzero(p2n == j)
        members = members[np.argsort(d2[members, j], kind="stable")][:point_limit]
        knn[j, : members.size] = members
    return p2n, np.bincount(p2n, minlength=m) > 0, knn, knn < n


@pytest.mark.parametrize("point_limit", [1, 5, 64])
def test_point_to_node_partition_matches_brute_force(point_limit):
    rng = np.random.default_rng(0)
    points = rng.uniform(0, 1, size=(400, 3)).astype(np.float32)
    nodes = rng.uniform(0, 1, size=(30, 3)).astype(np.float32)
    nodes[7] = [5.0, 5.0, 5.0]  # far away: receives no point, must be masked out
    got = point_to_node_partition(points, nodes, point_limit)
    want = brute_force_partition(points, nodes, point_limit)
    for g, w in zip(got, want):
        assert g.shape == w.shape and g.dtype == w.dtype
        np.testing.assert_array_equal(g, w)
    assert not got[1][7] and got[1].sum() == 29
    assert (got[2][7] == points.shape[0]).all()


def test_point_to_node_partition_is_fast_at_pipeline_scale():
    rng = np.random.default_rng(1)
    points = rng.uniform(0, 3, size=(30000, 3)).astype(np.float32)
    nodes = points[rng.choice(30000, 400, replace=False)]
    t0 = time.perf_counter()
    p2n, node_masks, knn, knn_masks = point_to_node_partition(points, nodes, 64)
    elapsed = time.perf_counter() - t0
    assert elapsed < 2.0, f"point_to_node_partition took {elapsed:.2f} s for 30k points"
    # Every point either sits in its node's patch or its node's patch is full.
    counts = np.bincount(p2n, minlength=400)
    np.testing.assert_array_equal(knn_masks.sum(1), np.minimum(counts, 64))
    assert node_masks.all()


# --------------------------------------------------------------------------------------------------
# (d) superpoint matching


def brute_force_superpoint_matching(ref, src, k, dual, ref_masks, src_masks):
    ref, src = ref.astype(np.float64), src.astype(np.float64)
    ri = [i for i in range(ref.shape[0]) if ref_masks[i]]
    si = [j for j in range(src.shape[0]) if src_masks[j]]
    S = np.zeros((len(ri), len(si)))
    for a, i in enumerate(ri):
        for b, j in enumerate(si):
            x = ref[i] / np.linalg.norm(ref[i])
            y = src[j] / np.linalg.norm(src[j])
            S[a, b] = np.exp(-np.sum((x - y) ** 2))
    if dual:
        rows = [sum(S[a]) for a in range(len(ri))]
        cols = [sum(S[:, b]) for b in range(len(si))]
        S = np.array([[S[a, b] / rows[a] * S[a, b] / cols[b] for b in range(len(si))] for a in range(len(ri))])
    pairs = sorted((-S[a, b], ri[a], si[b]) for a in range(len(ri)) for b in range(len(si)))[:k]
    return [p[1] for p in pairs], [p[2] for p in pairs], [-p[0] for p in pairs]


@pytest.mark.parametrize("dual", [True, False])
@pytest.mark.parametrize("use_masks", [False, True])
def test_superpoint_matching_matches_brute_force(dual, use_masks):
    rng = np.random.default_rng(2)
    ref = rng.normal(size=(13, 8)).astype(np.float32)
    src = rng.normal(size=(11, 8)).astype(np.float32)
    ref_m = np.ones(13, bool)
    src_m = np.ones(11, bool)
    if use_masks:
        ref_m[[0, 5, 12]] = False
        src_m[[3, 4]] = False
        # Make a masked pair the most similar one: it must still not be selected.
        ref[5] = src[3]
    k = 20
    r, s, sc = superpoint_matching(ref, src, k, dual, ref_m if use_masks else None, src_m if use_masks else None)
    wr, ws, wsc = brute_force_superpoint_matching(ref, src, k, dual, ref_m, src_m)
    np.testing.assert_array_equal(r, wr)
    np.testing.assert_array_equal(s, ws)
    np.testing.assert_allclose(sc, wsc, rtol=1e-9)
    assert ref_m[r].all() and src_m[s].all()


def test_superpoint_matching_ties_and_k_larger_than_pairs():
    # All features identical: every score ties; order must be row-major (lower ref, then lower src).
    ref = np.ones((3, 4))
    src = np.ones((2, 4))
    r, s, sc = superpoint_matching(ref, src, num_correspondences=100)
    assert len(r) == 6
    np.testing.assert_array_equal(r, [0, 0, 1, 1, 2, 2])
    np.testing.assert_array_equal(s, [0, 1, 0, 1, 0, 1])
    np.testing.assert_allclose(sc, (1 / 2) * (1 / 3))
    # k smaller than a tie group: still the lowest flat indices.
    r, s, _ = superpoint_matching(ref, src, num_correspondences=3)
    np.testing.assert_array_equal(r, [0, 0, 1])
    np.testing.assert_array_equal(s, [0, 1, 0])
    # Nothing valid on one side: empty result, not an error.
    r, s, sc = superpoint_matching(ref, src, ref_masks=np.zeros(3, bool))
    assert r.shape == s.shape == sc.shape == (0,)


# --------------------------------------------------------------------------------------------------
# (e) fine correspondences from the Sinkhorn output


def naive_extract(log_scores, ref_pts, src_pts, ref_m, src_m, k, thr, mutual):
    out = []
    P, K, L = ref_pts.shape[0], ref_pts.shape[1], src_pts.shape[1]
    for b in range(P):
        S = [
            [float(np.exp(log_scores[b, i, j])) if (ref_m[b, i] and src_m[b, j]) else 0.0 for j in range(L)]
            for i in range(K)
        ]
        row_top = set()
        for i in range(K):
            for j in sorted(range(L), key=lambda j: (-S[i][j], j))[:k]:
                row_top.add((i, j))
        col_top = set()
        for j in range(L):
            for i in sorted(range(K), key=lambda i: (-S[i][j], i))[:k]:
                col_top.add((i, j))
        chosen = (row_top & col_top) if mutual else (row_top | col_top)
        for i, j in sorted(chosen):
            if S[i][j] > thr and ref_m[b, i] and src_m[b, j]:
                out.append((b, i, j, S[i][j]))
    return out


@pytest.mark.parametrize("ties", [False, True])
@pytest.mark.parametrize("mutual", [True, False])
@pytest.mark.parametrize("k", [1, 3])
def test_extract_correspondences_matches_naive_loop(mutual, k, ties):
    rng = np.random.default_rng(3)
    P, K, L = 4, 6, 5
    logits = rng.normal(scale=2.0, size=(P, K + 1, L + 1))
    # Row-wise log-softmax so the values look like matching log-probabilities.
    log_scores = logits - np.log(np.exp(logits).sum(axis=2, keepdims=True))
    if ties:
        # Few distinct probabilities: many exact ties at the k-th place, lower index must win.
        log_scores = np.log(np.round(np.exp(log_scores), 1) + 0.01)
    ref_pts = rng.normal(size=(P, K, 3)).astype(np.float32)
    src_pts = rng.normal(size=(P, L, 3)).astype(np.float32)
    ref_m = rng.random((P, K)) > 0.2
    src_m = rng.random((P, L)) > 0.2
    # A padded entry with the highest score of its row must neither appear nor steal a top-k slot.
    src_m[0, 0] = False
    log_scores[0, :K, 0] = 0.0
    log_scores[1, 2, :] = -np.inf  # a ref point with zero probability everywhere
    thr = 0.05
    corr = extract_correspondences(log_scores, ref_pts, src_pts, ref_m, src_m, topk=k, threshold=thr, mutual=mutual)
    want = naive_extract(log_scores, ref_pts, src_pts, ref_m, src_m, k, thr, mutual)
    assert len(corr) == len(want) > 0
    np.testing.assert_array_equal(corr.patch_index, [w[0] for w in want])
    np.testing.assert_array_equal(corr.ref_points, [ref_pts[w[0], w[1]] for w in want])
    np.testing.assert_array_equal(corr.src_points, [src_pts[w[0], w[2]] for w in want])
    np.testing.assert_allclose(corr.scores, [w[3] for w in want], rtol=1e-12)
    assert np.all(np.diff(corr.patch_index) >= 0)


def test_extract_correspondences_reports_point_indices_and_accepts_no_dustbin():
    rng = np.random.default_rng(4)
    P, K, L = 3, 4, 4
    log_scores = np.log(rng.dirichlet(np.ones(L), size=(P, K)))
    ref_pts = rng.normal(size=(P, K, 3))
    src_pts = rng.normal(size=(P, L, 3))
    ref_idx = rng.integers(0, 1000, size=(P, K))
    src_idx = rng.integers(0, 1000, size=(P, L))
    corr = extract_correspondences(
        log_scores,
        ref_pts,
        src_pts,
        topk=2,
        threshold=0.0,
        has_dustbin=False,
        ref_knn_indices=ref_idx,
        src_knn_indices=src_idx,
    )
    padded = np.full((P, K + 1, L + 1), -np.inf)
    padded[:, :K, :L] = log_scores
    same = extract_correspondences(padded, ref_pts, src_pts, topk=2, threshold=0.0)
    np.testing.assert_array_equal(corr.ref_points, same.ref_points)
    for c in range(len(corr)):
        b = corr.patch_index[c]
        i = int(np.flatnonzero((ref_pts[b] == corr.ref_points[c]).all(1))[0])
        j = int(np.flatnonzero((src_pts[b] == corr.src_points[c]).all(1))[0])
        assert corr.ref_indices[c] == ref_idx[b, i] and corr.src_indices[c] == src_idx[b, j]


# --------------------------------------------------------------------------------------------------
# (b) weighted Kabsch


def test_weighted_kabsch_exact_on_noiseless_data():
    rng = np.random.default_rng(5)
    for _ in range(10):
        T = random_transform(rng)
        src = rng.uniform(-2, 2, size=(50, 3))
        ref = transform_points(T, src)
        w = rng.uniform(0.1, 1.0, size=50)
        R, t = weighted_kabsch(src, ref, w)
        assert np.abs(R - T[:3, :3]).max() <= 1e-6
        assert np.abs(t - T[:3, 3]).max() <= 1e-6
        assert abs(np.linalg.det(R) - 1) < 1e-9
    # Minimal problem: 3 points.
    R, t = weighted_kabsch(src[:3], ref[:3])
    assert np.abs(R - T[:3, :3]).max() <= 1e-6 and np.abs(t - T[:3, 3]).max() <= 1e-6


def test_weighted_kabsch_agrees_with_scipy_align_vectors_on_noisy_weighted_data():
    rng = np.random.default_rng(6)
    for _ in range(10):
        T = random_transform(rng)
        src = rng.uniform(-1, 1, size=(80, 3))
        ref = transform_points(T, src) + rng.normal(scale=0.05, size=(80, 3))
        w = rng.uniform(0.0, 1.0, size=80)
        R, t = weighted_kabsch(src, ref, w)
        # Independent solution: weighted centroids, then scipy's Kabsch on the centred points.
        cs = (w[:, None] * src).sum(0) / w.sum()
        cr = (w[:, None] * ref).sum(0) / w.sum()
        rot, _ = Rotation.align_vectors(ref - cr, src - cs, weights=w)
        R_ref = rot.as_matrix()
        np.testing.assert_allclose(R, R_ref, atol=1e-9)
        np.testing.assert_allclose(t, cr - R_ref @ cs, atol=1e-9)


def test_weighted_kabsch_batched_padding_and_reflection():
    rng = np.random.default_rng(7)
    B, C = 6, 20
    src = rng.normal(size=(B, C, 3))
    Ts = [random_transform(rng) for _ in range(B)]
    ref = np.stack([transform_points(T, s) for T, s in zip(Ts, src)]) + rng.normal(scale=0.01, size=(B, C, 3))
    w = rng.uniform(0.2, 1, size=(B, C))
    w[2, 10:] = 0.0  # padded entries
    src[2, 10:] = 1e3  # garbage in padding must not matter
    w[4] = 0.0  # degenerate problem inside a batch
    R, t, valid = weighted_kabsch(src, ref, w, return_valid=True)
    assert valid.tolist() == [True, True, True, True, False, True]
    np.testing.assert_array_equal(R[4], np.eye(3))
    for b in (0, 1, 2, 3, 5):
        n = 10 if b == 2 else C
        Rb, tb = weighted_kabsch(src[b, :n], ref[b, :n], w[b, :n])
        np.testing.assert_allclose(R[b], Rb, atol=1e-12)
        np.testing.assert_allclose(t[b], tb, atol=1e-12)
    # Mirror image target: the unconstrained optimum is a reflection; we must return a rotation.
    s = rng.normal(size=(30, 3))
    r = s * np.array([1.0, 1.0, -1.0])
    R, _ = weighted_kabsch(s, r)
    assert abs(np.linalg.det(R) - 1.0) < 1e-9


# --------------------------------------------------------------------------------------------------
# (a) LGR on synthetic patch-structured correspondences


def synthetic_correspondences(seed, num_patches=40, outlier_ratio=0.6, noise=0.01, structured=False):
    """Patch-structured correspondences like the real pipeline.

    Patch pairs are either correct (their correspondences follow T up to noise, a share of them
    outliers) or wrong (all outliers, as when coarse matching pairs the wrong superpoints). Outlier
    reference points are uniform in the reference cloud's bounding box; with ``structured`` the
    wrong patch pairs are instead rigidly consistent with a different, random transform, which
    makes each of them a locally perfect, globally wrong hypothesis.
    """
    rng = np.random.default_rng(seed)
    T = random_transform(rng)
    sizes = rng.integers(15, 26, size=num_patches)
    centres = rng.uniform([-2.0, -1.5, 0.5], [2.0, 1.5, 3.0], size=(num_patches, 3))  # room-sized
    src = np.concatenate([c + rng.normal(scale=0.08, size=(n, 3)) for c, n in zip(centres, sizes)])
    patch = np.repeat(np.arange(num_patches), sizes)
    ref = transform_points(T, src) + rng.normal(scale=noise, size=src.shape)
    lo, hi = ref.min(0), ref.max(0)
    c = src.shape[0]
    num_out = int(round(outlier_ratio * c))
    # Spread outliers over patches: 50 % of patches wrong (all outliers), 25 % mixed, 25 % clean;
    # the mixed ones take the remainder of the outlier budget.
    order = rng.permutation(num_patches)
    wrong, mixed = order[: num_patches // 2], order[num_patches // 2 : 3 * num_patches // 4]
    is_out = np.isin(patch, wrong)
    budget = num_out - int(is_out.sum())
    mixed_idx = np.flatnonzero(np.isin(patch, mixed))
    if budget > 0:
        is_out[rng.choice(mixed_idx, size=min(budget, mixed_idx.size), replace=False)] = True
    ref[is_out] = rng.uniform(lo, hi, size=(int(is_out.sum()), 3))
    if structured:
        for p in wrong:
            m = patch == p
            ref[m] = transform_points(random_transform(rng), src[m]) + rng.normal(scale=noise, size=(int(m.sum()), 3))
    scores = rng.uniform(0.05, 1.0, size=c)  # independent of inlier status: no free help
    corr = Correspondences(ref.astype(np.float32), src.astype(np.float32), scores.astype(np.float32), patch)
    return corr, T, is_out


def naive_lgr(ref, src, scores, patch, radius, min_count, steps):
    """Loop-based LGR with scipy's align_vectors as the Kabsch solver (independent reference)."""
    ref, src, scores = ref.astype(np.float64), src.astype(np.float64), scores.astype(np.float64)

    def fit(w):
        cs = (w[:, None] * src).sum(0) / w.sum()
        cr = (w[:, None] * ref).sum(0) / w.sum()
        keep = w > 0
        R = Rotation.align_vectors((ref - cr)[keep], (src - cs)[keep], weights=w[keep])[0].as_matrix()
        return R, cr - R @ cs

    def inliers(R, t):
        return np.array([np.linalg.norm(R @ src[i] + t - ref[i]) < radius for i in range(len(src))])

    best = None
    for p in sorted(set(patch.tolist())):
        m = patch == p
        if m.sum() >= min_count:
            R, t = fit(np.where(m, scores, 0.0))
            n = inliers(R, t).sum()
            if best is None or n > best[0]:
                best = (n, R, t)
    R, t = best[1], best[2]
    for _ in range(steps):
        R, t = fit(scores * inliers(R, t))
    return R, t


@pytest.mark.parametrize("structured", [False, True])
def test_lgr_recovers_transform_with_60_percent_outliers(structured):
    rre, rte = [], []
    for seed in range(6):
        corr, T, is_out = synthetic_correspondences(seed, structured=structured)
        assert 0.55 < is_out.mean() < 0.65
        res = local_to_global_registration(corr, acceptance_radius=0.1)
        assert isinstance(res, LGRResult) and res.success, res.message
        rre.append(relative_rotation_error_deg(res.R, T[:3, :3]))
        rte.append(relative_translation_error(res.t, T[:3, 3]))
        # The inlier set is essentially the true inliers (uniform outliers rarely land within 10 cm).
        true_in = ~is_out
        assert (res.inlier_mask & true_in).sum() >= 0.97 * true_in.sum()
        assert (res.inlier_mask & is_out).sum() <= 0.02 * is_out.sum()
        assert res.num_hypotheses == 40 and not res.used_fallback
    print(
        f"\nLGR structured={structured}: RRE deg max {max(rre):.4f} mean {np.mean(rre):.4f}; "
        f"RTE m max {max(rte):.5f} mean {np.mean(rte):.5f}"
    )
    assert max(rre) < 0.5
    assert max(rte) < 0.01


def test_lgr_matches_naive_loop_reference():
    corr, T, _ = synthetic_correspondences(11, num_patches=20)
    res = local_to_global_registration(corr, acceptance_radius=0.1, num_refinement_steps=5)
    R, t = naive_lgr(corr.ref_points, corr.src_points, corr.scores, corr.patch_index, 0.1, 3, 5)
    np.testing.assert_allclose(res.R, R, atol=1e-8)
    np.testing.assert_allclose(res.t, t, atol=1e-8)


def test_lgr_fallback_when_no_patch_has_enough_correspondences():
    rng = np.random.default_rng(12)
    T = random_transform(rng)
    src = rng.uniform(-1, 1, size=(30, 3))
    ref = transform_points(T, src) + rng.normal(scale=0.005, size=src.shape)
    patch = np.arange(30)  # every patch pair has a single correspondence
    res = local_to_global_registration((ref, src, None, patch), correspondence_threshold=3)
    assert res.used_fallback and res.num_hypotheses == 1 and res.best_patch == -1 and res.success
    assert relative_rotation_error_deg(res.R, T[:3, :3]) < 0.5
    assert relative_translation_error(res.t, T[:3, 3]) < 0.01


def test_metrics_helpers():
    R = Rotation.from_rotvec([0.0, 0.0, np.radians(30.0)]).as_matrix()
    assert relative_rotation_error_deg(R, np.eye(3)) == pytest.approx(30.0, abs=1e-9)
    assert relative_rotation_error_deg(np.eye(3), np.eye(3)) == 0.0  # clipped, no NaN
    assert relative_translation_error(np.array([0.03, 0.04, 0.0]), np.zeros(3)) == pytest.approx(0.05)
    T = np.eye(4)
    T[:3, :3] = R
    T[:3, 3] = [1, 2, 3]
    np.testing.assert_allclose(transform_points(T, np.array([[1.0, 0, 0]])), [R[:, 0] + [1, 2, 3]])


# --------------------------------------------------------------------------------------------------
# (f) bad inputs


def test_bad_inputs_raise_clear_errors():
    rng = np.random.default_rng(13)
    pts = rng.normal(size=(10, 3))
    nan_pts = pts.copy()
    nan_pts[3, 1] = np.nan
    with pytest.raises(MatchingError, match="points: 1 of 30 values are NaN"):
        point_to_node_partition(nan_pts, pts[:3])
    with pytest.raises(MatchingError, match=r"nodes: expected a 2-D array with last dimension 3"):
        point_to_node_partition(pts, pts[:3, :2])
    with pytest.raises(MatchingError, match="point_limit"):
        point_to_node_partition(pts, pts[:3], point_limit=0)
    with pytest.raises(MatchingError, match="same feature dimension"):
        superpoint_matching(rng.normal(size=(5, 8)), rng.normal(size=(5, 7)))
    with pytest.raises(MatchingError, match=r"ref_masks: expected a boolean mask of shape \(5,\)"):
        superpoint_matching(rng.normal(size=(5, 8)), rng.normal(size=(5, 8)), ref_masks=np.ones(4, bool))
    with pytest.raises(MatchingError, match=r"log_scores: expected shape \(2, 4, 5\)"):
        extract_correspondences(np.zeros((2, 3, 4)), np.zeros((2, 3, 3)), np.zeros((2, 4, 3)))
    with pytest.raises(MatchingError, match="NaN"):
        extract_correspondences(np.full((2, 4, 5), np.nan), np.zeros((2, 3, 3)), np.zeros((2, 4, 3)))

    with pytest.raises(RegistrationError, match="at least 3 points with non-zero weight, got 2"):
        weighted_kabsch(pts, pts, np.r_[1.0, 1.0, np.zeros(8)])
    with pytest.raises(RegistrationError, match="at least 3 points with non-zero weight, got 0"):
        weighted_kabsch(pts, pts, np.zeros(10))
    with pytest.raises(RegistrationError, match="must be >= 0"):
        weighted_kabsch(pts, pts, -np.ones(10))
    with pytest.raises(RegistrationError, match="ref: expected the same shape"):
        weighted_kabsch(pts, pts[:5])
    with pytest.raises(RegistrationError, match="src: 1 of 30 values are NaN"):
        weighted_kabsch(nan_pts, pts)

    with pytest.raises(RegistrationError, match="at least 3 correspondences with a positive score, got 2"):
        local_to_global_registration((pts[:2], pts[:2]))
    with pytest.raises(RegistrationError, match="src_points: expected shape"):
        local_to_global_registration((pts, pts[:4]))
    with pytest.raises(RegistrationError, match="acceptance_radius"):
        local_to_global_registration((pts, pts), acceptance_radius=-1.0)
    with pytest.raises(RegistrationError, match="ref_points: 1 of 30 values are NaN"):
        local_to_global_registration((nan_pts, pts))
    # The runtime can ask for a status instead of an exception.
    res = local_to_global_registration((pts[:2], pts[:2]), raise_on_failure=False)
    assert not res.success and "at least 3" in res.message
    np.testing.assert_array_equal(res.T, np.eye(4))
    # All errors are InputError (ValueError) so the CLI can print one line.
    assert issubclass(MatchingError, InputError) and issubclass(RegistrationError, ValueError)
