"""Tests of the DINOv2 ViT backbone (dinoreg_edge.model.vit) against Hugging Face transformers.

Every parameter of the reference transformers model (biases, LayerNorm affine, LayerScale,
position table, CLS / register tokens included) is set to non-trivial random values, so a wrong
mapping, order or interpolation shows up as a large error. Inputs are non-square (224 x 294) and
differ from the pretrain size (518), so the bicubic position-embedding resampling is exercised.
"""

from __future__ import annotations

import dataclasses
import math

import pytest
import torch

transformers = pytest.importorskip("transformers")
from transformers import (  # noqa: E402
    Dinov2Config,
    Dinov2Model,
    Dinov2WithRegistersConfig,
    Dinov2WithRegistersModel,
)

from dinoreg_edge.model.vit import (  # noqa: E402
    VIT_BASE,
    VIT_SMALL,
    VIT_TINY_CPU,
    DinoV2ViT,
    LoadReport,
    ViTConfig,
    ViTInputError,
    WeightLoadError,
    load_dinov2_weights,
    vit_preset,
)

torch.set_num_threads(2)

TOL = 1e-4
INPUT = (224, 294)  # -> 16 x 21 grid
DIM, DEPTH, HEADS = 96, 4, 3  # small but multi-head, 4 blocks: fast on 2 CPU cores
MAX_ERRORS: dict[str, float] = {}  # filled by the comparisons, printed with -s


# ---------------------------------------------------------------- reference models and helpers


def _randomise_(model: torch.nn.Module, seed: int) -> None:
    """Overwrite every parameter with seeded, well-scaled random values (in place)."""
    gen = torch.Generator().manual_seed(seed)
    with torch.no_grad():
        for name, p in model.named_parameters():
            r = torch.randn(p.shape, generator=gen)
            if name.endswith("lambda1"):  # LayerScale: far from 1 and from the 1e-5 init
                p.copy_(torch.rand(p.shape, generator=gen) * 0.8 + 0.2)
            elif ("norm" in name) and name.endswith("weight"):  # LayerNorm gains
                p.copy_(1.0 + 0.2 * r)
            elif name.endswith("bias"):
                p.copy_(0.1 * r)
            elif p.dim() >= 2 and "embeddings.position" not in name:  # Linear / Conv weights
                fan_in = math.prod(p.shape[1:])
                p.copy_(r / math.sqrt(fan_in))
            else:  # cls / register / mask tokens, position table
                p.copy_(r)


def _hf_model(
    dim: int = DIM,
    depth: int = DEPTH,
    heads: int = HEADS,
    registers: int = 0,
    image_size: int = 518,
    seed: int = 0,
) -> torch.nn.Module:
    torch.manual_seed(seed)
    common = dict(
        hidden_size=dim,
        num_hidden_layers=depth,
        num_attention_heads=heads,
        mlp_ratio=4,
        image_size=image_size,
        patch_size=14,
        layer_norm_eps=1e-6,
        attn_implementation="eager",
    )
    if registers:
        model = Dinov2WithRegistersModel(Dinov2WithRegistersConfig(num_register_tokens=registers, **common))
    else:
        model = Dinov2Model(Dinov2Config(**common))
    _randomise_(model, seed + 1)
    return model.eval()


def _images(batch: int = 2, size: tuple[int, int] = INPUT, seed: int = 123) -> torch.Tensor:
    gen = torch.Generator().manual_seed(seed)
    return torch.randn((batch, 3, *size), generator=gen)


def _hf_tokens(hf: torch.nn.Module, images: torch.Tensor) -> torch.Tensor:
    with torch.no_grad():
        return hf(pixel_values=images).last_hidden_state  # (B, 1 + R + N, D)


def _as_tokens(feature_map: torch.Tensor) -> torch.Tensor:
    """(B, C, H', W') -> (B, H'*W', C), row-major like the ViT token order."""
    return feature_map.flatten(2).transpose(1, 2)


def _max_err(a: torch.Tensor, b: torch.Tensor) -> float:
    return float((a - b).abs().max())


def _hf_to_official(sd: dict[str, torch.Tensor], depth: int) -> dict[str, torch.Tensor]:
    """Hugging Face (transformers 5 in-memory names) -> facebookresearch/dinov2 names, written
    independently of the module under test."""
    out = {
        "cls_token": sd["embeddings.cls_token"],
        "mask_token": sd["embeddings.mask_token"],
        "pos_embed": sd["embeddings.position_embeddings"],
        "patch_embed.proj.weight": sd["embeddings.patch_embeddings.projection.weight"],
        "patch_embed.proj.bias": sd["embeddings.patch_embeddings.projection.bias"],
        "norm.weight": sd["layernorm.weight"],
        "norm.bias": sd["layernorm.bias"],
    }
    if "embeddings.register_tokens" in sd:
        out["register_tokens"] = sd["embeddings.register_tokens"]
    for i in range(depth):
        h, o = f"encoder.layer.{i}.", f"blocks.{i}."
        for kind in ("weight", "bias"):
            out[o + f"attn.qkv.{kind}"] = torch.cat(
                [sd[h + f"attention.{x}_proj.{kind}"] for x in ("q", "k", "v")], dim=0
            )
            out[o + f"attn.proj.{kind}"] = sd[h + f"attention.o_proj.{kind}"]
            for norm in ("norm1", "norm2"):
                out[o + f"{norm}.{kind}"] = sd[h + f"{norm}.{kind}"]
            for fc in ("fc1", "fc2"):
                out[o + f"mlp.{fc}.{kind}"] = sd[h + f"mlp.{fc}.{kind}"]
        out[o + "ls1.gamma"] = sd[h + "layer_scale1.lambda1"]
        out[o + "ls2.gamma"] = sd[h + "layer_scale2.lambda1"]
    return out


def _to_legacy_hf(sd: dict[str, torch.Tensor], prefix: str = "dinov2.") -> dict[str, torch.Tensor]:
    """transformers 5 names -> the names stored in hub checkpoints (and transformers 4)."""
    ren = {
        ".attention.q_proj.": ".attention.attention.query.",
        ".attention.k_proj.": ".attention.attention.key.",
        ".attention.v_proj.": ".attention.attention.value.",
        ".attention.o_proj.": ".attention.output.dense.",
    }
    out = {}
    for k, v in sd.items():
        for a, b in ren.items():
            k = k.replace(a, b)
        out[prefix + k] = v
    return out


def _to_chunked(sd: dict[str, torch.Tensor], depth: int, chunks: int = 2) -> dict[str, torch.Tensor]:
    """Official layout -> block_chunks layout: blocks.<i>.* -> blocks.<chunk>.<i>.* (global i)."""
    per = depth // chunks
    out = {}
    for k, v in sd.items():
        if k.startswith("blocks."):
            i = int(k.split(".")[1])
            k = f"blocks.{i // per}." + k[len("blocks.") :]
        out[k] = v
    return out


def _ours(registers: int = 0, **kw: object) -> DinoV2ViT:
    cfg = ViTConfig(embed_dim=DIM, depth=DEPTH, num_heads=HEADS, num_register_tokens=registers, input_size=INPUT, **kw)
    return DinoV2ViT(cfg).eval()


# ---------------------------------------------------------------- numerical agreement


@pytest.mark.parametrize("variant", ["hf", "hf-legacy-prefixed"])
def test_huggingface_layout_matches_transformers(variant: str) -> None:
    hf = _hf_model()
    sd = hf.state_dict()
    if variant == "hf-legacy-prefixed":
        sd = _to_legacy_hf(sd)
    model = _ours()
    report = load_dinov2_weights(model, sd)
    assert report.layout == "huggingface" and report.ok
    assert report.dropped == [("dinov2." if variant != "hf" else "") + "embeddings.mask_token"]
    x = _images()
    ref = _hf_tokens(hf, x)
    with torch.no_grad():
        feat = model(x)
        tokens = model.forward_tokens(x)
    assert feat.shape == (2, DIM, 16, 21)
    err = _max_err(_as_tokens(feat), ref[:, 1:])
    MAX_ERRORS[f"tiny {variant}"] = err
    assert err <= TOL, err
    assert tokens.shape == ref.shape and _max_err(tokens, ref) <= TOL
    # The comparison is sensitive: outputs are O(1), not near zero.
    assert float(ref[:, 1:].abs().mean()) > 0.3


@pytest.mark.parametrize("chunked", [False, True])
def test_official_layout_matches_transformers(chunked: bool) -> None:
    hf = _hf_model(seed=10)
    sd = _hf_to_official(hf.state_dict(), DEPTH)
    if chunked:
        sd = _to_chunked(sd, DEPTH)
    model = _ours()
    report = load_dinov2_weights(model, sd)
    assert report.layout == ("official-chunked" if chunked else "official")
    assert report.ok and report.dropped == ["mask_token"]
    x = _images()
    with torch.no_grad():
        feat = model(x)
    err = _max_err(_as_tokens(feat), _hf_tokens(hf, x)[:, 1:])
    MAX_ERRORS[f"tiny official{'-chunked' if chunked else ''}"] = err
    assert err <= TOL, err


@pytest.mark.parametrize("layout", ["hf", "official"])
def test_register_tokens_match_transformers(layout: str) -> None:
    hf = _hf_model(registers=4, seed=20)
    sd = hf.state_dict()
    assert "embeddings.register_tokens" in sd
    if layout == "official":
        sd = _hf_to_official(sd, DEPTH)
    model = _ours(registers=4)
    assert model.config.antialias  # transformers resamples with antialias for registers models
    assert load_dinov2_weights(model, sd).ok
    x = _images()
    ref = _hf_tokens(hf, x)
    with torch.no_grad():
        feat = model(x)
        tokens = model.forward_tokens(x)
    assert tokens.shape == (2, 1 + 4 + 16 * 21, DIM)
    err = _max_err(_as_tokens(feat), ref[:, 1 + 4 :])
    MAX_ERRORS[f"tiny registers {layout}"] = err
    assert err <= TOL, err
    assert _max_err(tokens, ref) <= TOL  # CLS and registers too


def test_interpolation_mode_is_what_is_tested() -> None:
    # Swapping the antialias flag must break agreement: the comparison above really checks the
    # position-embedding resampling, not only the blocks.
    hf = _hf_model(seed=30)
    model = _ours(interpolate_antialias=True)
    load_dinov2_weights(model, hf.state_dict())
    x = _images(batch=1)
    with torch.no_grad():
        err = _max_err(_as_tokens(model(x)), _hf_tokens(hf, x)[:, 1:])
    assert err > 1e-2, err


def test_vit_small_width_matches_transformers() -> None:
    # ViT-S/14 width and heads (384, 6) with 3 blocks: the full 12 would only repeat the same
    # block math and triples the time on a loaded 2-core box.
    hf = _hf_model(dim=384, depth=3, heads=6, seed=40)
    model = DinoV2ViT(dataclasses.replace(VIT_SMALL, depth=3, input_size=INPUT)).eval()
    assert model.pos_embed.shape == (1, 1 + 37 * 37, 384)
    load_dinov2_weights(model, hf.state_dict())
    x = _images(batch=1)
    with torch.no_grad():
        feat = model(x)
    assert feat.shape == (1, 384, 16, 21)
    err = _max_err(_as_tokens(feat), _hf_tokens(hf, x)[:, 1:])
    MAX_ERRORS["ViT-S/14 width, 3 blocks, hf"] = err
    assert err <= TOL, err


def test_vit_small_preset_shapes() -> None:
    model = DinoV2ViT(dataclasses.replace(VIT_SMALL, input_size=INPUT)).eval()
    n_params = sum(p.numel() for p in model.parameters())
    # DINOv2 ViT-S/14 has 22.06 M parameters (pos_embed at 37 x 37, no mask token).
    assert 22.0e6 < n_params < 22.1e6, n_params
    with torch.no_grad():
        tokens = model.forward_tokens(_images(batch=1))
    assert tokens.shape == (1, 1 + 16 * 21, 384)


def test_pos_embed_grid_taken_from_checkpoint() -> None:
    hf = _hf_model(image_size=224, seed=50)  # 16 x 16 pos_embed grid
    model = _ours()  # built for 518 (37 x 37)
    report = load_dinov2_weights(model, hf.state_dict())
    assert report.pos_embed_grid == (37, 16) and report.ok
    assert model.config.pretrain_image_size == 224 and model.config.pretrain_grid == 16
    assert model.pos_embed.shape == (1, 1 + 16 * 16, DIM)
    assert "16x16" in str(report)
    x = _images(batch=1)
    with torch.no_grad():
        err = _max_err(_as_tokens(model(x)), _hf_tokens(hf, x)[:, 1:])
    MAX_ERRORS["tiny pretrain-224 grid"] = err
    assert err <= TOL, err


def test_input_at_pretrain_grid_uses_table_unchanged() -> None:
    hf = _hf_model(image_size=224, seed=60)
    model = DinoV2ViT(ViTConfig(DIM, DEPTH, HEADS, pretrain_image_size=224, input_size=(224, 224))).eval()
    load_dinov2_weights(model, hf.state_dict())
    assert model.interpolated_pos_embed() is model.pos_embed
    x = _images(batch=1, size=(224, 224))
    with torch.no_grad():
        err = _max_err(_as_tokens(model(x)), _hf_tokens(hf, x)[:, 1:])
    assert err <= TOL, err


# ---------------------------------------------------------------- position table: grads / export


def test_interpolated_pos_embed_is_differentiable() -> None:
    model = _ours()
    table = model.interpolated_pos_embed()
    assert table.shape == (1, 1 + 16 * 21, DIM)
    (table**2).sum().backward()
    assert model.pos_embed.grad is not None and float(model.pos_embed.grad.abs().sum()) > 0


def test_frozen_pos_embed_matches_and_follows_weight_loads() -> None:
    hf_a, hf_b = _hf_model(seed=70), _hf_model(seed=80)
    model = _ours()
    load_dinov2_weights(model, hf_a.state_dict())
    x = _images(batch=1)
    with torch.no_grad():
        live = model(x)
        model.freeze_pos_embed_for_export()
        assert model.pos_embed_frozen
        assert "frozen_pos_embed" not in model.state_dict()  # never saved, so never stale on disk
        torch.testing.assert_close(model(x), live, rtol=0, atol=0)
        # New weights through the loader: the frozen table is recomputed.
        load_dinov2_weights(model, hf_b.state_dict())
        assert _max_err(_as_tokens(model(x)), _hf_tokens(hf_b, x)[:, 1:]) <= TOL
        # ... and through plain load_state_dict (post-load hook).
        other = _ours()
        load_dinov2_weights(other, hf_a.state_dict())
        model.load_state_dict(other.state_dict())
        assert _max_err(_as_tokens(model(x)), _hf_tokens(hf_a, x)[:, 1:]) <= TOL
        model.unfreeze_pos_embed()
        assert not model.pos_embed_frozen and model.frozen_pos_embed is None


def test_frozen_table_exports_without_resize(tmp_path) -> None:
    onnx = pytest.importorskip("onnx")
    ort = pytest.importorskip("onnxruntime")
    import warnings

    model = DinoV2ViT(dataclasses.replace(VIT_TINY_CPU, depth=1, num_register_tokens=4, input_size=(56, 84)))
    model.eval().freeze_pos_embed_for_export()
    x = _images(batch=1, size=(56, 84))
    path = tmp_path / "vit.onnx"
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # tracer warnings about the Python-side shape check
        torch.onnx.export(
            model, (x,), str(path), dynamo=False, opset_version=17, input_names=["images"], output_names=["features"]
        )
    ops = {n.op_type for n in onnx.load(str(path)).graph.node}
    assert "Resize" not in ops, sorted(ops)
    sess = ort.InferenceSession(str(path), providers=["CPUExecutionProvider"])
    (out,) = sess.run(None, {"images": x.numpy()})
    with torch.no_grad():
        ref = model(x).numpy()
    assert out.shape == (1, 192, 4, 6) and float(abs(out - ref).max()) <= TOL


# ---------------------------------------------------------------- input and config validation


@pytest.mark.parametrize(
    "shape",
    [(1, 3, 224, 280), (1, 3, 294, 224), (1, 1, 224, 294), (1, 4, 224, 294), (3, 224, 294)],
)
def test_wrong_image_shape_raises(shape: tuple[int, ...]) -> None:
    model = _ours()
    with pytest.raises(ValueError) as exc:
        model(torch.zeros(shape))
    msg = str(exc.value)
    assert "(B, 3, 224, 294)" in msg and str(tuple(shape)) in msg


def test_integer_images_raise() -> None:
    with pytest.raises(ViTInputError, match="floating-point"):
        _ours()(torch.zeros((1, 3, 224, 294), dtype=torch.uint8))


@pytest.mark.parametrize(
    "kwargs, needle",
    [
        (dict(input_size=(10, 294)), "H=10"),  # smaller than one patch
        (dict(input_size=(0, 294)), "H=0"),
        (dict(input_size=(224, -14)), "W=-14"),
        (dict(input_size=(225, 294)), "H=225"),  # not a multiple of 14
        (dict(input_size=(224, 300)), "W=300"),
        (dict(input_size=(224,)), "(224,)"),
        (dict(pretrain_image_size=500), "500"),
        (dict(num_heads=5), "num_heads"),
        (dict(num_register_tokens=-1), "-1"),
    ],
)
def test_invalid_config_raises(kwargs: dict, needle: str) -> None:
    with pytest.raises(ValueError) as exc:
        dataclasses.replace(VIT_TINY_CPU, **kwargs)
    assert needle in str(exc.value)


def test_presets() -> None:
    assert (VIT_SMALL.embed_dim, VIT_SMALL.depth, VIT_SMALL.num_heads, VIT_SMALL.pretrain_grid) == (384, 12, 6, 37)
    assert (VIT_BASE.embed_dim, VIT_BASE.depth, VIT_BASE.num_heads, VIT_BASE.pretrain_grid) == (768, 12, 12, 37)
    cfg = vit_preset("small", input_size=[336, 448])
    assert cfg.input_size == (336, 448) and cfg.grid_size == (24, 32)
    assert dataclasses.replace(VIT_TINY_CPU, input_size=(112, 154)).num_patches == 8 * 11
    with pytest.raises(ValueError, match="preset"):
        vit_preset("huge")


def test_tiny_cpu_preset_trains() -> None:
    model = DinoV2ViT(dataclasses.replace(VIT_TINY_CPU, input_size=(56, 84))).train()
    opt = torch.optim.SGD(model.parameters(), lr=0.1)
    x = _images(batch=2, size=(56, 84))
    loss = model(x).pow(2).mean()
    loss.backward()
    opt.step()
    assert model.pos_embed.grad is not None and float(model.pos_embed.grad.abs().sum()) > 0


# ---------------------------------------------------------------- load report


def test_load_report_lists_misshaped_unexpected_and_missing() -> None:
    hf = _hf_model(seed=90)
    sd = dict(hf.state_dict())
    sd["layernorm.weight"] = sd["layernorm.weight"][:-1].clone()  # mis-shaped
    sd["encoder.layer.0.attention.extra.weight"] = torch.zeros(3, 3)  # unexpected
    del sd["encoder.layer.3.mlp.fc2.bias"]  # missing
    model = _ours()
    before = model.norm.weight.detach().clone()
    with pytest.raises(WeightLoadError) as exc:
        load_dinov2_weights(model, sd)
    assert "layernorm.weight" in str(exc.value)
    torch.testing.assert_close(model.norm.weight, before)  # strict loads nothing

    report = load_dinov2_weights(model, sd, strict=False)
    assert isinstance(report, LoadReport) and not report.ok
    assert report.mismatched == [("layernorm.weight", (DIM,), (DIM - 1,))]
    assert report.unexpected == ["encoder.layer.0.attention.extra.weight"]
    assert report.missing == ["blocks.3.mlp.fc2.bias"]
    text = str(report)
    assert f"model expects [{DIM}], checkpoint has [{DIM - 1}]" in text
    assert "encoder.layer.0.attention.extra.weight" in text and "blocks.3.mlp.fc2.bias" in text
    # Everything that fits was loaded.
    torch.testing.assert_close(model.blocks[0].ls1.gamma, sd["encoder.layer.0.layer_scale1.lambda1"])


def test_register_mismatch_gives_hint() -> None:
    sd = _hf_model(registers=4, seed=100).state_dict()
    with pytest.raises(WeightLoadError, match="num_register_tokens=4"):
        load_dinov2_weights(_ours(), sd)


def test_depth_mismatch_is_reported() -> None:
    sd = _hf_to_official(_hf_model(seed=110).state_dict(), DEPTH)
    model = DinoV2ViT(ViTConfig(DIM, DEPTH - 1, HEADS, input_size=INPUT))
    report = load_dinov2_weights(model, sd, strict=False)
    assert report.missing == [] and len(report.unexpected) == 14  # 12 tensors + 2 LayerScales
    assert all(k.startswith("blocks.3.") for k in report.unexpected)


def test_unrecognised_layout_raises() -> None:
    with pytest.raises(WeightLoadError, match="unrecognised DINOv2 checkpoint layout"):
        load_dinov2_weights(_ours(), {"conv1.weight": torch.zeros(1)}, strict=False)


def test_own_state_dict_round_trips() -> None:
    model = _ours()
    _randomise_(model, 5)
    clone = _ours()
    report = load_dinov2_weights(clone, {"state_dict": model.state_dict()})
    assert report.layout == "official" and report.ok and not report.dropped
    x = _images(batch=1)
    with torch.no_grad():
        torch.testing.assert_close(clone(x), model(x), rtol=0, atol=0)


def test_report_max_errors() -> None:
    # Runs last in file order; prints the measured errors (pytest -s) for the engineering log.
    for name, err in sorted(MAX_ERRORS.items()):
        print(f"max abs error {name}: {err:.3e}")
