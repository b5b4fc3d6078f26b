"""DINOv2 ViT visual backbone of DINOReg (PyTorch reference).

DINOReg (paper section "Visual backbone") uses the last-layer patch tokens of a DINOv2 ViT
(ViT-S/14 for DINOReg, ViT-B/14 for DINOReg-Super) as a dense visual feature map: one
``embed_dim``-vector per 14 x 14 pixel patch, the CLS (and register) tokens removed. DINOv2 is
frozen during DINOReg training, so this module is about *exact* reproduction of the pretrained
network and clean export, not about training tricks (no dropout, no drop-path, no mask token).

Architecture (identical to facebookresearch/dinov2 ``DinoVisionTransformer`` with the default MLP
FFN, and to Hugging Face ``Dinov2Model`` / ``Dinov2WithRegistersModel``)::

    images (B, 3, H, W)  ImageNet-normalised float
      patch_embed: Conv2d(3, D, kernel=p, stride=p)      -> (B, N, D),  N = (H/p) * (W/p), row-major
      prepend cls_token                                   -> (B, 1 + N, D)
      + position embedding, bicubically resampled from the pretrain grid G x G to (H/p, W/p)
      insert R register tokens after CLS (no position embedding for registers)
                                                          -> (B, 1 + R + N, D)
      depth x Block:  x = x + ls1(attn(norm1(x)));  x = x + ls2(mlp(norm2(x)))
      final LayerNorm                                     -> forward_tokens() output
      drop CLS + registers, reshape to the grid           -> forward() output (B, D, H/p, W/p)

Position-embedding interpolation follows Hugging Face transformers numerically (the test suite
compares against it): ``F.interpolate(..., size=(H/p, W/p), mode="bicubic", align_corners=False)``
in float32, with ``antialias=True`` for the "with registers" models and ``antialias=False``
without registers (this is what transformers does; see ``ViTConfig.interpolate_antialias``).
Note that the *original* facebookresearch code for the register-free models resizes with
``scale_factor=(grid + 0.1) / G`` instead of ``size=``, which gives slightly different tables;
we follow transformers, as the brief requires.

The model's input size is FIXED by ``ViTConfig.input_size``: the interpolated table is a pure
function of ``pos_embed`` and that size. ``interpolated_pos_embed()`` recomputes it (and stays
differentiable w.r.t. ``pos_embed``), so nothing goes stale when weights are loaded. For ONNX
export, ``freeze_pos_embed_for_export()`` stores the table as a (non-persistent) buffer so the
exported graph has a constant add instead of a bicubic ``Resize`` (which many edge runtimes and
INT8 toolchains implement differently or not at all). The frozen table is refreshed
automatically whenever weights are loaded (``load_dinov2_weights`` or ``load_state_dict``).

Weight loading (``load_dinov2_weights``) accepts the official facebookresearch/dinov2 layout
(also the chunked ``blocks.<chunk>.<i>.*`` variant) and the Hugging Face layout (legacy hub names
``attention.attention.query/key/value`` + ``attention.output.dense`` as well as the transformers
5.x in-memory names ``attention.q_proj/k_proj/v_proj/o_proj``), and converts them to this module's
own parameter names, which are the official ones.
"""

from __future__ import annotations

import dataclasses
import math
import re
from collections.abc import Mapping
from dataclasses import dataclass, field

import torch
import torch.nn.functional as F
from torch import nn

from dinoreg_edge.errors import InputError

__all__ = [
    "ViTConfig",
    "ViTConfigError",
    "ViTInputError",
    "WeightLoadError",
    "VIT_SMALL",
    "VIT_BASE",
    "VIT_TINY_CPU",
    "vit_preset",
    "DinoV2ViT",
    "LoadReport",
    "load_dinov2_weights",
]


class ViTConfigError(InputError):
    """An invalid ``ViTConfig`` value (the message names the field and the value)."""


class ViTInputError(InputError):
    """Images passed to ``DinoV2ViT`` have the wrong rank, channel count, size or dtype."""


class WeightLoadError(InputError):
    """A state dict could not be recognised or does not fit the model (see ``LoadReport``)."""


# --------------------------------------------------------------------------------------------
# Configuration
# --------------------------------------------------------------------------------------------


def _is_int(value: object) -> bool:
    # bool is an int subclass; True as a depth or a size is a bug, not a 1.
    return isinstance(value, int) and not isinstance(value, bool)


@dataclass(frozen=True)
class ViTConfig:
    """Hyper-parameters of a DINOv2 ViT.

    Attributes:
        embed_dim: token width D (384 for ViT-S/14, 768 for ViT-B/14).
        depth: number of transformer blocks.
        num_heads: attention heads; ``embed_dim`` must be divisible by it.
        patch_size: p, pixels per patch side (14 for DINOv2).
        mlp_ratio: MLP hidden width = ``int(embed_dim * mlp_ratio)``.
        num_register_tokens: R, 0 for plain DINOv2, 4 for the "with registers" checkpoints.
        layer_norm_eps: epsilon of every LayerNorm (1e-6 in DINOv2).
        pretrain_image_size: side in pixels of the square image the position embedding was trained
            for; the ``pos_embed`` grid is ``pretrain_image_size // patch_size`` (518 -> 37 x 37 for
            the official ViT-S/B checkpoints). Must be a multiple of ``patch_size``.
        input_size: (H, W) in pixels of the images this model accepts, each a positive multiple of
            ``patch_size`` (e.g. (224, 294) -> a 16 x 21 feature grid). Fixed per model instance.
        layerscale_init: initial LayerScale gamma (only used by random initialisation).
        interpolate_antialias: ``antialias`` flag of the bicubic position-embedding resampling.
            ``None`` (default) picks what transformers does: True with register tokens
            (Dinov2WithRegistersModel), False without (Dinov2Model).
    """

    embed_dim: int
    depth: int
    num_heads: int
    patch_size: int = 14
    mlp_ratio: float = 4.0
    num_register_tokens: int = 0
    layer_norm_eps: float = 1e-6
    pretrain_image_size: int = 518
    input_size: tuple[int, int] = (224, 294)
    layerscale_init: float = 1.0e-5
    interpolate_antialias: bool | None = None

    def __post_init__(self) -> None:
        for name in ("embed_dim", "depth", "num_heads", "patch_size"):
            value = getattr(self, name)
            if not _is_int(value) or value < 1:
                raise ViTConfigError(f"ViTConfig.{name} must be a positive int, got {value!r}")
        if self.embed_dim % self.num_heads != 0:
            raise ViTConfigError(
                f"ViTConfig.embed_dim ({self.embed_dim}) must be divisible by num_heads ({self.num_heads})"
            )
        if not _is_int(self.num_register_tokens) or self.num_register_tokens < 0:
            raise ViTConfigError(f"ViTConfig.num_register_tokens must be an int >= 0, got {self.num_register_tokens!r}")
        if not (isinstance(self.mlp_ratio, (int, float)) and self.mlp_ratio > 0):
            raise ViTConfigError(f"ViTConfig.mlp_ratio must be > 0, got {self.mlp_ratio!r}")
        if int(self.embed_dim * self.mlp_ratio) < 1:
            raise ViTConfigError(
                f"ViTConfig.mlp_ratio {self.mlp_ratio!r} gives an empty MLP for embed_dim {self.embed_dim}"
            )
        if not (isinstance(self.layer_norm_eps, (int, float)) and self.layer_norm_eps > 0):
            raise ViTConfigError(f"ViTConfig.layer_norm_eps must be > 0, got {self.layer_norm_eps!r}")
        if self.interpolate_antialias not in (None, True, False):
            raise ViTConfigError(
                f"ViTConfig.interpolate_antialias must be None, True or False, got {self.interpolate_antialias!r}"
            )
        p = self.patch_size
        if not _is_int(self.pretrain_image_size) or self.pretrain_image_size < p or (self.pretrain_image_size % p != 0):
            raise ViTConfigError(
                f"ViTConfig.pretrain_image_size must be a positive multiple of patch_size={p} "
                f"(at least one patch), got {self.pretrain_image_size!r}"
            )
        size = self.input_size
        if isinstance(size, list):
            size = tuple(size)
        if not (isinstance(size, tuple) and len(size) == 2 and all(_is_int(s) for s in size)):
            raise ViTConfigError(f"ViTConfig.input_size must be a (H, W) pair of ints, got {size!r}")
        for axis, s in zip(("H", "W"), size):
            if s < p or s % p != 0:
                raise ViTConfigError(
                    f"ViTConfig.input_size {axis}={s} (input_size={size!r}) must be a positive "
                    f"multiple of patch_size={p} and at least one patch"
                )
        # Normalise a list to a tuple so the frozen config stays hashable and comparable.
        object.__setattr__(self, "input_size", (int(size[0]), int(size[1])))

    @property
    def pretrain_grid(self) -> int:
        """G: side of the square pretrain position-embedding grid (37 for 518 / 14)."""
        return self.pretrain_image_size // self.patch_size

    @property
    def grid_size(self) -> tuple[int, int]:
        """(H', W') = input_size // patch_size: the output feature-map size."""
        return (self.input_size[0] // self.patch_size, self.input_size[1] // self.patch_size)

    @property
    def num_patches(self) -> int:
        """N = H' * W' patch tokens per image."""
        h, w = self.grid_size
        return h * w

    @property
    def head_dim(self) -> int:
        return self.embed_dim // self.num_heads

    @property
    def mlp_hidden_dim(self) -> int:
        return int(self.embed_dim * self.mlp_ratio)

    @property
    def antialias(self) -> bool:
        """Resolved ``interpolate_antialias`` (see the class docstring)."""
        if self.interpolate_antialias is None:
            return self.num_register_tokens > 0
        return bool(self.interpolate_antialias)


#: DINOv2 ViT-S/14 (DINOReg). 22 M parameters, pos_embed grid 37 x 37.
VIT_SMALL = ViTConfig(embed_dim=384, depth=12, num_heads=6)
#: DINOv2 ViT-B/14 (DINOReg-Super). 86 M parameters, pos_embed grid 37 x 37.
VIT_BASE = ViTConfig(embed_dim=768, depth=12, num_heads=12)
#: A small ViT trainable on CPU (tests, smoke training). 1.9 M parameters, pretrain grid 16 x 16.
VIT_TINY_CPU = ViTConfig(embed_dim=192, depth=4, num_heads=3, pretrain_image_size=224)

_PRESETS = {"small": VIT_SMALL, "base": VIT_BASE, "tiny_cpu": VIT_TINY_CPU}


def vit_preset(name: str, **overrides: object) -> ViTConfig:
    """A preset config ("small", "base" or "tiny_cpu") with fields replaced, e.g.
    ``vit_preset("small", input_size=(336, 448), num_register_tokens=4)``.

    Equivalent to ``dataclasses.replace(VIT_SMALL, ...)``; validation runs again.
    """
    if name not in _PRESETS:
        raise ViTConfigError(f"unknown ViT preset {name!r}; expected one of {sorted(_PRESETS)}")
    return dataclasses.replace(_PRESETS[name], **overrides)


# --------------------------------------------------------------------------------------------
# Modules (parameter names follow the official facebookresearch/dinov2 layout)
# --------------------------------------------------------------------------------------------


class PatchEmbed(nn.Module):
    """(B, 3, H, W) -> (B, N, D) with a p x p / stride p convolution, tokens in row-major order."""

    def __init__(self, patch_size: int, embed_dim: int, in_chans: int = 3) -> None:
        super().__init__()
        self.proj = nn.Conv2d(in_chans, embed_dim, kernel_size=patch_size, stride=patch_size)

    def forward(self, images: torch.Tensor) -> torch.Tensor:
        x = self.proj(images)  # (B, D, H', W')
        return x.flatten(2).transpose(1, 2)  # (B, H'*W', D); index = row * W' + col


class Attention(nn.Module):
    """Multi-head self-attention with one fused qkv projection (the official layout).

    Written with explicit matmul/softmax rather than ``scaled_dot_product_attention`` so that the
    exported ONNX graph is plain MatMul/Softmax, which every edge runtime and INT8 quantiser
    handles.
    """

    def __init__(self, dim: int, num_heads: int) -> None:
        super().__init__()
        self.num_heads = num_heads
        self.head_dim = dim // num_heads
        self.scale = self.head_dim**-0.5
        self.qkv = nn.Linear(dim, 3 * dim, bias=True)
        self.proj = nn.Linear(dim, dim, bias=True)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """x: (B, T, D) -> (B, T, D)."""
        b, t, d = x.shape
        # qkv output channels are ordered [q | k | v], each split into heads: (3, B, heads, T, hd).
        qkv = self.qkv(x).reshape(b, t, 3, self.num_heads, self.head_dim).permute(2, 0, 3, 1, 4)
        q, k, v = qkv[0], qkv[1], qkv[2]
        attn = torch.matmul(q, k.transpose(-2, -1)) * self.scale  # (B, heads, T, T)
        attn = attn.softmax(dim=-1)
        out = torch.matmul(attn, v)  # (B, heads, T, hd)
        out = out.transpose(1, 2).reshape(b, t, d)
        return self.proj(out)


class LayerScale(nn.Module):
    """Per-channel scale ``x * gamma`` (gamma: (D,))."""

    def __init__(self, dim: int, init_value: float) -> None:
        super().__init__()
        self.gamma = nn.Parameter(torch.full((dim,), float(init_value)))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return x * self.gamma


class Mlp(nn.Module):
    """fc1 -> exact (erf) GELU -> fc2, (B, T, D) -> (B, T, D)."""

    def __init__(self, dim: int, hidden_dim: int) -> None:
        super().__init__()
        self.fc1 = nn.Linear(dim, hidden_dim)
        self.act = nn.GELU(approximate="none")
        self.fc2 = nn.Linear(hidden_dim, dim)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.fc2(self.act(self.fc1(x)))


class Block(nn.Module):
    """Pre-norm transformer block with LayerScale on both residual branches."""

    def __init__(self, cfg: ViTConfig) -> None:
        super().__init__()
        d = cfg.embed_dim
        self.norm1 = nn.LayerNorm(d, eps=cfg.layer_norm_eps)
        self.attn = Attention(d, cfg.num_heads)
        self.ls1 = LayerScale(d, cfg.layerscale_init)
        self.norm2 = nn.LayerNorm(d, eps=cfg.layer_norm_eps)
        self.mlp = Mlp(d, cfg.mlp_hidden_dim)
        self.ls2 = LayerScale(d, cfg.layerscale_init)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """x: (B, T, D) -> (B, T, D)."""
        x = x + self.ls1(self.attn(self.norm1(x)))
        x = x + self.ls2(self.mlp(self.norm2(x)))
        return x


class DinoV2ViT(nn.Module):
    """DINOv2 ViT returning the last-layer patch-token feature map.

    Parameters (official names): ``cls_token`` (1, 1, D), ``register_tokens`` (1, R, D) only if
    R > 0, ``pos_embed`` (1, 1 + G*G, D), ``patch_embed.proj``, ``blocks.<i>.*``, ``norm``.
    Non-persistent buffer ``frozen_pos_embed`` (1, 1 + H'*W', D) or None (see
    ``freeze_pos_embed_for_export``).

    Args:
        config: architecture and the fixed input size.
    """

    def __init__(self, config: ViTConfig) -> None:
        super().__init__()
        if not isinstance(config, ViTConfig):
            raise ViTConfigError(f"DinoV2ViT needs a ViTConfig, got {type(config).__name__}")
        self.config = config
        d = config.embed_dim
        g = config.pretrain_grid
        self.patch_embed = PatchEmbed(config.patch_size, d)
        self.cls_token = nn.Parameter(torch.zeros(1, 1, d))
        if config.num_register_tokens > 0:
            self.register_tokens = nn.Parameter(torch.zeros(1, config.num_register_tokens, d))
        else:
            self.register_tokens = None
        self.pos_embed = nn.Parameter(torch.zeros(1, 1 + g * g, d))
        self.blocks = nn.ModuleList([Block(config) for _ in range(config.depth)])
        self.norm = nn.LayerNorm(d, eps=config.layer_norm_eps)
        # Export-time constant table; non-persistent so checkpoints never contain a stale copy.
        self.register_buffer("frozen_pos_embed", None, persistent=False)
        # Any load_state_dict (on this module or a parent) refreshes a frozen table.
        self.register_load_state_dict_post_hook(_refresh_frozen_after_load)
        self.reset_parameters()

    # ---- initialisation -------------------------------------------------------------------

    def reset_parameters(self) -> None:
        """Random init as in DINOv2 training (trunc-normal 0.02 for pos_embed and Linear weights,
        N(0, 1e-6) for CLS / registers, LayerScale = ``config.layerscale_init``)."""
        nn.init.trunc_normal_(self.pos_embed, std=0.02)
        nn.init.normal_(self.cls_token, std=1e-6)
        if self.register_tokens is not None:
            nn.init.normal_(self.register_tokens, std=1e-6)
        for m in self.modules():
            if isinstance(m, nn.Linear):
                nn.init.trunc_normal_(m.weight, std=0.02)
                nn.init.zeros_(m.bias)
            elif isinstance(m, nn.LayerNorm):
                nn.init.ones_(m.weight)
                nn.init.zeros_(m.bias)
            elif isinstance(m, LayerScale):
                nn.init.constant_(m.gamma, self.config.layerscale_init)
        self._refresh_frozen_pos_embed()

    # ---- shape helpers ---------------------------------------------------------------------

    @property
    def out_channels(self) -> int:
        """C of the output feature map (= embed_dim)."""
        return self.config.embed_dim

    @property
    def grid_size(self) -> tuple[int, int]:
        """(H', W') of the output feature map."""
        return self.config.grid_size

    @property
    def num_prefix_tokens(self) -> int:
        """1 + R: CLS and register tokens in front of the patch tokens."""
        return 1 + self.config.num_register_tokens

    # ---- position embedding -----------------------------------------------------------------

    def interpolated_pos_embed(self) -> torch.Tensor:
        """Position embedding resampled to the model's input grid: (1, 1 + H'*W', D).

        Row 0 is the CLS embedding (unchanged); rows 1.. are the G x G patch table resampled
        bicubically to (H', W') in float32, row-major, exactly as transformers'
        ``interpolate_pos_encoding``. When (H', W') == (G, G) the table is returned as is (as
        transformers does; bicubic at the same size would be an identity anyway). Always computed
        from the current ``pos_embed``, differentiable w.r.t. it.
        """
        pos = self.pos_embed
        n_pos = pos.shape[1] - 1
        g = math.isqrt(n_pos)
        h, w = self.config.grid_size
        if (h, w) == (g, g):
            return pos
        d = pos.shape[-1]
        cls_pos = pos[:, :1]
        patch_pos = pos[:, 1:].reshape(1, g, g, d).permute(0, 3, 1, 2)  # (1, D, G, G)
        patch_pos = F.interpolate(
            patch_pos.to(torch.float32),
            size=(h, w),
            mode="bicubic",
            align_corners=False,
            antialias=self.config.antialias,
        ).to(pos.dtype)
        patch_pos = patch_pos.permute(0, 2, 3, 1).reshape(1, h * w, d)  # (1, H'*W', D)
        return torch.cat((cls_pos, patch_pos), dim=1)

    def freeze_pos_embed_for_export(self) -> None:
        """Store ``interpolated_pos_embed()`` as the buffer ``frozen_pos_embed`` and use it in
        ``forward`` from now on.

        Why: the interpolation is fixed by the input size, so an exported graph should contain the
        resampled table as a constant instead of a bicubic (antialiased) ``Resize``, which ONNX
        runtimes and INT8 toolchains support unevenly. The buffer is detached (no gradient reaches
        ``pos_embed`` while frozen), non-persistent (not in ``state_dict``), and recomputed after
        every weight load. Call ``unfreeze_pos_embed()`` to go back to the live interpolation.
        """
        with torch.no_grad():
            table = self.interpolated_pos_embed().detach().clone()
        self.frozen_pos_embed = table

    def unfreeze_pos_embed(self) -> None:
        """Drop the frozen table; ``forward`` interpolates ``pos_embed`` again."""
        self.frozen_pos_embed = None

    @property
    def pos_embed_frozen(self) -> bool:
        return self.frozen_pos_embed is not None

    def _refresh_frozen_pos_embed(self) -> None:
        if getattr(self, "frozen_pos_embed", None) is not None:
            self.freeze_pos_embed_for_export()

    # ---- forward ---------------------------------------------------------------------------

    def _check_images(self, images: torch.Tensor) -> None:
        h, w = self.config.input_size
        expected = f"(B, 3, {h}, {w})"
        if not isinstance(images, torch.Tensor):
            raise ViTInputError(f"images must be a torch.Tensor {expected}, got {type(images).__name__}")
        shape = tuple(images.shape)
        if images.dim() != 4 or shape[1] != 3 or shape[2:] != (h, w):
            raise ViTInputError(
                f"images must have shape {expected} (ImageNet-normalised RGB at the model's input_size), got {shape}"
            )
        if not images.is_floating_point():
            raise ViTInputError(f"images must be a floating-point tensor (ImageNet-normalised), got {images.dtype}")

    def forward_tokens(self, images: torch.Tensor) -> torch.Tensor:
        """Full normalised token sequence.

        Args:
            images: (B, 3, H, W) float, ImageNet-normalised RGB, (H, W) == ``config.input_size``.
        Returns:
            (B, 1 + R + N, D): [CLS, R registers, N patch tokens in row-major grid order], after
            the final LayerNorm (the same as transformers' ``last_hidden_state``).
        """
        self._check_images(images)
        b = images.shape[0]
        x = self.patch_embed(images.to(self.patch_embed.proj.weight.dtype))  # (B, N, D)
        x = torch.cat((self.cls_token.expand(b, -1, -1), x), dim=1)  # (B, 1 + N, D)
        pos = self.frozen_pos_embed if self.frozen_pos_embed is not None else self.interpolated_pos_embed()
        x = x + pos
        if self.register_tokens is not None:
            # Registers go after CLS and carry no position embedding ("Vision Transformers Need
            # Registers"; same order as DINOv2 and transformers).
            x = torch.cat((x[:, :1], self.register_tokens.expand(b, -1, -1), x[:, 1:]), dim=1)
        for blk in self.blocks:
            x = blk(x)
        return self.norm(x)

    def forward(self, images: torch.Tensor) -> torch.Tensor:
        """Last-layer patch-token feature map.

        Args:
            images: (B, 3, H, W) float, ImageNet-normalised RGB, (H, W) == ``config.input_size``.
        Returns:
            (B, D, H/p, W/p) float: channel-first map; cell (i, j) describes pixels
            [i*p, (i+1)*p) x [j*p, (j+1)*p). CLS and register tokens removed.
        """
        tokens = self.forward_tokens(images)
        b = tokens.shape[0]
        h, w = self.config.grid_size
        patches = tokens[:, self.num_prefix_tokens :]  # (B, H'*W', D)
        return patches.reshape(b, h, w, self.config.embed_dim).permute(0, 3, 1, 2).contiguous()


def _refresh_frozen_after_load(module: nn.Module, incompatible_keys: object) -> None:
    # load_state_dict post-hook: a frozen export table must follow the newly loaded pos_embed.
    module._refresh_frozen_pos_embed()  # type: ignore[attr-defined]


# --------------------------------------------------------------------------------------------
# Checkpoint loading
# --------------------------------------------------------------------------------------------

Shape = tuple[int, ...]


@dataclass
class LoadReport:
    """What ``load_dinov2_weights`` did.

    Attributes:
        layout: detected layout: "official", "official-chunked" or "huggingface".
        prefix: key prefix stripped from the checkpoint ("" if none, e.g. "dinov2.").
        loaded: model parameter names that received a value.
        missing: model parameter names the checkpoint has no value for.
        unexpected: checkpoint keys (as found, prefix included) that map to nothing in the model.
        mismatched: (name, expected shape, checkpoint shape) for values that were not loaded.
        dropped: checkpoint keys ignored on purpose (``mask_token``: only used in pretraining).
        skipped: checkpoint keys outside the backbone prefix (e.g. a classifier head).
        pos_embed_grid: (old G, new G) if the model's pos_embed grid was changed to fit the
            checkpoint, else None.
    """

    layout: str
    prefix: str = ""
    loaded: list[str] = field(default_factory=list)
    missing: list[str] = field(default_factory=list)
    unexpected: list[str] = field(default_factory=list)
    mismatched: list[tuple[str, Shape, Shape]] = field(default_factory=list)
    dropped: list[str] = field(default_factory=list)
    skipped: list[str] = field(default_factory=list)
    pos_embed_grid: tuple[int, int] | None = None

    @property
    def ok(self) -> bool:
        """True when every parameter was loaded and nothing was left over or mis-shaped."""
        return not (self.missing or self.unexpected or self.mismatched)

    def __str__(self) -> str:
        lines = [
            f"DINOv2 weights ({self.layout} layout"
            + (f", prefix {self.prefix!r}" if self.prefix else "")
            + f"): {len(self.loaded)} tensors loaded, {len(self.missing)} missing, "
            f"{len(self.unexpected)} unexpected, {len(self.mismatched)} mis-shaped"
        ]
        if self.pos_embed_grid is not None:
            old, new = self.pos_embed_grid
            lines.append(f"  pos_embed grid changed from {old}x{old} to {new}x{new} to fit the checkpoint")
        for name in self.missing:
            lines.append(f"  missing:    {name}")
        for name in self.unexpected:
            lines.append(f"  unexpected: {name}")
        for name, want, got in self.mismatched:
            lines.append(f"  mis-shaped: {name}: model expects {list(want)}, checkpoint has {list(got)}")
        if self.dropped:
            lines.append(f"  dropped (not used for feature extraction): {', '.join(self.dropped)}")
        if self.skipped:
            shown = ", ".join(self.skipped[:5]) + (" ..." if len(self.skipped) > 5 else "")
            lines.append(f"  skipped {len(self.skipped)} keys outside the backbone: {shown}")
        return "\n".join(lines)


# Prefixes that wrap a backbone: HF task models (base_model_prefix), DDP, DINOv2 training ckpts.
_HF_PREFIXES = ("", "dinov2.", "dinov2_with_registers.", "model.", "backbone.")
_OFFICIAL_PREFIXES = ("", "module.", "backbone.", "teacher.backbone.", "student.backbone.", "model.")

_HF_LAYER_RE = re.compile(r"^encoder\.layer\.(\d+)\.(.+)$")
_CHUNK_RE = re.compile(r"^blocks\.\d+\.(\d+)\.(.+)$")

# HF per-layer suffix -> official per-block suffix (q/k/v handled separately: they are fused).
_HF_LAYER_MAP = {
    "norm1.weight": "norm1.weight",
    "norm1.bias": "norm1.bias",
    "attention.o_proj.weight": "attn.proj.weight",
    "attention.o_proj.bias": "attn.proj.bias",
    "attention.output.dense.weight": "attn.proj.weight",  # legacy hub name
    "attention.output.dense.bias": "attn.proj.bias",
    "layer_scale1.lambda1": "ls1.gamma",
    "norm2.weight": "norm2.weight",
    "norm2.bias": "norm2.bias",
    "mlp.fc1.weight": "mlp.fc1.weight",
    "mlp.fc1.bias": "mlp.fc1.bias",
    "mlp.fc2.weight": "mlp.fc2.weight",
    "mlp.fc2.bias": "mlp.fc2.bias",
    "layer_scale2.lambda1": "ls2.gamma",
}
_HF_QKV = {
    # suffix -> (part index in the fused qkv, "weight"/"bias")
    "attention.q_proj.weight": (0, "weight"),
    "attention.k_proj.weight": (1, "weight"),
    "attention.v_proj.weight": (2, "weight"),
    "attention.q_proj.bias": (0, "bias"),
    "attention.k_proj.bias": (1, "bias"),
    "attention.v_proj.bias": (2, "bias"),
    "attention.attention.query.weight": (0, "weight"),  # legacy hub names
    "attention.attention.key.weight": (1, "weight"),
    "attention.attention.value.weight": (2, "weight"),
    "attention.attention.query.bias": (0, "bias"),
    "attention.attention.key.bias": (1, "bias"),
    "attention.attention.value.bias": (2, "bias"),
}
_HF_TOP_MAP = {
    "embeddings.cls_token": "cls_token",
    "embeddings.position_embeddings": "pos_embed",
    "embeddings.register_tokens": "register_tokens",
    "embeddings.patch_embeddings.projection.weight": "patch_embed.proj.weight",
    "embeddings.patch_embeddings.projection.bias": "patch_embed.proj.bias",
    "layernorm.weight": "norm.weight",
    "layernorm.bias": "norm.bias",
}


def _unwrap(state_dict: Mapping[str, object]) -> Mapping[str, object]:
    # Training checkpoints often nest the weights one level down.
    if not any(isinstance(v, torch.Tensor) for v in state_dict.values()):
        for key in ("state_dict", "model", "teacher"):
            inner = state_dict.get(key)
            if isinstance(inner, Mapping):
                return inner
    return state_dict


def _detect_layout(keys: set[str]) -> tuple[str, str]:
    """(layout, prefix) from the key set; raises WeightLoadError if neither layout fits."""
    for prefix in _HF_PREFIXES:
        if f"{prefix}embeddings.cls_token" in keys or f"{prefix}embeddings.patch_embeddings.projection.weight" in keys:
            return "huggingface", prefix
    for prefix in _OFFICIAL_PREFIXES:
        if f"{prefix}patch_embed.proj.weight" in keys or (
            f"{prefix}cls_token" in keys and f"{prefix}pos_embed" in keys
        ):
            chunked = any(_CHUNK_RE.match(k[len(prefix) :]) for k in keys if k.startswith(prefix))
            return ("official-chunked" if chunked else "official"), prefix
    sample = sorted(keys)[:8]
    raise WeightLoadError(
        "unrecognised DINOv2 checkpoint layout: expected the official facebookresearch/dinov2 keys "
        "('cls_token', 'pos_embed', 'patch_embed.proj.weight', 'blocks.N.*') or the Hugging Face "
        "Dinov2Model keys ('embeddings.cls_token', 'encoder.layer.N.*', optional 'dinov2.' prefix); "
        f"got {len(keys)} keys such as {sample}"
    )


def _convert(
    state_dict: Mapping[str, object], layout: str, prefix: str, report: LoadReport
) -> dict[str, tuple[str, torch.Tensor]]:
    """Checkpoint -> {own (= official) name: (source key, tensor)}.

    Fills ``report.unexpected`` / ``dropped`` / ``skipped``, and ``report.mismatched`` for q/k/v
    parts that cannot be fused. The source key is kept so messages name keys as found."""
    out: dict[str, tuple[str, torch.Tensor]] = {}
    qkv_parts: dict[tuple[int, str], dict[int, tuple[str, torch.Tensor]]] = {}
    for key, value in state_dict.items():
        if not key.startswith(prefix):
            report.skipped.append(key)
            continue
        if not isinstance(value, torch.Tensor):
            report.unexpected.append(key)
            continue
        name = key[len(prefix) :]
        if name in ("mask_token", "embeddings.mask_token"):
            report.dropped.append(key)
            continue
        if layout == "huggingface":
            if name in _HF_TOP_MAP:
                out[_HF_TOP_MAP[name]] = (key, value)
                continue
            m = _HF_LAYER_RE.match(name)
            if m:
                i, rest = int(m.group(1)), m.group(2)
                if rest in _HF_LAYER_MAP:
                    out[f"blocks.{i}.{_HF_LAYER_MAP[rest]}"] = (key, value)
                    continue
                if rest in _HF_QKV:
                    part, kind = _HF_QKV[rest]
                    qkv_parts.setdefault((i, kind), {})[part] = (key, value)
                    continue
            report.unexpected.append(key)
        else:
            if layout == "official-chunked":
                m = _CHUNK_RE.match(name)
                if m:
                    # Official BlockChunk keeps global block indices: blocks.<chunk>.<i>.* -> blocks.<i>.*
                    name = f"blocks.{m.group(1)}.{m.group(2)}"
            # Unknown official names are detected later, against the model's own names.
            out[name] = (key, value)
    for (i, kind), parts in sorted(qkv_parts.items()):
        target = f"blocks.{i}.attn.qkv.{kind}"
        if set(parts) != {0, 1, 2}:
            # An incomplete q/k/v triple cannot be fused; its pieces are left over.
            report.unexpected.extend(src for src, _ in parts.values())
            continue
        shapes = [tuple(parts[j][1].shape) for j in range(3)]
        if len(set(shapes)) != 1:
            for j in range(3):
                report.mismatched.append((parts[j][0], shapes[0], shapes[j]))
            continue
        src = "+".join(parts[j][0] for j in range(3))
        out[target] = (src, torch.cat([parts[j][1] for j in range(3)], dim=0))  # rows [q | k | v]
    return out


def _square_grid(shape: Shape, embed_dim: int) -> int | None:
    """G if ``shape`` is a (1, 1 + G*G, embed_dim) position table, else None."""
    if len(shape) != 3 or shape[0] != 1 or shape[2] != embed_dim or shape[1] < 2:
        return None
    g = math.isqrt(shape[1] - 1)
    return g if g * g == shape[1] - 1 else None


def load_dinov2_weights(model: DinoV2ViT, state_dict: Mapping[str, object], strict: bool = True) -> LoadReport:
    """Load DINOv2 weights in the official or Hugging Face layout into ``model``.

    The layout is detected from the keys (see the module docstring); Hugging Face q/k/v
    projections are fused into ``attn.qkv`` (rows [q | k | v]); ``mask_token`` is dropped. A
    square ``pos_embed`` with a different grid than ``model.config.pretrain_grid`` is accepted:
    the parameter is re-created at the checkpoint's grid and ``model.config`` is replaced with
    ``pretrain_image_size = G * patch_size`` (the output size is unchanged: the table is
    resampled to ``config.input_size`` as usual). Being a new Parameter object, it is not in any
    optimiser built before the load (DINOv2 is frozen in DINOReg, so load first, then build the
    optimiser). A frozen export table is refreshed.

    Args:
        model: the target backbone (modified in place).
        state_dict: {name: tensor}; may also be a checkpoint dict nesting it under
            "state_dict" / "model" / "teacher".
        strict: if True (default), raise ``WeightLoadError`` (with the report as message) when
            anything is missing, unexpected or mis-shaped, and load nothing. If False, load every
            tensor that fits and return the report.
    Returns:
        The ``LoadReport``.
    Raises:
        WeightLoadError: unrecognised layout (always), or an imperfect match when strict.
    """
    if not isinstance(model, DinoV2ViT):
        raise TypeError(f"model must be a DinoV2ViT, got {type(model).__name__}")
    if not isinstance(state_dict, Mapping):
        raise WeightLoadError(f"state_dict must be a mapping of names to tensors, got {type(state_dict).__name__}")
    state_dict = _unwrap(state_dict)
    layout, prefix = _detect_layout(set(state_dict.keys()))
    report = LoadReport(layout=layout, prefix=prefix)
    converted = _convert(state_dict, layout, prefix, report)

    cfg = model.config
    own = model.state_dict()  # persistent params only; tensors share storage with the model
    new_grid: int | None = None
    ckpt_regs = converted.get("register_tokens", (None, None))[1]
    to_load: dict[str, torch.Tensor] = {}
    for name, (src, value) in converted.items():
        if name not in own:
            report.unexpected.append(src)
            continue
        want, got = tuple(own[name].shape), tuple(value.shape)
        if want == got:
            to_load[name] = value
        elif name == "pos_embed" and _square_grid(got, cfg.embed_dim) is not None:
            new_grid = _square_grid(got, cfg.embed_dim)
            to_load[name] = value
        else:
            report.mismatched.append((src, want, got))
    report.missing.extend(name for name in own if name not in converted)

    if strict and not report.ok:
        hint = ""
        if ckpt_regs is not None and cfg.num_register_tokens != ckpt_regs.shape[1]:
            hint = (
                f"\nhint: the checkpoint has {ckpt_regs.shape[1]} register tokens; build the model "
                f"with ViTConfig(num_register_tokens={ckpt_regs.shape[1]})"
            )
        elif ckpt_regs is None and cfg.num_register_tokens > 0:
            hint = "\nhint: the checkpoint has no register tokens; use ViTConfig(num_register_tokens=0)"
        raise WeightLoadError(f"DINOv2 checkpoint does not fit the model:\n{report}{hint}")

    with torch.no_grad():
        if new_grid is not None and new_grid != math.isqrt(model.pos_embed.shape[1] - 1):
            old = math.isqrt(model.pos_embed.shape[1] - 1)
            model.config = dataclasses.replace(cfg, pretrain_image_size=new_grid * cfg.patch_size)
            p = model.pos_embed
            model.pos_embed = nn.Parameter(
                torch.empty(to_load["pos_embed"].shape, dtype=p.dtype, device=p.device),
                requires_grad=p.requires_grad,
            )
            own["pos_embed"] = model.pos_embed.data
            report.pos_embed_grid = (old, new_grid)
        for name, value in to_load.items():
            own[name].copy_(value.to(dtype=own[name].dtype, device=own[name].device))
            report.loaded.append(name)
    model._refresh_frozen_pos_embed()
    return report
