"""Torch-free pose estimation: weighted Kabsch and local-to-global registration (LGR).

LGR follows GeoTransformer: every selected patch pair with enough correspondences gives one rigid
hypothesis (weighted Kabsch on its own correspondences); each hypothesis is scored by how many of
*all* correspondences it aligns within the acceptance radius; the best one is refined by repeated
weighted Kabsch on its inliers. No RANSAC, so the result is deterministic.

Transform convention: T is 4x4 and maps source points into the reference frame,
``p_ref = R @ p_src + t``.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from dinoreg_edge.core.transforms import check_transform, real_array, to_transform
from dinoreg_edge.errors import InputError
from dinoreg_edge.runtime.matching import Correspondences

__all__ = [
    "RegistrationError",
    "LGRResult",
    "weighted_kabsch",
    "local_to_global_registration",
]

# Hypotheses x correspondences scored at once: caps the float64 temporary at about 16 MB.
_SCORING_BLOCK = 1 << 21


class RegistrationError(InputError):
    """Registration could not be computed: bad input or too few (weighted) correspondences."""


# --------------------------------------------------------------------------------------------------
# small helpers (the transform arithmetic itself is core.transforms'; errors here are RegistrationError)


def _float_array(arr: np.ndarray, name: str) -> np.ndarray:
    return real_array(arr, name, RegistrationError)


def _check_transform(T: np.ndarray, name: str = "T") -> np.ndarray:
    return check_transform(T, name, RegistrationError)


# --------------------------------------------------------------------------------------------------
# weighted Kabsch


def weighted_kabsch(
    src: np.ndarray,
    ref: np.ndarray,
    weights: np.ndarray | None = None,
    return_valid: bool = False,
) -> tuple[np.ndarray, np.ndarray] | tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Least-squares rigid transform with per-point weights: argmin sum w ||R src + t - ref||^2.

    Closed form via the SVD of the weighted cross-covariance, with the reflection fix
    (det R = +1). Batched over leading dimensions; zero weights ignore a point (used for padding).

    Args:
        src: (..., C, 3) source points, metres.
        ref: (..., C, 3) reference points, metres (same shape).
        weights: (..., C) non-negative weights; None = all ones.
        return_valid: also return the (...) bool mask of problems that had >= 3 points with non-zero
            weight. Degenerate batch entries get R = I, t = 0.

    Returns:
        R: (..., 3, 3) float64 rotation, t: (..., 3) float64 translation in metres, mapping src to
        ref; plus ``valid`` when ``return_valid``.

    Raises:
        RegistrationError: bad shapes / NaN / negative weights; and, for a single unbatched (C, 3)
        problem without ``return_valid``, fewer than 3 points with non-zero weight.
    """
    src, ref, w = _kabsch_inputs(src, ref, weights)
    num_support = np.count_nonzero(w > 0, axis=-1)
    valid = num_support >= 3
    if src.ndim == 2 and not return_valid and not valid:
        raise RegistrationError(
            f"weighted_kabsch: needs at least 3 points with non-zero weight, got {int(num_support)} (of {src.shape[0]})"
        )
    R, t = _kabsch_solve(src, ref, w)
    if not np.all(valid):
        R = np.where(valid[..., None, None], R, np.eye(3))
        t = np.where(valid[..., None], t, 0.0)
    if return_valid:
        return R, t, np.asarray(valid)
    return R, t


def _kabsch_inputs(
    src: np.ndarray, ref: np.ndarray, weights: np.ndarray | None
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """``src``, ``ref`` (..., C, 3) and the weights (..., C) as float64, checked (shapes, NaN, sign)."""
    src = _float_array(src, "src")
    ref = _float_array(ref, "ref")
    if src.ndim < 2 or src.shape[-1] != 3:
        raise RegistrationError(f"src: expected an (..., C, 3) array, got shape {src.shape}")
    if ref.shape != src.shape:
        raise RegistrationError(f"ref: expected the same shape as src {src.shape}, got {ref.shape}")
    if weights is None:
        return src, ref, np.ones(src.shape[:-1], dtype=np.float64)
    w = _float_array(weights, "weights")
    if w.shape != src.shape[:-1]:
        raise RegistrationError(f"weights: expected shape {src.shape[:-1]}, got {w.shape}")
    if (w < 0).any():
        raise RegistrationError(f"weights: must be >= 0, got {int((w < 0).sum())} negative values")
    return src, ref, w


def _kabsch_solve(src: np.ndarray, ref: np.ndarray, w: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """R (..., 3, 3), t (..., 3) from the SVD of the weighted cross-covariance, reflection fixed."""
    # Normalise the weights per problem (better conditioned, and a zero total stays harmless).
    w_sum = w.sum(axis=-1, keepdims=True)
    wn = np.divide(w, w_sum, out=np.zeros_like(w), where=w_sum > 0)[..., None]  # (..., C, 1)
    src_c = (wn * src).sum(axis=-2)  # (..., 3)
    ref_c = (wn * ref).sum(axis=-2)
    src0 = src - src_c[..., None, :]
    ref0 = ref - ref_c[..., None, :]
    H = np.swapaxes(src0 * wn, -1, -2) @ ref0  # (..., 3, 3) = sum_c w_c src0_c ref0_c^T

    U, _, Vt = np.linalg.svd(H)
    V = np.swapaxes(Vt, -1, -2)
    Ut = np.swapaxes(U, -1, -2)
    # Reflection fix: flip the axis of the smallest singular value when V U^T is a reflection.
    d = np.sign(np.linalg.det(V @ Ut))
    d = np.where(d == 0, 1.0, d)
    D = np.broadcast_to(np.eye(3), H.shape).copy()
    D[..., 2, 2] = d
    R = V @ D @ Ut
    t = ref_c - (R @ src_c[..., None])[..., 0]
    return R, t


# --------------------------------------------------------------------------------------------------
# local-to-global registration


@dataclass(frozen=True)
class LGRResult:
    """Outcome of :func:`local_to_global_registration`.

    Attributes:
        T: (4, 4) float64 estimated transform, src -> ref (identity when not successful and no
            hypothesis could be formed).
        success: True when a transform was refined on >= 3 inliers.
        inlier_count: number of correspondences within ``acceptance_radius`` under ``T``.
        inlier_mask: (C,) bool, which correspondences are inliers under ``T``.
        inlier_ratio: inlier_count / C (0 when C == 0); a simple confidence.
        num_correspondences: C.
        num_hypotheses: patch-pair hypotheses evaluated (1 for the all-correspondence fallback).
        best_patch: patch index of the winning hypothesis, -1 for the fallback or a failure.
        best_hypothesis_inliers: inlier count of the winning hypothesis before refinement.
        used_fallback: no patch pair had enough correspondences; all were used as one hypothesis.
        refinement_steps: weighted-Kabsch refinements actually run (stops early at a fixed point).
        message: human-readable status.
    """

    T: np.ndarray
    success: bool
    inlier_count: int
    inlier_mask: np.ndarray
    inlier_ratio: float
    num_correspondences: int
    num_hypotheses: int
    best_patch: int = -1
    best_hypothesis_inliers: int = 0
    used_fallback: bool = False
    refinement_steps: int = 0
    message: str = ""

    @property
    def R(self) -> np.ndarray:
        """(3, 3) rotation block of ``T``."""
        return self.T[:3, :3]

    @property
    def t(self) -> np.ndarray:
        """(3,) translation of ``T``, metres."""
        return self.T[:3, 3]


def _unpack_correspondences(
    corr: Correspondences | Sequence[np.ndarray | None],
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Correspondences or (ref_points, src_points[, scores[, patch_index]]) -> validated arrays."""
    if isinstance(corr, Correspondences):
        ref, src, scores, patch = corr.ref_points, corr.src_points, corr.scores, corr.patch_index
    elif isinstance(corr, (tuple, list)) and 2 <= len(corr) <= 4:
        ref, src = corr[0], corr[1]
        scores = corr[2] if len(corr) > 2 else None
        patch = corr[3] if len(corr) > 3 else None
    else:
        raise RegistrationError(
            "corr: expected a Correspondences or a tuple (ref_points, src_points[, scores[, patch_index]]), "
            f"got {type(corr).__name__}"
        )
    ref = _float_array(ref, "ref_points")
    src = _float_array(src, "src_points")
    if ref.ndim != 2 or ref.shape[1] != 3:
        raise RegistrationError(f"ref_points: expected a (C, 3) array, got shape {ref.shape}")
    if src.shape != ref.shape:
        raise RegistrationError(f"src_points: expected shape {ref.shape} like ref_points, got {src.shape}")
    c = ref.shape[0]
    if scores is None:
        scores = np.ones(c, dtype=np.float64)
    else:
        scores = _float_array(scores, "scores")
        if scores.shape != (c,):
            raise RegistrationError(f"scores: expected shape ({c},), got {scores.shape}")
        if (scores < 0).any():
            raise RegistrationError("scores: must be >= 0 (they weight the Kabsch fits)")
    if patch is None:
        patch = np.zeros(c, dtype=np.int64)
    else:
        patch = np.asarray(patch)
        if patch.shape != (c,) or not np.issubdtype(patch.dtype, np.integer):
            raise RegistrationError(
                f"patch_index: expected an integer array of shape ({c},), got {patch.dtype} {patch.shape}"
            )
        patch = patch.astype(np.int64, copy=False)
    return ref, src, scores, patch


def _inlier_masks(R: np.ndarray, t: np.ndarray, src: np.ndarray, ref: np.ndarray, radius: float) -> np.ndarray:
    """(H, 3, 3), (H, 3), (C, 3), (C, 3) -> (H, C) bool: ||R src + t - ref|| < radius.

    The squared residual is expanded as ||s||^2 + ||r||^2 + ||t||^2 - 2 r.R s + 2 s.R^T t - 2 r.t,
    i.e. per-point terms plus one (C, 15) x (15, H) matrix product, instead of materialising the
    (H, C, 3) aligned points (10x faster for 256 hypotheses). In float64 the cancellation error is
    ~1e-16 of the squared coordinates, far below any sensible radius^2.
    """
    num_hyp, c = R.shape[0], src.shape[0]
    if c == 0 or num_hyp == 0:
        return np.zeros((num_hyp, c), dtype=bool)
    feats = np.concatenate([(ref[:, :, None] * src[:, None, :]).reshape(c, 9), src, ref], axis=1)  # (C, 15)
    Rt_t = np.einsum("hji,hj->hi", R, t)  # R^T t, (H, 3)
    coef = np.concatenate([-2.0 * R.reshape(num_hyp, 9), 2.0 * Rt_t, -2.0 * t], axis=1)  # (H, 15)
    base = np.einsum("ci,ci->c", src, src) + np.einsum("ci,ci->c", ref, ref)  # (C,)
    t2 = np.einsum("hi,hi->h", t, t)
    out = np.empty((num_hyp, c), dtype=bool)
    step = max(1, _SCORING_BLOCK // c)  # bounds the (H, C) float64 temporary
    for start in range(0, num_hyp, step):
        stop = min(num_hyp, start + step)
        sq = coef[start:stop] @ feats.T + base[None, :] + t2[start:stop, None]
        out[start:stop] = sq < radius * radius
    return out


def inlier_mask(T: np.ndarray, ref_points: np.ndarray, src_points: np.ndarray, radius: float) -> np.ndarray:
    """(C,) bool: ||R src + t - ref|| < ``radius`` (metres) under T (4, 4), for ref / src (C, 3) correspondences."""
    T = np.asarray(T, dtype=np.float64)
    return _inlier_masks(
        T[None, :3, :3],
        T[None, :3, 3],
        np.asarray(src_points, dtype=np.float64),
        np.asarray(ref_points, dtype=np.float64),
        float(radius),
    )[0]


def _patch_hypotheses(
    ref: np.ndarray, src: np.ndarray, scores: np.ndarray, patch: np.ndarray, min_count: int
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """One weighted-Kabsch hypothesis per patch with >= ``min_count`` correspondences.

    Returns (R (H, 3, 3), t (H, 3), patch id (H,)) for the hypotheses that are well posed.
    """
    ids, inverse, counts = np.unique(patch, return_inverse=True, return_counts=True)
    keep = counts >= min_count
    if not keep.any():
        return np.zeros((0, 3, 3)), np.zeros((0, 3)), np.zeros(0, dtype=np.int64)
    # Pack each kept patch's correspondences into a zero-weight-padded batch, vectorised:
    # position within the patch = rank after a stable sort by patch.
    hyp_of_group = np.cumsum(keep) - 1  # group -> hypothesis row (valid where keep)
    sel = np.flatnonzero(keep[inverse])
    group = inverse[sel]
    order = np.argsort(group, kind="stable")
    sel, group = sel[order], group[order]
    starts = np.concatenate(([0], np.cumsum(counts[keep])[:-1]))
    rows = hyp_of_group[group]
    pos = np.arange(sel.size) - starts[rows]
    num_hyp, width = int(keep.sum()), int(counts[keep].max())
    b_src = np.zeros((num_hyp, width, 3))
    b_ref = np.zeros((num_hyp, width, 3))
    b_w = np.zeros((num_hyp, width))
    b_src[rows, pos] = src[sel]
    b_ref[rows, pos] = ref[sel]
    b_w[rows, pos] = scores[sel]
    R, t, valid = weighted_kabsch(b_src, b_ref, b_w, return_valid=True)
    return R[valid], t[valid], ids[keep][valid]


def local_to_global_registration(
    corr: Correspondences | Sequence[np.ndarray | None],
    acceptance_radius: float = 0.1,
    correspondence_threshold: int = 3,
    num_refinement_steps: int = 5,
    correspondence_limit: int | None = None,
    raise_on_failure: bool = True,
) -> LGRResult:
    """GeoTransformer's local-to-global registration.

    1. Local: one weighted-Kabsch hypothesis (weights = scores) per patch pair with at least
       ``correspondence_threshold`` correspondences; if none has that many, all correspondences
       together form the single hypothesis.
    2. Global: each hypothesis is scored by its inlier count (residual < ``acceptance_radius``)
       over all correspondences (the top ``correspondence_limit`` by score, if given); the first
       best one wins.
    3. Refinement: ``num_refinement_steps`` times, weighted Kabsch on the inliers of the current
       estimate (weights = scores); stops early once the inlier set no longer changes.

    Args:
        corr: :class:`Correspondences`, or a tuple ``(ref_points (C, 3), src_points (C, 3)[, scores
            (C,)[, patch_index (C,)]])`` (scores default to 1, patch_index to a single patch).
        acceptance_radius: inlier radius in metres (GeoTransformer 3DMatch: 0.1); correspondence_threshold:
            minimum correspondences for a patch pair to give a hypothesis.
        num_refinement_steps: maximum refinement iterations (0 = keep the best hypothesis).
        correspondence_limit: optional cap on the verification set (highest scores kept).
        raise_on_failure: raise :class:`RegistrationError` when fewer than 3 correspondences (or
            weighted ones) are available; with False, return ``success=False`` and T = identity.

    Returns :class:`LGRResult`; its ``inlier_mask`` refers to all C input correspondences.
    """
    ref, src, scores, patch = _unpack_correspondences(corr)
    _check_lgr_settings(acceptance_radius, correspondence_threshold, num_refinement_steps, correspondence_limit)
    c = ref.shape[0]
    num_support = int(np.count_nonzero(scores > 0))
    if num_support < 3:
        return _too_few_correspondences(num_support, c, raise_on_failure)

    verif = _verification_set(scores, correspondence_limit)
    v_ref, v_src, v_scores = ref[verif], src[verif], scores[verif]
    R_h, t_h, hyp_patch, used_fallback = _hypotheses(ref, src, scores, patch, int(correspondence_threshold))
    best, hyp_counts, inliers = _best_hypothesis(R_h, t_h, v_src, v_ref, acceptance_radius)
    T0, steps = to_transform(R_h[best], t_h[best]), int(num_refinement_steps)
    T, inliers, steps_run, degenerate = _refine(T0, inliers, v_src, v_ref, v_scores, acceptance_radius, steps)
    final_mask = _inlier_masks(T[None, :3, :3], T[None, :3, 3], src, ref, acceptance_radius)[0]
    count = int(final_mask.sum())
    return LGRResult(
        T=T,
        success=count >= 3 and not degenerate,
        inlier_count=count,
        inlier_mask=final_mask,
        inlier_ratio=count / c,
        num_correspondences=c,
        num_hypotheses=int(R_h.shape[0]),
        best_patch=int(hyp_patch[best]),
        best_hypothesis_inliers=int(hyp_counts[best]),
        used_fallback=used_fallback,
        refinement_steps=steps_run,
        message=_status_message(count, c, degenerate, int(np.count_nonzero(v_scores * inliers)), acceptance_radius),
    )


def _too_few_correspondences(num_support: int, c: int, raise_on_failure: bool) -> LGRResult:
    """The unsuccessful :class:`LGRResult` (T the identity) for fewer than 3 scored correspondences."""
    message = (
        f"local_to_global_registration: needs at least 3 correspondences with a positive score, "
        f"got {num_support} (of {c})"
    )
    if raise_on_failure:
        raise RegistrationError(message)
    return LGRResult(
        T=np.eye(4),
        success=False,
        inlier_count=0,
        inlier_mask=np.zeros(c, dtype=bool),
        inlier_ratio=0.0,
        num_correspondences=c,
        num_hypotheses=0,
        message=message,
    )


def _check_lgr_settings(
    acceptance_radius: float, correspondence_threshold: int, num_refinement_steps: int, correspondence_limit: int | None
) -> None:
    """:class:`RegistrationError` for a setting of :func:`local_to_global_registration` out of range."""
    if not (np.isfinite(acceptance_radius) and acceptance_radius > 0):
        raise RegistrationError(f"acceptance_radius: expected a positive distance in metres, got {acceptance_radius!r}")
    for name, value, low in (
        ("correspondence_threshold", correspondence_threshold, 1),
        ("num_refinement_steps", num_refinement_steps, 0),
    ):
        if isinstance(value, bool) or not isinstance(value, (int, np.integer)) or value < low:
            raise RegistrationError(f"{name}: expected an integer >= {low}, got {value!r}")
    if correspondence_limit is not None and (
        isinstance(correspondence_limit, bool)
        or not isinstance(correspondence_limit, (int, np.integer))
        or correspondence_limit < 3
    ):
        raise RegistrationError(f"correspondence_limit: expected None or an integer >= 3, got {correspondence_limit!r}")


def _verification_set(scores: np.ndarray, correspondence_limit: int | None) -> np.ndarray:
    """Indices (ascending) of the correspondences hypotheses are scored on: all, or GeoTransformer's
    ``correspondence_limit`` highest-scoring ones."""
    c = scores.shape[0]
    if correspondence_limit is not None and c > correspondence_limit:
        return np.sort(np.argsort(-scores, kind="stable")[:correspondence_limit])
    return np.arange(c)


def _hypotheses(
    ref: np.ndarray, src: np.ndarray, scores: np.ndarray, patch: np.ndarray, min_count: int
) -> tuple[np.ndarray, np.ndarray, np.ndarray, bool]:
    """Hypothesis generation: one per patch pair with >= ``min_count`` correspondences
    (:func:`_patch_hypotheses`), or, when there is none, all correspondences as one (patch id -1).

    Returns (R (H, 3, 3), t (H, 3), patch id (H,), whether the all-correspondence fallback was used).
    """
    R_h, t_h, hyp_patch = _patch_hypotheses(ref, src, scores, patch, min_count)
    if R_h.shape[0] > 0:
        return R_h, t_h, hyp_patch, False
    R0, t0 = weighted_kabsch(src, ref, scores)
    return R0[None], t0[None], np.array([-1], dtype=np.int64), True


def _best_hypothesis(
    R_h: np.ndarray, t_h: np.ndarray, v_src: np.ndarray, v_ref: np.ndarray, radius: float
) -> tuple[int, np.ndarray, np.ndarray]:
    """Scoring: (index of the first hypothesis with the most inliers on the verification set,
    inlier count of every hypothesis (H,), the winner's inlier mask)."""
    hyp_inliers = _inlier_masks(R_h, t_h, v_src, v_ref, radius)
    hyp_counts = hyp_inliers.sum(axis=1)
    best = int(np.argmax(hyp_counts))  # first maximum: deterministic
    return best, hyp_counts, hyp_inliers[best]


def _refine(
    T: np.ndarray,
    inliers: np.ndarray,
    v_src: np.ndarray,
    v_ref: np.ndarray,
    v_scores: np.ndarray,
    radius: float,
    max_steps: int,
) -> tuple[np.ndarray, np.ndarray, int, bool]:
    """Refinement: up to ``max_steps`` weighted-Kabsch fits on the current inliers (weights = scores).

    Returns (T, the inliers the last fit used, steps run, degenerate). Stops early at a fixed point
    (the inlier set no longer changes); ``degenerate`` when fewer than 3 weighted inliers were left
    to fit, in which case the current estimate is kept.
    """
    steps_run = 0
    for _ in range(max_steps):
        w = v_scores * inliers
        if np.count_nonzero(w) < 3:
            return T, inliers, steps_run, True  # cannot refine on < 3 inliers; keep the current estimate
        R, t = weighted_kabsch(v_src, v_ref, w)
        T = to_transform(R, t)
        steps_run += 1
        new_inliers = _inlier_masks(R[None], t[None], v_src, v_ref, radius)[0]
        if np.array_equal(new_inliers, inliers):
            break  # fixed point: the next fit would use the same weights
        inliers = new_inliers
    return T, inliers, steps_run, False


def _status_message(count: int, c: int, degenerate: bool, weighted_inliers: int, radius: float) -> str:
    """The :class:`LGRResult` message for ``count`` final inliers of ``c``."""
    if count >= 3 and not degenerate:
        return f"ok: {count} of {c} correspondences are inliers"
    if degenerate:
        return (
            f"best hypothesis has only {weighted_inliers} weighted inliers "
            f"(< 3) within {radius} m; the transform is unreliable"
        )
    return f"only {count} inliers within {radius} m; the transform is unreliable"
