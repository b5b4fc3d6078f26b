"""Checkpoint save/load (``torch.load(weights_only=True)`` only) with a readable key report."""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import torch
from torch import nn

from dinoreg_edge.errors import InputError

CHECKPOINT_FORMAT = "dinoreg-edge-checkpoint/1"


@dataclass
class KeyReport:
    """What a state dict lacked, had extra, or had with the wrong shape, compared with a model."""

    missing: list[str] = field(default_factory=list)
    unexpected: list[str] = field(default_factory=list)
    mis_shaped: list[tuple[str, tuple[int, ...], tuple[int, ...]]] = field(default_factory=list)  # key, expected, got
    loaded: int = 0

    @property
    def clean(self) -> bool:
        return not (self.missing or self.unexpected or self.mis_shaped)

    def __str__(self) -> str:
        lines = [f"loaded {self.loaded} tensors"]
        if self.missing:
            lines.append(
                f"missing ({len(self.missing)}): "
                + ", ".join(self.missing[:20])
                + (" ..." if len(self.missing) > 20 else "")
            )
        if self.unexpected:
            lines.append(
                f"unexpected ({len(self.unexpected)}): "
                + ", ".join(self.unexpected[:20])
                + (" ..." if len(self.unexpected) > 20 else "")
            )
        for key, want, got in self.mis_shaped[:20]:
            lines.append(f"mis-shaped: {key}: model expects {list(want)}, checkpoint has {list(got)}")
        return "\n".join(lines)


def load_state_dict_checked(module: nn.Module, state_dict: dict[str, torch.Tensor], strict: bool = True) -> KeyReport:
    """Load the tensors whose names and shapes match; report the rest.

    With ``strict`` any missing, unexpected or mis-shaped key raises :class:`InputError` carrying
    the report; otherwise matching tensors are loaded and the report returned.
    """
    own = module.state_dict()
    report = KeyReport()
    usable = {}
    for key, value in state_dict.items():
        if key not in own:
            report.unexpected.append(key)
        elif tuple(own[key].shape) != tuple(value.shape):
            report.mis_shaped.append((key, tuple(own[key].shape), tuple(value.shape)))
        else:
            usable[key] = value
    report.missing = [k for k in own if k not in state_dict]
    if strict and not report.clean:
        raise InputError(f"checkpoint does not fit the model:\n{report}")
    module.load_state_dict(usable, strict=False)
    report.loaded = len(usable)
    return report


def save_checkpoint(
    path: str | Path, model: nn.Module, config: dict[str, Any], extra: dict[str, Any] | None = None
) -> None:
    """Write ``{format, config, state_dict, extra}``; ``config`` must be plain JSON-like data."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    payload = {"format": CHECKPOINT_FORMAT, "config": config, "state_dict": model.state_dict(), "extra": extra or {}}
    tmp = path.with_suffix(path.suffix + ".tmp")
    torch.save(payload, tmp)
    tmp.replace(path)  # atomic: a crash never leaves a half-written checkpoint


def read_checkpoint(path: str | Path) -> dict[str, Any]:
    """Read a checkpoint with ``weights_only=True`` (no pickled code is ever executed).

    Accepts this project's format and bare state dicts (returned as ``{"state_dict": ...}``).
    """
    path = Path(path)
    if not path.is_file():
        raise InputError(f"checkpoint not found: {path}")
    try:
        payload = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as exc:  # torch raises many types for truncated / non-torch files
        raise InputError(f"checkpoint {path} could not be read safely (weights_only=True): {exc}") from None
    if not isinstance(payload, dict):
        raise InputError(f"checkpoint {path}: expected a dict, got {type(payload).__name__}")
    if payload.get("format") == CHECKPOINT_FORMAT:
        return payload
    for key in ("state_dict", "model", "teacher"):
        if key in payload and isinstance(payload[key], dict):
            return {"state_dict": payload[key], "config": None, "extra": {}}
    if all(isinstance(v, torch.Tensor) for v in payload.values()):
        return {"state_dict": payload, "config": None, "extra": {}}
    raise InputError(f"checkpoint {path}: no state dict found (keys: {sorted(payload)[:10]})")


def save_model(path: str | Path, model: nn.Module, extra: dict[str, Any] | None = None) -> None:
    """Save a :class:`~dinoreg_edge.model.dinoreg.DINOReg` with its config (rebuildable by :func:`load_model`)."""
    save_checkpoint(path, model, model.config.to_dict(), extra)


def load_model(path: str | Path, preset: str | None = None, strict: bool = True):
    """Rebuild a DINOReg model from a checkpoint (``weights_only=True``).

    The config stored in the checkpoint is used; a bare state dict needs ``preset``. Returns
    ``(model, report)``; with ``strict`` a key mismatch raises :class:`InputError` naming the keys.
    """
    from dinoreg_edge.model.config import DINORegConfig, build_preset
    from dinoreg_edge.model.dinoreg import DINOReg

    payload = read_checkpoint(path)
    if payload.get("config"):
        config = DINORegConfig.from_dict(payload["config"])
    elif preset is not None:
        config = build_preset(preset)
    else:
        raise InputError(f"checkpoint {path} carries no model config: pass the preset it was trained with")
    model = DINOReg(config)
    report = load_state_dict_checked(model, payload["state_dict"], strict=strict)
    return model.eval(), report
