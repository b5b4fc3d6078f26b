"""Verified ICP refinement of a learned estimate (docs/design.md, step 10, after LGR).

LGR picks the best of its per-patch hypotheses by inlier count at the acceptance radius (0.1 m
indoors), from correspondences between *fine points* (6 cm apart with the default model): its
pose is as sharp as that grid and the matcher allow. Point-to-plane ICP on *dense* clouds
(:attr:`IcpSettings.cloud_voxel_m`, 1.5 cm: half the model's input voxel), coarse to fine
(acceptance radius -> positive radius -> half of it -> the cloud's voxel), then fits the surfaces
themselves.

Why not verify ICP by the learned correspondences alone (the first rule: keep ICP only when at
least as many learned correspondences lie within the positive radius under it as under LGR)?
LGR's pose is, by construction, the one that maximises exactly that count over the same
correspondences, so that rule nearly always kept LGR, also where dense ICP was several times closer
to the ground truth (docs/accuracy.md). The learned correspondences are therefore a *veto*: ICP is
kept unless it loses more than half of their support (it slid to another surface), or moves
further from the LGR pose than a registration error LGR can make (30 deg, 3 x the acceptance
radius), or is not finite. Either way :class:`IcpOutcome` records what happened and why.

Where ICP is not the better answer: on 7-Scenes frames ICP started *at* the ground truth drifts a
median 1.2 deg at 30-70 % overlap and 3.5 deg at 10-30 % (``bench/icp_from_ground_truth.py``):
the raw Kinect depth and the 7-Scenes poses disagree by about that much, and any ICP (Open3D's in
the FPFH + ICP baseline too) follows the depth.

The ICP is Open3D's ``registration_icp`` algorithm (point-to-plane Gauss-Newton on nearest
neighbours within the max distance, stopped when fitness and inlier RMSE change by < 1e-6), on
scipy's ``cKDTree``, which the runtime already uses: importing Open3D would load all of it into the
edge process, in memory, for one small step. The tests check it against Open3D.
"""

from __future__ import annotations

import functools
import time
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import numpy as np
from scipy.spatial import cKDTree

from dinoreg_edge.core.threads import kdtree_workers
from dinoreg_edge.core.transforms import transform_points
from dinoreg_edge.errors import InputError
from dinoreg_edge.runtime.lgr import inlier_mask

ICP_ITERATIONS = 30  # per distance; stops earlier once the fit changes < CONVERGENCE
NORMAL_NEIGHBOURS = 30  # max neighbours of the normal estimate (radius = the first ICP distance)
CONVERGENCE = 1e-6  # on fitness and on inlier RMSE (m), as Open3D's ICPConvergenceCriteria


@dataclass(frozen=True)
class IcpSettings:
    """ICP schedule, clouds and the veto rule.

    Attributes:
        distances_m: max correspondence distance of each ICP round, metres, coarse to fine.
        verify_radius_m: a learned correspondence supports a pose when its residual is below this.
        iterations: max ICP iterations per round.
        cloud_voxel_m: voxel of the dense clouds ICP runs on (None: the model's fine points).
        min_support_ratio: ICP is vetoed when its learned support is below this share of LGR's.
        max_rotation_deg, max_translation_m: ICP is vetoed when it moves further from the LGR pose.
        max_target_points, max_source_points: caps on the dense clouds (seeded random subsets),
            which bound the cost on large frames.
        min_step: a round also stops once a Gauss-Newton step is below this (radians and metres;
            3e-4: 0.017 deg and 0.3 mm), well inside any error that matters; None: Open3D's criterion
            only. Open3D's criterion alone rarely ends a round: one of 3000 points entering or
            leaving the pairing radius changes the fitness by 3e-4, and the last steps shrink slowly
            (1e-4 took 10-14 iterations in the last two rounds, 3e-4 takes 4-10).
    """

    distances_m: tuple[float, ...]
    verify_radius_m: float
    iterations: int = ICP_ITERATIONS
    cloud_voxel_m: float | None = None
    min_support_ratio: float = 1.0
    max_rotation_deg: float = float("inf")
    max_translation_m: float = float("inf")
    max_target_points: int = 8000
    max_source_points: int = 3000
    min_step: float | None = 3e-4

    def __post_init__(self) -> None:
        if not self.distances_m or not all(np.isfinite(d) and d > 0 for d in self.distances_m):
            raise InputError(f"ICP distances: expected positive distances in metres, got {self.distances_m!r}")
        if not (np.isfinite(self.verify_radius_m) and self.verify_radius_m > 0):
            raise InputError(f"ICP verify radius: expected a positive distance in metres, got {self.verify_radius_m!r}")
        if (
            isinstance(self.iterations, bool)
            or not isinstance(self.iterations, (int, np.integer))
            or self.iterations < 1
        ):
            raise InputError(f"ICP iterations: expected an integer >= 1, got {self.iterations!r}")
        if self.cloud_voxel_m is not None and not (np.isfinite(self.cloud_voxel_m) and self.cloud_voxel_m > 0):
            raise InputError(f"ICP cloud voxel: expected a positive size in metres or None, got {self.cloud_voxel_m!r}")
        if not 0.0 <= self.min_support_ratio <= 1.0:
            raise InputError(f"ICP min support ratio: expected a share in [0, 1], got {self.min_support_ratio!r}")

    @classmethod
    def for_model(
        cls, acceptance_radius: float, positive_radius: float, voxel_size: float | None = None
    ) -> IcpSettings:
        """The runtime's schedule from the model's radii and input voxel (metres).

        With ``voxel_size``: dense clouds at half of it, rounds (acceptance, positive, positive / 2,
        dense voxel), the veto rule of the module docstring. Without: the fine points, rounds
        (acceptance, positive) and ICP kept only with at least LGR's support (the first rule).
        """
        if voxel_size is None:
            return cls(
                distances_m=(float(acceptance_radius), float(positive_radius)), verify_radius_m=float(positive_radius)
            )
        dense = 0.5 * float(voxel_size)
        return cls(
            distances_m=(float(acceptance_radius), float(positive_radius), 0.5 * float(positive_radius), dense),
            verify_radius_m=float(positive_radius),
            cloud_voxel_m=dense,
            min_support_ratio=0.5,
            max_rotation_deg=30.0,
            max_translation_m=3.0 * float(acceptance_radius),
        )


@dataclass(frozen=True)
class IcpOutcome:
    """What the refinement did.

    Attributes:
        T: (4, 4) the pose kept (the ICP pose when ``accepted``, else the initial one).
        T_icp: (4, 4) the ICP pose, kept or not.
        accepted: whether the ICP pose was verified and kept.
        reason: why it was not kept ('' when accepted).
        support_initial, support_icp: learned correspondences within the verify radius under each pose.
        fitness: fraction of src points with a partner in the last round.
        inlier_rmse: RMSE of those partners, metres.
        ms: wall time, milliseconds.
    """

    T: np.ndarray
    T_icp: np.ndarray
    accepted: bool
    reason: str
    support_initial: int
    support_icp: int
    fitness: float
    inlier_rmse: float
    ms: float

    def to_json(self) -> dict[str, object]:
        return {
            "method": "icp",
            "accepted": bool(self.accepted),
            "reason": self.reason,
            "support_initial": int(self.support_initial),
            "support_icp": int(self.support_icp),
            "fitness": round(float(self.fitness), 4),
            "inlier_rmse_m": round(float(self.inlier_rmse), 5),
            "ms": round(float(self.ms), 3),
        }


def estimate_normals(
    points: np.ndarray,
    radius: float,
    max_nn: int = NORMAL_NEIGHBOURS,
    tree: cKDTree | None = None,
    workers: int = 2,
    rows: slice = slice(None),
) -> np.ndarray:
    """(N, 3) metres -> (N, 3) unit normals (sign arbitrary): smallest principal axis of each point's
    ``max_nn`` nearest neighbours within ``radius`` (itself included); zero where fewer than 3.

    ``rows``: only these points' normals, (R, 3) (each point's normal depends on the whole cloud
    but on no other normal, so a cloud's normals can be computed in parts, side by side).
    """
    tree = cKDTree(points) if tree is None else tree
    k = min(int(max_nn), len(points))
    query = points[rows]
    dist, idx = tree.query(query, k=k, distance_upper_bound=radius, workers=kdtree_workers(len(query), k, workers))
    dist, idx = dist.reshape(len(query), k), idx.reshape(len(query), k)
    valid = np.isfinite(dist)
    count = valid.sum(axis=1)
    idx = np.where(valid, idx, 0)
    n = np.maximum(count, 1).astype(np.float64)
    # neighbour offsets from the point itself (no cancellation), one (N, k) array per axis, zero
    # where there is no neighbour; the covariance from its six moments: (N, k) products instead of
    # an (N, k, 3) x (N, k, 3) contraction (45 -> 24 ms for an 8000-point ICP target)
    offsets = [np.where(valid, points[:, axis][idx] - query[:, axis, None], 0.0) for axis in range(3)]
    mean = [o.sum(axis=1) / n for o in offsets]
    cov = np.empty((len(query), 3, 3))
    for a in range(3):
        for b in range(a, 3):
            cov[:, a, b] = cov[:, b, a] = np.einsum("nk,nk->n", offsets[a], offsets[b]) / n - mean[a] * mean[b]
    _, vectors = np.linalg.eigh(cov)  # ascending eigenvalues
    normals = vectors[:, :, 0]
    normals[count < 3] = 0.0
    return normals


def _rotation_from_vector(w: np.ndarray) -> np.ndarray:
    """(3,) rotation vector, radians -> (3, 3) rotation (Rodrigues)."""
    angle = float(np.linalg.norm(w))
    if angle < 1e-12:
        return np.eye(3)
    k = w / angle
    K = np.array([[0.0, -k[2], k[1]], [k[2], 0.0, -k[0]], [-k[1], k[0], 0.0]])
    return np.eye(3) + np.sin(angle) * K + (1.0 - np.cos(angle)) * (K @ K)


@dataclass(frozen=True)
class _Fit:
    src_index: np.ndarray  # (P,) source rows with a partner within the max distance
    ref_index: np.ndarray  # (P,) their nearest ref rows
    fitness: float  # P / N_src
    rmse: float  # RMSE of the partner distances, metres (0 when P = 0)


def nearest_partners(tree: cKDTree, moved: np.ndarray, max_distance: float, workers: int) -> _Fit:
    """Each row of ``moved`` (N, 3) paired with its nearest tree point within ``max_distance`` (metres)."""
    dist, idx = tree.query(
        moved, k=1, distance_upper_bound=max_distance, workers=kdtree_workers(len(moved), 1, workers)
    )
    ok = np.isfinite(dist)
    n = int(ok.sum())
    return _Fit(np.flatnonzero(ok), idx[ok], n / len(moved), float(np.sqrt(np.mean(dist[ok] ** 2))) if n else 0.0)


def point_to_plane_icp(
    ref: np.ndarray,
    src: np.ndarray,
    T_init: np.ndarray,
    max_distance: float,
    iterations: int = ICP_ITERATIONS,
    ref_normals: np.ndarray | None = None,
    tree: cKDTree | None = None,
    workers: int = 2,
    min_step: float | None = None,
) -> tuple[np.ndarray, float, float]:
    """Point-to-plane ICP of src onto ref from ``T_init`` (the algorithm of Open3D's ``registration_icp``).

    Each iteration pairs every moved src point with its nearest ref point within ``max_distance``,
    then takes one Gauss-Newton step on sum ((R s + t - q) . n_q)^2 over the pairs; it stops after
    ``iterations`` steps or once fitness and inlier RMSE change by less than :data:`CONVERGENCE`.

    Args:
        ref, src: (N_r, 3), (N_s, 3) float64 points, metres. ref_normals: (N_r, 3) (estimated when None).
        T_init: (4, 4) initial src -> ref pose.
        max_distance: pairing distance, metres.
        min_step: also stop once a step rotates less than this (radians) and moves less than this
            (metres); None: Open3D's criterion only.

    Returns:
        (T (4, 4), fitness = paired fraction of src, inlier RMSE in metres), both measured at T.
    """
    tree = cKDTree(ref) if tree is None else tree
    normals = estimate_normals(ref, max_distance, tree=tree, workers=workers) if ref_normals is None else ref_normals
    T = np.asarray(T_init, dtype=np.float64).copy()
    moved = transform_points(T, src)
    fit = nearest_partners(tree, moved, max_distance, workers)
    for _ in range(int(iterations)):
        p, q, n = moved[fit.src_index], ref[fit.ref_index], normals[fit.ref_index]
        keep = np.any(n != 0.0, axis=1)
        if np.count_nonzero(keep) < 6:
            break  # 6 unknowns: too few pairs with a normal to take a step
        p, q, n = p[keep], q[keep], n[keep]
        J = np.concatenate([np.cross(p, n), n], axis=1)  # (P, 6): d residual / d (w, t)
        r = np.einsum("ij,ij->i", p - q, n)  # (P,) point-to-plane residuals
        try:
            step = np.linalg.solve(J.T @ J, -J.T @ r)
        except np.linalg.LinAlgError:
            break  # degenerate geometry (e.g. one plane): keep the current pose
        update = np.eye(4)
        update[:3, :3] = _rotation_from_vector(step[:3])
        update[:3, 3] = step[3:]
        T = update @ T
        moved = transform_points(update, moved)
        previous, fit = fit, nearest_partners(tree, moved, max_distance, workers)
        if abs(previous.fitness - fit.fitness) < CONVERGENCE and abs(previous.rmse - fit.rmse) < CONVERGENCE:
            break
        if min_step is not None and np.abs(step).max() < min_step:
            break
    return T, fit.fitness, fit.rmse


@dataclass(frozen=True)
class IcpTarget:
    """A cloud prepared as an ICP target: float64 points (N, 3) m, their KD-tree and normals (N, 3).

    It depends on the frame alone, so a stream builds it once per keyframe (``PreparedFrame.icp_target``).
    """

    points: np.ndarray
    tree: cKDTree
    normals: np.ndarray

    @classmethod
    def build(
        cls,
        cloud: np.ndarray,
        normal_radius: float,
        workers: int = 2,
        parts: int = 1,
        run: Callable[[list[Callable[[], np.ndarray]]], list[np.ndarray]] | None = None,
    ) -> IcpTarget:
        """The target of ``cloud`` (N, 3) m, its normals from the neighbours within ``normal_radius``.

        ``parts`` > 1 with ``run`` (a function that runs a list of jobs, e.g. on a thread pool, and
        returns their results in order): the normals are computed in that many row blocks by ``run``;
        the same normals as in one block.
        """
        if cloud.ndim != 2 or cloud.shape[1] != 3 or len(cloud) < 3:
            raise InputError(f"ICP ref_cloud: expected an (N >= 3, 3) array of points, got shape {cloud.shape}")
        points = np.asarray(cloud, dtype=np.float64)
        tree = cKDTree(points)
        # point-to-plane needs the target's normals only; their sign does not matter to it
        if parts <= 1 or run is None:
            return cls(points, tree, estimate_normals(points, normal_radius, tree=tree, workers=workers))
        bounds = np.linspace(0, len(points), int(parts) + 1).astype(int)
        jobs = [
            functools.partial(estimate_normals, points, normal_radius, tree=tree, workers=1, rows=slice(a, b))
            for a, b in zip(bounds[:-1], bounds[1:])
        ]
        return cls(points, tree, np.concatenate(run(jobs), axis=0))


def cap_points(points: np.ndarray, limit: int, seed: int = 0) -> np.ndarray:
    """At most ``limit`` rows of ``points`` (N, 3): a seeded random subset in the original order."""
    if len(points) <= limit:
        return points
    return points[np.sort(np.random.default_rng(seed).choice(len(points), int(limit), replace=False))]


def refine_with_icp(
    ref_cloud: np.ndarray | IcpTarget,
    src_cloud: np.ndarray,
    T_init: np.ndarray,
    ref_points: np.ndarray,
    src_points: np.ndarray,
    settings: IcpSettings,
    threads: int = 2,
) -> IcpOutcome:
    """Point-to-plane ICP of ``src_cloud`` onto ``ref_cloud`` from ``T_init``, vetoed by the correspondences.

    Args:
        ref_cloud, src_cloud: (N_r, 3), (N_s, 3) clouds, metres, each in its own camera frame; the ref
            cloud may come as an :class:`IcpTarget` built with ``settings.distances_m[0]``. The src
            cloud is capped at ``settings.max_source_points``.
        T_init: (4, 4) initial src -> ref pose (the LGR estimate).
        ref_points, src_points: (C, 3) learned correspondences that vote between the two poses.
        settings: :class:`IcpSettings`.
        threads: KD-tree query threads.

    Returns:
        :class:`IcpOutcome`.
    """
    t0 = time.perf_counter()
    if src_cloud.ndim != 2 or src_cloud.shape[1] != 3 or len(src_cloud) < 3:
        raise InputError(f"ICP src_cloud: expected an (N >= 3, 3) array of points, got shape {src_cloud.shape}")
    target = (
        ref_cloud
        if isinstance(ref_cloud, IcpTarget)
        else IcpTarget.build(
            cap_points(np.asarray(ref_cloud), settings.max_target_points), settings.distances_m[0], threads
        )
    )
    src = cap_points(np.asarray(src_cloud, dtype=np.float64), settings.max_source_points)
    T_init = np.asarray(T_init, dtype=np.float64)
    T, fitness, rmse = coarse_to_fine_icp(target, src, T_init, settings, threads)
    before = int(inlier_mask(T_init, ref_points, src_points, settings.verify_radius_m).sum())
    after = int(inlier_mask(T, ref_points, src_points, settings.verify_radius_m).sum())
    reason = _veto(T_init, T, before, after, settings)
    accepted = reason == ""
    return IcpOutcome(
        T=T if accepted else T_init.copy(),
        T_icp=T,
        accepted=accepted,
        reason=reason,
        support_initial=before,
        support_icp=after,
        fitness=float(fitness),
        inlier_rmse=float(rmse),
        ms=(time.perf_counter() - t0) * 1e3,
    )


def coarse_to_fine_icp(
    target: IcpTarget, src: np.ndarray, T: np.ndarray, settings: Any, threads: int
) -> tuple[np.ndarray, float, float]:
    """Point-to-plane ICP of ``src`` (N, 3) metres onto ``target`` from ``T`` (4, 4), at each of
    ``settings.distances_m`` in turn (coarse to fine; ``settings.iterations`` and ``min_step`` each):
    (T (4, 4), fitness, RMSE m) of the last round. ``settings``: :class:`IcpSettings` or tracking's."""
    fitness, rmse = 0.0, 0.0
    for dist in settings.distances_m:
        T, fitness, rmse = point_to_plane_icp(
            target.points,
            src,
            T,
            float(dist),
            settings.iterations,
            target.normals,
            target.tree,
            threads,
            settings.min_step,
        )
    return T, fitness, rmse


def _veto(T_init: np.ndarray, T: np.ndarray, before: int, after: int, settings: IcpSettings) -> str:
    """Why the ICP pose is not kept, or '' (see the module docstring)."""
    if not np.isfinite(T).all():
        return "ICP diverged (non-finite pose)"
    if after < settings.min_support_ratio * before or (settings.min_support_ratio >= 1.0 and after < before):
        return f"learned support fell from {before} to {after} correspondences"
    delta = np.linalg.solve(T_init, T)
    angle = float(np.degrees(np.arccos(np.clip((np.trace(delta[:3, :3]) - 1.0) / 2.0, -1.0, 1.0))))
    shift = float(np.linalg.norm(T[:3, 3] - T_init[:3, 3]))
    if angle > settings.max_rotation_deg or shift > settings.max_translation_m:
        return (
            f"ICP moved {angle:.1f} deg / {shift:.3f} m from the LGR pose (limits {settings.max_rotation_deg:g} deg / "
            f"{settings.max_translation_m:g} m)"
        )
    return ""
