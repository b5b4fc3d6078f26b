"""Patch-level visual-geometric feature fusion (paper section "Spatial Mapping and Feature Fusion").

The K x K window aggregation (eq. window_conv) is a K x K convolution evaluated only at each
superpoint's cell, i.e. one linear map of the gathered window (K*K*C_vis -> C_red); the geometric
feature is reduced to the same width; both are concatenated and fused by a feed-forward network.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
from torch import nn

from dinoreg_edge.errors import ConfigError


@dataclass(frozen=True)
class FusionConfig:
    """Widths of the fusion stage (standard DINOReg: window 3, reduced 256, FFN 1024 -> 512)."""

    window: int = 3
    reduced_dim: int = 256
    ffn_hidden: int = 1024
    output_dim: int = 512

    def __post_init__(self) -> None:
        if self.window < 1 or self.window % 2 == 0:
            raise ConfigError(f"FusionConfig.window must be a positive odd integer, got {self.window}")


def gather_windows_torch(feature_map: torch.Tensor, window_index: torch.Tensor) -> torch.Tensor:
    """Gather K x K windows of patch features (torch twin of ``runtime.mapping.gather_windows``).

    Args:
        feature_map: (C, H', W') patch features.
        window_index: (N, K*K) int64 flat cell indices, padding index H'*W' for cells off the grid.

    Returns:
        (N, K*K*C), window-position-major.
    """
    C = feature_map.shape[0]
    flat = feature_map.reshape(C, -1).transpose(0, 1)
    padded = torch.cat([flat, flat.new_zeros(1, C)], dim=0)
    return padded[window_index].reshape(window_index.shape[0], -1)


class PatchFusion(nn.Module):
    """Window aggregation + geometric reduction + FFN fusion.

    Args:
        visual_dim: C_vis of the DINOv2 patch features (384 ViT-S, 768 ViT-B).
        geometric_dim: C_geo of the KPConv-FPN coarse features (1024 indoor, 2048 KITTI).
    """

    def __init__(self, visual_dim: int, geometric_dim: int, config: FusionConfig) -> None:
        super().__init__()
        self.config = config
        k2 = config.window * config.window
        self.window_proj = nn.Linear(k2 * visual_dim, config.reduced_dim)
        self.geometric_proj = nn.Linear(geometric_dim, config.reduced_dim)
        self.ffn = nn.Sequential(
            nn.Linear(2 * config.reduced_dim, config.ffn_hidden),
            nn.LeakyReLU(0.1),
            nn.Linear(config.ffn_hidden, config.output_dim),
        )

    @property
    def output_dim(self) -> int:
        return self.config.output_dim

    def forward(self, geometric_feats: torch.Tensor, visual_windows: torch.Tensor) -> torch.Tensor:
        """(N, C_geo) superpoint features + (N, K*K*C_vis) gathered windows -> (N, output_dim)."""
        visual = self.window_proj(visual_windows)
        geometric = self.geometric_proj(geometric_feats)
        return self.ffn(torch.cat([geometric, visual], dim=1))
