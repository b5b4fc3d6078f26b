"""``dinoreg-edge train``: train a preset on scan pairs and/or synthetic scenes, resumably."""

from __future__ import annotations

import json
import logging
import time
from pathlib import Path
from typing import Annotated, Any

import typer

from dinoreg_edge.cli.options import PairsRoot, Threads
from dinoreg_edge.errors import InputError


def _validation_subset(pairs: list, count: int) -> list:
    """``count`` binned pairs spread evenly over the file, half 3DMatch and half 3DLoMatch when possible."""
    from dinoreg_edge.data.pairs import DEFAULT_BINS

    binned = {
        b: [p for p in pairs if p.overlap is not None and lo <= p.overlap < hi] for b, (lo, hi) in DEFAULT_BINS.items()
    }
    out = []
    for i, (_b, group) in enumerate(binned.items()):
        want = count // 2 + (count % 2 if i == 0 else 0)
        if group:
            idx = sorted({int(round(k)) for k in [j * (len(group) - 1) / max(1, want - 1) for j in range(want)]})
            out.extend(group[k] for k in idx)
    return out


def command(
    out: Annotated[Path, typer.Option("--out", help="Run folder (last.pt, best.pt, history.jsonl, loss.png).")],
    pairs: Annotated[
        list[Path] | None,
        typer.Option(
            "--pairs",
            help="Training pairs file (dinoreg-edge pairs), or a scene folder / folder of scenes (3DMatch "
            "scan, recorder folder, TUM sequence) built with the training construction; repeatable.",
        ),
    ] = None,
    root: PairsRoot = None,
    synthetic: Annotated[int, typer.Option("--synthetic", help="Number of rendered synthetic training pairs.")] = 0,
    val_pairs: Annotated[
        list[Path] | None, typer.Option("--val-pairs", help="Validation pairs file; repeatable.")
    ] = None,
    val_count: Annotated[
        int, typer.Option("--val-count", help="Validation pairs used per --val-pairs file (spread over both bins).")
    ] = 16,
    preset: Annotated[str, typer.Option("--preset", help="Model preset to train.")] = "tiny",
    steps: Annotated[int, typer.Option("--steps", help="Total training steps (one pair per step).")] = 3000,
    lr: Annotated[float, typer.Option("--lr", help="Initial Adam learning rate.")] = 3e-4,
    lr_decay: Annotated[float, typer.Option("--lr-decay", help="Learning-rate factor per --decay-steps.")] = 0.95,
    decay_steps: Annotated[int, typer.Option("--decay-steps")] = 200,
    synthetic_fraction: Annotated[
        float, typer.Option("--synthetic-fraction", help="Share of steps on synthetic pairs.")
    ] = 0.3,
    validate_every: Annotated[int, typer.Option("--validate-every")] = 250,
    checkpoint_every: Annotated[int, typer.Option("--checkpoint-every")] = 50,
    rotation: Annotated[float, typer.Option("--rotation", help="Max random src rotation (degrees).")] = 20.0,
    point_noise: Annotated[float, typer.Option("--point-noise", help="Point jitter sigma (metres).")] = 0.005,
    colour: Annotated[float, typer.Option("--colour", help="Colour jitter strength.")] = 0.2,
    views: Annotated[
        int,
        typer.Option(
            "--views",
            help="Prepared views per real frame: 1 as recorded + sensor-augmented "
            "ones (crop / intrinsics, depth noise and holes, exposure).",
        ),
    ] = 1,
    balance_files: Annotated[
        bool,
        typer.Option(
            "--balance-files/--no-balance-files", help="Draw a --pairs file uniformly, then one of its pairs."
        ),
    ] = False,
    vit_weights: Annotated[
        Path | None, typer.Option("--vit-weights", help="Pretrained DINOv2 weights (frozen when given).")
    ] = None,
    resume: Annotated[bool, typer.Option("--resume", help="Continue from OUT/last.pt.")] = False,
    init: Annotated[
        Path | None,
        typer.Option(
            "--init",
            help="Fine-tune: start from this checkpoint's model (config and weights) with a new optimizer "
            "and learning-rate schedule.",
        ),
    ] = None,
    override: Annotated[
        list[str] | None,
        typer.Option(
            "--override",
            help="Architecture override key=value of the preset's or --init checkpoint's config (angle_k, "
            "sinkhorn, voxel; kernel without --init), repeatable; e.g. --override voxel=0.05. A "
            "resumed run keeps the config it was started with.",
        ),
    ] = None,
    seed: Annotated[int, typer.Option("--seed")] = 0,
    threads: Threads = 2,
    device: Annotated[str, typer.Option("--device", help="auto (CUDA when present), cpu or cuda.")] = "auto",
) -> None:
    """Train DINOReg (the paper's losses, Adam with exponential decay), validating PIR / IR / RR."""
    import torch

    from dinoreg_edge.model.sensor_augment import SensorAugmentation
    from dinoreg_edge.model.trainer import Augmentation, TrainConfig, Trainer, check_count, plot_history

    if not pairs and synthetic <= 0:
        raise InputError("nothing to train on: give --pairs and/or --synthetic N")
    check_count("--synthetic", synthetic, 0)
    check_count("--val-count", val_count, 1)
    check_count("--views", views, 1)
    # checked before the run folder is made or anything is computed
    train_config = TrainConfig(
        steps=steps,
        lr=lr,
        lr_decay=lr_decay,
        decay_steps=decay_steps,
        synthetic_fraction=synthetic_fraction,
        validate_every=validate_every if val_pairs else 0,
        checkpoint_every=checkpoint_every,
        seed=seed,
        augmentation=Augmentation(rotation, point_noise, colour),
        freeze_vit=vit_weights is not None,
        balance_files=balance_files,
        sensor=SensorAugmentation(views=views),
    )
    torch.set_num_threads(int(threads))
    last = _check_run_folder(out, resume, init)
    logging.basicConfig(
        filename=out / "train.log", level=logging.INFO, format="%(asctime)s %(levelname)s %(name)s: %(message)s"
    )
    if device == "auto":
        device = "cuda" if torch.cuda.is_available() else "cpu"
    if resume and override:
        raise InputError("--override changes a new run's model; a resumed run keeps the config it was started with")
    model = _build_model(preset, seed, last if resume else None, init, vit_weights, override or []).to(device)
    if resume:
        from dinoreg_edge.model.checkpoint import read_checkpoint

        saved = read_checkpoint(last)["extra"]["train"]["train_config"]
        train_config = TrainConfig.from_dict({**saved, "steps": steps})

    from rich.progress import (
        BarColumn,
        MofNCompleteColumn,
        Progress,
        TextColumn,
        TimeElapsedColumn,
        TimeRemainingColumn,
    )

    columns = (
        TextColumn("{task.description}"),
        BarColumn(),
        MofNCompleteColumn(),
        TimeElapsedColumn(),
        TimeRemainingColumn(),
        TextColumn("{task.fields[info]}"),
    )
    with Progress(*columns) as bar:
        files = _pairs_files(pairs or [], out)
        data = _training_data(model.config, files, root, synthetic, seed, train_config.sensor, bar)
        validate = None if not val_pairs else _validation(model.config, val_pairs, root, val_count, bar)
        trainer = Trainer(model, data.pairs, train_config, out, validate)
        if resume:
            trainer.load(last)
        t0 = time.perf_counter()
        trainer.run(progress=_progress_printer(trainer, bar))
    plot = plot_history(trainer.history, trainer.validation, out / "loss.png")
    typer.echo(
        f"trained to step {trainer.step} in {time.perf_counter() - t0:.0f} s; "
        f"checkpoints {last} and {out / 'best.pt'}; curves {plot}"
    )


def _check_run_folder(out: Path, resume: bool, init: Path | None) -> Path:
    """The run's ``last.pt``; refuses to overwrite a run, or to resume one that is not there."""
    out.mkdir(parents=True, exist_ok=True)
    last = out / "last.pt"
    if resume and not last.is_file():
        raise InputError(f"--resume: {last} does not exist")
    if resume and init is not None:
        raise InputError("--resume continues OUT/last.pt and --init starts a new run from a checkpoint: give one")
    if not resume and last.is_file():
        raise InputError(f"{out} already holds a run (last.pt): pass --resume to continue it or choose another --out")
    return last


def _build_model(
    preset: str,
    seed: int,
    resume_from: Path | None,
    init: Path | None,
    vit_weights: Path | None,
    overrides: list[str] | None = None,
):
    """The model to train: a preset, the config of a run being resumed, or a checkpoint to fine-tune,
    with the architecture ``overrides`` (``model.overrides``) applied to a new run's config."""
    from dinoreg_edge.model.checkpoint import load_state_dict_checked, read_checkpoint
    from dinoreg_edge.model.config import PRESET_NAMES, build_preset
    from dinoreg_edge.model.dinoreg import build_model
    from dinoreg_edge.model.overrides import apply_overrides, check_loadable
    from dinoreg_edge.model.trainer import model_config_of
    from dinoreg_edge.model.vit import load_dinov2_weights

    if preset not in PRESET_NAMES:
        raise InputError(f"unknown preset {preset!r}; expected one of {list(PRESET_NAMES)}")
    overrides = list(overrides or [])
    if init is not None:
        check_loadable(overrides, init)
    source = resume_from or init
    config = model_config_of(source) if source is not None else build_preset(preset)
    model = build_model(apply_overrides(config, overrides), seed=seed)
    if overrides:
        logging.info("architecture overrides: %s", ", ".join(overrides))
    if init is not None:
        load_state_dict_checked(model, read_checkpoint(init)["state_dict"], strict=True)
        logging.info("fine-tuning from %s", init)
    if vit_weights is not None:
        if model.vit is None:
            raise InputError(f"preset {preset!r} has no visual branch to load --vit-weights into")
        load_dinov2_weights(model.vit, read_checkpoint(vit_weights)["state_dict"])
    return model


def _pairs_files(sources: list[Path], out: Path) -> list[Path]:
    """Pairs files for ``--pairs``: files as given, folders built into ``OUT/pairs-<name>.json``."""
    from dinoreg_edge.data.pair_builder import TRAIN_CONSTRUCTION, build_pairs
    from dinoreg_edge.data.pairs import write_pairs

    files = []
    for source in sources:
        if source.is_dir():
            target = out / f"pairs-{source.resolve().name}.json"
            if not target.is_file():  # a resumed run reuses the file it was built with
                write_pairs(build_pairs(source, **TRAIN_CONSTRUCTION), target)
            logging.info("--pairs %s: scene folder built into %s (%s)", source, target, TRAIN_CONSTRUCTION)
            files.append(target)
        else:
            files.append(source)
    return files


def _training_data(config: Any, pairs: list[Path], root: Path | None, synthetic: int, seed: int, sensor: Any, bar: Any):
    """Scan pairs of the pairs files and rendered synthetic pairs, each frame prepared once per view."""
    from dinoreg_edge.model.train_data import TrainingSet, scan_training_pairs, synthetic_training_pairs

    data = TrainingSet()
    if pairs:
        task = bar.add_task("preparing scan frames", total=None, info="")
        scan = scan_training_pairs(
            pairs, config, root, progress=lambda d, n: bar.update(task, completed=d, total=n), sensor=sensor, seed=seed
        )
        data.pairs += scan.pairs
        data.skipped += scan.skipped
    if synthetic > 0:
        task = bar.add_task("rendering synthetic pairs", total=synthetic, info="")
        syn = synthetic_training_pairs(synthetic, config, seed, progress=lambda d, n: bar.update(task, completed=d))
        data.pairs += syn.pairs
        data.skipped += syn.skipped
    logging.info("training data: %s; skipped: %s", json.dumps(data.counts()), data.skipped)
    return data


def _validation(config: Any, val_pairs: list[Path], root: Path | None, val_count: int, bar: Any):
    """``validate(model) -> metrics`` on ``val_count`` pairs of each validation file spread over both bins."""
    from dinoreg_edge.data.pairs import load_pairs
    from dinoreg_edge.model.train_data import scan_training_pairs
    from dinoreg_edge.model.trainer import evaluate_pairs

    chosen = [p for f in val_pairs for p in _validation_subset(load_pairs(f, root).pairs, val_count)]
    task = bar.add_task("preparing validation frames", total=None, info="")
    val = scan_training_pairs(
        val_pairs,
        config,
        root,
        min_overlap=0.1,
        max_overlap=0.7,
        progress=lambda d, n: bar.update(task, completed=d, total=n),
    )
    names = {p.name for p in chosen}
    val_set = [p for p in val.pairs if p.name in names]
    return lambda m: evaluate_pairs(m, val_set)


def _progress_printer(trainer: Any, bar: Any):
    """The trainer's per-step callback: a smoothed loss and each validation on the progress bar."""
    task = bar.add_task("training", total=trainer.config.steps, completed=trainer.step, info="")
    state = {"loss": None}

    def show(row: dict[str, Any]) -> None:
        if "loss" in row:
            state["loss"] = row["loss"] if state["loss"] is None else 0.98 * state["loss"] + 0.02 * row["loss"]
        info = f"loss {state['loss']:.3f}" if state["loss"] is not None else ""
        v = row.get("validation")
        if v:
            info += f" | val PIR {100 * (v['PIR'] or 0):.1f} IR {100 * (v['IR'] or 0):.1f} RR {100 * v['RR']:.1f}"
            bar.console.print(f"step {row['step'] + 1}: validation {json.dumps(v)}")
        bar.update(task, completed=trainer.step, info=info)

    return show
