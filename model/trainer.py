"""The DINOReg trainer: Adam with exponential decay, the paper's losses, resumable checkpoints and
periodic validation (PIR / IR / RR).

Determinism and resume: step ``s`` draws its pair, its augmentation and its ground-truth patch
sample from generators seeded by ``(seed, s)`` alone, and the learning rate is a function of ``s``.
A run resumed from the checkpoint written after step ``k`` therefore performs exactly the steps
an uninterrupted run would: the same pairs, augmentations and targets, and - with
``torch.use_deterministic_algorithms(True)``, since the default multi-threaded CPU scatter-add
backward is not bitwise reproducible - bit-identical weights (``tests/test_trainer.py``).

Files written into the run folder:
    ``last.pt``      model + optimizer + history (resume from it)
    ``best.pt``      model of the best validation so far (RR, then IR)
    ``history.jsonl``  one JSON line per training step, per validation and per resume
"""

from __future__ import annotations

import dataclasses
import json
import logging
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch

from dinoreg_edge.errors import InputError
from dinoreg_edge.model.augment import Augmentation, augment_pair
from dinoreg_edge.model.checkpoint import (
    CHECKPOINT_FORMAT,
    load_state_dict_checked,
    read_checkpoint,
)
from dinoreg_edge.model.config import DINORegConfig
from dinoreg_edge.model.dinoreg import DINOReg
from dinoreg_edge.model.inputs import ModelFrame
from dinoreg_edge.model.sensor_augment import SensorAugmentation
from dinoreg_edge.model.train_data import TrainingPair

log = logging.getLogger(__name__)
TRAIN_STATE_FORMAT = "dinoreg-edge-train-state/1"
# The counts of a run and the smallest each may be: fewer than one step trains nothing (and reported
# checkpoints it never wrote), 0 for decay_steps / checkpoint_every divides by zero; validate_every 0
# turns validation off.
MIN_COUNTS = {"steps": 1, "decay_steps": 1, "checkpoint_every": 1, "validate_every": 0}


def check_count(name: str, value: Any, low: int) -> int:
    """``value`` as an integer >= ``low``; InputError naming ``name`` (a field or an option) otherwise."""
    if isinstance(value, bool) or not isinstance(value, int) or value < low:
        raise InputError(f"{name}: expected an integer >= {low}, got {value!r}")
    return value


@dataclass(frozen=True)
class TrainConfig:
    """Optimisation settings (defaults: GeoTransformer's Adam + exponential decay, shortened)."""

    steps: int = 3000
    lr: float = 3e-4
    weight_decay: float = 1e-6
    lr_decay: float = 0.95  # multiplied into the learning rate every ``decay_steps``
    decay_steps: int = 200  # (continuously: lr = lr0 * decay ** (step / decay_steps))
    grad_clip: float = 10.0  # max gradient norm; steps with a non-finite loss are skipped
    synthetic_fraction: float = 0.3  # probability a step draws a synthetic pair (when there are any)
    validate_every: int = 250
    checkpoint_every: int = 50
    seed: int = 0
    augmentation: Augmentation = field(default_factory=Augmentation)
    freeze_vit: bool = False  # True when pretrained DINOv2 weights were loaded
    # Draw a pairs file uniformly first, then one of its pairs, so a scene (a file) with many pairs
    # does not crowd out the others (False: one pair uniformly of all, the single-scene recipe).
    balance_files: bool = False
    sensor: SensorAugmentation = field(default_factory=SensorAugmentation)  # views prepared per frame

    def __post_init__(self) -> None:
        for name, low in MIN_COUNTS.items():
            check_count(name, getattr(self, name), low)

    def to_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> TrainConfig:
        d = dict(d)
        d["augmentation"] = Augmentation(**d.get("augmentation", {}))
        sensor = dict(d.get("sensor", {}))
        for key in ("noise_scale", "gamma"):
            if key in sensor:
                sensor[key] = tuple(sensor[key])
        d["sensor"] = SensorAugmentation(**sensor)
        return cls(**d)

    def lr_at(self, step: int) -> float:
        return self.lr * self.lr_decay ** (step / self.decay_steps)


ValidateFn = Callable[[DINOReg], dict[str, Any]]


class Trainer:
    """Trains ``model`` on ``train_pairs``; ``validate(model)`` returns metrics (e.g. PIR, IR, RR)."""

    def __init__(
        self,
        model: DINOReg,
        train_pairs: list[TrainingPair],
        config: TrainConfig,
        out_dir: str | Path,
        validate: ValidateFn | None = None,
    ) -> None:
        if not train_pairs:
            raise InputError("training needs at least one training pair")
        self.model = model
        self.config = config
        self.out_dir = Path(out_dir)
        self.out_dir.mkdir(parents=True, exist_ok=True)
        self.validate_fn = validate
        self.scan_pairs = [p for p in train_pairs if p.source != "synthetic"]
        self.groups: dict[str, list[TrainingPair]] = {}
        for p in self.scan_pairs:
            self.groups.setdefault(p.group, []).append(p)
        self.synthetic_pairs = [p for p in train_pairs if p.source == "synthetic"]
        if config.freeze_vit and model.vit is not None:
            for p in model.vit.parameters():
                p.requires_grad_(False)
        self.params = [p for p in model.parameters() if p.requires_grad]
        self.optimizer = torch.optim.Adam(self.params, lr=config.lr, weight_decay=config.weight_decay)
        self.step = 0
        self.history: list[dict[str, Any]] = []
        self.validation: list[dict[str, Any]] = []
        self.best: tuple[float, float] | None = None

    # ------------------------------------------------------------------ one step
    def _draw(self, rng: np.random.Generator) -> tuple[TrainingPair, ModelFrame, ModelFrame]:
        """The step's pair and the view of each side (draws depend on the step's generator only)."""
        use_synthetic = self.synthetic_pairs and (not self.scan_pairs or rng.random() < self.config.synthetic_fraction)
        if use_synthetic:
            pool = self.synthetic_pairs
        elif self.config.balance_files:
            names = sorted(self.groups)
            pool = self.groups[names[int(rng.integers(len(names)))]]
        else:
            pool = self.scan_pairs
        pair = pool[int(rng.integers(len(pool)))]
        ref = pair.ref_views[int(rng.integers(len(pair.ref_views)))] if pair.ref_views else pair.ref
        src = pair.src_views[int(rng.integers(len(pair.src_views)))] if pair.src_views else pair.src
        return pair, ref, src

    def train_step(self) -> dict[str, Any]:
        """Run step ``self.step`` (draw, augment, forward, loss, backward, update); returns its log row."""
        t0 = time.perf_counter()
        cfg = self.config
        rng = np.random.default_rng([cfg.seed, self.step])
        generator = torch.Generator().manual_seed(cfg.seed * 1_000_003 + self.step)
        torch.manual_seed(cfg.seed * 1_000_003 + self.step)  # anything drawing from the global RNG, too
        pair, ref_view, src_view = self._draw(rng)
        ref, src, T = augment_pair(ref_view, src_view, pair.T, rng, cfg.augmentation)
        lr = cfg.lr_at(self.step)
        for group in self.optimizer.param_groups:
            group["lr"] = lr
        self.model.train()
        out = self.model(ref, src, transform=T, train=True, generator=generator)
        row: dict[str, Any] = {"step": self.step, "pair": pair.name, "lr": lr}
        if out.gt_node_corr_indices is None or out.gt_node_corr_indices.shape[0] == 0:
            row.update(skipped="no ground-truth patch overlap")
        else:
            losses = self.model.loss(out, T)
            loss = losses["loss"]
            if not torch.isfinite(loss):
                row.update(skipped="non-finite loss")
            else:
                self.optimizer.zero_grad(set_to_none=True)
                loss.backward()
                grad_norm = torch.nn.utils.clip_grad_norm_(self.params, cfg.grad_clip)
                self.optimizer.step()
                row.update({k: float(v.detach()) for k, v in losses.items()}, grad_norm=float(grad_norm))
        row["ms"] = (time.perf_counter() - t0) * 1e3
        self.step += 1
        self.history.append(row)
        self._append_log({"kind": "step", **row})
        return row

    # ------------------------------------------------------------------ loop
    def run(self, steps: int | None = None, progress: Callable[[dict[str, Any]], None] | None = None) -> None:
        """Train until ``steps`` (default ``config.steps``) steps are done, validating and saving on schedule."""
        target = self.config.steps if steps is None else int(steps)
        while self.step < target:
            row = self.train_step()
            if (
                self.validate_fn is not None
                and self.config.validate_every > 0
                and (self.step % self.config.validate_every == 0 or self.step == target)
            ):
                row = dict(row, validation=self.run_validation())
            if self.step % self.config.checkpoint_every == 0 or self.step == target:
                self.save(self.out_dir / "last.pt")
            if progress is not None:
                progress(row)

    def run_validation(self) -> dict[str, Any]:
        t0 = time.perf_counter()
        self.model.eval()
        with torch.no_grad():
            metrics = dict(self.validate_fn(self.model))
        metrics.update(step=self.step, s=time.perf_counter() - t0)
        self.validation.append(metrics)
        self._append_log({"kind": "validation", **metrics})
        score = (float(metrics.get("RR") or 0.0), float(metrics.get("IR") or 0.0))
        if self.best is None or score > self.best:
            self.best = score
            self.save(self.out_dir / "best.pt", with_optimizer=False)
        return metrics

    def _append_log(self, row: dict[str, Any]) -> None:
        with open(self.out_dir / "history.jsonl", "a") as f:
            f.write(json.dumps(row) + "\n")

    # ------------------------------------------------------------------ checkpoints
    def state(self, with_optimizer: bool = True) -> dict[str, Any]:
        train = {
            "format": TRAIN_STATE_FORMAT,
            "train_config": self.config.to_dict(),
            "step": self.step,
            "history": self.history,
            "validation": self.validation,
            "best": None if self.best is None else list(self.best),
        }
        if with_optimizer:
            train["optimizer"] = self.optimizer.state_dict()
        return {
            "format": CHECKPOINT_FORMAT,
            "config": self.model.config.to_dict(),
            "state_dict": self.model.state_dict(),
            "extra": {"train": train},
        }

    def save(self, path: str | Path, with_optimizer: bool = True) -> Path:
        path = Path(path)
        tmp = path.with_suffix(path.suffix + ".tmp")
        torch.save(self.state(with_optimizer), tmp)
        tmp.replace(path)  # atomic: an interrupted save never leaves a broken checkpoint
        return path

    def load(self, path: str | Path) -> None:
        """Restore model, optimizer, step and history from a ``last.pt`` (``weights_only=True``)."""
        payload = read_checkpoint(path)
        train = (payload.get("extra") or {}).get("train")
        if not train or train.get("format") != TRAIN_STATE_FORMAT or "optimizer" not in train:
            raise InputError(
                f"{path}: not a resumable training checkpoint (no optimizer state); "
                "resume from the run folder's last.pt"
            )
        if payload.get("config") != self.model.config.to_dict():
            raise InputError(f"{path}: the checkpoint's model config differs from the model being trained")
        load_state_dict_checked(self.model, payload["state_dict"], strict=True)
        self.optimizer.load_state_dict(train["optimizer"])
        self.step = int(train["step"])
        self.history = list(train["history"])
        self.validation = list(train["validation"])
        self.best = None if train.get("best") is None else tuple(train["best"])
        # history.jsonl is append-only: rows an interrupted run logged after this checkpoint stay in it,
        # and this marker says where the resumed run takes over (the checkpoint's history is authoritative)
        self._append_log({"kind": "resume", "step": self.step, "from": str(path)})


def model_config_of(path: str | Path) -> DINORegConfig:
    """The model config stored in a checkpoint (to rebuild the model before resuming)."""
    payload = read_checkpoint(path)
    if not payload.get("config"):
        raise InputError(f"{path}: checkpoint carries no model config")
    return DINORegConfig.from_dict(payload["config"])


def smoothed(values: list[float], window: int = 50) -> np.ndarray:
    """Trailing moving average (for the loss plot)."""
    v = np.asarray(values, np.float64)
    if v.size == 0:
        return v
    c = np.cumsum(np.insert(v, 0, 0.0))
    n = np.minimum(np.arange(1, v.size + 1), window)
    return (c[1:] - c[np.arange(1, v.size + 1) - n]) / n


def plot_history(history: list[dict[str, Any]], validation: list[dict[str, Any]], path: str | Path) -> Path:
    """Loss curves (raw + moving average) and validation PIR / IR / RR against the step, as a PNG."""
    from dinoreg_edge.core.plotting import headless_pyplot

    try:
        plt = headless_pyplot()
    except ImportError:
        raise InputError("the training plot needs matplotlib (pip install matplotlib)") from None
    rows = [r for r in history if "loss" in r]
    fig, axes = plt.subplots(1, 2, figsize=(12, 4.5))
    ax = axes[0]
    steps = [r["step"] for r in rows]
    for key, colour in (("loss", "black"), ("coarse_loss", "tab:blue"), ("fine_loss", "tab:orange")):
        vals = [r[key] for r in rows]
        ax.plot(steps, vals, color=colour, alpha=0.15, linewidth=0.6)
        ax.plot(steps, smoothed(vals), color=colour, label=f"{key} (moving avg 50)")
    ax.set_xlabel("step")
    ax.set_ylabel("loss")
    ax.set_title("training loss")
    ax.legend()
    ax.grid(alpha=0.3)
    ax = axes[1]
    if validation:
        vs = [v["step"] for v in validation]
        for key in ("PIR", "IR", "RR"):
            ax.plot(vs, [100 * (v.get(key) or 0.0) for v in validation], marker="o", label=key)
    ax.set_xlabel("step")
    ax.set_ylabel("%")
    ax.set_ylim(0, 100)
    ax.set_title("validation")
    ax.legend()
    ax.grid(alpha=0.3)
    fig.tight_layout()
    path = Path(path)
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def evaluate_pairs(model: DINOReg, pairs: list[TrainingPair]) -> dict[str, Any]:
    """PIR / IR / FMR / RR (and RRE / RTE medians) of ``model`` on prepared pairs, per bin and overall."""
    from dinoreg_edge.core import metrics as M
    from dinoreg_edge.data.pairs import DEFAULT_BINS, assign_bin
    from dinoreg_edge.model.outcome import model_outcome

    rows = []
    for p in pairs:
        t0 = time.perf_counter()
        o = model_outcome(model(p.ref, p.src), p.ref, p.src, p.T)
        ms = (time.perf_counter() - t0) * 1e3
        bin_name = None if p.overlap is None else assign_bin(p.overlap, DEFAULT_BINS)
        rows.append(
            M.pair_metrics(
                o["T"],
                p.T,
                p.src.geometry.pyramid.points[0],
                o["corr"],
                o["PIR"],
                ms,
                p.name,
                overlap=p.overlap,
                bin=bin_name,
                status=o["status"],
                reason=o["reason"],
            )
        )
    summary = M.summarize(rows, by_scene=False)["pair_mean"]
    out: dict[str, Any] = {
        k: summary[k] for k in ("PIR", "IR", "FMR", "RR", "RRE_median_registered", "RTE_median_registered", "n")
    }
    for b in DEFAULT_BINS:
        sub = [r for r in rows if r.bin == b]
        if sub:
            s = M.summarize(sub, by_scene=False)["pair_mean"]
            out[b] = {k: s[k] for k in ("PIR", "IR", "RR", "n")}
    return out
