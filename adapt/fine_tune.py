"""Fine-tune a bundle's checkpoint on a site's pairs with a replay of what it was trained on (step 2b).

Each step draws one pair: with ``synthetic_fraction`` a rendered synthetic pair (the recipe's share;
every box can render them), otherwise a pairs file uniformly - the site's pairs or the replay - and
one of its pairs (the trainer's ``balance_files``). The replay is a fixed sample of the pairs files
the base model trained on (``--replay``; a user who has none still gets the synthetic scenes), so
the model keeps what it knew while it learns the site. Augmentation is the recipe's
(``scripts/train_recipe.sh``): three prepared views per real frame (crop / intrinsics, depth noise
and holes, exposure), rotations up to 60 deg, 5 mm point jitter, colour jitter 0.3.

Budgets: ``steps`` and ``minutes`` (whichever ends first); the run folder's ``last.pt`` is saved
every ``checkpoint_every`` steps, and ``resume`` continues it (the trainer's steps depend on the
step number only, so a resumed run does what an uninterrupted one would).
"""

from __future__ import annotations

import logging
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from dinoreg_edge.errors import InputError

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class FineTuneSettings:
    """The fine-tuning's budget and recipe (see the module docstring)."""

    steps: int = 1000
    minutes: float | None = 40.0
    lr: float = 1e-4
    lr_decay: float = 0.95
    decay_steps: int = 200
    replay_pairs: int = 60
    synthetic: int = 40
    synthetic_fraction: float = 0.2
    views: int = 3
    checkpoint_every: int = 25
    seed: int = 0
    device: str = "cpu"

    def __post_init__(self) -> None:
        if self.steps < 1:
            raise InputError(f"--steps: expected at least 1, got {self.steps}")
        if self.minutes is not None and self.minutes <= 0:
            raise InputError(f"--minutes: expected a positive budget, got {self.minutes}")
        if not self.lr > 0:
            raise InputError(f"--lr: expected a positive learning rate, got {self.lr}")
        if self.replay_pairs < 0 or self.synthetic < 0:
            raise InputError("--replay-pairs and --synthetic must be >= 0")
        if self.views < 1:  # checked here, before the poses and pairs, not when the training starts
            raise InputError(f"--views: expected at least 1 (the frame as recorded), got {self.views}")


def replay_sample(files: Sequence[Path], count: int, seed: int, out: Path, root: Path | None = None) -> Path | None:
    """``count`` binned pairs drawn evenly from the replay pairs ``files``, written to ``out``
    (absolute image paths checked by :func:`data.pairs.load_pairs`); None when there is nothing to replay."""
    from dinoreg_edge.data.pairs import load_pairs, write_pairs

    if not files or count == 0:
        return None
    rng = np.random.default_rng([seed, 31])
    per_file = max(1, count // len(files))
    chosen: list[dict[str, Any]] = []
    for path in files:
        doc = load_pairs(path, root)
        binned = [p for p in doc.pairs if p.bin is not None]
        if not binned:
            raise InputError(f"--replay {path}: no pair with an overlap bin to replay")
        for k in sorted(rng.choice(len(binned), min(per_file, len(binned)), replace=False)):
            chosen.append(_entry(binned[int(k)]))
    write_pairs({"K": chosen[0]["K"], "pairs": chosen, "params": {"replay_of": [str(f) for f in files]}}, out)
    return out


def _entry(p: Any) -> dict[str, Any]:
    """A loaded pair (:class:`data.pairs.PairSpec`) as a pairs-file entry with its own K and depth units."""
    return {
        "ref": {"color": str(p.ref_color), "depth": str(p.ref_depth)},
        "src": {"color": str(p.src_color), "depth": str(p.src_depth)},
        "T": np.asarray(p.T).tolist(),
        "overlap": p.overlap,
        "bin": p.bin,
        "scene": p.scene,
        "ref_index": p.ref_index,
        "src_index": p.src_index,
        "K": np.asarray(p.K).tolist(),
        "depth_scale": p.depth_scale,
    }


def _train_config(settings: FineTuneSettings) -> Any:
    from dinoreg_edge.model.augment import Augmentation
    from dinoreg_edge.model.sensor_augment import SensorAugmentation
    from dinoreg_edge.model.trainer import TrainConfig

    return TrainConfig(
        steps=settings.steps,
        lr=settings.lr,
        lr_decay=settings.lr_decay,
        decay_steps=settings.decay_steps,
        synthetic_fraction=settings.synthetic_fraction,
        validate_every=0,
        checkpoint_every=settings.checkpoint_every,
        seed=settings.seed,
        augmentation=Augmentation(60.0, 0.005, 0.3),
        balance_files=True,
        sensor=SensorAugmentation(views=settings.views),
    )


def _model(checkpoint: Path, seed: int) -> Any:
    """The base checkpoint's model (config and weights), float32, to train."""
    from dinoreg_edge.model.checkpoint import load_state_dict_checked, read_checkpoint
    from dinoreg_edge.model.dinoreg import build_model
    from dinoreg_edge.model.trainer import model_config_of

    model = build_model(model_config_of(checkpoint), seed=seed)
    load_state_dict_checked(model, read_checkpoint(checkpoint)["state_dict"], strict=True)
    return model


def fine_tune(
    checkpoint: Path,
    site_pairs: Path,
    replay: Path | None,
    run_dir: Path,
    settings: FineTuneSettings,
    progress: Callable[[int, int], None] | None = None,
    say: Callable[[str], None] = print,
) -> dict[str, Any]:
    """Step 2b: train from ``checkpoint`` in ``run_dir`` (resuming its ``last.pt`` when there is one);
    returns what was done (steps, seconds, why it stopped, the data counts)."""
    from dinoreg_edge.model.train_data import scan_training_pairs, synthetic_training_pairs
    from dinoreg_edge.model.trainer import Trainer

    config = _train_config(settings)
    model = _model(checkpoint, settings.seed).to(settings.device)
    files = [site_pairs] + ([replay] if replay is not None else [])
    say(f"preparing the training frames ({settings.views} views each) of {', '.join(f.name for f in files)}")
    data = scan_training_pairs(files, model.config, sensor=config.sensor, seed=settings.seed)
    if settings.synthetic:
        say(f"rendering {settings.synthetic} synthetic pairs")
        synthetic = synthetic_training_pairs(settings.synthetic, model.config, settings.seed)
        data.pairs += synthetic.pairs
        data.skipped += synthetic.skipped
    trainer = Trainer(model, data.pairs, config, run_dir)
    last = run_dir / "last.pt"
    if last.is_file():
        trainer.load(last)
        say(f"resuming the fine-tuning at step {trainer.step} of {settings.steps}")
    if progress is not None:
        progress(trainer.step, settings.steps)
    deadline = None if settings.minutes is None else time.monotonic() + 60.0 * settings.minutes
    t0, first = time.monotonic(), trainer.step
    stopped = "steps"
    while trainer.step < settings.steps:
        if deadline is not None and time.monotonic() >= deadline:
            stopped = "minutes"
            break
        trainer.run(steps=min(settings.steps, trainer.step + settings.checkpoint_every))
        if progress is not None:
            progress(trainer.step, settings.steps)
    trainer.save(last)
    return {
        "steps": trainer.step,
        "steps_this_run": trainer.step - first,
        "seconds_this_run": round(time.monotonic() - t0, 1),
        "stopped_by": stopped,
        "data": data.counts(),
        "skipped": data.skipped[:20],
    }
