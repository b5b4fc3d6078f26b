"""Training pairs: real RGB-D pairs from a pairs file and rendered synthetic pairs, prepared once.

Each frame is read, preprocessed and turned into a :class:`~dinoreg_edge.model.inputs.ModelFrame`
(KPConv pyramid, superpoint mapping, patches) a single time; pairs share their frames. Training
steps then only augment (:mod:`model.augment`) and run the network. A frame that cannot be prepared
(unreadable file, too few superpoints) is counted, named in the log and skipped with its pairs.
"""

from __future__ import annotations

import logging
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field, replace
from pathlib import Path

import numpy as np

from dinoreg_edge.errors import GeometryError, InputError
from dinoreg_edge.model.config import DINORegConfig
from dinoreg_edge.model.inputs import ModelFrame, frame_from_rgbd
from dinoreg_edge.model.sensor_augment import SensorAugmentation, augment_rgbd

log = logging.getLogger(__name__)
ProgressFn = Callable[[int, int], None]

# Synthetic training scenes use seeds from here on, far from the demo's (0, 1, 2, ...), so the demo
# never shows a scene the model was trained on.
SYNTHETIC_TRAIN_SEED_BASE = 100_000


@dataclass
class TrainingPair:
    """One pair ready for training: prepared frames and T (4, 4) float64 src -> ref, metres.

    ``group``: the stem of the pairs file the pair came from. ``ref_views`` / ``src_views``: every prepared view of each frame (:mod:`model.sensor_augment`),
    the first being ``ref`` / ``src`` as recorded; empty means that one only.
    """

    ref: ModelFrame
    src: ModelFrame
    T: np.ndarray
    name: str
    source: str  # 'scan' | 'synthetic'
    overlap: float | None = None
    scene: str = "synthetic"
    group: str = "synthetic"  # the pairs file it came from (the trainer can draw files equally often)
    ref_views: list[ModelFrame] = field(default_factory=list)
    src_views: list[ModelFrame] = field(default_factory=list)


@dataclass
class TrainingSet:
    """Pairs of every source plus what was skipped while preparing them."""

    pairs: list[TrainingPair] = field(default_factory=list)
    skipped: list[str] = field(default_factory=list)  # "name: reason"

    def by_source(self, source: str) -> list[TrainingPair]:
        return [p for p in self.pairs if p.source == source]

    def counts(self) -> dict[str, int]:
        out: dict[str, int] = {}
        for p in self.pairs:
            out[p.source] = out.get(p.source, 0) + 1
        out["skipped"] = len(self.skipped)
        return out


# The pyramid's neighbour tables hold indices below a frame's point count (at most 30 000): int32 holds
# them exactly and halves what every prepared view keeps in memory for the whole run (an RGB-D view:
# 12.2 -> 6.6 MB; they are ~90 % of it). pyramid_to_tensors widens them to int64 at each step.
_COMPACT_INDEX = np.int32


def compact_view(frame: ModelFrame) -> ModelFrame:
    """``frame`` with its pyramid's neighbour, subsampling and upsampling tables stored as int32 (the
    same values; a frame whose indices do not fit is returned unchanged)."""
    pyramid = frame.geometry.pyramid
    # every index is below its stage's point count or equal to it (the shadow index)
    if max(len(p) for p in pyramid.points) >= np.iinfo(_COMPACT_INDEX).max:
        return frame
    tables = (pyramid.neighbors, pyramid.subsampling, pyramid.upsampling)
    narrow = [[a.astype(_COMPACT_INDEX) for a in stage] for stage in tables]
    compact = replace(pyramid, neighbors=narrow[0], subsampling=narrow[1], upsampling=narrow[2])
    return replace(frame, geometry=replace(frame.geometry, pyramid=compact))


def scan_training_pairs(
    pairs_path: str | Path | Sequence[str | Path],
    config: DINORegConfig,
    root: str | Path | None = None,
    min_overlap: float = 0.1,
    max_overlap: float = 0.95,
    limit: int | None = None,
    progress: ProgressFn | None = None,
    sensor: SensorAugmentation = SensorAugmentation(),
    seed: int = 0,
) -> TrainingSet:
    """Pairs of one or several pairs files (:func:`dinoreg_edge.data.pairs.load_pairs`) whose overlap
    is in [min, max], each frame prepared ``sensor.views`` times (view 0 as recorded).

    Pairs without an overlap value are kept. ``limit`` keeps the first pairs in file order (per
    file). View ``v`` of frame ``i`` is augmented with a generator seeded by (seed, i, v), so the
    same inputs give the same views.
    """
    from dinoreg_edge.core.image_io import read_color, read_depth
    from dinoreg_edge.data.pairs import load_pairs

    paths = [pairs_path] if isinstance(pairs_path, (str, Path)) else list(pairs_path)
    chosen = []  # (group: the pairs file's stem, pair)
    for path in paths:
        doc = load_pairs(path, root)
        picked = [p for p in doc.pairs if p.overlap is None or min_overlap <= p.overlap <= max_overlap]
        if limit is not None:
            picked = picked[:limit]
        if not picked:
            raise InputError(f"{path}: no pair has an overlap in [{min_overlap}, {max_overlap}]")
        chosen += [(Path(path).stem, p) for p in picked]
    frames: dict[Path, list[ModelFrame] | str] = {}
    sources: dict[Path, tuple[Path, np.ndarray, float]] = {}
    for _, p in chosen:
        sources.setdefault(p.ref_depth, (p.ref_color, p.K, p.depth_scale))
        sources.setdefault(p.src_depth, (p.src_color, p.K, p.depth_scale))
    needed = sorted(sources)
    for i, depth_path in enumerate(needed):
        color_path, K, scale = sources[depth_path]
        try:
            color = read_color(color_path) if config.has_visual else None
            depth = read_depth(depth_path, scale)
            views = [compact_view(frame_from_rgbd(color, depth, K, config))]
            for v in range(1, sensor.views):
                try:
                    augmented = augment_rgbd(color, depth, K, np.random.default_rng([seed, i, v]), sensor)
                    views.append(compact_view(frame_from_rgbd(*augmented, config)))
                except GeometryError as exc:  # e.g. a small crop of a sparse frame: that view only
                    log.info("training frame %s: augmented view %d dropped: %s", depth_path, v, exc)
            frames[depth_path] = views
        except (InputError, GeometryError) as exc:
            frames[depth_path] = str(exc)
            log.warning("training frame %s skipped: %s", depth_path, exc)
        if progress is not None:
            progress(i + 1, len(needed))
    out = TrainingSet()
    for group, p in chosen:
        ref, src = frames[p.ref_depth], frames[p.src_depth]
        if isinstance(ref, str) or isinstance(src, str):
            out.skipped.append(f"{p.name}: {ref if isinstance(ref, str) else src}")
            continue
        out.pairs.append(
            TrainingPair(
                ref[0],
                src[0],
                np.asarray(p.T, np.float64),
                p.name,
                "scan",
                p.overlap,
                p.scene,
                group,
                ref if len(ref) > 1 else [],
                src if len(src) > 1 else [],
            )
        )
    return out


def synthetic_training_pairs(
    count: int,
    config: DINORegConfig,
    seed: int = 0,
    overlap_range: tuple[float, float] = (0.15, 0.8),
    progress: ProgressFn | None = None,
) -> TrainingSet:
    """``count`` rendered pairs (:class:`devices.synthetic.SyntheticScene`), overlaps uniform in range.

    Scene seeds start at ``SYNTHETIC_TRAIN_SEED_BASE + 1000 * seed`` (disjoint from the demo's scenes).
    """
    from dinoreg_edge.devices.synthetic import SyntheticError, SyntheticScene

    out = TrainingSet()
    rng = np.random.default_rng([seed, 17])
    base = SYNTHETIC_TRAIN_SEED_BASE + 1000 * int(seed)
    for i in range(int(count)):
        name = f"synthetic-train-{base + i}"
        try:
            scene = SyntheticScene(seed=base + i)
            target = float(rng.uniform(*overlap_range))
            ref, src, T, measured = scene.sample_pair(overlap=target, rng=np.random.default_rng([base + i, 5]))
            out.pairs.append(
                TrainingPair(
                    compact_view(frame_from_rgbd(ref.color if config.has_visual else None, ref.depth, ref.K, config)),
                    compact_view(frame_from_rgbd(src.color if config.has_visual else None, src.depth, src.K, config)),
                    np.asarray(T, np.float64),
                    name,
                    "synthetic",
                    float(measured),
                )
            )
        except (SyntheticError, GeometryError, InputError) as exc:
            out.skipped.append(f"{name}: {exc}")
            log.warning("synthetic training pair %s skipped: %s", name, exc)
        if progress is not None:
            progress(i + 1, int(count))
    return out
