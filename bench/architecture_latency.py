"""What a cheaper architecture would cost: pairwise latency of random-weight variants of a preset.

    dinoreg-edge bench architecture-latency [--preset tiny] [--variant base --variant angle_k=1
        --variant sinkhorn=20 --variant voxel=0.04 --variant kernel=8 ...] [--num-pairs 3] [--repeats 2]
        [--threads 2] [--json-out OUT.json] [--checkpoint CKPT.pt] [--keep DIR]

Before retraining for speed, measure which change buys what. Each variant is the preset with
overrides, exported with random weights (``export``'s own path, parity-checked) to a temporary
bundle and profiled pairwise (:func:`bench.profile.run_profile`, real redkitchen pairs, pinned
threads). Latency of the subgraphs depends on the shapes, not the weights; the later numpy stages
(correspondences, LGR, ICP) depend on what a random model matches, so only the per-frame stages and
the network stages are comparable across variants. Overrides (several per variant, comma separated):

* ``angle_k=K``: angle neighbours of the geometric structure embedding (tables looked up N x N x K);
* ``sinkhorn=N``: Sinkhorn iterations of the fine matching;
* ``voxel=V``: input voxel, metres (radii and kernel sigma scale with it: fewer points and superpoints);
* ``kernel=K``: kernel points per KPConv.

The overrides change no weight's shape, so ``--checkpoint`` loads a trained model's weights into
each variant instead (strictly) and ``--keep DIR`` keeps the bundles (``DIR/<variant>``): ``bench``
on them then measures what the change costs in accuracy before any fine-tuning.

Prints the JSON and a table of p50 ms per stage (random or the checkpoint's weights: ``checkpoint``);
``sum`` is the listed stages less the time the pair's two frames ran side by side (``overlap_p50_ms``).
"""

from __future__ import annotations

import tempfile
from pathlib import Path
from typing import Any

from dinoreg_edge.bench.common import emit, moved_to_cli

STAGES = ("preprocess+geometry", "visual", "geometric", "fusion+transformer", "fine_matching")


def variant_config(base: Any, spec: str):
    """``base`` (a preset name or a ``DINORegConfig``) with the overrides of ``spec`` ('base' or
    'key=value,key=value', :mod:`model.overrides`)."""
    from dinoreg_edge.model.config import build_preset
    from dinoreg_edge.model.overrides import apply_overrides

    return apply_overrides(build_preset(base) if isinstance(base, str) else base, spec)


def _base_config(preset: str, checkpoint: Path | None):
    """The config the variants override: the preset's, or the checkpoint's own."""
    from dinoreg_edge.model.config import build_preset
    from dinoreg_edge.model.trainer import model_config_of

    return build_preset(preset) if checkpoint is None else model_config_of(checkpoint)


def measure(
    preset: str,
    variants: list[str],
    num_pairs: int,
    repeats: int,
    threads: int,
    checkpoint: Path | None = None,
    keep: Path | None = None,
) -> dict[str, Any]:
    from dinoreg_edge.bench.profile import run_profile
    from dinoreg_edge.export.command import run_export

    rows = []
    with tempfile.TemporaryDirectory(prefix="dinoreg-arch-") as tmp:
        for spec in variants:
            bundle = (Path(keep) if keep is not None else Path(tmp)) / spec.replace(",", "_").replace("=", "")
            # export's own path: random weights (seed 0) or the checkpoint's, the override recorded
            run_export(
                checkpoint,
                bundle,
                preset if checkpoint is None else None,
                None,
                checkpoint is None,
                0,
                None,
                1,
                overrides=[spec],
            )
            report = run_profile(bundle, threads=threads, repeats=repeats, num_pairs=num_pairs, warmup=1)
            stages = {s: report["stages"][s]["p50"] for s in STAGES if s in report["stages"]}
            # the two frames are prepared side by side: their overlap is taken off the stages' sum
            overlap = report.get("overlap_ms", {}).get("p50", 0.0)
            rows.append(
                {
                    "variant": spec,
                    "stages_p50_ms": stages,
                    "overlap_p50_ms": overlap,
                    "network_and_frames_ms": round(sum(stages.values()) - overlap, 1),
                    "end_to_end_p50_ms": report["end_to_end_ms"]["p50"],
                }
            )
    return {
        "preset": preset,
        "checkpoint": None if checkpoint is None else str(checkpoint),
        "threads": threads,
        "pairs": num_pairs,
        "repeats": repeats,
        "rows": rows,
    }


def architecture_latency(
    preset: str = "tiny",
    variants: list[str] | None = None,
    num_pairs: int = 3,
    repeats: int = 2,
    threads: int = 2,
    json_out: Path | None = None,
    checkpoint: Path | None = None,
    keep: Path | None = None,
) -> dict[str, Any]:
    """Check every variant (and, with ``checkpoint``, that its weights load) before any export, then
    measure them all; print the JSON and the table of p50 ms per stage."""
    from dinoreg_edge.model.overrides import check_loadable

    variants = variants or ["base"]
    base = _base_config(preset, checkpoint)
    for spec in variants:
        variant_config(base, spec)  # bad overrides fail before any export
        if checkpoint is not None:
            check_loadable(spec, checkpoint)
    report = measure(preset, variants, num_pairs, repeats, threads, checkpoint, keep)
    rows = [
        (
            r["variant"],
            *[f"{r['stages_p50_ms'].get(s, 0):.0f}" for s in STAGES],
            f"{r['network_and_frames_ms']:.0f}",
            f"{r['end_to_end_p50_ms']:.0f}",
        )
        for r in report["rows"]
    ]
    emit(report, rows, ("variant", *STAGES, "sum", "end to end"), json_out)
    return report


if __name__ == "__main__":
    moved_to_cli("architecture-latency")
