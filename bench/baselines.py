"""Classical registration baselines on RGB-D pairs: FPFH + RANSAC, FPFH + RANSAC + ICP, SIFT + RANSAC.

Every baseline is ``fn(ref_color, ref_depth, src_color, src_depth, K) -> BaselineResult`` with colour
(H, W, 3) uint8 BGR, depth (H, W) float32 metres and K (3, 3); ``T`` maps source points into the
reference frame (p_ref = R p_src + t).

* :func:`fpfh`: the Open3D global-registration tutorial's recipe ("Global registration",
  ``registration_ransac_based_on_feature_matching``) on the back-projected depth: voxel downsample
  (2.5 cm, the benchmark's voxel; the tutorial's 5 cm is meant for fused scenes), normals
  (hybrid search, radius 2 x voxel, 30 neighbours, oriented towards the camera: a single depth view
  knows where its camera is and consistent orientation makes FPFH comparable across views), FPFH
  (radius 5 x voxel, 100 neighbours), RANSAC with mutual filtering (the tutorial's setting),
  max correspondence distance 1.5 x voxel, point-to-point estimation, ``ransac_n`` 3, checkers edge
  length 0.9 + distance 1.5 x voxel, ``RANSACConvergenceCriteria(100000, 0.999)``; Open3D's RNG
  is seeded (``o3d.utility.random.seed``). Its RANSAC runs in OpenMP threads, so bit-identical
  results across thread counts are not guaranteed even when seeded.
* :func:`fpfh_icp`: the same, refined by point-to-plane ICP on the voxelised clouds with max
  correspondence distance 1.0 x voxel (2.5 cm: on clouds with 2.5 cm spacing the tutorial's
  0.4 x voxel would leave most points without a partner), 30 iterations.
* :func:`sift`: OpenCV SIFT on the grey images, Lowe ratio test 0.75, matched keypoints lifted to 3D
  with the depth at the nearest pixel (invalid depth rejected), then :func:`rigid_ransac` (our own
  3-point Kabsch RANSAC, fixed seed, 5 cm inlier threshold, refit on the inliers).

Correspondences returned for the IR / FMR metrics are the *putative* matches a method registers from
(FPFH mutual nearest neighbours in feature space; SIFT ratio-test matches with valid depth), not the
RANSAC inliers, which would make IR trivially high.

Threads: Open3D has no thread setter; it reads ``OMP_NUM_THREADS`` when its OpenMP runtime starts,
so the benchmark sets it (:func:`core.threads.pin_threads`) before Open3D is first imported, which
this module does lazily. OpenCV is pinned with ``cv2.setNumThreads``.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from dinoreg_edge.core.depth import depth_to_points
from dinoreg_edge.errors import InputError
from dinoreg_edge.runtime.classical import ClassicalSettings, FpfhCloud, fpfh_cloud, fpfh_ransac, open3d
from dinoreg_edge.runtime.lgr import weighted_kabsch

DEFAULT_VOXEL = 0.025
SIFT_RATIO = 0.75
SIFT_RANSAC_THRESHOLD = 0.05
ICP_DISTANCE_FACTOR = 1.0


@dataclass
class BaselineResult:
    """``T`` (4, 4) src -> ref (identity when failed); ``correspondences`` (ref (C, 3), src (C, 3)) or None.

    ``ms`` is the wall time of the registration itself (images in memory -> T); extracting the
    putative correspondences for the metrics is not counted when the method does not need them.
    """

    T: np.ndarray
    correspondences: tuple[np.ndarray, np.ndarray] | None
    ms: float
    status: str = "ok"
    reason: str = ""
    info: dict[str, Any] = field(default_factory=dict)


def _o3d():
    return open3d()  # lazily, so the benchmark can pin OMP_NUM_THREADS first


def _check_pair(ref_depth: np.ndarray, src_depth: np.ndarray, K: np.ndarray) -> None:
    for name, d in (("ref_depth", ref_depth), ("src_depth", src_depth)):
        if np.asarray(d).ndim != 2:
            raise InputError(f"{name}: expected an (H, W) depth map in metres, got shape {np.shape(d)}")
    if np.shape(K) != (3, 3):
        raise InputError(f"K: expected a 3x3 camera matrix, got shape {np.shape(K)}")


# --------------------------------------------------------------------------------------------------
# FPFH


def _fpfh_cloud(depth: np.ndarray, K: np.ndarray, voxel: float) -> FpfhCloud:
    """The depth image back-projected, voxelised, with normals and FPFH (the runtime's own recipe)."""
    return fpfh_cloud(depth_to_points(depth, K), voxel)


def _feats(cloud: FpfhCloud) -> np.ndarray:
    """(N, 33) float64 FPFH features of ``cloud``."""
    return np.asarray(cloud.feature.data).T.copy()


def feature_matches(ref_feats: np.ndarray, src_feats: np.ndarray, mutual: bool = True) -> tuple[np.ndarray, np.ndarray]:
    """Nearest neighbours in feature space: (ref indices (C,), src indices (C,)); ``mutual`` keeps mutual NNs."""
    from scipy.spatial import cKDTree

    if ref_feats.shape[0] == 0 or src_feats.shape[0] == 0:
        return np.zeros(0, np.int64), np.zeros(0, np.int64)
    _, ref_of_src = cKDTree(ref_feats).query(src_feats, k=1)
    src_idx = np.arange(src_feats.shape[0])
    if mutual:
        _, src_of_ref = cKDTree(src_feats).query(ref_feats, k=1)
        keep = src_of_ref[ref_of_src] == src_idx
        src_idx = src_idx[keep]
        ref_of_src = ref_of_src[keep]
    return np.asarray(ref_of_src, np.int64), np.asarray(src_idx, np.int64)


def _fpfh_register(ref_depth, src_depth, K, voxel, mutual_filter, seed, max_iterations, confidence):
    ref = _fpfh_cloud(ref_depth, K, voxel)
    src = _fpfh_cloud(src_depth, K, voxel)
    settings = ClassicalSettings(voxel_m=voxel, max_iterations=max_iterations, confidence=confidence, seed=seed)
    return ref, src, fpfh_ransac(ref, src, settings, mutual_filter)


def _fpfh_corr(ref: FpfhCloud, src: FpfhCloud, mutual: bool) -> tuple[np.ndarray, np.ndarray]:
    ri, si = feature_matches(_feats(ref), _feats(src), mutual)
    return ref.points[ri], src.points[si]


def fpfh(
    ref_color: np.ndarray | None,
    ref_depth: np.ndarray,
    src_color: np.ndarray | None,
    src_depth: np.ndarray,
    K: np.ndarray,
    voxel: float = DEFAULT_VOXEL,
    mutual_filter: bool = True,
    seed: int = 0,
    max_iterations: int = 100000,
    confidence: float = 0.999,
) -> BaselineResult:
    """FPFH + RANSAC (Open3D tutorial settings; see the module docstring). Colour is not used."""
    _check_pair(ref_depth, src_depth, K)
    t0 = time.perf_counter()
    ref, src, result = _fpfh_register(ref_depth, src_depth, K, voxel, mutual_filter, seed, max_iterations, confidence)
    ms = (time.perf_counter() - t0) * 1e3
    corr = _fpfh_corr(ref, src, mutual_filter)
    return BaselineResult(
        result.T,
        corr,
        ms,
        "ok" if result.found else "failed",
        "" if result.found else "RANSAC found fewer than 3 inliers",
        {
            "fitness": result.fitness,
            "inlier_rmse": result.inlier_rmse,
            "ransac_inliers": result.inliers,
            "points": list(result.points),
        },
    )


def fpfh_icp(
    ref_color: np.ndarray | None,
    ref_depth: np.ndarray,
    src_color: np.ndarray | None,
    src_depth: np.ndarray,
    K: np.ndarray,
    voxel: float = DEFAULT_VOXEL,
    mutual_filter: bool = True,
    seed: int = 0,
    max_iterations: int = 100000,
    confidence: float = 0.999,
    icp_distance: float | None = None,
    icp_iterations: int = 30,
) -> BaselineResult:
    """FPFH + RANSAC, then point-to-plane ICP (max distance ``icp_distance``, default 1.0 x voxel)."""
    _check_pair(ref_depth, src_depth, K)
    o3d = _o3d()
    reg = o3d.pipelines.registration
    t0 = time.perf_counter()
    ref, src, result = _fpfh_register(ref_depth, src_depth, K, voxel, mutual_filter, seed, max_iterations, confidence)
    dist = ICP_DISTANCE_FACTOR * voxel if icp_distance is None else float(icp_distance)
    icp = reg.registration_icp(
        src.pcd,
        ref.pcd,
        dist,
        result.T,
        reg.TransformationEstimationPointToPlane(),
        reg.ICPConvergenceCriteria(max_iteration=int(icp_iterations)),
    )
    ms = (time.perf_counter() - t0) * 1e3
    corr = _fpfh_corr(ref, src, mutual_filter)
    T = np.asarray(icp.transformation, dtype=np.float64).copy()
    return BaselineResult(
        T,
        corr,
        ms,
        "ok" if result.found else "failed",
        "" if result.found else "RANSAC found fewer than 3 inliers",
        {
            "ransac_fitness": result.fitness,
            "icp_fitness": float(icp.fitness),
            "icp_inlier_rmse": float(icp.inlier_rmse),
            "icp_distance": dist,
        },
    )


# --------------------------------------------------------------------------------------------------
# SIFT


def rigid_ransac(
    src: np.ndarray,
    ref: np.ndarray,
    threshold: float = SIFT_RANSAC_THRESHOLD,
    iterations: int = 2000,
    seed: int = 0,
    refinements: int = 5,
) -> tuple[np.ndarray, np.ndarray]:
    """Rigid transform from putative 3D correspondences by 3-point RANSAC.

    Each hypothesis is a Kabsch fit on 3 distinct random correspondences (fixed seed); the one with
    the most correspondences within ``threshold`` (metres) wins and is refitted on its inliers until
    the inlier set stops changing (at most ``refinements`` times).

    Args:
        src, ref: (C, 3) corresponding points, metres (src in its frame, ref in its frame).

    Returns:
        T (4, 4) src -> ref (identity if C < 3) and the (C,) inlier mask under T.
    """
    src = np.asarray(src, np.float64)
    ref = np.asarray(ref, np.float64)
    if src.shape != ref.shape or src.ndim != 2 or src.shape[1] != 3:
        raise InputError(f"rigid_ransac: expected two (C, 3) arrays of the same shape, got {src.shape} and {ref.shape}")
    C = src.shape[0]
    T = np.eye(4)
    if C < 3:
        return T, np.zeros(C, bool)
    rng = np.random.default_rng(seed)
    samples = _distinct_triples(rng, C, iterations)
    R, t = weighted_kabsch(src[samples], ref[samples])
    best, best_count = 0, -1
    thr2 = threshold * threshold
    for start in range(0, iterations, 256):
        Rb, tb = R[start : start + 256], t[start : start + 256]
        pred = np.einsum("hij,cj->hci", Rb, src) + tb[:, None, :]
        counts = (((pred - ref[None]) ** 2).sum(-1) < thr2).sum(1)
        j = int(np.argmax(counts))
        if counts[j] > best_count:
            best, best_count = start + j, int(counts[j])
    Rb, tb = R[best], t[best]
    mask = (((src @ Rb.T + tb) - ref) ** 2).sum(1) < thr2
    for _ in range(refinements):
        if mask.sum() < 3:
            break
        Rb, tb = weighted_kabsch(src[mask], ref[mask])
        new = (((src @ Rb.T + tb) - ref) ** 2).sum(1) < thr2
        if np.array_equal(new, mask):
            break
        mask = new
    T[:3, :3], T[:3, 3] = Rb, tb
    return T, mask


def _distinct_triples(rng: np.random.Generator, C: int, n: int) -> np.ndarray:
    out = rng.integers(0, C, size=(n, 3))
    while True:
        bad = (out[:, 0] == out[:, 1]) | (out[:, 0] == out[:, 2]) | (out[:, 1] == out[:, 2])
        if not bad.any():
            return out
        out[bad] = rng.integers(0, C, size=(int(bad.sum()), 3))


def _lift(kps: list, depth: np.ndarray, K: np.ndarray, min_depth: float = 0.1, max_depth: float = 6.0):
    """Keypoints -> (points (N, 3) metres, valid (N,) bool) using the depth at the nearest pixel."""
    uv = np.array([kp.pt for kp in kps], dtype=np.float64).reshape(-1, 2)
    H, W = depth.shape
    ui = np.clip(np.rint(uv[:, 0]).astype(np.int64), 0, W - 1)
    vi = np.clip(np.rint(uv[:, 1]).astype(np.int64), 0, H - 1)
    z = depth[vi, ui].astype(np.float64)
    with np.errstate(invalid="ignore"):
        valid = np.isfinite(z) & (z >= min_depth) & (z <= max_depth)
    x = (uv[:, 0] - K[0, 2]) * z / K[0, 0]
    y = (uv[:, 1] - K[1, 2]) * z / K[1, 1]
    return np.stack([x, y, z], axis=1), valid


def sift(
    ref_color: np.ndarray,
    ref_depth: np.ndarray,
    src_color: np.ndarray,
    src_depth: np.ndarray,
    K: np.ndarray,
    ratio: float = SIFT_RATIO,
    threshold: float = SIFT_RANSAC_THRESHOLD,
    iterations: int = 2000,
    seed: int = 0,
) -> BaselineResult:
    """SIFT matches lifted to 3D + rigid RANSAC (see the module docstring)."""
    import cv2

    _check_pair(ref_depth, src_depth, K)
    for name, c, d in (("ref", ref_color, ref_depth), ("src", src_color, src_depth)):
        if c is None or np.asarray(c).ndim != 3 or np.asarray(c).shape[:2] != np.asarray(d).shape:
            raise InputError(
                f"sift: the {name} colour image must be (H, W, 3) and match its depth map "
                f"{np.shape(d)}, got {None if c is None else np.shape(c)}"
            )
    K = np.asarray(K, np.float64)
    t0 = time.perf_counter()
    detector = cv2.SIFT_create()
    kr, dr = detector.detectAndCompute(cv2.cvtColor(ref_color, cv2.COLOR_BGR2GRAY), None)
    ks, ds = detector.detectAndCompute(cv2.cvtColor(src_color, cv2.COLOR_BGR2GRAY), None)
    empty = (np.zeros((0, 3)), np.zeros((0, 3)))
    if dr is None or ds is None or len(kr) < 2 or len(ks) < 2:
        return BaselineResult(np.eye(4), empty, (time.perf_counter() - t0) * 1e3, "failed", "too few SIFT keypoints")
    knn = cv2.BFMatcher(cv2.NORM_L2).knnMatch(ds, dr, k=2)
    good = [m[0] for m in knn if len(m) == 2 and m[0].distance < ratio * m[1].distance]
    pr, vr = _lift(kr, ref_depth, K)
    ps, vs = _lift(ks, src_depth, K)
    ri = np.array([m.trainIdx for m in good], np.int64)
    si = np.array([m.queryIdx for m in good], np.int64)
    keep = vr[ri] & vs[si] if len(good) else np.zeros(0, bool)
    ref_pts, src_pts = pr[ri[keep]], ps[si[keep]]
    T, inliers = rigid_ransac(src_pts, ref_pts, threshold, iterations, seed)
    ms = (time.perf_counter() - t0) * 1e3
    ok = int(inliers.sum()) >= 3
    info = {
        "keypoints": [len(kr), len(ks)],
        "ratio_matches": len(good),
        "with_depth": int(keep.sum()),
        "ransac_inliers": int(inliers.sum()),
    }
    return BaselineResult(
        T if ok else np.eye(4),
        (ref_pts, src_pts),
        ms,
        "ok" if ok else "failed",
        "" if ok else f"only {int(inliers.sum())} RANSAC inliers among {int(keep.sum())} matches",
        info,
    )


BASELINES: dict[str, Callable[..., BaselineResult]] = {"fpfh": fpfh, "fpfh_icp": fpfh_icp, "sift": sift}


def get_baseline(name: str) -> Callable[..., BaselineResult]:
    """The baseline function called ``name`` (fpfh, fpfh_icp, sift)."""
    try:
        return BASELINES[name]
    except KeyError:
        raise InputError(f"unknown baseline {name!r}: choose one of {', '.join(BASELINES)}") from None
