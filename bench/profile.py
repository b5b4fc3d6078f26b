"""Latency profiler: where the time, memory and CPU of a bundle go on a CPU thread budget.

    dinoreg-edge profile --bundle DIR [--pairs PAIRS.json [--root DIR]] [--num-pairs N] [--threads 2] [--stream]
        [--json-out OUT] [--plot OUT.png] [--vs DIR] [--warmup 2] [--repeats 5] [--deploy deploy.yaml]

Reports per-stage latency (p50 / p90 / p99, ms), end-to-end latency, frames per second, peak RSS
and CPU time of the torch-free runtime, pairwise and (``--stream``) streaming, and flags stages over
the deployment's budgets. With ``--vs`` two bundles run alternately in one process (A, B, A, B, ...
per pair, so machine noise hits both alike) and the ratios are reported.

**What is pinned** (:func:`pin_process`, undone when :func:`run_profile` returns):

* CPU affinity: every thread of the process is restricted to ``threads`` CPUs (the first ``threads``
  of its current affinity set) with ``os.sched_setaffinity``; threads created later (ONNX Runtime's
  pools, KD-tree workers) inherit it. Skipped where the platform lacks it; no-op when the process
  already has no more than ``threads`` CPUs.
* ONNX Runtime: ``threads`` intra-op threads, 1 inter-op thread per session (``Registrar(threads=)``);
  the KD-tree neighbour queries use ``threads`` workers.
* OpenBLAS (numpy's, scipy's and OpenCV's copies, when loaded): set to ``threads`` at run time via
  their ``*_set_num_threads`` entry points (ctypes), previous counts restored afterwards.
* ``OMP_NUM_THREADS`` / ``OPENBLAS_NUM_THREADS`` / ``MKL_NUM_THREADS``: set to ``threads``. They only
  act on libraries loaded afterwards; :func:`profile_command` sets them before its heavy imports, but a
  host process (the CLI, pytest) has usually loaded numpy already, hence the two items above.

**Stages.** The runtime's timings are merged into profile stages (:data:`STAGES`); per-frame stages
of the two frames of a pair (``ref_*`` / ``src_*``) are summed because a pair needs both:
``preprocess+geometry`` (depth -> dense cloud, the model scale's superpoint count (:mod:`runtime.model_scale`),
voxelisation, image resize/normalise, KPConv pyramid),
``visual`` (DINOv2 subgraph), ``mapping`` (superpoint -> pixel mapping + window gather),
``geometric`` (KPConv-FPN subgraph), ``fusion+transformer`` (fusion subgraph: window aggregation,
fusion and the visual-geometric transformer), ``coarse_matching``, ``fine_matching`` (fine subgraph,
Sinkhorn), ``correspondences``, ``lgr``, ``icp`` (the verified ICP refinement), ``tracking`` (streams: the
verified ICP from the predicted pose), ``acceptance``
(each frame's sub-sampled depth view and the pair's acceptance rule, :mod:`runtime.view_check`).
A stage a sample did not reach (a registration that failed
early) counts as 0 ms in that sample; ``failed`` says how many samples that concerns.

**Modes.** ``pairwise``: one sample = prepare ref + prepare src + register (``Registrar``), the cost
of registering two fresh frames. The two frames are prepared side by side
(``Registrar.prepare_rgbd_pair``), so their stages overlap in wall time: ``overlap_ms`` (the table's
*frames side by side* row, ms p50) is how much of the frames' stage time ran beside the other
frame's; the stages minus it add up to the end-to-end time. ``stream`` (with ``--stream``, reported in addition to pairwise):
the per-frame cost of ``dinoreg-edge run``: ``--stream-frames`` consecutive frames of a real scan
(default: redkitchen frames 0, 1, 2, ...; synthetic frames when it is absent) go through ``run``'s
own loop (:class:`~dinoreg_edge.runtime.stream.StreamRegistrar`,
the deploy file's ``runtime.tracking`` and ``keyframe`` settings), and one sample = one frame after
the first: prepared once and registered against its keyframe, by tracking (``tracking`` stage:
the frame's ICP cloud and the verified ICP, :mod:`runtime.tracking`) or, when tracking refuses it,
by the model (the per-frame stages that then run, and the per-pair stages). Each repeat replays
the frames with a fresh tracker. ``--vs-tracking`` sets the tracking mode of the ``--vs`` bundle's
stream (default: the same), so that a stream that tracks can be timed against one that runs the
model on every frame, interleaved.

**Numbers.** Latencies are wall-clock (``time.perf_counter``). ``fps = 1000 / end_to_end_ms.p50``
(pairs per second pairwise, frames per second streaming); ``throughput_fps`` = samples / total timed
wall time. ``cpu_s`` = process CPU time (user + sys, all threads) accumulated over the timed samples
of that bundle and mode; ``cpu_util = cpu_s / wall_s`` (1.0 = one core busy, at most ``threads``).
``peak_rss_mb`` = the process's peak resident set so far (``getrusage`` ``ru_maxrss``, MiB), read at
the end of the run: with ``--vs`` both bundles are loaded in the process, so it covers both;
``rss_added_mb`` is the resident memory that bundle's own work added (the sum of the increases of
the current RSS past the process's high-water mark over its load, warm-up and timed runs, read
outside the timed window; Linux only;
a lower bound: memory the process freed earlier (the other bundle's, an earlier profile's) is
reused without growing the RSS, and frees are not subtracted). It grows over the first runs while
ONNX Runtime's memory arenas expand, so few repeats understate the steady state; for a clean
per-bundle figure profile one bundle per process and read ``peak_rss_mb``.

Pairwise, ``learned_settled_ms`` are the pairs the learned path settles (no classical second
opinion), ``first_try_ms`` (``first_try_samples``) those of them settled at the first model scale,
without a second try at scale 1, and ``fallback_ms`` (``fallback_samples``) the pairs that needed the
classical second opinion.

``load_average`` gives the system's 1-minute load before and after: other processes compete for
the pinned CPUs, so a load above ``threads`` means the latencies are inflated.

**Budgets** come from ``deploy.yaml`` (:func:`~dinoreg_edge.app.deploy_config.load_deploy_config`;
default: the repository's ``deploy.yaml`` when it exists): ``runtime.stage_budgets_ms`` (profile
stage name -> ms; the runtime's raw names ``geometry`` and ``fusion`` are accepted as aliases) and
``runtime.latency_budget_ms`` (end to end). The budgets are per frame as deployed; the pairwise
mode, which pays two frames' per-frame stages, is checked against them too (the stricter view).
``over_budget`` lists ``{stage, p50, budget}`` where the p50 exceeds the budget (``end_to_end`` for
the latency budget). The deploy file also gives ``runtime.max_points``, ``runtime.refine`` (the ICP
refinement is timed as the ``icp`` stage when it is on) and, when ``--threads`` is not given,
``runtime.threads``.

**Data.** ``--pairs``: a pairs file (docs/design.md, "File formats"; read by :func:`dinoreg_edge.data.pairs.load_pairs`
with its ``depth_scale``; ``--root`` as there). Otherwise real redkitchen pairs (frames
i, i + 20 for i = 0, 40, 80, ...) from ``shared/data/redkitchen`` when present, else synthetic pairs
(``SyntheticScene(seed).sample_pair(overlap=0.5)``, seeds 0, 1, ...). ``--warmup`` untimed runs of
the first pair per bundle and mode precede ``--repeats`` timed passes over all pairs.

Torch-free: numpy, the runtime, devices, rich; matplotlib only for ``--plot``.
"""

from __future__ import annotations

import json
import os
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from dinoreg_edge.core.memory import current_rss_mb, peak_rss_mb
from dinoreg_edge.core.threads import pin_process
from dinoreg_edge.data.locations import DEFAULT_DEPLOY, REDKITCHEN
from dinoreg_edge.data.pairs import RGBDPair, load_pairs, read_pair, read_rgbd
from dinoreg_edge.data.scans import is_scan, list_frames, read_scene_intrinsics
from dinoreg_edge.errors import InputError

if TYPE_CHECKING:
    from dinoreg_edge.runtime.pipeline import Registrar, RegistrationResult

DEFAULT_SCAN = REDKITCHEN
FRAME_GAP = 20  # default real pairs: frames (i, i + FRAME_GAP)
PAIR_STRIDE = 40  # ... for i = 0, PAIR_STRIDE, 2 * PAIR_STRIDE, ...
DEFAULT_NUM_PAIRS = 3
DEFAULT_STREAM_FRAMES = 60
DEFAULT_MAX_POINTS = 30000
PERCENTILES = (50, 90, 99)

# profile stage -> runtime timing keys (without the ref_/src_ prefix) summed into it, in pipeline order
STAGES: dict[str, tuple[str, ...]] = {
    "preprocess+geometry": ("dense_cloud", "model_scale", "geometry"),  # depth -> dense cloud, the scale, the model's
    "visual": ("visual",),
    "mapping": ("mapping",),
    "geometric": ("geometric",),
    "fusion+transformer": ("fusion",),
    "coarse_matching": ("coarse_matching",),
    "fine_matching": ("fine_matching",),
    "correspondences": ("correspondences",),
    "lgr": ("lgr",),
    "icp": ("icp_target", "icp"),  # the ref's ICP target (built while the pair is prepared), the ICP
    "tracking": ("tracking",),  # a tracked frame: the verified ICP (its dense cloud is preprocessing)
    "acceptance": ("view", "acceptance"),  # each frame's sub-sampled view, then the pair's rule
}
_RUNTIME_TO_STAGE = {key: stage for stage, keys in STAGES.items() for key in keys}
END_TO_END = "end_to_end"


# ---------------------------------------------------------------------------------------------
# Stage bookkeeping and statistics
# ---------------------------------------------------------------------------------------------


def merge_stage_timings(timings_ms: dict[str, float]) -> dict[str, float]:
    """Runtime timings (``ref_geometry``, ``src_visual``, ``fusion``, ...) -> profile stages, ms.

    ``ref_``/``src_`` prefixes are dropped and the two frames' values summed; runtime keys with no
    profile stage (a newer runtime) keep their own (prefix-free) name.
    """
    out: dict[str, float] = {}
    for key, value in timings_ms.items():
        base = key[4:] if key.startswith(("ref_", "src_")) else key
        stage = _RUNTIME_TO_STAGE.get(base, base)
        out[stage] = out.get(stage, 0.0) + float(value)
    return out


def percentiles(samples: list[float] | np.ndarray) -> dict[str, float]:
    """``{"p50", "p90", "p99"}`` of ``samples`` (linear interpolation, so p50 <= p90 <= p99)."""
    arr = np.asarray(samples, dtype=np.float64)
    if arr.size == 0:
        raise InputError("no timing samples to summarise (repeats and pairs must be >= 1)")
    values = np.percentile(arr, PERCENTILES)
    return {f"p{p}": round(float(v), 3) for p, v in zip(PERCENTILES, values)}


def _ordered_stages(names: set[str]) -> list[str]:
    known = [s for s in STAGES if s in names]
    return known + sorted(names - set(STAGES))


@dataclass
class Sample:
    """One timed run: end-to-end wall ms, process CPU seconds, merged stage ms, outcome."""

    wall_ms: float
    cpu_s: float
    stages: dict[str, float]
    status: str
    reason: str = ""
    tracked: bool = False
    overlap_ms: float = 0.0  # frame-stage time run side by side with the other frame's (pairwise)
    fallback: bool = False  # the classical second opinion ran (the learned answer was refused)
    retried: bool = False  # the pair was registered again at scale 1 after its first model scale

    @classmethod
    def of(cls, result: RegistrationResult, wall_ms: float, cpu_s: float, overlap_ms: float = 0.0) -> Sample:
        """The sample of one timed registration ``result``."""
        return cls(
            wall_ms,
            cpu_s,
            merge_stage_timings(result.timings_ms),
            result.status,
            result.reason,
            result.tracked,
            overlap_ms,
            fallback=result.candidates is not None,
            retried=result.first_model_scale is not None,
        )


class _RssHighWater:
    """The highest current RSS (MiB) any profiled bundle's sample has left so far in this process."""

    mb: float = 0.0


@dataclass
class Budgets:
    """Per-stage budgets (profile stage -> ms) and the end-to-end budget (ms or None)."""

    stages: dict[str, float] = field(default_factory=dict)
    end_to_end_ms: float | None = None
    source: str | None = None

    def to_json(self) -> dict[str, Any]:
        return {"stages": dict(self.stages), "end_to_end_ms": self.end_to_end_ms, "source": self.source}


def normalise_stage_budgets(raw: dict[str, float]) -> dict[str, float]:
    """Map budget keys onto profile stage names (``geometry`` -> ``preprocess+geometry``, ...).

    Raises:
        InputError: a key that names no stage (a typo would otherwise silently disable a budget).
    """
    out: dict[str, float] = {}
    for key, value in raw.items():
        stage = key if key in STAGES else _RUNTIME_TO_STAGE.get(key)
        if stage is None:
            raise InputError(
                f"runtime.stage_budgets_ms: unknown stage '{key}'; expected one of "
                f"{', '.join(STAGES)} (or the runtime names geometry, fusion)"
            )
        if not (float(value) > 0):
            raise InputError(f"runtime.stage_budgets_ms.{key}: a budget must be > 0 ms, got {value}")
        out[stage] = float(value)
    return out


def load_budgets(deploy: Path | None) -> tuple[Budgets, Any]:
    """Budgets (and the parsed config, or None) from ``deploy``; no file -> no budgets."""
    if deploy is None:
        return Budgets(), None
    from dinoreg_edge.app.deploy_config import load_deploy_config

    config = load_deploy_config(deploy)
    budgets = Budgets(
        normalise_stage_budgets(config.runtime.stage_budgets_ms), float(config.runtime.latency_budget_ms), str(deploy)
    )
    return budgets, config


def flag_over_budget(block: dict[str, Any], budgets: Budgets) -> list[dict[str, Any]]:
    """``[{stage, p50, budget}]`` for each stage (and ``end_to_end``) whose p50 exceeds its budget."""
    flags = []
    for stage, budget in budgets.stages.items():
        stats = block["stages"].get(stage)
        if stats is not None and stats["p50"] > budget:
            flags.append({"stage": stage, "p50": stats["p50"], "budget": budget})
    if budgets.end_to_end_ms is not None and block["end_to_end_ms"]["p50"] > budgets.end_to_end_ms:
        flags.append({"stage": END_TO_END, "p50": block["end_to_end_ms"]["p50"], "budget": budgets.end_to_end_ms})
    return flags


# ---------------------------------------------------------------------------------------------
# Process pinning and memory
# ---------------------------------------------------------------------------------------------


def _load_average() -> float | None:
    """1-minute system load average (other work on the box competes for the pinned CPUs), or None."""
    try:
        return round(os.getloadavg()[0], 2)
    except (AttributeError, OSError):
        return None


# ---------------------------------------------------------------------------------------------
# Pairs
# ---------------------------------------------------------------------------------------------


def load_profile_pairs(
    pairs: Path | None, num_pairs: int | None = None, scan: Path = DEFAULT_SCAN, pairs_root: Path | None = None
) -> tuple[list[RGBDPair], str]:
    """The pairs to time and a description of where they came from.

    Args:
        pairs: a pairs file (:func:`dinoreg_edge.data.pairs.load_pairs`; all its pairs, or the first
            ``num_pairs``); None -> real pairs (frames i, i + 20) of the 3DMatch-format ``scan``
            when present, else synthetic pairs.
        num_pairs: how many pairs (default: all of a file, 3 otherwise).
        pairs_root: folder the file's relative image paths are resolved against (default: its folder).
    """
    if num_pairs is not None and num_pairs < 1:
        raise InputError(f"num_pairs must be >= 1, got {num_pairs}")
    if pairs is not None:
        doc = load_pairs(pairs, pairs_root)
        specs = doc.pairs[:num_pairs] if num_pairs else doc.pairs
        loaded = [read_pair(p) for p in specs]
        return loaded, f"{pairs} (first {len(loaded)} of {len(doc.pairs)} pairs)"
    n = num_pairs or DEFAULT_NUM_PAIRS
    if is_scan(scan):
        K = read_scene_intrinsics(scan)
        frames = {f.index: f for f in list_frames(scan)[0]}
        starts = [i for i in (k * PAIR_STRIDE for k in range(n)) if i in frames and i + FRAME_GAP in frames]
        if starts:
            loaded = [
                RGBDPair(
                    f"frames {i}/{i + FRAME_GAP}",
                    *read_rgbd(frames[i].color, frames[i].depth),
                    *read_rgbd(frames[i + FRAME_GAP].color, frames[i + FRAME_GAP].depth),
                    K,
                )
                for i in starts
            ]
            return loaded, f"real: {scan.name} frames (i, i+{FRAME_GAP}), i = {', '.join(map(str, starts))}"
    from dinoreg_edge.devices.synthetic import SyntheticScene

    loaded = []
    for seed in range(n):
        ref, src, T, overlap = SyntheticScene(seed).sample_pair(overlap=0.5, rng=np.random.default_rng(seed))
        loaded.append(RGBDPair(f"synthetic seed {seed}", ref.color, ref.depth, src.color, src.depth, ref.K, T, overlap))
    return loaded, f"synthetic: {n} pairs (overlap 0.5, seeds 0..{n - 1})"


@dataclass
class StreamFrames:
    """Consecutive frames of one recording: colour (H, W, 3) uint8 BGR, depth (H, W) m, K (3, 3)."""

    colors: list[np.ndarray]
    depths: list[np.ndarray]
    K: np.ndarray
    description: str


def load_stream_frames(count: int, scan: Path = DEFAULT_SCAN) -> StreamFrames:
    """``count`` consecutive frames of the 3DMatch-format ``scan`` when present, else of a synthetic stream."""
    if count < 2:
        raise InputError(f"stream frames must be >= 2 (a keyframe and one frame), got {count}")
    if is_scan(scan):
        frames = list_frames(scan)[0][:count]
        if len(frames) >= 2:
            loaded = [read_rgbd(f.color, f.depth) for f in frames]
            return StreamFrames(
                [c for c, _ in loaded],
                [d for _, d in loaded],
                read_scene_intrinsics(scan),
                f"real: {scan.name} frames {frames[0].index}-{frames[-1].index}",
            )
    from dinoreg_edge.devices.synthetic import SyntheticSource

    with SyntheticSource(num_frames=count, seed=0) as source:
        frames = list(source)
    return StreamFrames(
        [f.color for f in frames],
        [f.depth for f in frames],
        frames[0].camera.K,
        f"synthetic: {len(frames)} frames (seed 0)",
    )


# ---------------------------------------------------------------------------------------------
# Timing
# ---------------------------------------------------------------------------------------------


class _Side:
    """One bundle under test: its registrar, stream tracker and samples."""

    def __init__(
        self,
        bundle: Path,
        threads: int,
        max_points: int | None,
        label: str,
        refine: str = "icp",
        tracking: str = "icp",
        keyframe: Any = None,
        model_scale: str | float = "auto",
    ) -> None:
        from dinoreg_edge.runtime.pipeline import Registrar
        from dinoreg_edge.runtime.stream import KeyframePolicy

        self.rss_added_mb: float | None = 0.0
        rss0 = current_rss_mb()
        self.bundle = Path(bundle)
        self.label = label
        self.registrar: Registrar = Registrar(
            self.bundle,
            threads=threads,
            max_points=max_points,
            refine=refine,
            tracking=tracking,
            model_scale=model_scale,
        )
        self.model_scale = self.registrar.model_scale.label
        self.tracking = str(self.registrar.settings.tracking)
        if keyframe is None:  # no deploy file: its keyframe defaults
            from dinoreg_edge.app.deploy_config import KeyframeConfig

            keyframe = KeyframeConfig()
        self.policy = KeyframePolicy.from_config(keyframe)
        self.stream = None
        self.preset = str(self.registrar.bundle.manifest.model.get("preset", "?"))
        self.samples: dict[str, list[Sample]] = {"pairwise": [], "stream": []}
        self._grew(rss0)

    def _grew(self, before: float | None) -> None:
        # resident memory this bundle's own work added (ONNX Runtime arenas grow over the first runs);
        # read outside the timed window. None where /proc is unavailable.
        # Only growth past the process's high-water mark counts: a pair prepared on two workers frees
        # and re-grows its working set every sample, which a sum of raw increases counted each time.
        now = current_rss_mb()
        if before is None or now is None or self.rss_added_mb is None:
            self.rss_added_mb = None
        else:
            floor = max(before, _RssHighWater.mb)
            self.rss_added_mb += max(0.0, now - floor)
            _RssHighWater.mb = max(_RssHighWater.mb, now)

    def run_pairwise(self, pair: RGBDPair) -> Sample:
        rss0 = current_rss_mb()
        c0, t0 = time.process_time(), time.perf_counter()
        try:
            ref, src = self.registrar.prepare_rgbd_pair(
                pair.ref_color, pair.ref_depth, pair.src_color, pair.src_depth, pair.K
            )
        except InputError as exc:  # GeometryError etc.: say which pair and bundle
            raise InputError(f"{pair.name} with bundle {self.bundle}: {exc}") from None
        prepared_ms = (time.perf_counter() - t0) * 1e3
        result = self.registrar.register(ref, src)
        wall, cpu = (time.perf_counter() - t0) * 1e3, time.process_time() - c0
        self._grew(rss0)
        # the two frames were prepared side by side: their stages add up to more than the wall time
        frame_ms = sum(ref.timings_ms.values()) + sum(src.timings_ms.values())
        return Sample.of(result, wall, cpu, overlap_ms=max(0.0, frame_ms - prepared_ms))

    def restart_stream(self) -> None:
        """A fresh stream (``run``'s loop): the next :meth:`run_stream` frame is its first keyframe."""
        from dinoreg_edge.runtime.stream import StreamRegistrar

        self.stream = StreamRegistrar(self.registrar, self.policy, capacity=3)

    def run_stream(self, index: int, frames: StreamFrames) -> Sample | None:
        """Frame ``index`` into the stream; its sample (None for the stream's first frame, the keyframe)."""
        rss0 = current_rss_mb()
        c0, t0 = time.process_time(), time.perf_counter()
        from dinoreg_edge.runtime.frames import RgbdInput

        try:
            step = self.stream.register_frame(RgbdInput(frames.colors[index], frames.depths[index], frames.K), index)
        except InputError as exc:
            raise InputError(f"stream frame {index} with bundle {self.bundle}: {exc}") from None
        wall, cpu = (time.perf_counter() - t0) * 1e3, time.process_time() - c0
        self._grew(rss0)
        if step.result is None:
            return None
        result: RegistrationResult = step.result  # the frame's own stages, the pair's and the keyframe's run now
        return Sample.of(result, wall, cpu)

    def block(self, mode: str, threads: int) -> dict[str, Any]:
        """The JSON summary of one mode (see the module docstring for each key)."""
        samples = self.samples[mode]
        names = _ordered_stages({s for sample in samples for s in sample.stages})
        e2e = [s.wall_ms for s in samples]
        wall_s, cpu_s = sum(e2e) / 1e3, sum(s.cpu_s for s in samples)
        end_to_end = percentiles(e2e)
        reasons: dict[str, int] = {}
        for s in samples:
            if s.status != "ok":
                reasons[s.reason or s.status] = reasons.get(s.reason or s.status, 0) + 1
        return {
            "bundle": str(self.bundle),
            "label": self.label,
            "preset": self.preset,
            "mode": mode,
            "threads": threads,
            "samples": len(samples),
            "stages": {n: percentiles([s.stages.get(n, 0.0) for s in samples]) for n in names},
            "end_to_end_ms": end_to_end,
            "end_to_end_samples_ms": [round(v, 3) for v in e2e],
            "fps": round(1000.0 / end_to_end["p50"], 4),
            "throughput_fps": round(len(samples) / wall_s, 4),
            "peak_rss_mb": None,
            "rss_added_mb": None if self.rss_added_mb is None else round(self.rss_added_mb, 1),
            "cpu_s": round(cpu_s, 4),
            "wall_s": round(wall_s, 4),
            "cpu_util": round(cpu_s / wall_s, 4),
            "registered": sum(s.status == "ok" for s in samples),
            "failed": sum(s.status != "ok" for s in samples),
            "tracked": sum(s.tracked for s in samples),
            "tracking": self.tracking if mode == "stream" else None,
            "model_scale": self.model_scale,
            "failure_reasons": reasons,
            "over_budget": [],
            "overlap_ms": percentiles([s.overlap_ms for s in samples]),
            # the pairs the learned path settled, and those that needed the classical second opinion
            "learned_settled_ms": _percentiles_or_none([s.wall_ms for s in samples if not s.fallback]),
            # of those, the ones settled at the first model scale (no second try at scale 1)
            "first_try_ms": _percentiles_or_none([s.wall_ms for s in samples if not (s.fallback or s.retried)]),
            "first_try_samples": sum(not (s.fallback or s.retried) for s in samples),
            "fallback_ms": _percentiles_or_none([s.wall_ms for s in samples if s.fallback]),
            "fallback_samples": sum(s.fallback for s in samples),
        }


def _percentiles_or_none(values: list[float]) -> dict[str, float] | None:
    return percentiles(values) if values else None


def _label(path: Path, taken: set[str]) -> str:
    name = Path(path).resolve().name or str(path)
    label, k = name, 2
    while label in taken:  # --vs DIR with the same folder (or two folders of one name)
        label, k = f"{name} #{k}", k + 1
    return label


def run_profile(
    bundle: Path,
    pairs: Path | None = None,
    threads: int | None = None,
    stream: bool = False,
    vs: Path | None = None,
    warmup: int = 2,
    repeats: int = 5,
    deploy: Path | None = None,
    num_pairs: int | None = None,
    json_out: Path | None = None,
    plot: Path | None = None,
    pairs_root: Path | None = None,
    progress: Callable[[str, int], None] | None = None,
    stream_frames: int = DEFAULT_STREAM_FRAMES,
    vs_tracking: str | None = None,
    tracking: str | None = None,
    model_scale: str | float | None = None,
    vs_model_scale: str | float | None = None,
) -> dict[str, Any]:
    """Profile ``bundle`` (and ``vs``, alternately) on a ``threads``-CPU budget; returns the JSON report.

    Args:
        bundle: bundle folder under test.
        pairs: pairs file; None -> real redkitchen pairs, else synthetic (see the module docstring).
        threads: CPU budget (None -> ``runtime.threads`` of the deploy file, else 2).
        stream: also time the streaming mode (``stream_frames`` consecutive frames, module docstring).
        vs: a second bundle folder, run alternately with ``bundle``; adds ``vs`` and ``speedup_p50``.
        warmup: untimed runs of the first pair per bundle and mode (streams: untimed frames).
        repeats: timed passes over all pairs (streams: over the frames, each with a fresh tracker).
        deploy: deploy.yaml with the budgets (None -> the repository's deploy.yaml if it exists).
        num_pairs: number of pairs (default: all of a pairs file, 3 otherwise).
        json_out, plot: also write the report as JSON / a PNG (:func:`plot_profile`).
        pairs_root: folder the pairs file's relative paths are resolved against (default: its folder).
        progress: called after every (warm-up or timed) run with a short message and the total
            number of runs.
        tracking, vs_tracking: the stream tracking mode ('icp' | 'off') of ``bundle`` / ``vs`` (None: the
            deploy file's ``runtime.tracking``).
        model_scale, vs_model_scale: the model scale ('auto' or a number >= 1, :mod:`runtime.model_scale`)
            of ``bundle`` / ``vs`` (None: the deploy file's ``runtime.model_scale``, else 'auto').

    Returns:
        The report: the pairwise block of ``bundle`` at the top level (``stages``, ``end_to_end_ms``,
        ``fps``, ``peak_rss_mb``, ``cpu_s``, ``cpu_util``, ``threads``, ``mode``, ``over_budget``, ...),
        ``stream`` (a block of the same shape) with ``stream``, ``vs`` (the other bundle's blocks) and
        ``speedup_p50`` (its end-to-end p50 / this one's) with ``vs``, and the run's settings.
    """
    from dinoreg_edge.runtime.model_scale import ModelScaleRule
    from dinoreg_edge.runtime.settings import parse_mode

    if warmup < 0:
        raise InputError(f"warmup must be >= 0, got {warmup}")
    if repeats < 1:
        raise InputError(f"repeats must be >= 1, got {repeats}")
    for path, what in ((bundle, "--bundle"), (vs, "--vs")):  # fail before the (slow) data loading
        if path is not None and not (Path(path) / "manifest.json").is_file():
            raise InputError(f"{what}: {path} is not a bundle folder (no manifest.json)")
    if deploy is None and DEFAULT_DEPLOY.is_file():
        deploy = DEFAULT_DEPLOY
    budgets, config = load_budgets(deploy)
    if threads is None:
        threads = int(config.runtime.threads) if config is not None else 2
    max_points = config.runtime.max_points if config is not None else DEFAULT_MAX_POINTS
    refine = config.runtime.refine if config is not None else "icp"
    deployed = config.runtime.tracking if config is not None else "icp"
    trackings = [parse_mode("tracking", t).value if t is not None else deployed for t in (tracking, vs_tracking)]
    deployed_scale = config.runtime.model_scale if config is not None else "auto"
    scales = [ModelScaleRule.parse(x if x is not None else deployed_scale).label for x in (model_scale, vs_model_scale)]
    keyframe = config.keyframe if config is not None else None
    modes = ["pairwise", "stream"] if stream else ["pairwise"]

    load_before = _load_average()
    with pin_process(threads) as pinning:
        data, source = load_profile_pairs(pairs, num_pairs, pairs_root=pairs_root)
        sequence = load_stream_frames(stream_frames) if stream else None
        per_pass = {"pairwise": len(data), "stream": (len(sequence.colors) if sequence else 0)}
        total = sum((2 if vs is not None else 1) * (warmup + repeats * per_pass[m]) for m in modes)
        say = (lambda msg: progress(msg, total)) if progress is not None else (lambda _msg: None)
        sides: list[_Side] = []
        for k, path in enumerate([bundle] + ([vs] if vs is not None else [])):
            side = _Side(
                Path(path),
                threads,
                max_points,
                _label(Path(path), {s.label for s in sides}),
                refine,
                trackings[k],
                keyframe,
                scales[k],
            )
            for mode in modes:  # warm-up: session creation, first-run allocations, caches
                if mode == "stream":
                    side.restart_stream()
                for w in range(warmup):
                    if mode == "pairwise":
                        side.run_pairwise(data[0])
                    else:
                        side.run_stream(min(w, len(sequence.colors) - 1), sequence)
                    say(f"warm-up {side.label} {mode}")
            sides.append(side)
        for _rep in range(repeats):
            for pair in data:
                for side in sides:  # alternate: A, B, A, B, ...
                    side.samples["pairwise"].append(side.run_pairwise(pair))
                    say(f"{side.label} pairwise {pair.name}")
        if stream:
            for _rep in range(repeats):
                for side in sides:
                    side.restart_stream()
                for i in range(len(sequence.colors)):
                    for side in sides:  # alternate frame by frame
                        sample = side.run_stream(i, sequence)
                        if sample is not None:
                            side.samples["stream"].append(sample)
                        say(f"{side.label} stream frame {i}")
        peak = round(peak_rss_mb(), 1)

    reports = []
    for side in sides:
        blocks = {}
        for mode in modes:
            b = side.block(mode, threads)
            b["peak_rss_mb"] = peak
            b["over_budget"] = flag_over_budget(b, budgets)
            blocks[mode] = b
        report = blocks["pairwise"]
        if stream:
            report["stream"] = blocks["stream"]
        reports.append(report)
    report = reports[0]
    if vs is not None:
        other = reports[1]
        report["vs"] = other
        for mine, theirs in [(report, other)] + ([(report["stream"], other["stream"])] if stream else []):
            mine["speedup_p50"] = round(theirs["end_to_end_ms"]["p50"] / mine["end_to_end_ms"]["p50"], 4)
            mine["stage_speedup_p50"] = {
                n: (round(theirs["stages"][n]["p50"] / st["p50"], 4) if st["p50"] > 0 else None)
                for n, st in mine["stages"].items()
                if n in theirs["stages"]
            }
    if stream:
        report.update(stream_data=sequence.description, stream_frames=len(sequence.colors))
    report.update(
        pairs=len(data),
        data=source,
        warmup=warmup,
        repeats=repeats,
        pinning=pinning,
        budgets=budgets.to_json(),
        peak_rss_scope="process" + (" (both bundles loaded)" if vs else ""),
        load_average={"before": load_before, "after": _load_average()},
    )
    if json_out is not None:
        json_out = Path(json_out)
        json_out.parent.mkdir(parents=True, exist_ok=True)
        json_out.write_text(json.dumps(report, indent=2) + "\n")
    if plot is not None:
        plot_profile(report, Path(plot))
    return report


# ---------------------------------------------------------------------------------------------
# Output: table and plot
# ---------------------------------------------------------------------------------------------


def report_blocks(report: dict[str, Any]) -> list[dict[str, Any]]:
    """Every (bundle, mode) block of a report, this bundle first: pairwise, stream, then vs's."""
    out = []
    for r in [report] + ([report["vs"]] if "vs" in report else []):
        out.append(r)
        if "stream" in r:
            out.append(r["stream"])
    return out


def _fmt(stats: dict[str, float]) -> str:
    return f"{stats['p50']:.0f} / {stats['p90']:.0f} / {stats['p99']:.0f}"


def render_table(report: dict[str, Any]):
    """A rich Table: stages x (bundle, mode), cells 'p50 / p90 / p99' ms; over-budget cells in red."""
    from rich.table import Table

    blocks = report_blocks(report)
    budgets = report.get("budgets", {})
    stage_budgets, e2e_budget = budgets.get("stages", {}), budgets.get("end_to_end_ms")
    table = Table(
        title=f"latency ms (p50 / p90 / p99), {report['threads']} threads, {report['pairs']} pairs x "
        f"{report['repeats']} repeats"
    )
    table.add_column("stage")
    for b in blocks:
        mode = b["mode"] + (f" (tracking {b['tracking']})" if b["mode"] == "stream" and b.get("tracking") else "")
        mode += f"\nmodel scale {b.get('model_scale', 'auto')}"
        table.add_column(f"{b['label']}\n{mode}", justify="right")
    table.add_column("budget", justify="right")
    names = _ordered_stages({n for b in blocks for n in b["stages"]})

    def cell(b: dict[str, Any], stats: dict[str, float] | None, budget: float | None) -> str:
        if stats is None:
            return "-"
        text = _fmt(stats)
        return f"[bold red]{text}[/]" if budget is not None and stats["p50"] > budget else text

    for n in names:
        table.add_row(
            n,
            *[cell(b, b["stages"].get(n), stage_budgets.get(n)) for b in blocks],
            f"{stage_budgets[n]:.0f}" if n in stage_budgets else "",
        )
    table.add_row(
        "[bold]end to end[/]",
        *[cell(b, b["end_to_end_ms"], e2e_budget) for b in blocks],
        f"{e2e_budget:.0f}" if e2e_budget else "",
        end_section=True,
    )
    rows = [
        ("fps (1000 / p50)", lambda b: f"{b['fps']:.2f}"),
        ("peak RSS MiB", lambda b: f"{b['peak_rss_mb']:.0f}"),
        ("RSS added MiB", lambda b: "-" if b.get("rss_added_mb") is None else f"{b['rss_added_mb']:.0f}"),
        ("CPU s / util", lambda b: f"{b['cpu_s']:.1f} / {b['cpu_util']:.2f}"),
        ("registered", lambda b: f"{b['registered']}/{b['samples']}"),
        ("tracked", lambda b: f"{b.get('tracked', 0)}/{b['samples']}" if b["mode"] == "stream" else ""),
        (
            "frames side by side",
            lambda b: f"-{b['overlap_ms']['p50']:.0f}" if b.get("overlap_ms", {}).get("p50") else "",
        ),
    ]
    if "vs" in report:
        rows.append(("speedup p50", lambda b: f"{b['speedup_p50']:.2f}x" if "speedup_p50" in b else ""))
    for title, fn in rows:
        table.add_row(title, *[fn(b) for b in blocks], "")
    return table


def print_report(report: dict[str, Any], console=None) -> None:
    """Print the table, the over-budget flags, the pinning and the data source."""
    from rich.console import Console

    console = console or Console()
    console.print(render_table(report))
    for b in report_blocks(report):
        for f in b["over_budget"]:
            console.print(
                f"[bold red]over budget[/] {b['label']} {b['mode']}: {f['stage']} p50 {f['p50']:.0f} ms "
                f"> {f['budget']:.0f} ms"
            )
        if b["failed"]:
            console.print(
                f"[yellow]{b['label']} {b['mode']}: {b['failed']} of {b['samples']} registrations failed[/] "
                f"(their later stages count as 0 ms): {b['failure_reasons']}"
            )
    if "vs" in report:
        a, o = report["label"], report["vs"]["label"]
        msg = f"speedup_p50 = {o} p50 / {a} p50 = {report['speedup_p50']:.2f} pairwise"
        if "stream" in report:
            msg += f", {report['stream']['speedup_p50']:.2f} stream"
        console.print(msg + f" (> 1: {a} is faster, < 1: {o} is faster)")
    p = report["pinning"]
    blas = ", ".join(f"{b['library']} {b['threads']}" for b in p["openblas"]) or "none loaded"
    console.print(
        f"pinned: CPUs {p['affinity']['cpus']} ({p['affinity']['note']}); ONNX Runtime intra-op "
        f"{p['onnxruntime']['intra_op_threads']}, inter-op 1; OpenBLAS: {blas}"
    )
    if "stream_data" in report:
        console.print(
            f"stream: {report['stream_data']}, each frame against its keyframe ({report['repeats']} "
            "passes, a fresh tracker each)"
        )
    console.print(
        f"data: {report['data']}; budgets: {report['budgets']['source'] or 'none'}; "
        f"peak RSS is per {report['peak_rss_scope']}"
    )
    load = report.get("load_average") or {}
    if load.get("before") is not None:
        console.print(
            f"system load average (1 min): {load['before']} before, {load['after']} after "
            "(other work on the box competes for the same CPUs)"
        )


def plot_profile(report: dict[str, Any], path: Path) -> Path:
    """PNG: stacked horizontal bars of the per-stage p50 (one per bundle and mode) + end-to-end CDFs."""
    from dinoreg_edge.core.plotting import headless_pyplot

    try:
        plt = headless_pyplot()
    except ImportError:
        raise InputError("--plot needs matplotlib (pip install matplotlib); it is not installed") from None

    blocks = report_blocks(report)
    names = _ordered_stages({n for b in blocks for n in b["stages"]})
    colours = plt.get_cmap("tab10")
    labels = [f"{b['label']}\n{b['mode']}" for b in blocks]
    fig, (ax_bar, ax_cdf) = plt.subplots(
        1, 2, figsize=(15, 2.2 + 1.0 * len(blocks)), gridspec_kw={"width_ratios": [1.7, 1]}
    )
    y = np.arange(len(blocks))[::-1]
    left = np.zeros(len(blocks))
    for k, n in enumerate(names):
        widths = np.array([b["stages"].get(n, {"p50": 0.0})["p50"] for b in blocks])
        ax_bar.barh(y, widths, left=left, color=colours(k % 10), label=n, edgecolor="white", linewidth=0.5)
        for yi, x0, w in zip(y, left, widths):
            if w > 0.07 * max(1.0, max(b["end_to_end_ms"]["p50"] for b in blocks)):
                ax_bar.text(x0 + w / 2, yi, f"{w:.0f}", ha="center", va="center", fontsize=8, color="white")
        left += widths
    for k, b in enumerate(blocks):
        ax_bar.text(
            left[k] * 1.01,
            y[k],
            f"e2e p50 {b['end_to_end_ms']['p50']:.0f} ms\n{b['fps']:.2f} fps",
            va="center",
            fontsize=8,
        )
    ax_bar.set_yticks(y, labels)
    ax_bar.set_xlabel("p50 latency per stage (ms)")
    ax_bar.set_xlim(0, left.max() * 1.25)
    ax_bar.legend(loc="upper center", bbox_to_anchor=(0.5, -0.18), ncol=min(5, len(names)), fontsize=8, frameon=False)
    ax_bar.set_title("per-stage p50 breakdown (stacked)")
    budget = report.get("budgets", {}).get("end_to_end_ms")
    for k, b in enumerate(blocks):
        v = np.sort(np.asarray(b["end_to_end_samples_ms"]))
        # empirical CDF: 0 before the fastest sample, 1 at the slowest
        ax_cdf.step(
            np.r_[v[0], v],
            np.r_[0.0, np.arange(1, len(v) + 1) / len(v)],
            where="post",
            label=labels[k].replace("\n", " "),
            linewidth=1.8,
        )
    if budget:
        ax_cdf.axvline(budget, color="red", linestyle="--", linewidth=1, label=f"budget {budget:.0f} ms")
    ax_cdf.set_xlabel("end-to-end latency (ms)")
    ax_cdf.set_ylabel("fraction of samples")
    ax_cdf.set_ylim(0, 1.05)
    ax_cdf.grid(alpha=0.3)
    ax_cdf.legend(fontsize=8, loc="lower right")
    ax_cdf.set_title(f"end-to-end CDF ({report['pairs']} pairs x {report['repeats']} repeats)")
    bundles = " vs ".join(
        dict.fromkeys(b["label"] + ("" if b["label"] == b["preset"] else f" ({b['preset']})") for b in blocks)
    )
    fig.suptitle(f"dinoreg-edge profile: {bundles} - {report['threads']} threads", fontsize=12)
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path
