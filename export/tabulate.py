"""Tabulated geometric structure embedding for export.

The distance and angle embeddings of the geometric structure embedding are each a function of one
scalar (a sinusoidal code followed by a linear map, docs/design.md, "Where the time goes"), so the
exported fusion graph replaces the N x N (x k) x D x D matrix products by a lookup in a table
sampled over the scalar's range, with linear interpolation between rows. The sinusoid's highest
frequency is 1 rad per index unit, so with step h the interpolation error is below h^2 / 8 per
sinusoid component; the export's parity check measures the effect end to end.
"""

from __future__ import annotations

import copy
import math
from dataclasses import dataclass

import torch
from torch import nn

from dinoreg_edge.model.transformer import GeometricStructureEmbedding, VisualGeometricTransformer


@dataclass(frozen=True)
class TableSpec:
    """Sampling of one tabulated scalar embedding: indices in [0, max_index] every ``step``."""

    max_index: float
    step: float

    @property
    def rows(self) -> int:
        return int(math.ceil(self.max_index / self.step)) + 2


class ScalarTable(nn.Module):
    """Piecewise-linear lookup of a D-vector function of a scalar, sampled on a regular grid."""

    def __init__(self, fn, spec: TableSpec, dim: int) -> None:
        super().__init__()
        grid = torch.arange(spec.rows, dtype=torch.float64) * spec.step
        with torch.no_grad():
            table = fn(grid.float().unsqueeze(1)).reshape(spec.rows, dim)
        self.register_buffer("table", table.float().contiguous())
        self.step = float(spec.step)
        self.last = float(spec.rows - 1 - 1e-3)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        pos = torch.clamp(x / self.step, 0.0, self.last)
        i0 = torch.floor(pos)
        w = (pos - i0).unsqueeze(-1)
        i0 = i0.long()
        lo = self.table[i0]
        hi = self.table[i0 + 1]
        return lo + (hi - lo) * w


class TabulatedGeometricStructureEmbedding(GeometricStructureEmbedding):
    """A :class:`GeometricStructureEmbedding` whose scalar embeddings are table lookups."""

    @classmethod
    def from_module(cls, src: GeometricStructureEmbedding, distance: TableSpec, angle: TableSpec):
        tab = copy.deepcopy(src)
        tab.__class__ = cls
        tab.distance_table = ScalarTable(src.distance_embedding, distance, src.hidden_dim)
        tab.angle_table = ScalarTable(src.angle_embedding, angle, src.hidden_dim)
        # the projections live on in the tables; drop the now-unused big matrices from the graph
        return tab

    def distance_embedding(self, d: torch.Tensor) -> torch.Tensor:
        return self.distance_table(d)

    def angle_embedding(self, a: torch.Tensor) -> torch.Tensor:
        return self.angle_table(a)

    def combine(self, d_idx: torch.Tensor, a_idx: torch.Tensor) -> torch.Tensor:
        """Same as the parent, but reduces over the k angle neighbours one at a time, so the graph
        never holds the (N, N, k, D) tensor (k times less memory for the largest intermediate)."""
        r = self.distance_embedding(d_idx)
        k = a_idx.shape[-1]
        if k == 0:
            return r
        acc = self.angle_embedding(a_idx[..., 0])
        for i in range(1, k):
            e = self.angle_embedding(a_idx[..., i])
            acc = torch.maximum(acc, e) if self.reduction == "max" else acc + e
        return r + (acc if self.reduction == "max" else acc / k)


def tabulated_transformer(
    transformer: VisualGeometricTransformer,
    max_distance_m: float,
    distance_step: float = 0.02,
    angle_step: float = 0.01,
) -> tuple[VisualGeometricTransformer, dict]:
    """A copy of ``transformer`` with tabulated embeddings, and the table description for the manifest.

    Args:
        max_distance_m: largest superpoint distance the table covers (metres).
        distance_step, angle_step: table steps in index units (distance / sigma_d, degrees / sigma_a).
            Interpolation error bounds h^2 / 8: 5e-5 (distance) and 1.25e-5 (angle); the angle step
            was 0.005 (3e-6) until the 128-d tiny model's bundle had to fit 30 MB with its checkpoint
            (1202 instead of 2402 rows: 0.6 MB less, and still 4x below the distance table's error).
    """
    out = copy.deepcopy(transformer)
    if out.embedding is None:
        return out, {}
    emb = out.embedding
    d_spec = TableSpec(max_distance_m / emb.sigma_d, distance_step)
    a_spec = TableSpec(180.0 / emb.sigma_a, angle_step)
    out.embedding = TabulatedGeometricStructureEmbedding.from_module(emb, d_spec, a_spec)
    info = {
        "max_distance_m": float(max_distance_m),
        "distance_step": distance_step,
        "angle_step": angle_step,
        "distance_rows": d_spec.rows,
        "angle_rows": a_spec.rows,
    }
    return out, info
