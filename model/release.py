"""Turn a training checkpoint into a release checkpoint: weights in float16, a compact training summary.

    dinoreg-edge release RUN/best.pt models/default-fp32/checkpoint.pt

A run's ``best.pt`` / ``last.pt`` carries the whole per-step history (and ``last.pt`` the optimizer);
the release keeps the model config, the weights rounded to float16 (half the size; loading casts
them back to float32, and the bundle is exported *from the release file*, so checkpoint and bundle
hold the same rounded weights) and a summary: the training settings, the number of steps, the
validation results over time and the final losses.
"""

from __future__ import annotations

import sys
from pathlib import Path
from typing import Any

import numpy as np
import torch

from dinoreg_edge.errors import InputError
from dinoreg_edge.model.checkpoint import CHECKPOINT_FORMAT, read_checkpoint


def training_summary(train: dict[str, Any], window: int = 100) -> dict[str, Any]:
    """Steps, settings, validation history and mean losses of the first / last ``window`` steps."""
    rows = [r for r in train.get("history", []) if "loss" in r]

    def mean(part: list[dict[str, Any]], key: str) -> float | None:
        return float(np.mean([r[key] for r in part])) if part else None

    return {
        "steps": int(train.get("step", 0)),
        "train_config": train.get("train_config"),
        "validation": train.get("validation", []),
        "loss_first": {k: mean(rows[:window], k) for k in ("loss", "coarse_loss", "fine_loss")},
        "loss_last": {k: mean(rows[-window:], k) for k in ("loss", "coarse_loss", "fine_loss")},
        "skipped_steps": sum("skipped" in r for r in train.get("history", [])),
        "best": train.get("best"),
    }


def write_release(src: str | Path, dst: str | Path, extra: dict[str, Any] | None = None) -> Path:
    """Write ``dst`` from the training checkpoint ``src`` (read with ``weights_only=True``)."""
    payload = read_checkpoint(src)
    if not payload.get("config"):
        raise InputError(f"{src}: checkpoint carries no model config")
    train = (payload.get("extra") or {}).get("train") or {}
    state = {k: (v.half() if v.is_floating_point() else v) for k, v in payload["state_dict"].items()}
    out = {
        "format": CHECKPOINT_FORMAT,
        "config": payload["config"],
        "state_dict": state,
        "extra": {"weights_dtype": "float16", "training": training_summary(train), **(extra or {})},
    }
    dst = Path(dst)
    dst.parent.mkdir(parents=True, exist_ok=True)
    tmp = dst.with_suffix(dst.suffix + ".tmp")
    torch.save(out, tmp)
    tmp.replace(dst)
    return dst


if __name__ == "__main__":  # the older form (model sits below the command line: it says where to go)
    print("error: this is now a command: dinoreg-edge release CHECKPOINT OUT", file=sys.stderr)
    raise SystemExit(2)
