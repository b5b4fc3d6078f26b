"""Calibration data for static quantization: every subgraph's real inputs, recorded while the FP32
bundle's own runtime (:class:`~dinoreg_edge.runtime.pipeline.Registrar`) registers real frame pairs.

So the calibration tensors went through exactly the preprocessing, window gather, superpoint
matching and padding the deployed runtime applies (:mod:`runtime.feeds`); nothing is re-implemented
here. Samples are keyed by the subgraph registry (:mod:`runtime.subgraphs`), in its order, and each
recorded feed is checked to carry the registry's input names. One registered pair yields two visual
and two geometric samples (one per frame, per-frame-normalised models) and one fusion and one fine
sample.
"""

from __future__ import annotations

from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from dinoreg_edge.data.pairs import RGBDPair
from dinoreg_edge.errors import GeometryError, InputError
from dinoreg_edge.runtime.bundle import Bundle, BundleError
from dinoreg_edge.runtime.subgraphs import SUBGRAPHS, Layout, subgraphs_for

Feeds = dict[str, np.ndarray]
ProgressFn = Callable[[int, int], None]

# frames between the two frames of a calibration pair taken from a scan folder (30 Hz Kinect scans:
# a third of a second, which keeps overlap high so the fine subgraph sees matched patches)
SCAN_PAIR_GAP = 10


class RecordingBundle(Bundle):
    """A :class:`Bundle` that keeps a copy of every feed it runs, per subgraph (registry order)."""

    def __init__(self, bundle_dir: str | Path, threads: int = 2) -> None:
        super().__init__(bundle_dir, threads=threads)
        self.layout = Layout.from_config(self.config)
        self.recorded: dict[str, list[Feeds]] = {s.name: [] for s in subgraphs_for(self.layout) if self.has(s.name)}

    def run(self, name: str, feeds: dict[str, Any]) -> list[Any]:
        expected = SUBGRAPHS[name].input_names(self.layout)
        if tuple(feeds) != expected:
            raise BundleError(
                f"calibration: the {name} feeds {list(feeds)} are not the registry's inputs {list(expected)}"
            )
        self.recorded.setdefault(name, []).append({k: np.array(v, copy=True) for k, v in feeds.items()})
        return super().run(name, feeds)


@dataclass
class CalibrationSet:
    """Recorded subgraph inputs.

    Attributes:
        feeds: subgraph name -> list of feed dicts (input name -> array), in recording order.
        pair_of_sample: subgraph name -> the index (into ``pairs``) of the pair each sample came from.
        pairs: names of the pairs that were registered.
        source: the calibration source, as given.
        skipped: pairs the runtime could not prepare (with the reason).
    """

    feeds: dict[str, list[Feeds]]
    pair_of_sample: dict[str, list[int]]
    pairs: list[str]
    source: str
    skipped: list[str] = field(default_factory=list)

    def split(self, held_out: int) -> tuple[CalibrationSet, CalibrationSet]:
        """(calibration, held-back) split by pair: the last ``held_out`` pairs are held back.

        Splitting by pair (not by sample) keeps the two frames of a pair on one side, so the
        held-back error is measured on frames the calibration never saw.
        """
        n = len(self.pairs)
        if not 0 < held_out < n:
            raise InputError(f"cannot hold back {held_out} of {n} calibration pairs (need 1 <= held-back < pairs)")
        cut = n - held_out

        def part(keep: Callable[[int], bool], offset: int) -> CalibrationSet:
            feeds, owner = {}, {}
            for name, samples in self.feeds.items():
                chosen = [i for i, p in enumerate(self.pair_of_sample[name]) if keep(p)]
                feeds[name] = [samples[i] for i in chosen]
                owner[name] = [self.pair_of_sample[name][i] - offset for i in chosen]
            names = [p for i, p in enumerate(self.pairs) if keep(i)]
            return CalibrationSet(feeds, owner, names, self.source)

        return part(lambda i: i < cut, 0), part(lambda i: i >= cut, cut)

    def counts(self) -> dict[str, int]:
        return {name: len(v) for name, v in self.feeds.items()}


def pairs_from_pairs_file(path: Path, root: Path | None, count: int) -> tuple[list[str], Iterator[RGBDPair]]:
    """``count`` pairs spread evenly over a pairs file (all when it has fewer): (names, lazy loader)."""
    from dinoreg_edge.data.pairs import load_pairs, read_pair

    doc = load_pairs(path, root)
    if not doc.pairs:
        raise InputError(f"{path}: the pairs file lists no pairs")
    idx = np.unique(np.linspace(0, len(doc.pairs) - 1, min(count, len(doc.pairs))).round().astype(int))
    specs = [doc.pairs[i] for i in idx]

    def load() -> Iterator[RGBDPair]:
        for s in specs:
            yield read_pair(s)

    return [s.name for s in specs], load()


def pairs_from_scan(folder: Path, count: int, gap: int = SCAN_PAIR_GAP) -> tuple[list[str], Iterator[RGBDPair]]:
    """``count`` pairs (frame i, frame i + ``gap``) with i spread evenly over a 3DMatch-layout scan folder."""
    from dinoreg_edge.devices.replay.threedmatch import ThreeDMatchSource

    with ThreeDMatchSource(folder) as probe:
        total = probe.num_recorded
    if total < gap + 1:
        raise InputError(f"{folder}: {total} frame(s); calibration pairs need at least {gap + 1}")
    starts = np.unique(np.linspace(0, total - 1 - gap, min(count, total - gap)).round().astype(int))

    def load() -> Iterator[RGBDPair]:
        for s in starts:
            # one source per pair: positions s and s + gap (a frame that cannot be decoded is skipped by the
            # source, which leaves fewer than two frames and drops the pair)
            with ThreeDMatchSource(folder, start=int(s), stop=int(s) + gap + 1, step=gap) as src:
                frames = [f for f in src if f.color is not None and f.depth is not None and f.camera is not None]
            if len(frames) == 2:
                a, b = frames
                yield RGBDPair(f"{folder.name}/{a.index}-{b.index}", a.color, a.depth, b.color, b.depth, a.camera.K)

    return [f"position {s}-{s + gap}" for s in starts], load()


def calibration_pairs(source: Path, count: int, root: Path | None = None) -> tuple[list[str], Iterator[RGBDPair]]:
    """A scan folder or a pairs file (``*.json``) -> ``count`` calibration pairs (names, lazy loader)."""
    source = Path(source)
    if count < 2:
        raise InputError(f"--samples must be at least 2 (one pair is held back to measure errors), got {count}")
    if source.is_dir():
        return pairs_from_scan(source, count)
    if source.is_file() and source.suffix.lower() == ".json":
        return pairs_from_pairs_file(source, root, count)
    raise InputError(f"--calib {source}: expected a 3DMatch-layout scan folder or a pairs file (.json)")


def record_calibration(
    bundle_dir: str | Path,
    source: Path,
    count: int,
    root: Path | None = None,
    threads: int = 2,
    progress: ProgressFn | None = None,
) -> CalibrationSet:
    """Register ``count`` real pairs with the FP32 bundle and record every subgraph's inputs."""
    from dinoreg_edge.runtime.pipeline import Registrar

    names, frames = calibration_pairs(source, count, root)
    bundle = RecordingBundle(bundle_dir, threads=threads)
    registrar = Registrar(bundle, refine="off")  # only the subgraph inputs are recorded
    owner: dict[str, list[int]] = {}
    used: list[str] = []
    skipped: list[str] = []
    for i, pair in enumerate(frames):
        before = {k: len(v) for k, v in bundle.recorded.items()}
        try:
            # lazily, so that register runs each frame's model stages once, at the pair's model scale:
            # the inputs the deployed runtime feeds (runtime.model_scale), one frame after the other
            ref = registrar.prepare_rgbd(pair.ref_color, pair.ref_depth, pair.K, lazy=True)
            src = registrar.prepare_rgbd(pair.src_color, pair.src_depth, pair.K, lazy=True)
            registrar.register(ref, src)
        except GeometryError as exc:
            # a pair the runtime cannot prepare (too few points) is not calibration data; drop what it recorded
            for k, v in bundle.recorded.items():
                del v[before.get(k, 0) :]
            skipped.append(f"{pair.name}: {exc}")
        else:
            for k, v in bundle.recorded.items():
                owner.setdefault(k, []).extend([len(used)] * (len(v) - before.get(k, 0)))
            used.append(pair.name)
        if progress is not None:
            progress(i + 1, len(names))
    if len(used) < 2:
        raise InputError(
            f"--calib {source}: only {len(used)} pair(s) could be registered "
            f"(need 2 or more); skipped: {'; '.join(skipped[:3])}"
        )
    return CalibrationSet(bundle.recorded, owner, used, str(source), skipped)
