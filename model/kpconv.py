"""KPConv building blocks (rigid kernel point convolution) in GeoTransformer's "stack mode".

Point sets are batch-free: B clouds (B = 1 for a frame, 2 for a pair) are stacked along the point
axis, ``(N, C)`` features with per-cloud ``lengths``. Neighbour index tables are padded with a
*shadow index* equal to the number of support points; the shadow point sits at infinity (zero
kernel influence) and carries a zero feature.

The module and parameter names (``KPConv.weights``, ``norm.norm.weight``, ``unary1``, ``unary2``,
``unary_shortcut``, ``norm_conv``, ``mlp``) mirror GeoTransformer's so that its backbone state dicts
load unchanged.
"""

from __future__ import annotations

import functools
import math

import numpy as np
import torch
import torch.nn as nn

from dinoreg_edge.errors import ConfigError

NORM_MODES = ("pair", "frame")

# ----------------------------------------------------------------------------------------------
# Kernel points
# ----------------------------------------------------------------------------------------------

# Mean distance of the non-centre kernel points from the centre, as a fraction of the KPConv
# radius (KPConv / GeoTransformer's ``ratio=0.66`` rescaling after optimisation).
KERNEL_RATIO = 0.66


@functools.lru_cache(maxsize=16)
def _unit_kernel_points(kernel_size: int, dimension: int, seed: int) -> np.ndarray:
    """Optimised unit kernel (kernel_size, dimension) float64; row 0 is the fixed centre."""
    if kernel_size == 1:
        return np.zeros((1, dimension))
    rng = np.random.default_rng(seed)
    restarts, max_iter = 16, 2000
    free = kernel_size - 1
    # Start uniformly inside the ball of radius sqrt(0.5) (KPConv's initialisation region).
    direction = rng.normal(size=(restarts, free, dimension))
    direction /= np.linalg.norm(direction, axis=-1, keepdims=True)
    r = np.sqrt(0.5) * rng.uniform(size=(restarts, free, 1)) ** (1.0 / dimension)
    pts = direction * r  # (R, free, D)

    def energy_and_grad(p: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        # Energy: sum over pairs of 1/d (including the fixed centre at the origin, so the free
        # points are pushed off it) + 5 |x|^2 confining potential (KPConv's "circle potential").
        allp = np.concatenate([np.zeros((p.shape[0], 1, dimension)), p], axis=1)  # (R, K, D)
        diff = p[:, :, None, :] - allp[:, None, :, :]  # (R, free, K, D)
        d2 = np.sum(diff**2, axis=-1)
        # The self-pair (free point i vs itself, column i + 1) has d2 = 0: mask it out.
        self_mask = np.zeros((free, kernel_size), dtype=bool)
        self_mask[np.arange(free), np.arange(free) + 1] = True
        d2 = np.where(self_mask, np.inf, d2)
        d = np.sqrt(d2)
        inv = 1.0 / d
        # Pairs among free points are counted twice in the row sums -> halve; centre pairs once.
        e_pairs = 0.5 * inv[:, :, 1:].sum(axis=(1, 2)) + inv[:, :, 0].sum(axis=1)
        energy = e_pairs + 5.0 * np.sum(p**2, axis=(1, 2))
        grad = -np.sum(diff * (inv**3)[..., None], axis=2) + 10.0 * p
        return energy, grad

    # Clipped, decaying gradient steps (as in KPConv's optimiser): robust to the 1/d singularity.
    step, decay, clip = 1e-2, 0.9995, 0.05
    for _ in range(max_iter):
        _, grad = energy_and_grad(pts)
        gnorm = np.linalg.norm(grad, axis=-1, keepdims=True)
        move = np.minimum(step * gnorm, clip)
        pts = pts - move * grad / (gnorm + 1e-12)
        step *= decay
    energy, _ = energy_and_grad(pts)
    best = pts[int(np.argmin(energy))]
    # Rescale so the mean radius of the free points equals KERNEL_RATIO (of a unit radius).
    best = best * (KERNEL_RATIO / np.mean(np.linalg.norm(best, axis=-1)))
    return np.concatenate([np.zeros((1, dimension)), best], axis=0)


def make_kernel_points(kernel_size: int, radius: float, dimension: int = 3, seed: int = 0) -> np.ndarray:
    """Deterministic rigid KPConv kernel with a fixed centre point.

    One point is fixed at the origin; the other ``kernel_size - 1`` minimise a repulsion energy
    (sum of 1/d over pairs) plus a quadratic confinement inside the unit ball, by clipped gradient
    descent from 16 seeded random starts (lowest energy wins). The result is rescaled so
    the mean distance of the free points from the centre is ``0.66 * radius`` — KPConv's
    convention, which keeps every kernel point well inside ``radius``.

    Unlike GeoTransformer's ``load_kernels`` no random rotation or jitter is applied, so every
    KPConv with the same ``kernel_size`` shares the same (scaled) disposition.

    Args:
        kernel_size: number of kernel points K (>= 1).
        radius: KPConv radius in metres (> 0).
        dimension: point dimension (3 for point clouds).
        seed: seed of the optimiser's random starts.

    Returns:
        (K, dimension) float32 kernel point offsets in metres; row 0 is the origin.
    """
    if int(kernel_size) != kernel_size or kernel_size < 1:
        raise ConfigError(f"kernel_size must be a positive integer, got {kernel_size!r}")
    if not radius > 0:
        raise ConfigError(f"kernel radius must be > 0 metres, got {radius!r}")
    if dimension < 1:
        raise ConfigError(f"dimension must be >= 1, got {dimension!r}")
    return (_unit_kernel_points(int(kernel_size), int(dimension), int(seed)) * radius).astype(np.float32)


# ----------------------------------------------------------------------------------------------
# Functional ops
# ----------------------------------------------------------------------------------------------


def _gather(data: torch.Tensor, indices: torch.Tensor) -> torch.Tensor:
    """data (N, C), indices (M, H) int64 -> (M, H, C) via one index_select (ONNX Gather)."""
    return data.index_select(0, indices.reshape(-1)).reshape(indices.shape[0], indices.shape[1], data.shape[1])


def _pad_zero_row(x: torch.Tensor) -> torch.Tensor:
    """Append the shadow row: (N, C) -> (N + 1, C), last row zero."""
    return torch.cat([x, torch.zeros_like(x[:1])], dim=0)


def maxpool(feats: torch.Tensor, neighbor_indices: torch.Tensor) -> torch.Tensor:
    """Max of the neighbours' features; the shadow neighbour contributes a zero feature.

    Args:
        feats: (N, C) support features.
        neighbor_indices: (M, H) int64 into ``feats`` rows, shadow index N.

    Returns:
        (M, C) pooled features.
    """
    return _gather(_pad_zero_row(feats), neighbor_indices).max(dim=1).values


def nearest_upsample(feats: torch.Tensor, upsample_indices: torch.Tensor) -> torch.Tensor:
    """Copy each fine point's nearest coarse feature (column 0 of the distance-sorted table).

    Args:
        feats: (N_coarse, C) coarse features.
        upsample_indices: (N_fine, H) int64 into ``feats`` rows, nearest first, shadow N_coarse
            (a fine point with no coarse point in range gets a zero feature).

    Returns:
        (N_fine, C) features.
    """
    return _pad_zero_row(feats).index_select(0, upsample_indices[:, 0])


# ----------------------------------------------------------------------------------------------
# KPConv
# ----------------------------------------------------------------------------------------------


class KPConv(nn.Module):
    """Rigid kernel point convolution with linear kernel correlation.

    ``out[q] = (1 / n_q) * sum_h sum_k max(0, 1 - |p_h - q - x_k| / sigma) * f_h @ W_k (+ bias)``
    where ``n_q`` is the number of neighbours whose feature sum is > 0 (at least 1) —
    GeoTransformer's normalisation.
    """

    def __init__(
        self,
        in_channels: int,
        out_channels: int,
        kernel_size: int,
        radius: float,
        sigma: float,
        bias: bool = False,
        dimension: int = 3,
        inf: float = 1e6,
    ) -> None:
        """
        Args:
            in_channels, out_channels: feature dimensions.
            kernel_size: number of kernel points K.
            radius: radius (m) the kernel points are spread in (the neighbour search radius).
            sigma: influence distance (m) of each kernel point.
            bias: add a learnable bias.
            dimension: point dimension.
            inf: coordinate of the shadow point (far enough to have zero influence).
        """
        super().__init__()
        if not sigma > 0:
            raise ConfigError(f"KPConv sigma must be > 0 metres, got {sigma!r}")
        if in_channels < 1 or out_channels < 1:
            raise ConfigError(f"KPConv channels must be >= 1, got in={in_channels}, out={out_channels}")
        self.kernel_size = int(kernel_size)
        self.in_channels = int(in_channels)
        self.out_channels = int(out_channels)
        self.radius = float(radius)
        self.sigma = float(sigma)
        self.dimension = int(dimension)
        self.inf = float(inf)

        self.weights = nn.Parameter(torch.zeros(self.kernel_size, self.in_channels, self.out_channels))
        if bias:
            self.bias = nn.Parameter(torch.zeros(self.out_channels))
        else:
            self.register_parameter("bias", None)
        self.reset_parameters()
        # A buffer, so that checkpoints and exported graphs carry the exact kernel used.
        kp = torch.from_numpy(make_kernel_points(self.kernel_size, self.radius, self.dimension))
        self.register_buffer("kernel_points", kp)

    def reset_parameters(self) -> None:
        # Same initialisation as GeoTransformer (kaiming-uniform on the (K, Cin, Cout) tensor).
        nn.init.kaiming_uniform_(self.weights, a=math.sqrt(5))
        if self.bias is not None:
            fan_in, _ = nn.init._calculate_fan_in_and_fan_out(self.weights)
            bound = 1.0 / math.sqrt(fan_in)
            nn.init.uniform_(self.bias, -bound, bound)

    def forward(
        self,
        s_feats: torch.Tensor,
        q_points: torch.Tensor,
        s_points: torch.Tensor,
        neighbor_indices: torch.Tensor,
    ) -> torch.Tensor:
        """
        Args:
            s_feats: (Ns, Cin) support features.
            q_points: (Nq, 3) query points, metres.
            s_points: (Ns, 3) support points, metres.
            neighbor_indices: (Nq, H) int64 into the support set, shadow index Ns.

        Returns:
            (Nq, Cout) query features.
        """
        if s_feats.dim() != 2 or s_feats.shape[1] != self.in_channels:
            raise ConfigError(f"KPConv: s_feats must be (Ns, {self.in_channels}), got {tuple(s_feats.shape)}")
        if s_points.dim() != 2 or s_points.shape[0] != s_feats.shape[0]:
            raise ConfigError(f"KPConv: s_points must be (Ns={s_feats.shape[0]}, 3), got {tuple(s_points.shape)}")
        if neighbor_indices.dim() != 2 or neighbor_indices.shape[0] != q_points.shape[0]:
            raise ConfigError(
                f"KPConv: neighbor_indices must be (Nq={q_points.shape[0]}, H), got {tuple(neighbor_indices.shape)}"
            )
        shadow = torch.full_like(s_points[:1], self.inf)
        rel = _gather(torch.cat([s_points, shadow], dim=0), neighbor_indices) - q_points.unsqueeze(1)  # (M, H, 3)
        influence = self.kernel_influence(rel)  # (M, H, K)
        nb_feats = _gather(_pad_zero_row(s_feats), neighbor_indices)  # (M, H, Cin)
        per_kernel = torch.matmul(influence.transpose(1, 2), nb_feats)  # (M, K, Cin)
        # Sum over kernel points folded into one GEMM: (M, K*Cin) @ (K*Cin, Cout).
        out = torch.matmul(
            per_kernel.reshape(per_kernel.shape[0], -1),
            self.weights.reshape(self.kernel_size * self.in_channels, self.out_channels),
        )
        # GeoTransformer's neighbour count: neighbours whose feature sum is positive, at least 1.
        count = torch.sum((nb_feats.sum(dim=-1) > 0).to(out.dtype), dim=-1).clamp(min=1.0)
        out = out / count.unsqueeze(1)
        if self.bias is not None:
            out = out + self.bias
        return out

    def kernel_influence(self, rel: torch.Tensor) -> torch.Tensor:
        """Linear correlation ``max(0, 1 - |rel_h - x_k| / sigma)`` of every neighbour with every kernel point.

        ``|rel - x|^2 / sigma^2 = (|rel|^2 - 2 rel.x + |x|^2) / sigma^2`` is one matrix product of
        the neighbours' augmented coordinates ``[rel, |rel|^2, 1]`` (M, H, 5) with a (5, K) table
        of the kernel points scaled by 1 / sigma^2: the (M, H, K) differences are never formed
        coordinate by coordinate (the backbone's hottest loop is memory bound; this reads and
        writes it about half as often). Cancellation can leave a square a rounding error below
        zero; it is clamped before the square root.

        Args:
            rel: (M, H, 3) neighbour coordinates relative to their query point, metres.

        Returns:
            (M, H, K) influence in [0, 1].
        """
        kp = self.kernel_points.to(rel.dtype)  # (K, 3)
        table = torch.cat([-2.0 * kp, torch.ones_like(kp[:, :1]), (kp * kp).sum(dim=1, keepdim=True)], dim=1)
        table = (table / (self.sigma * self.sigma)).t()  # (5, K)
        augmented = torch.cat([rel, (rel * rel).sum(dim=-1, keepdim=True), torch.ones_like(rel[..., :1])], dim=-1)
        scaled_sq = torch.relu(torch.matmul(augmented, table))  # (M, H, K): |rel - x_k|^2 / sigma^2
        return torch.relu(1.0 - torch.sqrt(scaled_sq))

    def extra_repr(self) -> str:
        return (
            f"kernel_size={self.kernel_size}, in_channels={self.in_channels}, out_channels={self.out_channels}, "
            f"radius={self.radius:g}, sigma={self.sigma:g}, bias={self.bias is not None}"
        )


# ----------------------------------------------------------------------------------------------
# Normalisation
# ----------------------------------------------------------------------------------------------


def _is_exporting() -> bool:
    """True while the graph is being traced / compiled (ONNX export), where shapes must stay symbolic."""
    if torch.jit.is_tracing() or torch.jit.is_scripting():
        return True
    compiler = getattr(torch, "compiler", None)
    return bool(compiler is not None and compiler.is_compiling())


def segment_group_norm(
    x: torch.Tensor,
    lengths: torch.Tensor,
    num_groups: int,
    weight: torch.Tensor | None,
    bias: torch.Tensor | None,
    eps: float = 1e-5,
) -> torch.Tensor:
    """GroupNorm with statistics per cloud, in closed form with a (N, B) membership mask.

    Export-friendly (no data-dependent slicing): shapes depend only on N, C and B. Two-pass
    (mean, then variance of the deviations) like torch's own GroupNorm.

    Args:
        x: (N, C) stacked features, cloud b occupying a contiguous block of ``lengths[b]`` rows.
        lengths: (B,) int64 points per cloud (sum N).
        num_groups: G, dividing C.
        weight, bias: (C,) affine parameters or None.

    Returns:
        (N, C) normalised features.
    """
    n, c = x.shape
    gsize = c // num_groups
    ends = torch.cumsum(lengths, dim=0)
    starts = ends - lengths
    idx = torch.arange(n, device=x.device, dtype=lengths.dtype).unsqueeze(1)  # (N, 1)
    member = ((idx >= starts.unsqueeze(0)) & (idx < ends.unsqueeze(0))).to(x.dtype)  # (N, B)
    count = (lengths.to(x.dtype) * gsize).clamp(min=1.0).unsqueeze(1)  # (B, 1)
    xg = x.reshape(n, num_groups, gsize)
    mean = torch.matmul(member.t(), xg.sum(dim=-1)) / count  # (B, G)
    dev = xg - torch.matmul(member, mean).unsqueeze(-1)  # (N, G, Cg)
    var = torch.matmul(member.t(), (dev * dev).sum(dim=-1)) / count  # (B, G), biased like GroupNorm
    rstd = torch.matmul(member, torch.rsqrt(var + eps))  # (N, G)
    y = (dev * rstd.unsqueeze(-1)).reshape(n, c)
    if weight is not None:
        y = y * weight
    if bias is not None:
        y = y + bias
    return y


class GroupNorm(nn.Module):
    """GroupNorm over the points of stacked clouds: (N, C) treated as (1, C, N).

    ``mode='pair'`` (GeoTransformer): one set of statistics over all stacked clouds, so a cloud's
    features depend on its partner. ``mode='frame'``: statistics per cloud (from ``lengths``), so a
    cloud's features are the same whatever it is stacked with — what a stream needs to cache
    per-frame features. With a single cloud (``lengths`` None or of length 1) the modes coincide.
    """

    def __init__(self, num_groups: int, num_channels: int, mode: str = "pair", eps: float = 1e-5) -> None:
        super().__init__()
        check_group_norm(num_groups, num_channels)
        if mode not in NORM_MODES:
            raise ConfigError(f"norm mode must be one of {NORM_MODES}, got {mode!r}")
        self.num_groups = int(num_groups)
        self.num_channels = int(num_channels)
        self.mode = mode
        # Wrapped (not subclassed) so state-dict keys are "...norm.norm.weight" as in GeoTransformer.
        self.norm = nn.GroupNorm(self.num_groups, self.num_channels, eps=eps)

    def forward(self, x: torch.Tensor, lengths: torch.Tensor | None = None) -> torch.Tensor:
        """
        Args:
            x: (N, C) features of the stacked clouds.
            lengths: (B,) int64 points per cloud; required in 'frame' mode when B > 1, ignored in
                'pair' mode. None means one cloud.

        Returns:
            (N, C) normalised features.
        """
        if x.dim() != 2 or x.shape[1] != self.num_channels:
            raise ConfigError(f"GroupNorm: expected (N, {self.num_channels}) features, got {tuple(x.shape)}")
        if self.mode == "frame" and lengths is not None and lengths.shape[0] > 1:
            return self._per_cloud(x, lengths)
        return self.norm(x.t().unsqueeze(0)).squeeze(0).t()

    def _per_cloud(self, x: torch.Tensor, lengths: torch.Tensor) -> torch.Tensor:
        if _is_exporting():
            return segment_group_norm(x, lengths, self.num_groups, self.norm.weight, self.norm.bias, self.norm.eps)
        sizes = [int(n) for n in lengths.tolist()]
        if sum(sizes) != x.shape[0]:
            raise ConfigError(f"GroupNorm: lengths {sizes} sum to {sum(sizes)}, but features have {x.shape[0]} rows")
        # Eager: normalise each cloud's own block — bit-for-bit what the cloud alone would get.
        parts = [self.norm(part.t().unsqueeze(0)).squeeze(0).t() for part in torch.split(x, sizes, dim=0)]
        return torch.cat(parts, dim=0)

    def extra_repr(self) -> str:
        return f"num_groups={self.num_groups}, num_channels={self.num_channels}, mode={self.mode!r}"


def check_group_norm(num_groups: int, num_channels: int) -> None:
    """Raise ValueError unless ``num_groups`` is a positive divisor of ``num_channels``."""
    if num_groups < 1 or num_channels % num_groups != 0:
        raise ConfigError(
            f"group_norm={num_groups} must be a positive divisor of the channel count {num_channels} "
            f"(GroupNorm splits the channels into equal groups)"
        )


# ----------------------------------------------------------------------------------------------
# Blocks
# ----------------------------------------------------------------------------------------------


class UnaryBlock(nn.Module):
    """Linear -> GroupNorm -> LeakyReLU(0.1) (ReLU optional), per point."""

    def __init__(
        self,
        in_channels: int,
        out_channels: int,
        group_norm: int,
        has_relu: bool = True,
        bias: bool = True,
        norm_mode: str = "pair",
    ) -> None:
        super().__init__()
        self.in_channels = in_channels
        self.out_channels = out_channels
        self.mlp = nn.Linear(in_channels, out_channels, bias=bias)
        self.norm = GroupNorm(group_norm, out_channels, mode=norm_mode)
        self.leaky_relu = nn.LeakyReLU(0.1) if has_relu else None

    def forward(self, x: torch.Tensor, lengths: torch.Tensor | None = None) -> torch.Tensor:
        """x (N, Cin), lengths (B,) or None -> (N, Cout)."""
        x = self.norm(self.mlp(x), lengths)
        if self.leaky_relu is not None:
            x = self.leaky_relu(x)
        return x


class LastUnaryBlock(nn.Module):
    """A plain Linear layer (no norm, no activation): the FPN's output head."""

    def __init__(self, in_channels: int, out_channels: int, bias: bool = True) -> None:
        super().__init__()
        self.in_channels = in_channels
        self.out_channels = out_channels
        self.mlp = nn.Linear(in_channels, out_channels, bias=bias)

    def forward(self, x: torch.Tensor, lengths: torch.Tensor | None = None) -> torch.Tensor:
        """x (N, Cin) -> (N, Cout); ``lengths`` is accepted for a uniform block interface."""
        return self.mlp(x)


class ConvBlock(nn.Module):
    """KPConv -> GroupNorm -> LeakyReLU."""

    def __init__(
        self,
        in_channels: int,
        out_channels: int,
        kernel_size: int,
        radius: float,
        sigma: float,
        group_norm: int,
        negative_slope: float = 0.1,
        bias: bool = True,
        norm_mode: str = "pair",
    ) -> None:
        super().__init__()
        self.in_channels = in_channels
        self.out_channels = out_channels
        self.KPConv = KPConv(in_channels, out_channels, kernel_size, radius, sigma, bias=bias)
        self.norm = GroupNorm(group_norm, out_channels, mode=norm_mode)
        self.leaky_relu = nn.LeakyReLU(negative_slope)

    def forward(
        self,
        s_feats: torch.Tensor,
        q_points: torch.Tensor,
        s_points: torch.Tensor,
        neighbor_indices: torch.Tensor,
        q_lengths: torch.Tensor | None = None,
    ) -> torch.Tensor:
        """s_feats (Ns, Cin), q_points (Nq, 3), s_points (Ns, 3), neighbor_indices (Nq, H),
        q_lengths (B,) of the query stage -> (Nq, Cout)."""
        x = self.KPConv(s_feats, q_points, s_points, neighbor_indices)
        return self.leaky_relu(self.norm(x, q_lengths))


class ResidualBlock(nn.Module):
    """KPConv bottleneck: unary(C/4) -> KPConv -> norm -> LeakyReLU -> unary(no ReLU), plus shortcut.

    ``strided=True`` maps a finer support stage onto coarser query points (``neighbor_indices`` is
    then the subsampling table) and max-pools the shortcut over the same neighbourhood.
    """

    def __init__(
        self,
        in_channels: int,
        out_channels: int,
        kernel_size: int,
        radius: float,
        sigma: float,
        group_norm: int,
        strided: bool = False,
        bias: bool = True,
        norm_mode: str = "pair",
    ) -> None:
        super().__init__()
        self.in_channels = in_channels
        self.out_channels = out_channels
        self.strided = strided
        mid_channels = out_channels // 4
        if mid_channels < 1:
            raise ConfigError(f"ResidualBlock: out_channels must be >= 4 (bottleneck C/4), got {out_channels}")
        self.mid_channels = mid_channels
        if in_channels != mid_channels:
            self.unary1: nn.Module = UnaryBlock(in_channels, mid_channels, group_norm, bias=bias, norm_mode=norm_mode)
        else:
            self.unary1 = nn.Identity()
        self.KPConv = KPConv(mid_channels, mid_channels, kernel_size, radius, sigma, bias=bias)
        self.norm_conv = GroupNorm(group_norm, mid_channels, mode=norm_mode)
        self.unary2 = UnaryBlock(mid_channels, out_channels, group_norm, has_relu=False, bias=bias, norm_mode=norm_mode)
        if in_channels != out_channels:
            self.unary_shortcut: nn.Module = UnaryBlock(
                in_channels, out_channels, group_norm, has_relu=False, bias=bias, norm_mode=norm_mode
            )
        else:
            self.unary_shortcut = nn.Identity()
        self.leaky_relu = nn.LeakyReLU(0.1)

    def forward(
        self,
        s_feats: torch.Tensor,
        q_points: torch.Tensor,
        s_points: torch.Tensor,
        neighbor_indices: torch.Tensor,
        s_lengths: torch.Tensor | None = None,
        q_lengths: torch.Tensor | None = None,
    ) -> torch.Tensor:
        """
        Args:
            s_feats: (Ns, Cin) support features.
            q_points: (Nq, 3) query points (the support points themselves unless strided).
            s_points: (Ns, 3) support points.
            neighbor_indices: (Nq, H) neighbour (or, strided, subsampling) table, shadow Ns.
            s_lengths: (B,) points per cloud at the support stage (None: one cloud).
            q_lengths: (B,) points per cloud at the query stage; defaults to ``s_lengths`` when not
                strided. Only 'frame' normalisation reads the lengths.

        Returns:
            (Nq, Cout) features.
        """
        if q_lengths is None and not self.strided:
            q_lengths = s_lengths
        if self.strided and (s_lengths is None) != (q_lengths is None):
            raise ConfigError("ResidualBlock (strided): give both s_lengths and q_lengths, or neither")
        x = _apply(self.unary1, s_feats, s_lengths)
        x = self.KPConv(x, q_points, s_points, neighbor_indices)
        x = self.leaky_relu(self.norm_conv(x, q_lengths))
        x = self.unary2(x, q_lengths)
        shortcut = maxpool(s_feats, neighbor_indices) if self.strided else s_feats
        shortcut = _apply(self.unary_shortcut, shortcut, q_lengths)
        return self.leaky_relu(x + shortcut)


def _apply(block: nn.Module, x: torch.Tensor, lengths: torch.Tensor | None) -> torch.Tensor:
    # nn.Identity takes one argument; UnaryBlock also takes the stage lengths.
    return x if isinstance(block, nn.Identity) else block(x, lengths)
