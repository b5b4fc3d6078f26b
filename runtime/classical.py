"""The classical second opinion: FPFH features + RANSAC on the frames' dense clouds (Open3D).

When the learned estimate is refused, :meth:`runtime.pipeline.Registrar.register` asks this module
for a candidate from geometry alone (docs/design.md, step 11): the clouds voxelised at
:attr:`ClassicalSettings.voxel_m`, coarser (by factors of 1.25) until neither keeps more than
:attr:`ClassicalSettings.max_points` (RANSAC's cost grows with the points, and a room-scale frame keeps
10 000-15 000 at 2.5 cm), normals (hybrid search, radius 2 x voxel, 30 neighbours, oriented
towards the sensor at the origin: one view knows where its camera is, and consistent orientation
keeps FPFH comparable across views), FPFH (radius 5 x voxel, 100 neighbours), then RANSAC with
mutual filtering, max correspondence distance 1.5 x voxel, 3-point samples, the edge-length (0.9)
and distance checkers and ``RANSACConvergenceCriteria(max_iterations, confidence)`` — the recipe of
Open3D's global-registration tutorial, the one the ``fpfh`` baselines of ``bench`` run (here at half
its iteration cap, :class:`ClassicalSettings`). The pipeline
refines the RANSAC pose with its own ICP and judges it with the same dense view check as a tracked
pose.

Open3D is imported here only, and only when a candidate is asked for: a pair the learned path
settles never loads it. Its RANSAC runs in OpenMP threads (``OMP_NUM_THREADS`` is read when Open3D
loads; :func:`core.threads.pin_threads` sets it), so results are seeded but not bit-identical across
thread counts.
"""

from __future__ import annotations

import dataclasses
import time
from dataclasses import dataclass
from typing import Any

import numpy as np

from dinoreg_edge.core.voxel import occupied_voxels
from dinoreg_edge.errors import InputError

MIN_RANSAC_INLIERS = 3


@dataclass(frozen=True)
class ClassicalSettings:
    """FPFH + RANSAC parameters: ``voxel_m`` metres (2.5 cm: the benchmark baselines' voxel, fine
    enough for close range), made coarser until each voxelised cloud keeps at most ``max_points``;
    RANSAC's iteration cap and confidence, its seed.

    The iteration cap is what a low-overlap pair costs: there RANSAC never reaches its confidence and
    runs to the cap (kitchen 10-30 %: FPFH + RANSAC 647 ms p50 at 100 000, 404 ms at 20 000). 50 000 instead of
    Open3D's tutorial 100 000 (``bench classical-caps``, docs/latency.md): 150 ms less on the pairs
    that need the second opinion, and over three seeds 94 -> 92 of 108 desk and 39 -> 45 of 168
    kitchen low-overlap poses right (a seed moves either by up to 5); fewer points instead (4 000)
    cost the desk more (34 -> 30 of 36)."""

    voxel_m: float = 0.025
    max_points: int = 6000
    max_iterations: int = 50000
    confidence: float = 0.999
    seed: int = 0


@dataclass(frozen=True)
class FpfhCloud:
    """A cloud voxelised for FPFH: the Open3D point cloud, its points (N, 3) float64 metres, and its
    FPFH features (Open3D's ``Feature``; (N, 33) as ``np.asarray(feature.data).T``)."""

    pcd: Any
    points: np.ndarray
    feature: Any


@dataclass(frozen=True)
class RansacEstimate:
    """RANSAC's pose ``T`` (4, 4, src -> ref, metres), its inlier count and fitness (share of the src
    cloud's points with a partner), inlier RMSE (m), the clouds' point counts and the wall time (ms)."""

    T: np.ndarray
    inliers: int
    fitness: float
    inlier_rmse: float
    points: tuple[int, int]
    ms: float

    @property
    def found(self) -> bool:
        return self.inliers >= MIN_RANSAC_INLIERS

    def to_json(self) -> dict[str, Any]:
        return {
            "ransac_inliers": int(self.inliers),
            "ransac_fitness": round(float(self.fitness), 4),
            "ransac_rmse_m": round(float(self.inlier_rmse), 5),
            "points": [int(n) for n in self.points],
            "ransac_ms": round(float(self.ms), 1),
        }


def open3d() -> Any:
    """Open3D, imported on first use (the classical path and the baselines only)."""
    import open3d as o3d

    return o3d


def fpfh_cloud(points: np.ndarray, voxel_m: float) -> FpfhCloud:
    """``points`` (N, 3) metres, in their sensor's frame -> :class:`FpfhCloud` at ``voxel_m``."""
    points = np.asarray(points, dtype=np.float64)
    if points.ndim != 2 or points.shape[1] != 3:
        raise InputError(f"FPFH cloud: expected an (N, 3) array of points, got shape {points.shape}")
    o3d = open3d()
    pcd = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(points)).voxel_down_sample(voxel_m)
    pcd.estimate_normals(o3d.geometry.KDTreeSearchParamHybrid(radius=2.0 * voxel_m, max_nn=30))
    pcd.orient_normals_towards_camera_location(np.zeros(3))
    feature = o3d.pipelines.registration.compute_fpfh_feature(
        pcd, o3d.geometry.KDTreeSearchParamHybrid(radius=5.0 * voxel_m, max_nn=100)
    )
    return FpfhCloud(pcd, np.asarray(pcd.points), feature)


def fpfh_ransac(
    ref: FpfhCloud, src: FpfhCloud, settings: ClassicalSettings, mutual_filter: bool = True
) -> RansacEstimate:
    """RANSAC on mutual FPFH matches between two :class:`FpfhCloud` (the module docstring's recipe)."""
    o3d = open3d()
    reg = o3d.pipelines.registration
    t0 = time.perf_counter()
    o3d.utility.random.seed(int(settings.seed))
    dist = 1.5 * settings.voxel_m
    result = reg.registration_ransac_based_on_feature_matching(
        src.pcd,
        ref.pcd,
        src.feature,
        ref.feature,
        mutual_filter,
        dist,
        reg.TransformationEstimationPointToPoint(False),
        3,
        [reg.CorrespondenceCheckerBasedOnEdgeLength(0.9), reg.CorrespondenceCheckerBasedOnDistance(dist)],
        reg.RANSACConvergenceCriteria(int(settings.max_iterations), float(settings.confidence)),
    )
    return RansacEstimate(
        np.asarray(result.transformation, dtype=np.float64).copy(),
        len(result.correspondence_set),
        float(result.fitness),
        float(result.inlier_rmse),
        (int(ref.points.shape[0]), int(src.points.shape[0])),
        (time.perf_counter() - t0) * 1e3,
    )


def classical_voxel(ref_points: np.ndarray, src_points: np.ndarray, settings: ClassicalSettings) -> float:
    """The voxel (metres) both clouds are voxelised at: ``settings.voxel_m``, times 1.25 until
    neither cloud (N, 3) keeps more than ``settings.max_points`` occupied voxels (at most 8 steps)."""
    voxel = float(settings.voxel_m)
    for _ in range(8):
        if max(occupied_voxels(p, voxel) for p in (ref_points, src_points)) <= settings.max_points:
            break
        voxel *= 1.25
    return voxel


def classical_estimate(ref_points: np.ndarray, src_points: np.ndarray, settings: ClassicalSettings) -> RansacEstimate:
    """FPFH + RANSAC of ``src_points`` onto ``ref_points`` ((N, 3) metres, each in its own sensor frame)."""
    t0 = time.perf_counter()
    voxel = classical_voxel(ref_points, src_points, settings)
    ref, src = fpfh_cloud(ref_points, voxel), fpfh_cloud(src_points, voxel)
    estimate = fpfh_ransac(ref, src, dataclasses.replace(settings, voxel_m=voxel))
    return RansacEstimate(
        estimate.T,
        estimate.inliers,
        estimate.fitness,
        estimate.inlier_rmse,
        estimate.points,
        (time.perf_counter() - t0) * 1e3,
    )
