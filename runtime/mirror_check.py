"""Handedness of the learned correspondences: do they fit a mirror image better than a rigid motion?

A camera never sees a mirror image, but a pair of frames can look like one: a view against its
reflection (the verifier's hardest calibration negatives), left and right halves of a symmetric
room, a shelf and its mirror-built twin. Image features such as DINOv2's are trained with horizontal
flips and match a view with its reflection about as well as with itself, so the correspondences of
such a pair are consistent - with an *improper* orthogonal transform (a rotation times a reflection,
det = -1), not with a rigid one. A rigid motion can still meet a near-symmetric reflected scene well
enough to pass every test under the pose; this check asks the correspondences instead, before any
pose: the best inlier support of a rigid motion against that of a reflection.

Both are found the same way (a RANSAC over three-point samples of the most confident
correspondences, the Kabsch solution with det = +1 or -1), so that the ratio compares like with
like; a fixed seed makes it deterministic. Near-planar scenes (a desk) fit a reflection through
their plane almost as well as the right motion, so the ratio is evidence to weigh, not a rule: the
verifier (:mod:`runtime.verifier`) weighs it as ``log_mirror_rigid``.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

MAX_CORRESPONDENCES = 1000  # the most confident correspondences the check reads
SAMPLES = 1000  # three-point samples per handedness
PRESCORE_POINTS = 100  # every sample is first scored on this many correspondences ...
KEEP_SAMPLES = 50  # ... and the best of them on all (a preemptive RANSAC: a tenth of the work)
SEED = 0


@dataclass(frozen=True)
class MirrorSupport:
    """Best inlier counts of the two hypotheses over the same correspondences.

    Attributes:
        rigid: correspondences within the radius under the best rotation + translation.
        mirror: the same under the best reflection + translation.
    """

    rigid: int
    mirror: int

    @property
    def log_ratio(self) -> float:
        """log((mirror + 1) / (rigid + 1)): > 0 where a reflection explains the matches better."""
        return float(np.log((self.mirror + 1.0) / (self.rigid + 1.0)))


def _kabsch(src: np.ndarray, ref: np.ndarray) -> dict[int, tuple[np.ndarray, np.ndarray]]:
    """Batched least-squares orthogonal fits of (S, k, 3) ``src`` onto ``ref``: handedness (+1 rigid,
    -1 reflection) -> ((S, 3, 3) R with that det(R), (S, 3) t); one SVD serves both."""
    sc, rc = src.mean(axis=1, keepdims=True), ref.mean(axis=1, keepdims=True)
    U, _, Vt = np.linalg.svd(np.matmul((src - sc).transpose(0, 2, 1), ref - rc))
    V, Ut = Vt.transpose(0, 2, 1), U.transpose(0, 2, 1)
    proper = np.sign(np.linalg.det(V @ Ut))
    out = {}
    for handedness in (+1, -1):
        D = np.zeros((len(src), 3, 3))
        D[:, 0, 0] = D[:, 1, 1] = 1.0
        D[:, 2, 2] = handedness * proper
        R = V @ D @ Ut
        out[handedness] = (R, rc[:, 0] - np.einsum("sij,sj->si", R, sc[:, 0]))
    return out


def _inliers(R: np.ndarray, t: np.ndarray, src: np.ndarray, ref: np.ndarray, radius: float) -> np.ndarray:
    """(S,) counts of (n, 3) correspondences within ``radius`` under each of S transforms (R (S, 3, 3)
    orthogonal, t (S, 3))."""
    # |R s + t - r|^2 = |s|^2 + |t|^2 + |r|^2 + 2 t.(R s) - 2 r.t - 2 r.(R s), with |R s| = |s|: three
    # (n, k) x (k, S) products instead of S transformed copies of the cloud
    outer = (ref[:, :, None] * src[:, None, :]).reshape(len(src), 9)  # r_i s_j
    Rt_t = np.einsum("sij,si->sj", R, t)  # R^T t
    d2 = (
        (src * src).sum(1)[:, None]
        + (ref * ref).sum(1)[:, None]
        + (t * t).sum(1)[None]
        + 2.0 * (src @ Rt_t.T - ref @ t.T - outer @ R.reshape(len(R), 9).T)
    )
    return (d2 < radius * radius).sum(axis=0)


def _best_support(R: np.ndarray, t: np.ndarray, src: np.ndarray, ref: np.ndarray, radius: float) -> int:
    pre = np.linspace(0, len(src) - 1, min(PRESCORE_POINTS, len(src))).astype(np.intp)
    best = np.argsort(_inliers(R, t, src[pre], ref[pre], radius))[-KEEP_SAMPLES:]
    return int(_inliers(R[best], t[best], src, ref, radius).max())


def mirror_support(
    ref_points: np.ndarray, src_points: np.ndarray, scores: np.ndarray, radius_m: float
) -> MirrorSupport:
    """How well the correspondences fit a rigid motion and a reflection.

    Args:
        ref_points, src_points: (C, 3) corresponding points in metres, each in its camera's frame.
        scores: (C,) matching confidences; the :data:`MAX_CORRESPONDENCES` highest are read.
        radius_m: a correspondence is an inlier within this residual (the bundle's acceptance radius).
    """
    ref = np.asarray(ref_points, np.float64)
    src = np.asarray(src_points, np.float64)
    if len(ref) < 3:
        return MirrorSupport(0, 0)
    top = np.argsort(-np.asarray(scores, np.float64), kind="stable")[:MAX_CORRESPONDENCES]
    ref, src = ref[top], src[top]
    samples = np.random.default_rng(SEED).integers(0, len(ref), size=(SAMPLES, 3))
    fits = _kabsch(src[samples], ref[samples])
    return MirrorSupport(
        rigid=_best_support(*fits[+1], src, ref, radius_m),
        mirror=_best_support(*fits[-1], src, ref, radius_m),
    )
