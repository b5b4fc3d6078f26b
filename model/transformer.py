"""DINOReg's visual-geometric transformer (interlaced self/cross attention, mixed positional embedding).

Paper: "Visual-Geometric Transformer" (eqs. geo_attn, rope, shared_gpe, mixed_attn). Structure follows
GeoTransformer's ``GeometricTransformer`` (qinzheng93/GeoTransformer): geometric structure embedding of
pairwise distances and k-NN triplet angles, in_proj -> self/cross layers -> out_proj, the same
post-norm attention + feed-forward ("AttentionOutput") blocks. DINOReg changes the self attention:

* the geometric embedding is projected ONCE per cloud, ``r_hat_ij = W^R LeakyReLU(r_ij)``, with one
  ``W^R`` shared by every self-attention layer (instead of one ``proj_p`` per layer);
* two MLPs map normalised pixel positions (u/W, v/H) to rotary angles ``p`` and ``p'``; the score is
  ``([R(p_i) q_i].[R(p_j) k_j] + [R(p'_i) q_i].[R(p'_j) r_hat_ij]) / sqrt(head_dim)``.

Everything that depends on one cloud only (``r_hat`` and the rotary tables) is computed by
:meth:`VisualGeometricTransformer.encode_positions` and can be cached per frame; the per-pair work is
:meth:`VisualGeometricTransformer.forward_encoded`.

Shapes are batch-free: one cloud is ``(N, C)``. ``D`` = hidden_dim, ``H`` = num_heads,
``hd = D / H`` (head_dim, must be even for the rotary pairs).
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import torch
import torch.nn as nn
import torch.nn.functional as F

from dinoreg_edge.errors import InputError

PE_MODES = ("mixed", "geometric", "none")
BLOCK_TYPES = ("self", "cross")

# Model-size presets from the paper's appendix: hidden size / heads of every attention layer, and the
# fusion feed-forward output size (= transformer input_dim). output_dim is an assumption (see PRESETS
# users): the paper does not state it; 256 is GeoTransformer's 3DMatch value, kept equal to hidden.
PRESETS: dict[str, dict[str, int]] = {
    "standard": {"input_dim": 512, "hidden_dim": 256, "output_dim": 256, "num_heads": 4},
    "super": {"input_dim": 1024, "hidden_dim": 512, "output_dim": 512, "num_heads": 8},
}


class TransformerInputError(InputError):
    """Bad input to the visual-geometric transformer (shape, dtype, range or configuration)."""


# ----------------------------------------------------------------------------------------------
# Small helpers
# ----------------------------------------------------------------------------------------------


def _check_cloud(name: str, x: torch.Tensor, width: int | None = None, rows: int | None = None) -> None:
    """Raise TransformerInputError unless ``x`` is a finite floating (rows, width) tensor."""
    if not isinstance(x, torch.Tensor):
        raise TransformerInputError(f"{name} must be a torch.Tensor, got {type(x).__name__}")
    if x.dim() != 2:
        raise TransformerInputError(
            f"{name} must have shape (N, {width if width is not None else 'C'}) (batch-free), got {tuple(x.shape)}"
        )
    if width is not None and x.shape[1] != width:
        raise TransformerInputError(f"{name} must have {width} columns, got shape {tuple(x.shape)}")
    if rows is not None and x.shape[0] != rows:
        raise TransformerInputError(f"{name} has {x.shape[0]} rows but the cloud has {rows} points")
    if not x.is_floating_point():
        raise TransformerInputError(f"{name} must be a floating tensor, got dtype {x.dtype}")
    if x.shape[0] < 1:
        raise TransformerInputError(f"{name} is empty: need at least 1 point, got shape {tuple(x.shape)}")
    if not bool(torch.isfinite(x).all()):
        raise TransformerInputError(f"{name} contains NaN or Inf values")


def _check_mask(name: str, mask: torch.Tensor | None, rows: int) -> None:
    if mask is None:
        return
    if mask.dtype != torch.bool or mask.shape != (rows,):
        raise TransformerInputError(
            f"{name} must be a bool tensor of shape ({rows},) (True = padding, ignored), "
            f"got dtype {mask.dtype} shape {tuple(mask.shape)}"
        )
    if bool(mask.all()):
        raise TransformerInputError(f"{name} masks every point; at least one key must stay visible")


def _dropout(p: float) -> nn.Module:
    if not 0.0 <= p < 1.0:
        raise TransformerInputError(f"dropout must be in [0, 1), got {p}")
    return nn.Dropout(p) if p > 0 else nn.Identity()


def _split_heads(x: torch.Tensor, num_heads: int) -> torch.Tensor:
    """(*, L, C) -> (H, *, L, C/H): heads are contiguous slices of the channel axis (like GeoTransformer)."""
    *lead, c = x.shape
    x = x.reshape(*lead, num_heads, c // num_heads)
    # explicit non-negative permutation: the ONNX exporter mishandles movedim's negative axes
    nd = x.dim()
    return x.permute(nd - 2, *range(nd - 2), nd - 1)


def _merge_heads(x: torch.Tensor) -> torch.Tensor:
    """(H, N, hd) -> (N, H*hd)."""
    h, n, hd = x.shape
    return x.permute(1, 0, 2).reshape(n, h * hd)


# ----------------------------------------------------------------------------------------------
# Sinusoidal + geometric structure embedding
# ----------------------------------------------------------------------------------------------


class SinusoidalEmbedding(nn.Module):
    """Fixed sinusoidal embedding of scalars, GeoTransformer layout.

    ``div_term_k = exp(2k * -ln(10000) / d)``; output channels interleave
    ``[sin(x w_0), cos(x w_0), sin(x w_1), cos(x w_1), ...]``.
    """

    def __init__(self, d: int) -> None:
        super().__init__()
        if d <= 0 or d % 2 != 0:
            raise TransformerInputError(f"SinusoidalEmbedding needs a positive even dimension, got {d}")
        self.d = d
        div_term = torch.exp(torch.arange(0, d, 2, dtype=torch.float32) * (-math.log(10000.0) / d))
        self.register_buffer("div_term", div_term, persistent=False)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """x: (*) scalars (embedding indices) -> (*, d)."""
        omegas = x.unsqueeze(-1) * self.div_term.to(x.dtype)  # (*, d/2)
        return torch.stack((torch.sin(omegas), torch.cos(omegas)), dim=-1).reshape(*x.shape, self.d)


class GeometricStructureEmbedding(nn.Module):
    """GeoTransformer's geometric structure embedding plus DINOReg's shared projection (eq. shared_gpe).

    ``r_ij = proj_d(sin(d_ij / sigma_d)) + reduce_k proj_a(sin(angle_ijk[deg] / sigma_a))`` where
    ``angle_ijk`` is the angle at point i between (x_k - x_i), x_k the k-th nearest neighbour of i
    (self excluded), and (x_j - x_i). ``r_hat_ij = W^R LeakyReLU(r_ij)``.

    The scalar -> embedding maps (:meth:`distance_embedding`, :meth:`angle_embedding`) are separate so
    a runtime can tabulate them over a grid of indices; the reduction over k comes after proj_a, so
    tabulating ``angle_embedding`` per scalar is exact.
    """

    def __init__(
        self,
        hidden_dim: int,
        sigma_d: float,
        sigma_a: float,
        angle_k: int,
        reduction: str = "max",
        negative_slope: float = 0.1,
    ) -> None:
        super().__init__()
        if sigma_d <= 0 or sigma_a <= 0:
            raise TransformerInputError(f"sigma_d and sigma_a must be > 0, got {sigma_d}, {sigma_a}")
        if angle_k < 1:
            raise TransformerInputError(f"angle_k must be >= 1, got {angle_k}")
        if reduction not in ("max", "mean"):
            raise TransformerInputError(f"reduction must be 'max' or 'mean', got {reduction!r}")
        self.hidden_dim = hidden_dim
        self.sigma_d = float(sigma_d)
        self.sigma_a = float(sigma_a)
        self.angle_k = int(angle_k)
        self.reduction = reduction
        # radians -> degrees / sigma_a, as GeoTransformer's factor_a
        self.factor_a = 180.0 / (self.sigma_a * math.pi)

        self.sinusoid = SinusoidalEmbedding(hidden_dim)
        self.proj_d = nn.Linear(hidden_dim, hidden_dim)
        self.proj_a = nn.Linear(hidden_dim, hidden_dim)
        # W^R of eq. shared_gpe: ONE projection for all self-attention layers.
        self.act = nn.LeakyReLU(negative_slope)
        self.proj_r = nn.Linear(hidden_dim, hidden_dim)

    def effective_k(self, num_points: int) -> int:
        """Number of angle reference neighbours used for a cloud of ``num_points`` (clamped to N-1)."""
        return min(self.angle_k, num_points - 1)

    @torch.no_grad()
    def geometric_indices(self, points: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Embedding indices of one cloud.

        Args:
            points: (N, 3) float metres.

        Returns:
            d_idx: (N, N) distance ||x_i - x_j|| / sigma_d.
            a_idx: (N, N, k) angle in degrees / sigma_a, k = min(angle_k, N-1) (k = 0 for N = 1).
        """
        _check_cloud("points", points, 3)
        n = points.shape[0]
        # Centre first: the embedding is translation invariant and this keeps float32 differences exact-ish.
        pts = points - points.mean(dim=0, keepdim=True)
        diff = pts.unsqueeze(0) - pts.unsqueeze(1)  # (N, N, 3): diff[i, j] = x_j - x_i
        dist = torch.linalg.vector_norm(diff, dim=-1)  # (N, N)
        d_idx = dist / self.sigma_d

        k = self.effective_k(n)
        if k == 0:
            return d_idx, dist.new_zeros((n, n, 0))
        # Exclude self explicitly (GeoTransformer drops the first neighbour, which is only self when the
        # cloud has no duplicate points).
        idx = torch.arange(n, device=points.device)
        eye = idx.unsqueeze(1) == idx.unsqueeze(0)  # not torch.eye: ONNX Runtime has no bool EyeLike
        knn = dist.masked_fill(eye, float("inf")).topk(k, dim=1, largest=False).indices  # (N, k)
        ref_vec = torch.gather(diff, 1, knn.unsqueeze(-1).expand(n, k, 3))  # (N, k, 3) x_knn - x_i
        a = ref_vec.unsqueeze(1)  # (N, 1, k, 3)
        b = diff.unsqueeze(2)  # (N, N, 1, 3)
        # |a x b| written out by components (export-friendly; same as torch.linalg.cross).
        cx = a[..., 1] * b[..., 2] - a[..., 2] * b[..., 1]
        cy = a[..., 2] * b[..., 0] - a[..., 0] * b[..., 2]
        cz = a[..., 0] * b[..., 1] - a[..., 1] * b[..., 0]
        sin_v = torch.sqrt(cx * cx + cy * cy + cz * cz)  # (N, N, k)
        cos_v = (a * b).sum(dim=-1)  # (N, N, k)
        # atan2(0, 0) is 0 in torch but NaN in ONNX's atan(y / x) decomposition (the i == j anchor
        # vector is zero): give those entries x = 1, which yields the same 0 in both.
        cos_v = torch.where((sin_v == 0) & (cos_v == 0), torch.ones_like(cos_v), cos_v)
        a_idx = torch.atan2(sin_v, cos_v) * self.factor_a
        return d_idx, a_idx

    def distance_embedding(self, d: torch.Tensor) -> torch.Tensor:
        """d: (*) distance indices (metres / sigma_d) -> (*, D)."""
        return self.proj_d(self.sinusoid(d))

    def angle_embedding(self, a: torch.Tensor) -> torch.Tensor:
        """a: (*) angle indices (degrees / sigma_a) -> (*, D), before the reduction over k."""
        return self.proj_a(self.sinusoid(a))

    def combine(self, d_idx: torch.Tensor, a_idx: torch.Tensor) -> torch.Tensor:
        """(N, N) and (N, N, k) indices -> r_ij (N, N, D). k = 0 contributes no angular term."""
        r = self.distance_embedding(d_idx)
        if a_idx.shape[-1] > 0:
            a_emb = self.angle_embedding(a_idx)  # (N, N, k, D)
            r = r + (a_emb.max(dim=2).values if self.reduction == "max" else a_emb.mean(dim=2))
        return r

    def structure_embedding(self, points: torch.Tensor) -> torch.Tensor:
        """GeoTransformer's r_ij. points (N, 3) metres -> (N, N, D)."""
        d_idx, a_idx = self.geometric_indices(points)
        return self.combine(d_idx, a_idx)

    def shared_projection(self, r: torch.Tensor) -> torch.Tensor:
        """Eq. shared_gpe: r_hat = W^R LeakyReLU(r). (*, D) -> (*, D)."""
        return self.proj_r(self.act(r))

    def forward(self, points: torch.Tensor) -> torch.Tensor:
        """points (N, 3) metres -> shared r_hat (N, N, D)."""
        return self.shared_projection(self.structure_embedding(points))

    def rotated_projection(
        self, points: torch.Tensor, cos_pp: torch.Tensor, sin_pp: torch.Tensor, num_heads: int
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """``R(p'_j) r_hat_ij`` per head, with the rotation folded into ``W^R``.

        ``R(p'_j) (W^R a + b) = (R(p'_j) W^R) a + R(p'_j) b``: the key's rotation is applied to the
        (D, D) projection once per key, (N, D, D), instead of to the (N, N, D) embedding, and the
        projection becomes one matrix product per key. The same numbers as
        ``rotate_geometric_embedding(split_heads(forward(points)), ...)`` up to rounding, without
        the rotation's passes over the largest tensor of the transformer (and, with the bias kept
        apart, without adding it to that tensor).

        Args:
            points: (N, 3) metres.
            cos_pp, sin_pp: (N, D/2) rotary tables of p' (head h uses columns [h*hd/2, (h+1)*hd/2)).
            num_heads: H.

        Returns:
            geo: (H, N, N, hd), [h, i, j] = R(p'_j) (W^R a_ij) restricted to head h, where
                a_ij = LeakyReLU(r_ij);
            bias: (H, N, hd), [h, j] = R(p'_j) b^R restricted to head h. The full embedding is
                ``geo[h, i, j] + bias[h, j]``; the bias is kept apart because its score term,
                q_i . bias_j, is an (N, N) matrix product per layer instead of an (N, N, D) addition.
        """
        d_idx, a_idx = self.geometric_indices(points)
        # key-major (j, i) layout, so that the product below is batched over keys; distances are
        # symmetric and the angle indices are scalars, so transposing them is cheap
        act = self.act(self.combine(d_idx.transpose(0, 1), a_idx.transpose(0, 1)))  # (N_j, N_i, D)
        n = points.shape[0]
        weight_t = self.proj_r.weight.t().unsqueeze(0)  # (1, D_in, D_out)
        rotated_w = apply_rotary(weight_t, cos_pp.unsqueeze(1), sin_pp.unsqueeze(1))  # (N_j, D_in, D_out)
        rotated_b = apply_rotary(self.proj_r.bias.unsqueeze(0), cos_pp, sin_pp)  # (N_j, D_out)
        out = torch.matmul(act, rotated_w)  # (N_j, N_i, D_out)
        return out.reshape(n, n, num_heads, -1).permute(2, 1, 0, 3), _split_heads(rotated_b, num_heads)


# ----------------------------------------------------------------------------------------------
# Rotary (mixed) positional embedding
# ----------------------------------------------------------------------------------------------


def rotary_cos_sin(angles: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Rotary tables. angles (*, m) radians -> (cos, sin), each (*, m)."""
    return torch.cos(angles), torch.sin(angles)


def apply_rotary(x: torch.Tensor, cos: torch.Tensor, sin: torch.Tensor) -> torch.Tensor:
    """Apply R(p) of eq. rope: rotate each consecutive pair (x_{2i}, x_{2i+1}) by angle p_i.

    Args:
        x: (*, 2m).
        cos, sin: (*, m), broadcastable against x's leading dims.

    Returns:
        (*, 2m): y_{2i} = cos p_i x_{2i} - sin p_i x_{2i+1}, y_{2i+1} = sin p_i x_{2i} + cos p_i x_{2i+1}.
    """
    if x.shape[-1] % 2 != 0 or cos.shape[-1] * 2 != x.shape[-1] or sin.shape != cos.shape:
        raise TransformerInputError(
            f"apply_rotary needs x (*, 2m) and cos/sin (*, m) of equal shape, got x {tuple(x.shape)}, "
            f"cos {tuple(cos.shape)}, sin {tuple(sin.shape)}"
        )
    pairs = x.unflatten(-1, (-1, 2))
    x0, x1 = pairs[..., 0], pairs[..., 1]
    y0 = x0 * cos - x1 * sin
    y1 = x0 * sin + x1 * cos
    return torch.stack((y0, y1), dim=-1).flatten(-2)


class MixedPositionalEmbedding(nn.Module):
    """Two MLPs: normalised pixel positions (u/W, v/H) -> rotary angles p (for q.k) and p' (for q.r_hat).

    The D/2 angles of one point are laid out head by head: head h uses angles [h*hd/2, (h+1)*hd/2),
    which rotate that head's consecutive channel pairs (so rotating the full D-vector with the D/2
    angles equals rotating every head separately).
    """

    def __init__(self, hidden_dim: int, num_heads: int, mlp_hidden: int | None = None) -> None:
        super().__init__()
        if hidden_dim % num_heads != 0 or (hidden_dim // num_heads) % 2 != 0:
            raise TransformerInputError(
                f"hidden_dim ({hidden_dim}) must split into {num_heads} heads of even size for rotary pairs"
            )
        mlp_hidden = int(mlp_hidden) if mlp_hidden is not None else hidden_dim
        if mlp_hidden < 1:
            raise TransformerInputError(f"mlp_hidden must be >= 1, got {mlp_hidden}")
        self.hidden_dim = hidden_dim
        self.num_heads = num_heads
        self.mlp_p = nn.Sequential(nn.Linear(2, mlp_hidden), nn.ReLU(), nn.Linear(mlp_hidden, hidden_dim // 2))
        self.mlp_pp = nn.Sequential(nn.Linear(2, mlp_hidden), nn.ReLU(), nn.Linear(mlp_hidden, hidden_dim // 2))

    def forward(self, uv: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """uv (N, 2) normalised (u/W, v/H) in [0, 1] -> (p, p'), each (N, D/2) radians."""
        _check_cloud("uv", uv, 2)
        lo, hi = float(uv.min()), float(uv.max())
        # Loose bounds: noisy mappings may leave the image a little; raw pixels (hundreds) must not pass.
        if lo < -1.0 or hi > 2.0:
            raise TransformerInputError(
                f"uv must be normalised pixel positions (u/W, v/H) in [0, 1]; got range [{lo:.3g}, {hi:.3g}]"
                " (raw pixel coordinates?)"
            )
        return self.mlp_p(uv), self.mlp_pp(uv)


# ----------------------------------------------------------------------------------------------
# Attention scores
# ----------------------------------------------------------------------------------------------


def _combine_scores(
    q_a: torch.Tensor,
    k_a: torch.Tensor,
    q_b: torch.Tensor | None,
    r_b: torch.Tensor | None,
    r_bias: torch.Tensor | None = None,
) -> torch.Tensor:
    """(q_a.k_a + q_b.(r_b + r_bias)) / sqrt(hd).

    q (H, N, hd), k (H, M, hd), r_b (H, N, M, hd), r_bias (H, M, hd) or None (a per-key part of
    r_b kept apart) -> (H, N, M).
    """
    scores = torch.matmul(q_a, k_a.transpose(-1, -2))
    if r_b is not None:
        # Batched mat-vec over (h, n): r_b (H, N, M, hd) @ q_b (H, N, hd, 1). Written as matmul rather
        # than einsum so the large r_b is used in place (einsum may permute/copy it every layer).
        scores = scores + torch.matmul(r_b, q_b.unsqueeze(-1)).squeeze(-1)
        if r_bias is not None:
            scores = scores + torch.matmul(q_b, r_bias.transpose(-1, -2))
    return scores / math.sqrt(q_a.shape[-1])


def rotate_geometric_embedding(r_hat: torch.Tensor, cos_pp: torch.Tensor, sin_pp: torch.Tensor) -> torch.Tensor:
    """R(p'_j) r_hat_ij: rotate every pair embedding by its KEY's angles.

    r_hat (H, N, M, hd), cos_pp/sin_pp (H, M, hd/2) -> (H, N, M, hd).
    """
    return apply_rotary(r_hat, cos_pp.unsqueeze(1), sin_pp.unsqueeze(1))


def self_attention_scores(
    q: torch.Tensor,
    k: torch.Tensor,
    r_hat: torch.Tensor | None,
    cos_p: torch.Tensor | None = None,
    sin_p: torch.Tensor | None = None,
    cos_pp: torch.Tensor | None = None,
    sin_pp: torch.Tensor | None = None,
) -> torch.Tensor:
    """Pre-softmax self-attention scores of eq. mixed_attn, per head.

    ``e_ij = ([R(p_i) q_i].[R(p_j) k_j] + [R(p'_i) q_i].[R(p'_j) r_hat_ij]) / sqrt(hd)``.
    Omitted tables drop the rotation (cos_p None: GeoTransformer's q.k; cos_pp None: q.r_hat);
    r_hat None drops the geometric term.

    Args:
        q: (H, N, hd) queries; k: (H, N, hd) keys (self attention: same points).
        r_hat: (H, N, N, hd) shared geometric embedding split per head, or None.
        cos_p, sin_p, cos_pp, sin_pp: (H, N, hd/2) rotary tables of p and p', or None.

    Returns:
        (H, N, N) scores (row i = query, column j = key).
    """
    if (cos_p is None) != (sin_p is None) or (cos_pp is None) != (sin_pp is None):
        raise TransformerInputError("pass cos and sin tables together (both or neither)")
    if (cos_p is not None or cos_pp is not None) and q.shape[-2] != k.shape[-2]:
        raise TransformerInputError("rotary self attention needs as many keys as queries")
    q_a, k_a = q, k
    if cos_p is not None:
        q_a, k_a = apply_rotary(q, cos_p, sin_p), apply_rotary(k, cos_p, sin_p)
    q_b = r_b = None
    if r_hat is not None:
        q_b, r_b = q, r_hat
        if cos_pp is not None:
            q_b, r_b = apply_rotary(q, cos_pp, sin_pp), rotate_geometric_embedding(r_hat, cos_pp, sin_pp)
    return _combine_scores(q_a, k_a, q_b, r_b)


@dataclass
class CloudPositions:
    """Per-cloud positional work, shared by all self-attention layers (cacheable per frame).

    Attributes:
        mode: the ``pe`` mode it was computed for ('mixed' | 'geometric' | 'none').
        num_points: N.
        geo: (H, N, N, hd) shared embedding r_hat split per head; in 'mixed' mode already rotated by
            its key's angles and without its bias, R(p'_j) W^R LeakyReLU(r_ij). None in 'none' mode.
        cos_p, sin_p, cos_pp, sin_pp: (H, N, hd/2) rotary tables of p and p' ('mixed' only, else None).
        geo_bias: (H, N, hd) the embedding's rotated bias per key, R(p'_j) b^R ('mixed' only): the
            embedding is ``geo[h, i, j] + geo_bias[h, j]``.
    """

    mode: str
    num_points: int
    geo: torch.Tensor | None = None
    cos_p: torch.Tensor | None = None
    sin_p: torch.Tensor | None = None
    cos_pp: torch.Tensor | None = None
    sin_pp: torch.Tensor | None = None
    geo_bias: torch.Tensor | None = None


# ----------------------------------------------------------------------------------------------
# Layers
# ----------------------------------------------------------------------------------------------


class AttentionOutput(nn.Module):
    """GeoTransformer's feed-forward block: Linear d->2d, ReLU, Linear 2d->d, dropout, residual + LayerNorm."""

    def __init__(self, d_model: int, dropout: float = 0.0) -> None:
        super().__init__()
        self.expand = nn.Linear(d_model, 2 * d_model)
        self.activation = nn.ReLU()
        self.squeeze = nn.Linear(2 * d_model, d_model)
        self.dropout = _dropout(dropout)
        self.norm = nn.LayerNorm(d_model)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """x (N, D) -> (N, D)."""
        return self.norm(x + self.dropout(self.squeeze(self.activation(self.expand(x)))))


class _AttentionBase(nn.Module):
    def __init__(self, d_model: int, num_heads: int, dropout: float) -> None:
        super().__init__()
        if num_heads < 1 or d_model % num_heads != 0:
            raise TransformerInputError(f"d_model ({d_model}) must be a multiple of num_heads ({num_heads})")
        self.d_model = d_model
        self.num_heads = num_heads
        self.head_dim = d_model // num_heads
        self.proj_q = nn.Linear(d_model, d_model)
        self.proj_k = nn.Linear(d_model, d_model)
        self.proj_v = nn.Linear(d_model, d_model)
        self.attn_dropout = _dropout(dropout)
        self.linear = nn.Linear(d_model, d_model)
        self.dropout = _dropout(dropout)
        self.norm = nn.LayerNorm(d_model)
        self.output = AttentionOutput(d_model, dropout)

    def _finish(
        self, x: torch.Tensor, scores: torch.Tensor, v: torch.Tensor, key_mask: torch.Tensor | None
    ) -> torch.Tensor:
        """Softmax over keys, weighted sum of v, output Linear, residual + LayerNorm, feed-forward."""
        if key_mask is not None:
            scores = scores.masked_fill(key_mask.view(1, 1, -1), float("-inf"))
        attn = self.attn_dropout(F.softmax(scores, dim=-1))
        hidden = _merge_heads(torch.matmul(attn, v))  # (N, D)
        hidden = self.norm(x + self.dropout(self.linear(hidden)))
        return self.output(hidden)


class MixedSelfAttention(_AttentionBase):
    """One self-attention layer with the mixed (or geometric, or no) positional embedding + feed-forward.

    pe: 'mixed' (DINOReg eq. mixed_attn), 'geometric' (GeoTransformer-style q.k + q.r_hat with the
    shared r_hat, no rotary) or 'none' (plain attention).
    """

    def __init__(self, d_model: int, num_heads: int, pe: str = "mixed", dropout: float = 0.0) -> None:
        super().__init__(d_model, num_heads, dropout)
        if pe not in PE_MODES:
            raise TransformerInputError(f"pe must be one of {PE_MODES}, got {pe!r}")
        if pe == "mixed" and self.head_dim % 2 != 0:
            raise TransformerInputError(f"mixed pe needs an even head_dim, got {self.head_dim}")
        self.pe = pe

    def attention_logits(self, x: torch.Tensor, pos: CloudPositions) -> tuple[torch.Tensor, torch.Tensor]:
        """Pre-softmax scores (H, N, N) and values (H, N, hd) for features x (N, D)."""
        if pos.mode != self.pe:
            raise TransformerInputError(f"positions were encoded for pe={pos.mode!r}, layer uses pe={self.pe!r}")
        if pos.num_points != x.shape[0]:
            raise TransformerInputError(f"positions are for {pos.num_points} points, features have {x.shape[0]}")
        h = self.num_heads
        q = _split_heads(self.proj_q(x), h)
        k = _split_heads(self.proj_k(x), h)
        v = _split_heads(self.proj_v(x), h)
        if self.pe == "mixed":
            # pos.geo is already R(p'_j) r_hat_ij (computed once per cloud), only q needs R(p'_i).
            scores = _combine_scores(
                apply_rotary(q, pos.cos_p, pos.sin_p),
                apply_rotary(k, pos.cos_p, pos.sin_p),
                apply_rotary(q, pos.cos_pp, pos.sin_pp),
                pos.geo,
                pos.geo_bias,
            )
        elif self.pe == "geometric":
            scores = _combine_scores(q, k, q, pos.geo)
        else:
            scores = _combine_scores(q, k, None, None)
        return scores, v

    def forward(self, x: torch.Tensor, pos: CloudPositions, key_mask: torch.Tensor | None = None) -> torch.Tensor:
        """x (N, D) features, pos from encode_positions, key_mask (N,) bool True = ignore -> (N, D)."""
        scores, v = self.attention_logits(x, pos)
        return self._finish(x, scores, v, key_mask)


class CrossAttention(_AttentionBase):
    """Plain multi-head attention of x over memory (other cloud), residual + LayerNorm, feed-forward."""

    def forward(self, x: torch.Tensor, memory: torch.Tensor, memory_mask: torch.Tensor | None = None) -> torch.Tensor:
        """x (N, D) queries, memory (M, D) keys/values, memory_mask (M,) bool True = ignore -> (N, D)."""
        h = self.num_heads
        q = _split_heads(self.proj_q(x), h)
        k = _split_heads(self.proj_k(memory), h)
        v = _split_heads(self.proj_v(memory), h)
        return self._finish(x, _combine_scores(q, k, None, None), v, memory_mask)


# ----------------------------------------------------------------------------------------------
# The transformer
# ----------------------------------------------------------------------------------------------


class VisualGeometricTransformer(nn.Module):
    """in_proj -> interlaced self/cross layers -> out_proj (outputs are NOT L2-normalised).

    Self layers are shared by both clouds (one set of weights, run on ref then src); a cross layer
    first updates ref from src, then src from the UPDATED ref (GeoTransformer's default,
    ``parallel=False``).
    """

    def __init__(
        self,
        input_dim: int,
        hidden_dim: int = 256,
        output_dim: int = 256,
        num_heads: int = 4,
        blocks: Sequence[str] = ("self", "cross") * 3,
        sigma_d: float = 0.2,
        sigma_a: float = 15.0,
        angle_k: int = 3,
        pe: str = "mixed",
        mlp_hidden: int | None = None,
        reduction: str = "max",
        dropout: float = 0.0,
        negative_slope: float = 0.1,
    ) -> None:
        super().__init__()
        if pe not in PE_MODES:
            raise TransformerInputError(f"pe must be one of {PE_MODES}, got {pe!r}")
        blocks = tuple(blocks)
        bad = [b for b in blocks if b not in BLOCK_TYPES]
        if not blocks or bad:
            raise TransformerInputError(f"blocks must be a non-empty sequence of 'self'/'cross', got {blocks}")
        if num_heads < 1 or hidden_dim % num_heads != 0:
            raise TransformerInputError(f"hidden_dim ({hidden_dim}) must be a multiple of num_heads ({num_heads})")
        self.input_dim = input_dim
        self.hidden_dim = hidden_dim
        self.output_dim = output_dim
        self.num_heads = num_heads
        self.blocks = blocks
        self.pe = pe

        self.embedding = (
            GeometricStructureEmbedding(hidden_dim, sigma_d, sigma_a, angle_k, reduction, negative_slope)
            if pe != "none"
            else None
        )
        self.positional = MixedPositionalEmbedding(hidden_dim, num_heads, mlp_hidden) if pe == "mixed" else None
        self.in_proj = nn.Linear(input_dim, hidden_dim)
        self.layers = nn.ModuleList(
            MixedSelfAttention(hidden_dim, num_heads, pe, dropout)
            if b == "self"
            else CrossAttention(hidden_dim, num_heads, dropout)
            for b in blocks
        )
        self.out_proj = nn.Linear(hidden_dim, output_dim)

    @classmethod
    def from_preset(cls, name: str, **overrides: object) -> VisualGeometricTransformer:
        """Build 'standard' (hidden 256, 4 heads) or 'super' (hidden 512, 8 heads); overrides win."""
        if name not in PRESETS:
            raise TransformerInputError(f"unknown preset {name!r}; expected one of {sorted(PRESETS)}")
        return cls(**{**PRESETS[name], **overrides})  # type: ignore[arg-type]

    def encode_positions(self, points: torch.Tensor, uv: torch.Tensor | None = None) -> CloudPositions:
        """Per-cloud positional work (cache it per frame in a stream).

        Args:
            points: (N, 3) float superpoint coordinates, metres.
            uv: (N, 2) normalised pixel positions (u/W, v/H) in [0, 1]; required for pe='mixed'.

        Returns:
            CloudPositions for this transformer's pe mode.
        """
        _check_cloud("points", points, 3)
        # Coordinates often arrive as float64 from numpy; the embedding runs in the model's dtype.
        points = points.to(self.in_proj.weight.dtype)
        n = points.shape[0]
        if self.pe == "none":
            return CloudPositions("none", n)
        h = self.num_heads
        if self.pe == "geometric":
            return CloudPositions("geometric", n, geo=_split_heads(self.embedding(points), h).contiguous())
        if uv is None:
            raise TransformerInputError("pe='mixed' needs uv, the (N, 2) normalised pixel positions")
        _check_cloud("uv", uv, 2, rows=n)
        p, pp = self.positional(uv.to(points.dtype))  # uv likewise cast to the model's dtype
        cos_p, sin_p = rotary_cos_sin(_split_heads(p, h))  # (H, N, hd/2)
        cos_pp_full, sin_pp_full = rotary_cos_sin(pp)  # (N, D/2)
        geo, geo_bias = self.embedding.rotated_projection(points, cos_pp_full, sin_pp_full, h)
        cos_pp, sin_pp = _split_heads(cos_pp_full, h), _split_heads(sin_pp_full, h)
        return CloudPositions(
            "mixed", n, geo=geo, cos_p=cos_p, sin_p=sin_p, cos_pp=cos_pp, sin_pp=sin_pp, geo_bias=geo_bias
        )

    def forward_encoded(
        self,
        ref_feats: torch.Tensor,
        src_feats: torch.Tensor,
        ref_pos: CloudPositions,
        src_pos: CloudPositions,
        ref_masks: torch.Tensor | None = None,
        src_masks: torch.Tensor | None = None,
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """Per-pair work. feats (N, Cin) / (M, Cin), positions from encode_positions -> (N, Dout), (M, Dout)."""
        _check_cloud("ref_feats", ref_feats, self.input_dim, rows=ref_pos.num_points)
        _check_cloud("src_feats", src_feats, self.input_dim, rows=src_pos.num_points)
        dtype = self.in_proj.weight.dtype
        for name, feats in (("ref_feats", ref_feats), ("src_feats", src_feats)):
            if feats.dtype != dtype:
                raise TransformerInputError(f"{name} has dtype {feats.dtype}, the model runs in {dtype}")
        _check_mask("ref_masks", ref_masks, ref_feats.shape[0])
        _check_mask("src_masks", src_masks, src_feats.shape[0])
        ref = self.in_proj(ref_feats)
        src = self.in_proj(src_feats)
        for block, layer in zip(self.blocks, self.layers):
            if block == "self":
                ref = layer(ref, ref_pos, ref_masks)
                src = layer(src, src_pos, src_masks)
            else:
                ref = layer(ref, src, src_masks)
                src = layer(src, ref, ref_masks)  # attends to the UPDATED ref, as GeoTransformer
        return self.out_proj(ref), self.out_proj(src)

    def forward(
        self,
        ref_points: torch.Tensor,
        src_points: torch.Tensor,
        ref_feats: torch.Tensor,
        src_feats: torch.Tensor,
        ref_uv: torch.Tensor | None = None,
        src_uv: torch.Tensor | None = None,
        ref_masks: torch.Tensor | None = None,
        src_masks: torch.Tensor | None = None,
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """Refine superpoint features of a pair.

        Args:
            ref_points, src_points: (N, 3), (M, 3) metres, each in its own camera frame.
            ref_feats, src_feats: (N, Cin), (M, Cin) fused features.
            ref_uv, src_uv: (N, 2), (M, 2) normalised pixel positions; needed for pe='mixed'.
            ref_masks, src_masks: optional (N,), (M,) bool, True = padding (ignored as a key).

        Returns:
            ref_out (N, Dout), src_out (M, Dout), not normalised (the caller L2-normalises).
        """
        ref_pos = self.encode_positions(ref_points, ref_uv)
        src_pos = self.encode_positions(src_points, src_uv)
        return self.forward_encoded(ref_feats, src_feats, ref_pos, src_pos, ref_masks, src_masks)
