"""Registration metrics of the 3DMatch / 3DLoMatch protocol as GeoTransformer computes them.

Definitions (GeoTransformer ``experiments/geotransformer.3dmatch.*/eval.py``, ``loss.py`` and
``geotransformer/utils/registration.py``; DINOReg reports the same four plus time):

* **PIR**, patch inlier ratio (GeoTransformer's coarse "precision"): the fraction of the selected
  superpoint pairs that are ground-truth patch correspondences. A patch is a superpoint plus its
  point-to-node partition of the fine points (at most ``point_limit``); a pair (i, j) is a ground
  truth correspondence when its patch overlap is > 0 (``eval.acceptance_overlap = 0``), the patch
  overlap being the mean over the two sides of the fraction of a patch's points that have a point of
  the other patch within ``PATCH_RADIUS`` = 0.05 m under the GT transform
  (``model.ground_truth_matching_radius``; ``get_node_correspondences``).
* **IR**, inlier ratio: fraction of point correspondences with ``||T_gt src - ref|| < 0.1 m``
  (``eval.acceptance_radius``).
* **FMR**, feature matching recall: fraction of pairs with IR >= 5 % (``inlier_ratio_threshold``).
* **RR**, registration recall: fraction of pairs with RMSE < 0.2 m, RMSE being the root mean
  square of ``||T_est p - T_gt p||`` over the source cloud voxelised at 2.5 cm. (The 3DMatch
  benchmark approximates this RMSE with the gt.info covariance; GeoTransformer's training-time
  evaluator uses the *mean* distance instead of the RMS: the RMS used here is >= that mean, so it
  is the stricter of the two.)
* **RRE** ``arccos((trace(R_gt^T R_est) - 1) / 2)`` in degrees, **RTE** ``||t_est - t_gt||`` in metres.
  GeoTransformer averages them over the *registered* pairs only (RMSE < 0.2 m); medians over all
  pairs are given too (they do not hide failures).
* **KITTI RR**: RRE < 5 deg and RTE < 2 m (GeoTransformer's KITTI protocol), reported per pair.
* **pass** (a fine registration): RRE < 2 deg and RTE < 0.05 m; what a demo pair must reach.

RR and pass are the only two recall definitions in the package (:func:`is_registered`,
:func:`passes`): the demo, the benchmarks, training validation and the quantization report all use them.

**Averaging.** GeoTransformer's 3DMatch evaluation (as Predator's) computes every metric per scene
and reports the mean of the scene means; :func:`summarize` gives that (``scene_mean``) and the plain
mean over pairs (``pair_mean``). With one scene they coincide.
"""

from __future__ import annotations

import statistics
from collections.abc import Iterable, Sequence
from dataclasses import asdict, dataclass
from typing import Any

import numpy as np

from dinoreg_edge.core.depth import depth_to_points
from dinoreg_edge.core.transforms import relative_rotation_error_deg, relative_translation_error, transform_points
from dinoreg_edge.core.voxel import voxel_subsample
from dinoreg_edge.errors import InputError

IR_RADIUS = 0.1  # m, inlier residual threshold (eval.acceptance_radius)
FMR_THRESHOLD = 0.05  # IR at or above this counts as a matched pair
RMSE_THRESHOLD = 0.2  # m, registration recall
PATCH_RADIUS = 0.05  # m, GT patch overlap radius (model.ground_truth_matching_radius)
RMSE_VOXEL = 0.025  # m, the source cloud the RMSE is computed on
KITTI_RRE_DEG = 5.0
KITTI_RTE_M = 2.0
PASS_RRE_DEG = 2.0  # a fine registration: what a demo pair must reach (DINOReg's "fine RR" bar)
PASS_RTE_M = 0.05

# The two recall definitions every command reports, named for what they are:
RR_DEFINITION = f"RMSE < {RMSE_THRESHOLD:g} m over the source cloud ({100 * RMSE_VOXEL:g} cm voxels)"
PASS_DEFINITION = f"RRE < {PASS_RRE_DEG:g} deg and RTE < {PASS_RTE_M:g} m"


def is_registered(rmse: float) -> bool:
    """RR: the pair counts as registered when its RMSE (:func:`registration_rmse`, metres) is < 0.2 m."""
    return bool(rmse < RMSE_THRESHOLD)


def passes(rre_deg: float, rte_m: float) -> bool:
    """pass: a fine registration, RRE < 2 degrees and RTE < 0.05 m."""
    return bool(rre_deg < PASS_RRE_DEG and rte_m < PASS_RTE_M)


__all__ = [
    "PairMetrics",
    "inlier_ratio",
    "registration_rmse",
    "rotation_translation_error",
    "gt_patch_correspondences",
    "patch_inlier_ratio",
    "patch_inlier_ratio_from_geometry",
    "pair_metrics",
    "summarize",
]


def _points(arr: Any, name: str) -> np.ndarray:
    a = np.asarray(arr, dtype=np.float64)
    if a.ndim != 2 or a.shape[1] != 3:
        raise InputError(f"{name}: expected an (N, 3) array of points, got shape {a.shape}")
    if not np.isfinite(a).all():
        raise InputError(f"{name}: contains NaN or inf")
    return a


def _transform(T: Any, name: str) -> np.ndarray:
    a = np.asarray(T, dtype=np.float64)
    if a.shape != (4, 4):
        raise InputError(f"{name}: expected a (4, 4) transform, got shape {a.shape}")
    if not np.isfinite(a).all():
        raise InputError(f"{name}: contains NaN or inf")
    return a


def inlier_ratio(ref_corr: np.ndarray, src_corr: np.ndarray, T_gt: np.ndarray, radius: float = IR_RADIUS) -> float:
    """IR: fraction of correspondences with ``||T_gt src - ref|| < radius``.

    Args:
        ref_corr, src_corr: (C, 3) corresponding points, metres, each in its own camera frame.
        T_gt: (4, 4) ground truth src -> ref.

    Returns:
        IR in [0, 1]; 0.0 for an empty set (a pair with no correct match).
    """
    ref = _points(ref_corr, "ref correspondences")
    src = _points(src_corr, "src correspondences")
    if ref.shape != src.shape:
        raise InputError(f"correspondences: ref {ref.shape} and src {src.shape} must have the same shape")
    if ref.shape[0] == 0:
        return 0.0
    res = np.linalg.norm(transform_points(_transform(T_gt, "T_gt"), src) - ref, axis=1)
    return float(np.mean(res < radius))


def rmse_source_cloud(depth: np.ndarray, K: np.ndarray) -> np.ndarray:
    """The cloud RR's RMSE is computed on: a source depth map (H, W) metres back-projected with K (3, 3)
    and voxelised at :data:`RMSE_VOXEL` -> (N, 3) float32 metres, source camera frame."""
    return voxel_subsample(depth_to_points(depth, K), RMSE_VOXEL)


def registration_rmse(src_points: np.ndarray, T_est: np.ndarray, T_gt: np.ndarray) -> float:
    """``sqrt(mean_p ||T_est p - T_gt p||^2)`` over the source cloud (N, 3) metres (voxelised at 2.5 cm)."""
    src = _points(src_points, "source cloud")
    if src.shape[0] == 0:
        raise InputError("source cloud: empty, the RMSE needs points")
    d = transform_points(_transform(T_est, "T_est"), src) - transform_points(_transform(T_gt, "T_gt"), src)
    return float(np.sqrt(np.mean(np.einsum("ij,ij->i", d, d))))


def rotation_translation_error(T_est: np.ndarray, T_gt: np.ndarray) -> tuple[float, float]:
    """(RRE degrees, RTE metres) of an estimate against the ground truth (both (4, 4) src -> ref)."""
    T_est = _transform(T_est, "T_est")
    T_gt = _transform(T_gt, "T_gt")
    return (
        float(relative_rotation_error_deg(T_est[:3, :3], T_gt[:3, :3])),
        float(relative_translation_error(T_est[:3, 3], T_gt[:3, 3])),
    )


# --------------------------------------------------------------------------------------------------
# patch inlier ratio


def gt_patch_correspondences(
    ref_nodes: np.ndarray,
    src_nodes: np.ndarray,
    ref_knn_points: np.ndarray,
    src_knn_points: np.ndarray,
    ref_knn_masks: np.ndarray,
    src_knn_masks: np.ndarray,
    T_gt: np.ndarray,
    radius: float = PATCH_RADIUS,
) -> tuple[np.ndarray, np.ndarray]:
    """Ground-truth patch correspondences and their overlaps (GeoTransformer's definition).

    Args:
        ref_nodes: (M, 3) reference superpoints, metres; src_nodes: (N, 3) source superpoints.
        ref_knn_points: (M, K, 3) points of each reference patch (padding rows arbitrary);
        src_knn_points: (N, K, 3).
        ref_knn_masks: (M, K) bool, True for real patch points; src_knn_masks: (N, K).
        T_gt: (4, 4) ground truth src -> ref.
        radius: point match radius, metres.

    Returns:
        indices (C, 2) int64 (ref, src) of the pairs with overlap > 0, in row-major order, and
        overlaps (C,) float64 = mean of the two sides' matched-point fractions.
    """
    ref_nodes = _points(ref_nodes, "ref_nodes")
    src_nodes = _points(src_nodes, "src_nodes")
    ref_knn = np.asarray(ref_knn_points, dtype=np.float64)
    src_knn = np.asarray(src_knn_points, dtype=np.float64)
    rm = np.asarray(ref_knn_masks, dtype=bool)
    sm = np.asarray(src_knn_masks, dtype=bool)
    M, N = ref_nodes.shape[0], src_nodes.shape[0]
    if ref_knn.ndim != 3 or ref_knn.shape[0] != M or ref_knn.shape[2] != 3 or rm.shape != ref_knn.shape[:2]:
        raise InputError(
            f"ref patches: expected ({M}, K, 3) points and ({M}, K) masks, got {ref_knn.shape} and {rm.shape}"
        )
    if src_knn.ndim != 3 or src_knn.shape[0] != N or src_knn.shape[2] != 3 or sm.shape != src_knn.shape[:2]:
        raise InputError(
            f"src patches: expected ({N}, K, 3) points and ({N}, K) masks, got {src_knn.shape} and {sm.shape}"
        )
    T = _transform(T_gt, "T_gt")
    src_nodes = transform_points(T, src_nodes)
    src_knn = transform_points(T, src_knn.reshape(-1, 3)).reshape(src_knn.shape)
    # enclosing-sphere prefilter: patches farther apart than their radii + radius cannot overlap
    r_ref = np.where(rm, np.linalg.norm(ref_knn - ref_nodes[:, None], axis=-1), 0.0).max(axis=1, initial=0.0)
    r_src = np.where(sm, np.linalg.norm(src_knn - src_nodes[:, None], axis=-1), 0.0).max(axis=1, initial=0.0)
    node_dist = np.linalg.norm(ref_nodes[:, None, :] - src_nodes[None, :, :], axis=-1)
    node_ok = rm.any(axis=1)[:, None] & sm.any(axis=1)[None, :]
    cand_r, cand_s = np.nonzero((r_ref[:, None] + r_src[None, :] + radius - node_dist > 0) & node_ok)
    if cand_r.size == 0:
        return np.zeros((0, 2), np.int64), np.zeros(0)
    overlaps = np.empty(cand_r.size)
    r2 = radius * radius
    for start in range(0, cand_r.size, 2048):  # bounded memory: 2048 x K x K distances at a time
        sl = slice(start, start + 2048)
        a, b = ref_knn[cand_r[sl]], src_knn[cand_s[sl]]
        ma, mb = rm[cand_r[sl]], sm[cand_s[sl]]
        d2 = ((a[:, :, None, :] - b[:, None, :, :]) ** 2).sum(-1)
        close = (d2 < r2) & ma[:, :, None] & mb[:, None, :]
        ref_frac = close.any(axis=2).sum(1) / np.maximum(ma.sum(1), 1)
        src_frac = close.any(axis=1).sum(1) / np.maximum(mb.sum(1), 1)
        overlaps[sl] = 0.5 * (ref_frac + src_frac)
    keep = overlaps > 0
    return np.stack([cand_r[keep], cand_s[keep]], axis=1).astype(np.int64), overlaps[keep]


def patch_inlier_ratio(superpoint_pairs: np.ndarray, gt_pairs: np.ndarray) -> float | None:
    """PIR: fraction of selected (ref, src) superpoint pairs (P, 2) found in the GT set (C, 2).

    Returns None when no pair was selected (PIR is undefined, not 0).
    """
    sel = (
        np.asarray(superpoint_pairs, dtype=np.int64).reshape(-1, 2)
        if np.size(superpoint_pairs)
        else np.zeros((0, 2), np.int64)
    )
    gt = np.asarray(gt_pairs, dtype=np.int64).reshape(-1, 2) if np.size(gt_pairs) else np.zeros((0, 2), np.int64)
    if sel.shape[0] == 0:
        return None
    gt_set = {(int(i), int(j)) for i, j in gt}
    return float(np.mean([(int(i), int(j)) in gt_set for i, j in sel]))


def patch_inlier_ratio_from_geometry(
    ref_geometry: Any, src_geometry: Any, superpoint_pairs: np.ndarray, T_gt: np.ndarray, radius: float = PATCH_RADIUS
) -> float | None:
    """PIR for two :class:`runtime.frame_geometry.FrameGeometry` objects (superpoints, fine points, patches).

    ``superpoint_pairs`` (P, 2) index ``ref_geometry.superpoints`` / ``src_geometry.superpoints``.
    """

    def patches(g):
        pad = np.concatenate([np.asarray(g.fine_points, np.float64), np.zeros((1, 3))])
        return pad[g.node_knn_indices], np.asarray(g.node_knn_masks, bool)

    rk, rmask = patches(ref_geometry)
    sk, smask = patches(src_geometry)
    gt, _ = gt_patch_correspondences(
        ref_geometry.superpoints, src_geometry.superpoints, rk, sk, rmask, smask, T_gt, radius
    )
    return patch_inlier_ratio(superpoint_pairs, gt)


# --------------------------------------------------------------------------------------------------
# per pair + aggregation


@dataclass
class PairMetrics:
    """Metrics of one registered pair (units: fractions 0-1, degrees, metres, milliseconds).

    ``IR`` / ``FMR`` are None when the method gives no correspondences (and ``PIR`` when it selects
    no superpoint pairs, e.g. classical baselines); ``RR`` / ``KITTI_RR`` are always defined.
    """

    name: str
    scene: str
    overlap: float | None
    bin: str | None
    status: str
    PIR: float | None
    IR: float | None
    FMR: bool | None
    num_correspondences: int | None
    RMSE: float
    RR: bool
    RRE: float
    RTE: float
    KITTI_RR: bool
    ms: float
    reason: str = ""
    passed: bool = False

    def to_row(self) -> dict[str, Any]:
        return asdict(self)


def pair_metrics(
    T_est: np.ndarray,
    T_gt: np.ndarray,
    src_cloud: np.ndarray,
    correspondences: tuple[np.ndarray, np.ndarray] | None = None,
    pir: float | None = None,
    ms: float = 0.0,
    name: str = "",
    scene: str = "scene",
    overlap: float | None = None,
    bin: str | None = None,
    status: str = "ok",
    reason: str = "",
) -> PairMetrics:
    """All per-pair metrics.

    Args:
        T_est, T_gt: (4, 4) src -> ref (a failed method passes its fallback, usually identity).
        src_cloud: (N, 3) source cloud in its camera frame, metres, voxelised at 2.5 cm (RMSE).
        correspondences: (ref (C, 3), src (C, 3)) or None.
        pir: PIR from :func:`patch_inlier_ratio` or None.
        status: 'ok' or 'failed'; a failed pair counts as neither registered nor passed.
    """
    rmse = registration_rmse(src_cloud, T_est, T_gt)
    rre, rte = rotation_translation_error(T_est, T_gt)
    ir = fmr = ncorr = None
    if correspondences is not None:
        ir = inlier_ratio(correspondences[0], correspondences[1], T_gt)
        fmr = ir >= FMR_THRESHOLD
        ncorr = int(np.asarray(correspondences[0]).shape[0])
    # a 'failed' result is never a registration, even when its fallback pose (identity) happens to
    # lie near the truth (a small motion): RR, KITTI RR and pass count answers, not fallbacks
    answered = status == "ok"
    return PairMetrics(
        name,
        scene,
        overlap,
        bin,
        status,
        pir,
        ir,
        fmr,
        ncorr,
        rmse,
        answered and is_registered(rmse),
        rre,
        rte,
        answered and bool(rre < KITTI_RRE_DEG and rte < KITTI_RTE_M),
        float(ms),
        reason,
        answered and passes(rre, rte),
    )


def _mean(values: Iterable[Any]) -> float | None:
    v = [float(x) for x in values if x is not None]
    return float(np.mean(v)) if v else None


def _median(values: Iterable[Any]) -> float | None:
    v = [float(x) for x in values if x is not None]
    return float(statistics.median(v)) if v else None


def _aggregate(rows: Sequence[PairMetrics]) -> dict[str, Any]:
    reg = [r for r in rows if r.RR]
    return {
        "n": len(rows),
        "PIR": _mean(r.PIR for r in rows),
        "IR": _mean(r.IR for r in rows),
        "FMR": _mean(None if r.FMR is None else float(r.FMR) for r in rows),
        "RR": _mean(float(r.RR) for r in rows),
        "pass": _mean(float(r.passed) for r in rows),
        "RRE": _mean(r.RRE for r in reg),  # over registered pairs (GeoTransformer)
        "RTE": _mean(r.RTE for r in reg),
        "RRE_median_registered": _median(r.RRE for r in reg),
        "RTE_median_registered": _median(r.RTE for r in reg),
        "RRE_median_all": _median(r.RRE for r in rows),
        "RTE_median_all": _median(r.RTE for r in rows),
        "RMSE_median_all": _median(r.RMSE for r in rows),
        "KITTI_RR": _mean(float(r.KITTI_RR) for r in rows),
        "ms_per_pair": _mean(r.ms for r in rows),
        "ms_median": _median(r.ms for r in rows),
        "failed": sum(r.status != "ok" for r in rows),
        # returned 'ok' with a pose that does not register the pair (what an acceptance rule must avoid)
        "ok_wrong": sum(r.status == "ok" and not r.RR for r in rows),
    }


def summarize(rows: Sequence[PairMetrics], by_scene: bool = True) -> dict[str, Any]:
    """Aggregate per-pair metrics.

    Returns:
        ``{"pair_mean": {...}, "scene_mean": {...} (by_scene), "per_scene": {scene: {...}}}``; each
        block has n, PIR, IR, FMR, RR (fractions), RRE / RTE (mean over registered pairs, deg / m,
        None if none registered), medians over registered and over all pairs, KITTI_RR, ms_per_pair.
        ``scene_mean`` is the mean of the per-scene values (the 3DMatch protocol's headline number);
        its ``n`` is the total pair count.
    """
    rows = list(rows)
    if not rows:
        raise InputError("summarize: no pair metrics to aggregate")
    out: dict[str, Any] = {"pair_mean": _aggregate(rows)}
    if by_scene:
        scenes: dict[str, list[PairMetrics]] = {}
        for r in rows:
            scenes.setdefault(r.scene, []).append(r)
        per = {s: _aggregate(v) for s, v in sorted(scenes.items())}
        counts = ("n", "failed", "ok_wrong")
        keys = [k for k in out["pair_mean"] if k not in counts]
        scene_mean: dict[str, Any] = {k: out["pair_mean"][k] for k in counts}
        for k in keys:
            scene_mean[k] = _mean(v[k] for v in per.values())
        out["scene_mean"] = scene_mean
        out["per_scene"] = per
    return out
