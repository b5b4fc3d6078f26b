"""Verified ICP refinement of a learned estimate (DESIGN.md step 9, after LGR).

LGR picks the best of its per-patch hypotheses by inlier count at the acceptance radius (0.1 m
indoors). When the correspondences cluster on a shape that leaves the pose ambiguous (one sphere,
one wall) that count can favour a hypothesis several degrees off although more correspondences
agree, at the fine matcher's own precision, with a pose nearby. Point-to-plane ICP on the two fine
clouds (Open3D; coarse-to-fine max distances acceptance radius -> fine positive radius) finds that
nearby pose from the geometry alone.

ICP, though, also slides to whatever the raw depth fits best, and on sensor depth whose geometry
disagrees with the poses (7-Scenes: ICP started *at* the ground truth moves 1-4 deg away) that would
trade the learned answer for a worse one. So the ICP pose is kept only when it is *verified by the
learned correspondences*: at least as many of them lie within the fine positive radius (the
0.05 m a correct correspondence was trained to reach) under the ICP pose as under the LGR pose.
Otherwise the LGR pose stands. Either way :class:`IcpOutcome` records what happened.

Open3D runs ICP in OpenMP threads; its pool size is read from ``OMP_NUM_THREADS`` when Open3D is
first imported, so :func:`load_open3d` sets that variable to the registrar's thread budget when
it is unset and Open3D is not loaded yet.
"""
from __future__ import annotations

import os
import sys
import time
from dataclasses import dataclass

import numpy as np

from .errors import InputError
from .lgr import inlier_mask

REFINE_MODES = ("icp", "none")
ICP_ITERATIONS = 30       # per distance; Open3D stops earlier once the fit changes < 1e-6
NORMAL_NEIGHBOURS = 30    # max neighbours of the normal estimate (radius = the first ICP distance)


@dataclass(frozen=True)
class IcpSettings:
    """ICP schedule and its verification.

    Attributes:
        distances_m: max correspondence distance of each ICP round, metres, coarse to fine.
        verify_radius_m: a learned correspondence supports a pose when its residual is below this.
        iterations: max ICP iterations per round.
    """

    distances_m: tuple[float, ...]
    verify_radius_m: float
    iterations: int = ICP_ITERATIONS

    def __post_init__(self) -> None:
        if not self.distances_m or not all(np.isfinite(d) and d > 0 for d in self.distances_m):
            raise InputError(f"ICP distances: expected positive distances in metres, got {self.distances_m!r}")
        if not (np.isfinite(self.verify_radius_m) and self.verify_radius_m > 0):
            raise InputError(f"ICP verify radius: expected a positive distance in metres, got {self.verify_radius_m!r}")
        if isinstance(self.iterations, bool) or not isinstance(self.iterations, (int, np.integer)) or self.iterations < 1:
            raise InputError(f"ICP iterations: expected an integer >= 1, got {self.iterations!r}")

    @classmethod
    def for_model(cls, acceptance_radius: float, positive_radius: float) -> "IcpSettings":
        """Schedule from the model's own radii: (acceptance, positive) distances, verified at positive."""
        return cls(distances_m=(float(acceptance_radius), float(positive_radius)), verify_radius_m=float(positive_radius))


@dataclass(frozen=True)
class IcpOutcome:
    """What the refinement did.

    Attributes:
        T: (4, 4) the pose kept (the ICP pose when ``accepted``, else the initial one).
        T_icp: (4, 4) the ICP pose, kept or not.
        accepted: whether the ICP pose was verified and kept.
        support_initial, support_icp: learned correspondences within the verify radius under each pose.
        fitness: Open3D fitness of the last round (fraction of src points with a partner).
        inlier_rmse: RMSE of those partners, metres.
        ms: wall time, milliseconds.
    """

    T: np.ndarray
    T_icp: np.ndarray
    accepted: bool
    support_initial: int
    support_icp: int
    fitness: float
    inlier_rmse: float
    ms: float

    def to_json(self) -> dict[str, object]:
        return {"method": "icp", "accepted": bool(self.accepted), "support_initial": int(self.support_initial),
                "support_icp": int(self.support_icp), "fitness": round(float(self.fitness), 4),
                "inlier_rmse_m": round(float(self.inlier_rmse), 5), "ms": round(float(self.ms), 3)}


def check_refine_mode(mode: str) -> str:
    """``mode`` if it is one of :data:`REFINE_MODES`, else a clear error."""
    if mode not in REFINE_MODES:
        raise InputError(f"refine: expected one of {', '.join(REFINE_MODES)}, got {mode!r}")
    return mode


def load_open3d(threads: int):
    """Import Open3D (once, ~0.5 s), with ``OMP_NUM_THREADS`` = ``threads`` unless set or already imported."""
    if "open3d" not in sys.modules:
        os.environ.setdefault("OMP_NUM_THREADS", str(int(threads)))
    import open3d as o3d

    return o3d


def refine_with_icp(ref_cloud: np.ndarray, src_cloud: np.ndarray, T_init: np.ndarray, ref_points: np.ndarray,
                    src_points: np.ndarray, settings: IcpSettings, threads: int = 2) -> IcpOutcome:
    """Point-to-plane ICP of ``src_cloud`` onto ``ref_cloud`` from ``T_init``, verified by the correspondences.

    Args:
        ref_cloud, src_cloud: (N_r, 3), (N_s, 3) clouds, metres, each in its own camera frame.
        T_init: (4, 4) initial src -> ref pose (the LGR estimate).
        ref_points, src_points: (C, 3) learned correspondences that vote between the two poses.
        settings: :class:`IcpSettings`.
        threads: OpenMP threads, applied only if Open3D is not imported yet (module docstring).

    Returns:
        :class:`IcpOutcome`.
    """
    t0 = time.perf_counter()
    for name, cloud in (("ref_cloud", ref_cloud), ("src_cloud", src_cloud)):
        if cloud.ndim != 2 or cloud.shape[1] != 3 or len(cloud) < 3:
            raise InputError(f"ICP {name}: expected an (N >= 3, 3) array of points, got shape {cloud.shape}")
    o3d = load_open3d(threads)
    reg = o3d.pipelines.registration
    ref = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(np.asarray(ref_cloud, dtype=np.float64)))
    src = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(np.asarray(src_cloud, dtype=np.float64)))
    # point-to-plane needs target normals only; their sign does not matter to it
    ref.estimate_normals(o3d.geometry.KDTreeSearchParamHybrid(radius=settings.distances_m[0], max_nn=NORMAL_NEIGHBOURS))
    T = np.asarray(T_init, dtype=np.float64)
    result = None
    for dist in settings.distances_m:
        result = reg.registration_icp(src, ref, float(dist), T, reg.TransformationEstimationPointToPlane(),
                                      reg.ICPConvergenceCriteria(max_iteration=int(settings.iterations)))
        T = np.asarray(result.transformation, dtype=np.float64).copy()
    before = int(inlier_mask(T_init, ref_points, src_points, settings.verify_radius_m).sum())
    after = int(inlier_mask(T, ref_points, src_points, settings.verify_radius_m).sum())
    accepted = bool(np.isfinite(T).all() and after >= before)
    return IcpOutcome(T=T if accepted else np.asarray(T_init, dtype=np.float64).copy(), T_icp=T, accepted=accepted,
                      support_initial=before, support_icp=after, fitness=float(result.fitness),
                      inlier_rmse=float(result.inlier_rmse), ms=(time.perf_counter() - t0) * 1e3)
