"""The KPConv multi-stage pyramid: per-stage points, neighbours, subsampling and upsampling indices.

Follows GeoTransformer's "stack mode": B clouds (1 for one frame, 2 for a pair) are stacked along
the point axis; each cloud is subsampled and searched on its own, and indices are global into the
stacked array. Missing neighbours are padded with a *shadow index* equal to the number of support
points, which the network maps to a point at infinity / a zero feature.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.spatial import cKDTree

from dinoreg_edge.core.threads import kdtree_workers
from dinoreg_edge.core.voxel import check_points, voxel_subsample
from dinoreg_edge.errors import GeometryError
from dinoreg_edge.runtime.geometry.config import PyramidConfig


@dataclass
class Pyramid:
    """Stacked multi-stage point pyramid for B clouds.

    Attributes:
        points: per stage i, (N_i, 3) float32 metres; cloud b is a contiguous block.
        lengths: per stage i, (B,) int64 number of points of each cloud.
        neighbors: per stage i, (N_i, neighbor_limits[i]) int64 indices into ``points[i]``, sorted by
            distance, radius ``stage_radius(i)``, padded with the shadow index N_i.
        subsampling: per stage i < S-1, (N_{i+1}, neighbor_limits[i]) int64 indices into ``points[i]``
            (neighbours of the coarser points among the finer ones), shadow N_i.
        upsampling: per stage i < S-1, (N_i, neighbor_limits[i+1]) int64 indices into ``points[i+1]``
            (radius ``2 * stage_radius(i)``), shadow N_{i+1}; column 0 is the nearest coarse point.
            ``upsampling[0]`` is empty (0 rows): the KPConv-FPN decoder stops at stage 1, where the
            fine features live, so stage 0 is never upsampled to (it was a quarter of the pyramid's time).
    """

    points: list[np.ndarray]
    lengths: list[np.ndarray]
    neighbors: list[np.ndarray]
    subsampling: list[np.ndarray]
    upsampling: list[np.ndarray]

    @property
    def num_stages(self) -> int:
        return len(self.points)

    def cloud_slice(self, stage: int, cloud: int) -> slice:
        """Rows of ``points[stage]`` that belong to cloud ``cloud``."""
        ends = np.cumsum(self.lengths[stage])
        start = 0 if cloud == 0 else int(ends[cloud - 1])
        return slice(start, int(ends[cloud]))


def radius_neighbors(
    queries: np.ndarray,
    supports: np.ndarray,
    radius: float,
    limit: int,
    workers: int = 2,
    tree: cKDTree | None = None,
) -> np.ndarray:
    """Up to ``limit`` support points within ``radius`` of each query, nearest first.

    Args:
        queries: (Q, 3) float32; supports: (S, 3) float32; radius in metres.
        tree: a KD-tree of ``supports`` already built (a stage's points serve three queries).

    Returns:
        (Q, limit) int64 indices into ``supports``; missing entries hold the shadow index S.
    """
    tree = cKDTree(supports) if tree is None else tree
    k = min(limit, supports.shape[0])
    workers = kdtree_workers(queries.shape[0], k, workers)
    # scipy reports "no neighbour within the bound" with index == len(supports): the shadow index.
    _, idx = tree.query(queries, k=k, distance_upper_bound=radius * (1 + 1e-6), workers=workers)
    idx = np.asarray(idx, dtype=np.int64).reshape(queries.shape[0], k)
    if k < limit:
        idx = np.concatenate([idx, np.full((queries.shape[0], limit - k), supports.shape[0])], axis=1)
    return idx


def _stack(blocks: list[np.ndarray], offsets: list[int], shadow: int, sizes: list[int]) -> np.ndarray:
    # Re-index each cloud's local indices into the stacked array; local shadow -> global shadow.
    out = []
    for block, offset, size in zip(blocks, offsets, sizes):
        out.append(np.where(block >= size, shadow, block + offset))
    return np.concatenate(out, axis=0)


def build_pyramid(
    clouds: list[np.ndarray], config: PyramidConfig, workers: int = 2, min_superpoints: int = 1
) -> Pyramid:
    """Build the KPConv pyramid for one or more clouds.

    Args:
        clouds: list of B (N_b, 3) point clouds in metres, already voxelised at ``config.voxel_size``
            (stage 0 is the input as given).
        config: voxel sizes, radii and neighbour limits.
        workers: KD-tree query threads.
        min_superpoints: fewest last-stage points (superpoints) a cloud must leave.

    Raises:
        GeometryError: a cloud is empty, non-finite, or too small to leave ``min_superpoints``
            points at the last stage.
    """
    if not clouds:
        raise GeometryError("build_pyramid: no point cloud given")
    per_cloud_points = [_cloud_stages(cloud, b, config, min_superpoints) for b, cloud in enumerate(clouds)]
    points = [np.concatenate([c[i] for c in per_cloud_points], axis=0) for i in range(config.num_stages)]
    lengths = [np.asarray([c[i].shape[0] for c in per_cloud_points], dtype=np.int64) for i in range(config.num_stages)]
    # one KD-tree per cloud and stage: its points are the supports of that stage's neighbours, of
    # the next stage's subsampling and of the previous stage's upsampling
    trees = [[cKDTree(stage) for stage in c] for c in per_cloud_points]

    def stacked(queries: int, supports: int, radius: float, limit: int, stage: int) -> np.ndarray:
        """Radius neighbours of stage ``queries`` in stage ``supports``, per cloud, stacked with offsets."""
        sizes = lengths[stage].tolist()
        offsets = np.concatenate([[0], np.cumsum(sizes)[:-1]]).tolist()
        local = [
            radius_neighbors(c[queries], c[supports], radius, limit, workers, t[supports])
            for c, t in zip(per_cloud_points, trees)
        ]
        return _stack(local, offsets, points[stage].shape[0], sizes)

    neighbors, subsampling, upsampling = [], [], []
    for i in range(config.num_stages):
        radius, limit = config.stage_radius(i), config.neighbor_limits[i]
        neighbors.append(stacked(i, i, radius, limit, i))
        if i == config.num_stages - 1:
            continue
        subsampling.append(stacked(i + 1, i, radius, limit, i))
        upsampling.append(
            np.zeros((0, config.neighbor_limits[1]), dtype=np.int64)
            if i == 0
            else stacked(i, i + 1, 2 * radius, config.neighbor_limits[i + 1], i + 1)
        )
    return Pyramid(points, lengths, neighbors, subsampling, upsampling)


def _cloud_stages(cloud: np.ndarray, b: int, config: PyramidConfig, min_superpoints: int) -> list[np.ndarray]:
    """Cloud ``b``'s points at every stage (stage 0 as given, then voxelised); too few superpoints
    -> :class:`GeometryError`."""
    pts = check_points(cloud, name=f"cloud {b}")
    stages = [pts]
    for i in range(1, config.num_stages):
        stages.append(voxel_subsample(stages[-1], config.stage_voxel(i)))
    if stages[-1].shape[0] < min_superpoints:
        raise GeometryError(
            f"cloud {b}: {pts.shape[0]} points leave only {stages[-1].shape[0]} superpoints at "
            f"stage {config.num_stages - 1} ({config.stage_voxel(config.num_stages - 1):.3g} m voxels); "
            f"at least {min_superpoints} are needed — the cloud is too small or too sparse"
        )
    return stages


def calibrate_neighbor_limits(
    clouds: list[np.ndarray], config: PyramidConfig, keep_ratio: float = 0.8, max_limit: int = 128
) -> tuple[int, ...]:
    """Neighbour limits that keep ``keep_ratio`` of all radius neighbours, per stage.

    GeoTransformer calibrates its limits this way on training data: for each stage, the smallest
    limit such that ``keep_ratio`` of the points have at most that many neighbours within the radius.

    Args:
        clouds: sample clouds (N_b, 3) metres, voxelised at ``config.voxel_size``.
    """
    counts: list[list[np.ndarray]] = [[] for _ in range(config.num_stages)]
    for cloud in clouds:
        pts = check_points(cloud)
        for i in range(config.num_stages):
            if i > 0:
                pts = voxel_subsample(pts, config.stage_voxel(i))
            tree = cKDTree(pts)
            n = tree.query_ball_point(pts, config.stage_radius(i), return_length=True)
            counts[i].append(np.minimum(np.asarray(n), max_limit))
    limits = []
    for i in range(config.num_stages):
        c = np.concatenate(counts[i])
        hist = np.bincount(c, minlength=max_limit + 1)
        cum = np.cumsum(hist)
        limits.append(int(np.searchsorted(cum, keep_ratio * cum[-1])) + 0)
    return tuple(max(1, n) for n in limits)


def stack_pyramids(pyramids: list[Pyramid]) -> Pyramid:
    """Stack single- or multi-cloud pyramids into one (indices re-based, shadow index = new total).

    ``stack_pyramids([build_pyramid([a]), build_pyramid([b])])`` equals ``build_pyramid([a, b])``:
    each cloud is processed on its own, so a stream can build a frame's pyramid once and pair it later.
    """
    if len(pyramids) == 1:
        return pyramids[0]
    S = pyramids[0].num_stages
    if any(p.num_stages != S for p in pyramids):
        raise GeometryError("stack_pyramids: pyramids have different stage counts")
    sizes = [[p.points[i].shape[0] for p in pyramids] for i in range(S)]
    offsets = [np.concatenate([[0], np.cumsum(s)[:-1]]).tolist() for s in sizes]
    totals = [int(sum(s)) for s in sizes]
    points = [np.concatenate([p.points[i] for p in pyramids]) for i in range(S)]
    lengths = [np.concatenate([p.lengths[i] for p in pyramids]) for i in range(S)]
    neighbors = [_stack([p.neighbors[i] for p in pyramids], offsets[i], totals[i], sizes[i]) for i in range(S)]
    subsampling = [_stack([p.subsampling[i] for p in pyramids], offsets[i], totals[i], sizes[i]) for i in range(S - 1)]
    upsampling = [
        _stack([p.upsampling[i] for p in pyramids], offsets[i + 1], totals[i + 1], sizes[i + 1]) for i in range(S - 1)
    ]
    return Pyramid(points, lengths, neighbors, subsampling, upsampling)
