"""``dinoreg-edge adapt``: fine-tune a bundle on your own recording, without ground truth."""

from __future__ import annotations

import contextlib
import json
import logging
from pathlib import Path
from typing import Annotated, Any

import typer

from dinoreg_edge.cli.errors import EXIT_FAILED
from dinoreg_edge.cli.options import PairsRoot, Threads
from dinoreg_edge.data.locations import MODELS_DIR

UNITS = {"tracking": "frames", "fine-tuning": "steps"}


def command(
    recording: Annotated[
        Path, typer.Argument(help="A recorder folder, or any folder `pairs` reads (3DMatch / 7-Scenes, TUM).")
    ],
    out: Annotated[Path, typer.Option("--out", help="Output folder (the adapted bundle is OUT/bundle).")],
    bundle: Annotated[Path, typer.Option("--bundle", help="The base bundle.")] = MODELS_DIR / "default-int8",
    frames: Annotated[
        str | None, typer.Option("--frames", help="Use frames A <= index < B of the recording (A:B).")
    ] = None,
    use_poses: Annotated[
        bool, typer.Option("--use-poses", help="Train on the recording's own poses instead of estimating them.")
    ] = False,
    holdout: Annotated[
        float, typer.Option("--holdout", help="Share of the frames, the last ones, held back for the self-check.")
    ] = 0.2,
    check_pairs: Annotated[
        int,
        typer.Option("--check-pairs", min=1, help="Self-check pairs per overlap bin, spread over the held-back tail."),
    ] = 20,  # SitePairSettings.check_per_bin (tests/test_adapt.py checks they agree)
    steps: Annotated[int, typer.Option("--steps", help="Fine-tuning steps (one pair each).")] = 1000,
    minutes: Annotated[
        float, typer.Option("--minutes", help="Fine-tuning time budget; it stops at --steps or here (0: none).")
    ] = 40.0,
    lr: Annotated[
        float, typer.Option("--lr", help="Fine-tuning learning rate (Adam; decays x0.95 every 200 steps).")
    ] = 1e-4,
    replay: Annotated[
        list[Path] | None,
        typer.Option("--replay", help="Pairs file of the base model's training data to replay; repeatable."),
    ] = None,
    replay_pairs: Annotated[int, typer.Option("--replay-pairs", help="Replay pairs drawn from --replay.")] = 60,
    root: PairsRoot = None,
    synthetic: Annotated[
        int, typer.Option("--synthetic", help="Rendered synthetic pairs mixed in (20 % of steps).")
    ] = 40,
    views: Annotated[
        int, typer.Option("--views", help="Prepared views per real frame (1 as recorded + sensor-augmented ones).")
    ] = 3,
    checkpoint: Annotated[
        Path | None, typer.Option("--checkpoint", help="The base bundle's checkpoint (default: its provenance's).")
    ] = None,
    resume: Annotated[bool, typer.Option("--resume", help="Continue an adaptation in OUT.")] = False,
    device: Annotated[
        str, typer.Option("--device", help="Fine-tune on cpu or cuda (auto: CUDA when present).")
    ] = "auto",
    threads: Threads = 2,
) -> None:
    """Adapt a bundle to your site: poses of the recording without ground truth (tracking, loop
    closures, a pose graph), binned pairs from them, fine-tuning with a replay of the base's training
    data, export + quantization + acceptance recalibrated on the site, and a self-check on the
    recording's held-back tail. Exit 1 when the adapted bundle is not better than the base on that
    tail (it is kept in OUT/bundle, marked 'not better')."""
    import torch

    from dinoreg_edge.adapt.fine_tune import FineTuneSettings
    from dinoreg_edge.adapt.pipeline import AdaptSettings, SiteAdapter
    from dinoreg_edge.adapt.site_pairs import SitePairSettings
    from dinoreg_edge.cli.progress import progress
    from dinoreg_edge.core.threads import pin_threads
    from dinoreg_edge.data.pair_builder import parse_frame_range

    pin_threads(threads)
    torch.set_num_threads(threads)
    if device == "auto":
        device = "cuda" if torch.cuda.is_available() else "cpu"
    settings = AdaptSettings(
        frames=parse_frame_range(frames),
        use_poses=use_poses,
        checkpoint=checkpoint,
        replay=tuple(replay or ()),
        replay_root=root,
        threads=threads,
        resume=resume,
        pairs=SitePairSettings(holdout=holdout, check_per_bin=check_pairs),
        training=FineTuneSettings(
            steps=steps,
            minutes=minutes or None,
            lr=lr,
            replay_pairs=replay_pairs,
            synthetic=synthetic,
            views=views,
            device=device,
        ),
    )
    with contextlib.ExitStack() as stack:
        bars: dict[str, Any] = {}

        def report(label: str, done: int, total: int) -> None:
            if label not in bars:  # one bar (or log line) per stage: tracking, fine-tuning, the self-check
                bars[label] = stack.enter_context(progress(label, UNITS.get(label, "pairs"), start=done))
            bars[label](done, total)

        adapter = SiteAdapter(recording, bundle, out, settings, say=typer.echo, progress=report)
        # the libraries' own log lines (the quantizer's, the trainer's) go to OUT/adapt.log, not the terminal
        logging.basicConfig(
            filename=out / "adapt.log", level=logging.INFO, format="%(asctime)s %(levelname)s %(name)s: %(message)s"
        )
        state = adapter.run()
    check = state["self_check"]
    rows = [
        (
            name,
            b,
            str(check[name][b]["pairs"]),
            f"{check[name][b]['RR']:.1f}",
            f"{check[name][b]['fine_RR']:.1f}",
            str(check[name][b]["ok_wrong"]),
            "-" if check[name][b].get("IR") is None else f"{check[name][b]['IR']:.1f}",
        )
        for b in check["base"]
        for name in ("base", "adapted")
    ]
    typer.echo(f"self-check: {check.get('judged_against', 'the held-back tail')}")
    typer.echo(f"{'bundle':8} {'bin':10} {'pairs':>5} {'RR %':>6} {'fine %':>6} {'ok wrong':>8} {'IR %':>6}")
    for name, b, n, rr, fine, wrong, ir in rows:
        typer.echo(f"{name:8} {b:10} {n:>5} {rr:>6} {fine:>6} {wrong:>8} {ir:>6}")
    typer.echo(json.dumps({"bundle": state["bundle"]["path"], "better": check["better"]}))
    if not check["better"]:
        typer.echo(
            f"the adapted bundle is not better than {bundle} on the held-back tail; it is kept in "
            f"{state['bundle']['path']} for inspection, marked 'not better'",
            err=True,
        )
        raise typer.Exit(code=EXIT_FAILED)
    typer.echo(f"adapted bundle: {state['bundle']['path']} (deploy it with --bundle or deploy.yaml's bundle:)")
