"""Spatial mapping, window gather and window aggregation against explicit loops and conv2d."""

from __future__ import annotations

import numpy as np
import pytest
import torch
import torch.nn.functional as F
from realdata import load_rgbd

from dinoreg_edge.core.depth import depth_to_points
from dinoreg_edge.core.voxel import voxel_subsample
from dinoreg_edge.errors import InputError
from dinoreg_edge.model.fusion import FusionConfig, PatchFusion, gather_windows_torch
from dinoreg_edge.runtime.mapping import gather_windows, spatial_mapping, window_indices


def _loop_gather(fmap: np.ndarray, cells: np.ndarray, k: int) -> np.ndarray:
    C, Hg, Wg = fmap.shape
    r = k // 2
    out = np.zeros((cells.shape[0], k * k * C), np.float32)
    for n, (row, col) in enumerate(cells):
        w = 0
        for dr in range(-r, r + 1):
            for dc in range(-r, r + 1):
                rr, cc = row + dr, col + dc
                if 0 <= rr < Hg and 0 <= cc < Wg:
                    out[n, w * C : (w + 1) * C] = fmap[:, rr, cc]
                w += 1
    return out


@pytest.mark.parametrize("k", [1, 3, 5])
def test_window_gather_matches_loop_including_borders(k):
    rng = np.random.default_rng(k)
    fmap = rng.normal(size=(7, 6, 9)).astype(np.float32)
    # every cell, including corners and edges
    cells = np.stack(np.meshgrid(np.arange(6), np.arange(9), indexing="ij"), -1).reshape(-1, 2)
    idx = window_indices(cells, (6, 9), k)
    ours = gather_windows(fmap, idx)
    assert np.array_equal(ours, _loop_gather(fmap, cells, k))
    torch_ours = gather_windows_torch(torch.from_numpy(fmap), torch.from_numpy(idx)).numpy()
    assert np.array_equal(torch_ours, ours)


def test_window_aggregation_is_a_kxk_convolution():
    torch.manual_seed(0)
    C, Hg, Wg, k = 5, 6, 8, 3
    fusion = PatchFusion(
        visual_dim=C, geometric_dim=4, config=FusionConfig(window=k, reduced_dim=6, ffn_hidden=8, output_dim=4)
    )
    fmap = torch.randn(C, Hg, Wg)
    cells = np.array([[0, 0], [5, 7], [2, 3], [0, 7], [5, 0], [3, 1]])
    windows = gather_windows_torch(fmap, torch.from_numpy(window_indices(cells, (Hg, Wg), k)))
    ours = fusion.window_proj(windows)
    # Linear weight (O, K*K*C) with index (p*K + q)*C + c  ->  conv weight (O, C, K, K)
    w = fusion.window_proj.weight.detach().reshape(6, k, k, C).permute(0, 3, 1, 2)
    conv = F.conv2d(fmap[None], w, fusion.window_proj.bias.detach(), padding=k // 2)[0]
    ref = conv[:, cells[:, 0], cells[:, 1]].T
    assert torch.allclose(ours, ref, atol=1e-5)


def test_superpoints_project_back_to_their_pixels(redkitchen):
    _, depth, K, _ = load_rgbd(redkitchen, 0)
    points, pixels = depth_to_points(depth, K, return_pixels=True)
    m = spatial_mapping(points, K, depth.shape, (24, 32), window=3)
    assert m.valid.all()
    assert np.abs(m.uv - pixels).max() < 0.5
    # the cell is the floor of the scaled pixel position
    assert np.array_equal(m.cells[:, 1], np.floor((pixels[:, 0] + 0.5) * 32 / 640).astype(int))
    assert np.array_equal(m.cells[:, 0], np.floor((pixels[:, 1] + 0.5) * 24 / 480).astype(int))
    # voxel barycentres still land inside the image (they average in-image pixels' rays)
    sp = voxel_subsample(points, 0.2)
    assert spatial_mapping(sp, K, depth.shape, (24, 32)).valid.mean() > 0.97


def test_points_behind_or_outside_are_invalid():
    K = np.array([[100.0, 0, 50], [0, 100, 40], [0, 0, 1]])
    pts = np.array([[0, 0, 1.0], [0, 0, -1.0], [10, 0, 1.0], [-0.504, -0.404, 1.0], [-0.506, 0, 1.0]])
    m = spatial_mapping(pts, K, (80, 100), (4, 5))
    assert m.valid.tolist() == [True, False, False, True, False]
    assert m.cells[3].tolist() == [0, 0]
    with pytest.raises(InputError, match="odd"):
        window_indices(np.zeros((1, 2), np.int64), (4, 5), 2)
