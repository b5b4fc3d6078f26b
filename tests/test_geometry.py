"""runtime.geometry against independent references: Open3D back-projection, brute-force voxels and
radius search."""

from __future__ import annotations

import numpy as np
import pytest
from realdata import load_rgbd

from dinoreg_edge.core.depth import depth_to_points
from dinoreg_edge.core.voxel import voxel_subsample
from dinoreg_edge.errors import GeometryError, InputError
from dinoreg_edge.runtime.geometry.config import INDOOR_PYRAMID, PyramidConfig
from dinoreg_edge.runtime.geometry.pyramid import build_pyramid, radius_neighbors


def test_depth_to_points_matches_open3d(redkitchen):
    import open3d as o3d

    _, depth, K, _ = load_rgbd(redkitchen, 0)
    ours = depth_to_points(depth, K, min_depth=1e-3, max_depth=10.0)
    intr = o3d.camera.PinholeCameraIntrinsic(depth.shape[1], depth.shape[0], K[0, 0], K[1, 1], K[0, 2], K[1, 2])
    ref = o3d.geometry.PointCloud.create_from_depth_image(
        o3d.geometry.Image(depth), intr, depth_scale=1.0, depth_trunc=10.0
    )
    ref = np.asarray(ref.points)
    assert ours.shape == ref.shape
    # Both enumerate valid pixels row-major.
    assert np.abs(ours - ref).max() < 1e-5


def test_depth_pixels_back_project(redkitchen):
    _, depth, K, _ = load_rgbd(redkitchen, 10)
    pts, pix = depth_to_points(depth, K, return_pixels=True)
    proj = pts @ K.T
    assert np.abs(proj[:, :2] / proj[:, 2:] - pix).max() < 1e-3


def _voxel_reference(points: np.ndarray, voxel: float) -> np.ndarray:
    groups: dict[tuple[int, int, int], list[np.ndarray]] = {}
    for p in points.astype(np.float64):
        groups.setdefault(tuple(np.floor(p / voxel).astype(int)), []).append(p)
    return np.array(sorted(np.mean(g, axis=0).tolist() for g in groups.values()))


def test_voxel_subsample_matches_brute_force():
    rng = np.random.default_rng(0)
    points = rng.uniform(-0.5, 0.5, size=(3000, 3)).astype(np.float32)
    ours = voxel_subsample(points, 0.1)
    ref = _voxel_reference(points, 0.1)
    assert ours.shape == ref.shape
    assert np.abs(np.array(sorted(ours.tolist())) - ref).max() < 1e-5


def test_float64_depth_and_voxels_are_computed_in_float64():
    rng = np.random.default_rng(2)
    depth = rng.uniform(0.5, 4.0, size=(24, 32))
    depth[3, 5] = 0.0
    K = np.array([[30.0, 0.0, 15.5], [0.0, 30.0, 11.5], [0.0, 0.0, 1.0]])
    pts64, px64 = depth_to_points(depth, K, return_pixels=True, dtype=np.float64)
    assert pts64.dtype == np.float64 and px64.dtype == np.float64 and pts64.shape == (24 * 32 - 1, 3)
    v, u = px64[:, 1].astype(int), px64[:, 0].astype(int)
    assert np.array_equal(pts64[:, 2], depth[v, u])  # the depth itself, not a float32 rounding of it
    assert np.array_equal(pts64[:, 0], (u - K[0, 2]) * depth[v, u] / K[0, 0])
    pts32 = depth_to_points(depth, K)  # the default stays float32
    assert pts32.dtype == np.float32 and np.allclose(pts32, pts64, atol=1e-5)
    vox = voxel_subsample(pts64, 0.2, dtype=np.float64)
    assert vox.dtype == np.float64
    assert np.abs(np.array(sorted(vox.tolist())) - _voxel_reference(pts64, 0.2)).max() < 1e-12
    assert voxel_subsample(pts64, 0.2).dtype == np.float32
    with pytest.raises(InputError, match="dtype"):
        depth_to_points(depth, K, dtype=np.int32)
    with pytest.raises(InputError, match="dtype"):
        voxel_subsample(pts64, 0.2, dtype=np.float16)


def _radius_reference(q: np.ndarray, s: np.ndarray, radius: float, limit: int) -> np.ndarray:
    d = np.linalg.norm(q[:, None].astype(np.float64) - s[None].astype(np.float64), axis=2)
    out = np.full((q.shape[0], limit), s.shape[0])
    for i in range(q.shape[0]):
        order = np.argsort(d[i], kind="stable")
        order = order[d[i, order] <= radius][:limit]
        out[i, : order.size] = order
    return out


def test_radius_neighbors_matches_brute_force():
    rng = np.random.default_rng(1)
    s = rng.uniform(0, 1, size=(400, 3)).astype(np.float32)
    q = rng.uniform(0, 1, size=(100, 3)).astype(np.float32)
    ours = radius_neighbors(q, s, 0.15, 12)
    ref = _radius_reference(q, s, 0.15, 12)
    # Same neighbour sets (ties in distance may swap order; there are none with random floats).
    assert np.array_equal(ours, ref)


def test_pyramid_stack_indices_are_global_and_padded(redkitchen):
    clouds = []
    for idx in (0, 50):
        _, depth, K, _ = load_rgbd(redkitchen, idx)
        clouds.append(voxel_subsample(depth_to_points(depth, K), INDOOR_PYRAMID.voxel_size))
    pyr = build_pyramid(clouds, INDOOR_PYRAMID)
    assert pyr.num_stages == 4
    for i in range(pyr.num_stages):
        n = pyr.points[i].shape[0]
        assert pyr.lengths[i].sum() == n
        assert pyr.neighbors[i].shape == (n, INDOOR_PYRAMID.neighbor_limits[i])
        assert pyr.neighbors[i].max() <= n and pyr.neighbors[i].min() >= 0
        # each point is its own nearest neighbour
        assert np.array_equal(pyr.neighbors[i][:, 0], np.arange(n))
        # neighbours never cross clouds
        for b in range(2):
            sl = pyr.cloud_slice(i, b)
            nb = pyr.neighbors[i][sl]
            real = nb[nb < n]
            assert real.min() >= sl.start and real.max() < sl.stop
    # stage voxel sizes double
    for i in range(1, pyr.num_stages):
        assert pyr.points[i].shape[0] < pyr.points[i - 1].shape[0]
    # subsampling of stage i -> i+1 for cloud 1 equals brute force on that cloud alone
    i = 2
    sl, sub_sl = pyr.cloud_slice(i, 1), pyr.cloud_slice(i + 1, 1)
    ref = _radius_reference(
        pyr.points[i + 1][sub_sl], pyr.points[i][sl], INDOOR_PYRAMID.stage_radius(i), INDOOR_PYRAMID.neighbor_limits[i]
    )
    local = np.where(ref >= sl.stop - sl.start, pyr.points[i].shape[0], ref + sl.start)
    ours = pyr.subsampling[i][sub_sl]
    # Same neighbour sets; order may differ only between (float32-)equidistant neighbours.
    assert np.array_equal(np.sort(ours, axis=1), np.sort(local, axis=1))
    padded = np.concatenate([pyr.points[i], np.full((1, 3), np.inf, np.float32)])
    dist = np.linalg.norm(padded[ours] - pyr.points[i + 1][sub_sl][:, None], axis=2)
    assert np.all(np.diff(np.where(np.isinf(dist), 1e9, dist), axis=1) >= -1e-6)
    # upsampling column 0 is the nearest coarse point of the same cloud (stage 1 -> 2; stage 0 is
    # never upsampled to, the decoder stops at stage 1)
    assert pyr.upsampling[0].shape[0] == 0
    up = pyr.upsampling[1][pyr.cloud_slice(1, 1)]
    coarse = pyr.points[2][pyr.cloud_slice(2, 1)]
    fine = pyr.points[1][pyr.cloud_slice(1, 1)]
    nearest = np.argmin(np.linalg.norm(fine[:500, None] - coarse[None], axis=2), axis=1)
    assert np.array_equal(up[:500, 0] - pyr.cloud_slice(2, 1).start, nearest)  # global -> local index


def test_bad_inputs_raise_clear_errors():
    K = np.array([[585.0, 0, 320], [0, 585, 240], [0, 0, 1]])
    with pytest.raises(GeometryError, match="no valid pixel"):
        depth_to_points(np.zeros((480, 640), np.float32), K)
    with pytest.raises(GeometryError, match="no valid pixel"):
        depth_to_points(np.full((480, 640), np.nan, np.float32), K)
    with pytest.raises(GeometryError, match=r"\(H, W\)"):
        depth_to_points(np.zeros((0,), np.float32), K)
    with pytest.raises(ValueError, match="focal"):
        depth_to_points(np.ones((4, 4), np.float32), np.diag([0.0, 1.0, 1.0]))
    pts = np.random.default_rng(0).normal(size=(100, 3)).astype(np.float32)
    pts[7, 1] = np.nan
    with pytest.raises(GeometryError, match="NaN"):
        build_pyramid([pts], INDOOR_PYRAMID)
    with pytest.raises(GeometryError, match="empty"):
        build_pyramid([np.zeros((0, 3), np.float32)], INDOOR_PYRAMID)
    tiny = np.random.default_rng(0).uniform(0, 0.05, size=(50, 3)).astype(np.float32)
    with pytest.raises(GeometryError, match="superpoints"):
        build_pyramid([tiny], INDOOR_PYRAMID, min_superpoints=4)
    with pytest.raises(ValueError, match="neighbor_limits"):
        PyramidConfig(4, 0.025, 0.0625, (10, 10))


def test_stacking_single_pyramids_equals_joint_build():
    rng = np.random.default_rng(3)
    a = voxel_subsample(rng.uniform(0, 1.5, size=(4000, 3)).astype(np.float32), 0.025)
    b = voxel_subsample(rng.uniform(0, 1.0, size=(3000, 3)).astype(np.float32), 0.025)
    from dinoreg_edge.runtime.geometry.pyramid import stack_pyramids

    joint = build_pyramid([a, b], INDOOR_PYRAMID)
    stacked = stack_pyramids([build_pyramid([a], INDOOR_PYRAMID), build_pyramid([b], INDOOR_PYRAMID)])
    for name in ("points", "lengths", "neighbors", "subsampling", "upsampling"):
        for x, y in zip(getattr(joint, name), getattr(stacked, name)):
            assert np.array_equal(x, y), name
