"""KPConv-FPN geometric backbone (GeoTransformer's, 4 stages for RGB-D / 3DMatch, 5 for KITTI).

Encoder: stage 1 is ConvBlock + ResidualBlock at the input resolution; every further stage s is a
strided ResidualBlock (subsampling from stage s-1) followed by two ResidualBlocks, doubling the
channels (stage s outputs ``init_dim * 2**s``) and the kernel radius / sigma per stage. Decoder:
nearest upsampling + concatenation + unary blocks back to stage index 1 (the first downsampled
level). Outputs: coarse (superpoint) features at the last stage, fine point features at stage 1.

Module names (``encoder{s}_{j}``, ``decoder{s}``) match GeoTransformer's so its checkpoints load.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass
from functools import reduce
from typing import Any

import numpy as np
import torch
import torch.nn as nn

from dinoreg_edge.errors import ConfigError
from dinoreg_edge.model.kpconv import (
    NORM_MODES,
    ConvBlock,
    LastUnaryBlock,
    ResidualBlock,
    UnaryBlock,
    nearest_upsample,
)


@dataclass(frozen=True)
class BackboneConfig:
    """Hyper-parameters of the KPConv-FPN.

    Attributes:
        num_stages: pyramid stages S (>= 3); must equal the pyramid's.
        input_dim: per-point input feature size (GeoTransformer feeds ones: 1).
        init_dim: channels of the first KPConv; stage s (1-based) outputs ``init_dim * 2**s``.
        output_dim: fine (point) feature size.
        kernel_size: kernel points per KPConv.
        init_radius: stage-0 KPConv radius, metres (= the pyramid's stage-0 neighbour radius).
        init_sigma: stage-0 kernel point influence distance, metres.
        group_norm: GroupNorm groups; must divide every normalised channel count.
        norm_mode: 'pair' (statistics shared by the stacked clouds, GeoTransformer) or 'frame'
            (per cloud; features independent of the partner cloud).
    """

    num_stages: int = 4
    input_dim: int = 1
    init_dim: int = 64
    output_dim: int = 256
    kernel_size: int = 15
    init_radius: float = 2.5 * 0.025
    init_sigma: float = 2.0 * 0.025
    group_norm: int = 32
    norm_mode: str = "pair"

    def __post_init__(self) -> None:
        for name in ("num_stages", "input_dim", "init_dim", "output_dim", "kernel_size", "group_norm"):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, (int, np.integer)) or value < 1:
                raise ConfigError(f"BackboneConfig.{name} must be a positive integer, got {value!r}")
        if self.num_stages < 3:
            raise ConfigError(f"BackboneConfig.num_stages must be >= 3 (KPConv-FPN), got {self.num_stages}")
        if self.init_dim % 2 != 0:
            raise ConfigError(
                f"BackboneConfig.init_dim must be even (the stage-1 bottleneck has init_dim/2 channels), "
                f"got {self.init_dim}"
            )
        for name in ("init_radius", "init_sigma"):
            value = getattr(self, name)
            if not (isinstance(value, (int, float)) and math.isfinite(value) and value > 0):
                raise ConfigError(f"BackboneConfig.{name} must be a finite positive length in metres, got {value!r}")
        if self.norm_mode not in NORM_MODES:
            raise ConfigError(f"BackboneConfig.norm_mode must be one of {NORM_MODES}, got {self.norm_mode!r}")
        channels = self.normalized_channels()
        bad = [c for c in channels if c % self.group_norm != 0]
        if bad:
            largest = reduce(math.gcd, channels)
            raise ConfigError(
                f"BackboneConfig.group_norm={self.group_norm} does not divide the normalised channel "
                f"counts {bad} (all: {channels}) of init_dim={self.init_dim}; use a divisor of {largest}"
            )

    def stage_dim(self, stage: int) -> int:
        """Encoder output channels at 0-based stage index ``stage``: init_dim * 2**(stage + 1)."""
        return self.init_dim * 2 ** (stage + 1)

    @property
    def coarse_dim(self) -> int:
        """Channels of the coarse (last-stage) features."""
        return self.stage_dim(self.num_stages - 1)

    @property
    def fine_dim(self) -> int:
        """Channels of the fine (stage-1) features."""
        return self.output_dim

    def normalized_channels(self) -> list[int]:
        """Sorted distinct channel counts that a GroupNorm normalises in this network."""
        chans = {self.init_dim}  # encoder1_1
        for _, out_c, _ in _residual_specs(self):
            chans.update({out_c // 4, out_c})  # bottleneck norm_conv / unary1, and unary2 / shortcut
        for s in range(3, self.num_stages):  # decoders with a norm (decoder2 is a plain Linear)
            chans.add(self.stage_dim(s - 1))
        return sorted(chans)

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> BackboneConfig:
        known = {f: d[f] for f in cls.__dataclass_fields__ if f in d}
        unknown = sorted(set(d) - set(known))
        if unknown:
            raise ConfigError(f"BackboneConfig: unknown keys {unknown}")
        return cls(**known)


def _residual_specs(cfg: BackboneConfig) -> list[tuple[int, int, str]]:
    """(in, out, name) of every ResidualBlock in build order."""
    d = cfg.init_dim
    specs = [(d, 2 * d, "encoder1_2")]
    for s in range(2, cfg.num_stages + 1):
        prev, cur = cfg.stage_dim(s - 2), cfg.stage_dim(s - 1)
        specs += [(prev, prev, f"encoder{s}_1"), (prev, cur, f"encoder{s}_2"), (cur, cur, f"encoder{s}_3")]
    return specs


# GeoTransformer's configurations: 3DMatch (4 stages, 2.5 cm voxels) and KITTI (5 stages, 30 cm).
INDOOR_BACKBONE = BackboneConfig(num_stages=4, init_radius=2.5 * 0.025, init_sigma=2.0 * 0.025)
OUTDOOR_BACKBONE = BackboneConfig(num_stages=5, init_radius=4.25 * 0.3, init_sigma=2.0 * 0.3)


class KPConvFPN(nn.Module):
    """KPConv feature pyramid: stacked clouds -> (coarse, fine) features."""

    def __init__(self, config: BackboneConfig) -> None:
        super().__init__()
        if not isinstance(config, BackboneConfig):
            raise TypeError(f"KPConvFPN expects a BackboneConfig, got {type(config).__name__}")
        self.config = config
        c = config
        k, r0, s0, g, mode = c.kernel_size, c.init_radius, c.init_sigma, c.group_norm, c.norm_mode

        self.encoder1_1 = ConvBlock(c.input_dim, c.init_dim, k, r0, s0, g, norm_mode=mode)
        self.encoder1_2 = ResidualBlock(c.init_dim, c.stage_dim(0), k, r0, s0, g, norm_mode=mode)
        for s in range(2, c.num_stages + 1):
            i = s - 1  # 0-based stage index of this encoder stage
            prev, cur = c.stage_dim(i - 1), c.stage_dim(i)
            r_prev, s_prev = r0 * 2 ** (i - 1), s0 * 2 ** (i - 1)
            r_cur, s_cur = r0 * 2**i, s0 * 2**i
            # The strided block convolves on the finer stage, so it uses that stage's radius.
            self.add_module(
                f"encoder{s}_1", ResidualBlock(prev, prev, k, r_prev, s_prev, g, strided=True, norm_mode=mode)
            )
            self.add_module(f"encoder{s}_2", ResidualBlock(prev, cur, k, r_cur, s_cur, g, norm_mode=mode))
            self.add_module(f"encoder{s}_3", ResidualBlock(cur, cur, k, r_cur, s_cur, g, norm_mode=mode))
        for s in range(c.num_stages - 1, 2, -1):
            # Input: upsampled stage s+1 features (stage_dim(s) channels) + stage s skip.
            in_c = c.stage_dim(s) + c.stage_dim(s - 1)
            self.add_module(f"decoder{s}", UnaryBlock(in_c, c.stage_dim(s - 1), g, norm_mode=mode))
        self.decoder2 = LastUnaryBlock(c.stage_dim(2) + c.stage_dim(1), c.output_dim)

    @property
    def num_stages(self) -> int:
        return self.config.num_stages

    @property
    def coarse_dim(self) -> int:
        """Channels of the coarse features (1024 for 3DMatch, 2048 for KITTI at init_dim 64)."""
        return self.config.coarse_dim

    @property
    def fine_dim(self) -> int:
        """Channels of the fine features (``output_dim``)."""
        return self.config.fine_dim

    def forward(
        self,
        feats: torch.Tensor,
        points: list[torch.Tensor],
        neighbors: list[torch.Tensor],
        subsampling: list[torch.Tensor],
        upsampling: list[torch.Tensor],
        lengths: list[torch.Tensor] | None = None,
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """
        Args:
            feats: (N_0, input_dim) input point features (GeoTransformer: ones).
            points: S tensors (N_i, 3) float32 metres.
            neighbors: S tensors (N_i, H_i) int64, shadow N_i.
            subsampling: S-1 tensors (N_{i+1}, H_i) int64 into stage i, shadow N_i.
            upsampling: S-1 tensors (N_i, H_{i+1}) int64 into stage i+1, nearest first, shadow N_{i+1}.
            lengths: S tensors (B,) int64 points per cloud; needed by norm_mode='frame' with B > 1,
                ignored by 'pair'. None means one cloud.

        Returns:
            coarse_feats (N_{S-1}, coarse_dim) and fine_feats (N_1, fine_dim).
        """
        self._check_inputs(feats, points, neighbors, subsampling, upsampling, lengths)

        def lens(i: int) -> torch.Tensor | None:
            return None if lengths is None else lengths[i]

        x = self.encoder1_1(feats, points[0], points[0], neighbors[0], lens(0))
        x = self.encoder1_2(x, points[0], points[0], neighbors[0], lens(0))
        skips = [x]
        for s in range(2, self.num_stages + 1):
            i = s - 1
            x = getattr(self, f"encoder{s}_1")(x, points[i], points[i - 1], subsampling[i - 1], lens(i - 1), lens(i))
            x = getattr(self, f"encoder{s}_2")(x, points[i], points[i], neighbors[i], lens(i))
            x = getattr(self, f"encoder{s}_3")(x, points[i], points[i], neighbors[i], lens(i))
            skips.append(x)

        coarse = x
        latent = coarse
        for s in range(self.num_stages - 1, 1, -1):
            i = s - 1  # decode onto 0-based stage i from stage i + 1
            latent = torch.cat([nearest_upsample(latent, upsampling[i]), skips[i]], dim=1)
            latent = getattr(self, f"decoder{s}")(latent, lens(i))
        return coarse, latent

    def _check_inputs(
        self,
        feats: torch.Tensor,
        points: list[torch.Tensor],
        neighbors: list[torch.Tensor],
        subsampling: list[torch.Tensor],
        upsampling: list[torch.Tensor],
        lengths: list[torch.Tensor] | None,
    ) -> None:
        S = self.num_stages
        counts = {
            "points": (points, S),
            "neighbors": (neighbors, S),
            "subsampling": (subsampling, S - 1),
            "upsampling": (upsampling, S - 1),
        }
        if lengths is not None:
            counts["lengths"] = (lengths, S)
        for name, (seq, expected) in counts.items():
            if len(seq) != expected:
                raise ConfigError(
                    f"KPConvFPN ({S} stages): expected {expected} '{name}' tensors, got {len(seq)} "
                    f"(does the pyramid config have num_stages={S}?)"
                )
        if feats.dim() != 2 or feats.shape[1] != self.config.input_dim or feats.shape[0] != points[0].shape[0]:
            raise ConfigError(
                f"KPConvFPN: feats must be (N_0={points[0].shape[0]}, input_dim={self.config.input_dim}), "
                f"got {tuple(feats.shape)}"
            )


def pyramid_to_tensors(pyramid: Any, device: torch.device | str = "cpu") -> dict[str, list[torch.Tensor]]:
    """Convert a ``runtime.geometry.Pyramid`` (numpy) into the backbone's tensor inputs.

    Args:
        pyramid: object with list attributes ``points`` (N_i, 3) float, ``lengths`` (B,) int,
            ``neighbors``, ``subsampling``, ``upsampling`` (int index tables).
        device: target device.

    Returns:
        dict with keys 'points' (float32), 'lengths', 'neighbors', 'subsampling', 'upsampling'
        (int64), each a list of tensors per stage — pass as ``backbone(feats, **tensors)``.
    """
    out: dict[str, list[torch.Tensor]] = {}
    for key, dtype in (
        ("points", np.float32),
        ("lengths", np.int64),
        ("neighbors", np.int64),
        ("subsampling", np.int64),
        ("upsampling", np.int64),
    ):
        arrays = getattr(pyramid, key, None)
        if arrays is None:
            raise ConfigError(f"pyramid_to_tensors: the pyramid has no '{key}' attribute (expected a Pyramid)")
        out[key] = [torch.from_numpy(np.ascontiguousarray(a, dtype=dtype)).to(device) for a in arrays]
    return out
