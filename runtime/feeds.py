"""The input arrays of every subgraph, built one way for the runtime and the exporter (numpy, no torch).

Each ``*_feeds`` function maps frame geometry (:class:`~runtime.frame_geometry.FrameGeometry`) and
upstream subgraph outputs to a feed dict whose keys are the subgraph's input names in the order of
the registry (:mod:`runtime.subgraphs`): the runtime passes it to ONNX Runtime as it is, and the
exporter turns its values into the torch wrappers' positional arguments
(``[torch.from_numpy(a) for a in feeds.values()]``), so PyTorch, the parity check, calibration
and the deployed runtime all see the same inputs.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

from dinoreg_edge.runtime.frame_geometry import FrameGeometry
from dinoreg_edge.runtime.geometry.pyramid import Pyramid, stack_pyramids
from dinoreg_edge.runtime.mapping import gather_windows
from dinoreg_edge.runtime.subgraphs import SUBGRAPHS, fusion_inputs, geometric_inputs

Feeds = dict[str, np.ndarray]


def _named(names: Sequence[str], arrays: Sequence[np.ndarray]) -> Feeds:
    if len(names) != len(arrays):
        raise ValueError(f"{len(arrays)} arrays for the {len(names)} inputs {list(names)}")
    return dict(zip(names, arrays))


def gather_padded(rows: np.ndarray, index: np.ndarray) -> np.ndarray:
    """``rows`` (N, C) with a zero row appended, gathered at ``index`` (any shape, values 0..N; N = the shadow)."""
    return np.concatenate([rows, np.zeros((1, rows.shape[1]), rows.dtype)])[index]


# ------------------------------------------------------------------ visual
def visual_feeds(image: np.ndarray) -> Feeds:
    """(1, 3, H_in, W_in) normalised image -> visual feeds."""
    return _named(SUBGRAPHS["visual"].input_names(), [image])


def frame_windows(feature_map: np.ndarray, geometry: FrameGeometry) -> np.ndarray:
    """The visual subgraph's (1, C, H', W') output -> (M, K*K*C) windows around the frame's kept superpoints."""
    return gather_windows(feature_map[0], geometry.mapping.window_index)


# ------------------------------------------------------------------ geometric
def pyramid_arrays(pyramid: Pyramid) -> list[np.ndarray]:
    """Flat pyramid arrays in the geometric subgraph's input order: points, neighbours, subsampling,
    upsampling from stage 1 (``upsampling[0]`` is empty and not an input)."""
    p = pyramid
    return [*p.points, *p.neighbors, *p.subsampling, *p.upsampling[1:]]


def geometric_feeds(geometries: Sequence[FrameGeometry]) -> Feeds:
    """One frame (per-frame normalisation) or a pair stacked in order ('pair' normalisation) -> geometric feeds."""
    p = stack_pyramids([g.pyramid for g in geometries])
    return _named(geometric_inputs(p.num_stages), pyramid_arrays(p))


def split_geometric(
    coarse: np.ndarray, fine: np.ndarray, geometries: Sequence[FrameGeometry]
) -> list[tuple[np.ndarray, np.ndarray]]:
    """The geometric outputs of :func:`geometric_feeds` -> per frame (coarse features of its kept
    superpoints (M, C_c), fine point features (N_1, C_f))."""
    out, c0, f0 = [], 0, 0
    for g in geometries:
        nc, nf = g.pyramid.points[-1].shape[0], g.pyramid.points[1].shape[0]
        out.append((coarse[c0 : c0 + nc][g.superpoint_index], fine[f0 : f0 + nf]))
        c0, f0 = c0 + nc, f0 + nf
    return out


# ------------------------------------------------------------------ fusion
def fusion_feeds(
    ref_coarse: np.ndarray,
    src_coarse: np.ndarray,
    ref: FrameGeometry,
    src: FrameGeometry,
    windows: tuple[np.ndarray, np.ndarray] | None = None,
) -> Feeds:
    """Kept-superpoint coarse features and superpoints of both frames (+ their visual ``windows`` and
    normalised pixel positions for a model with a visual branch) -> fusion feeds."""
    arrays = [ref_coarse, src_coarse, ref.superpoints, src.superpoints]
    if windows is not None:
        arrays += [windows[0], windows[1], ref.mapping.uv_norm, src.mapping.uv_norm]
    return _named(fusion_inputs(windows is not None), arrays)


# ------------------------------------------------------------------ fine
def fine_feeds(
    ref_fine: np.ndarray,
    src_fine: np.ndarray,
    ref: FrameGeometry,
    src: FrameGeometry,
    ref_nodes: np.ndarray,
    src_nodes: np.ndarray,
) -> Feeds:
    """Fine point features of both frames and the matched superpoint pairs (``ref_nodes[k]``,
    ``src_nodes[k]``) -> fine feeds: each patch's point features (zero at the shadow index) and masks."""
    return _named(
        SUBGRAPHS["fine"].input_names(),
        [
            gather_padded(ref_fine, ref.node_knn_indices[ref_nodes]),
            gather_padded(src_fine, src.node_knn_indices[src_nodes]),
            ref.node_knn_masks[ref_nodes],
            src.node_knn_masks[src_nodes],
        ],
    )


def patch_points(geometry: FrameGeometry, nodes: np.ndarray) -> np.ndarray:
    """(P, point_limit, 3) fine points of the patches ``nodes`` (zero at the shadow index), aligned with :func:`fine_feeds`."""
    return gather_padded(geometry.fine_points, geometry.node_knn_indices[nodes])
