"""``dinoreg-edge run DEPLOY.yaml``: stream frames through the runtime, register each frame against
the current keyframe, and write a TUM trajectory, per-frame results and a summary.

Robustness rules: a bad frame is logged, counted and skipped (the stream goes on); when processing
falls behind a live or real-time source only the latest frame is kept (the skipped ones are
counted); SIGINT / SIGTERM stop the stream cleanly and every output is flushed; outputs are
written line by line, a frame's lines all or none, so a crash loses at most the frame in flight.

Earlier runs are never lost: the output folder (``outputs.dir`` or ``--out``) must be empty or
absent, unless ``overwrite`` (``run --overwrite``) is given, which replaces the earlier run's
trajectory, frames, summary and recording there (other files in the folder are left alone). Even
then nothing is touched before the source has opened, so a wrong source path leaves the earlier
run whole. (:func:`run_stream`'s ``overwrite`` defaults to True for scripts that re-run into one
folder; the command line defaults to refusing.)

Every dropped frame is counted once, by cause, in the summary's ``dropped`` (see
:mod:`~dinoreg_edge.app.run_stats`) and has a ``frames.jsonl`` record with ``dropped: <cause>``
(one record with ``count: n`` where the source only counts its drops). The stream *fails*
(summary ``ok: false``, ``failure`` says why; ``run`` exits 1) when no frame was processed, when
the source is lost for good, or when an output cannot be written (disk full: ``stopped_by``
names the file). A configuration whose every frame would be bad (a source without colour for a
bundle with a visual branch, a source without a camera and no ``calibration``, a ``calibration``
that cannot be for the frames of a source that knows their size once open), ``source.options`` of
an unknown name or a wrong type, an output name that leaves the output folder and an output folder
that is a file or in use by another run are refused before the stream starts.

``calibration`` is matched to the frames' image size as ``register`` matches ``--intrinsics``
(:class:`~dinoreg_edge.runtime.intrinsics.ImageCalibration`): a file for a uniform resize of the
frames is scaled, one that cannot be for them is refused at start-up (replays and synthetic know
their frame size once open) or, for a source that does not, makes each frame that size a bad frame.
"""

from __future__ import annotations

import contextlib
import signal
import threading
import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from dinoreg_edge.app.deploy_config import DeployConfig
from dinoreg_edge.app.frame_feeder import LatestFrameFeeder
from dinoreg_edge.app.run_outputs import OutputError, RunOutputs, write_summary
from dinoreg_edge.app.run_stats import RunStats, SourceDrops
from dinoreg_edge.app.stream_session import StreamSession
from dinoreg_edge.core.paths import lock_exclusive, project_cache_dir, unlock
from dinoreg_edge.devices.registry import SourceType, get_source_type
from dinoreg_edge.errors import InputError

__all__ = ["LatestFrameFeeder", "RunStats", "make_source", "resolve_bundle", "run_stream"]

UNTRAINED_PREFIX = "untrained:"


def _release_freed_memory() -> Callable[[], None]:
    """glibc's ``malloc_trim``: per-frame buffers of varying size are freed but glibc keeps the pages,
    so a long stream's RSS drifts with the largest frames seen; trimming after each frame keeps RSS
    equal to what is really in use (a no-op where glibc is absent)."""
    try:
        import ctypes

        libc = ctypes.CDLL("libc.so.6")
        return lambda: libc.malloc_trim(0)
    except (OSError, AttributeError):
        return lambda: None


def resolve_bundle(config: DeployConfig, say: Callable[[str], None] = print) -> Path:
    """The bundle folder; ``untrained:<preset>`` exports a fixed-seed random-weight bundle once (needs torch)
    into the project's cache folder (:func:`~dinoreg_edge.core.paths.project_cache_dir`) — a stand-in
    until a trained default model is committed."""
    spec = config.bundle
    if not spec.startswith(UNTRAINED_PREFIX):
        path = config.resolve(spec)
        if not (path / "manifest.json").is_file():
            raise InputError(f"bundle: {path} is not a bundle folder (no manifest.json)")
        return path
    preset = spec[len(UNTRAINED_PREFIX) :] or "tiny"
    path = project_cache_dir() / f"untrained-{preset}-seed0"
    if not (path / "manifest.json").is_file():
        try:
            from dinoreg_edge.export.command import run_export
        except ImportError as exc:
            raise InputError(
                f"bundle '{spec}' must be exported first and this install has no PyTorch ({exc}); "
                "point 'bundle' at an exported bundle folder"
            ) from None
        say(f"exporting an UNTRAINED (random-weight, seed 0) '{preset}' bundle to {path} (once)...")
        run_export(None, path, preset, None, True, 0, None, 1)
    return path


def make_source(config: DeployConfig):
    """Build the configured :class:`~dinoreg_edge.devices.base.FrameSource` (unopened) from the source registry.

    ``source.options`` are validated by the source type's options model first (an unknown key or a
    value of the wrong type is an :class:`InputError` naming ``source.options.<key>`` and what was
    expected); a value the constructor refuses is an InputError naming the source. ``calibration`` is handed to a replay
    reader through its camera keyword (:attr:`SourceType.camera_option`), so it overrides the
    recording's own intrinsics for every source type (live ones get it per frame).
    """
    s = config.source
    source_type = get_source_type(s.type)
    if source_type.needs_path and s.path is None:
        raise InputError(f"source.path is required for source type '{s.type}'")
    options = source_type.check_options(s.options)
    if config.calibration is not None and source_type.camera_option is not None:
        if source_type.camera_option in options:
            raise InputError(
                f"calibration and source.options.{source_type.camera_option} both give the camera; keep one"
            )
        # the override reaches the reader itself: a recording without intrinsics opens with these
        options[source_type.camera_option] = str(config.resolve(config.calibration))
    try:
        return source_type.create(config.resolve(s.path) if s.path is not None else None, **options)
    except (TypeError, ValueError) as exc:  # InputError is a ValueError: a source's own message, made one line
        message = str(exc)
        key = next((k for k in s.options if message.startswith((f"{k}:", f"{k} "))), None)
        raise InputError(
            f"source.options.{message}" if key is not None else f"source '{s.type}' (source.options): {message}"
        ) from None


def _check_source_fits_bundle(config: DeployConfig, source_type: SourceType, registrar: Any, bundle: Path) -> None:
    """Refuse a configuration whose every frame would be a bad frame, before the stream starts."""
    if not source_type.color and getattr(registrar.spec, "has_visual", False):
        raise InputError(
            f"source.type '{source_type.name}' gives frames without a colour image, but the bundle "
            f"{bundle} has a visual branch that needs one: use a geometry-only bundle "
            "(preset 'geometric') or a source with a camera"
        )
    if not source_type.camera and config.calibration is None:
        raise InputError(
            f"calibration: source.type '{source_type.name}' frames carry no camera calibration; "
            "set 'calibration' in deploy.yaml to the camera the points are projected into"
        )


def check_out_dir(out: Path, what: str, overwrite: bool) -> None:
    """Refuse an output folder that is a file, or that holds anything (an earlier run) unless ``overwrite``."""
    if out.exists() and not out.is_dir():
        raise InputError(f"{what} {out} is a file; expected an output folder (absent, or empty)")
    parent = next((p for p in out.parents if p.exists()), None)
    if parent is not None and not parent.is_dir():
        raise InputError(f"{what} {out}: {parent} is a file, so the output folder cannot be created there")
    if not overwrite and out.is_dir():
        names = sorted(p.name for p in out.iterdir())
        if names:
            shown = ", ".join(names[:5]) + (f" and {len(names) - 5} more" if len(names) > 5 else "")
            raise InputError(
                f"{what} {out} is not empty ({shown}): a run never replaces an earlier one; "
                "choose a new folder (--out DIR) or pass --overwrite to replace its outputs"
            )


def _lock_out_dir(out: Path, what: str, overwrite: bool) -> int | None:
    """Create the output folder and lock it for the run's lifetime (the lock's descriptor): a second
    run into it is refused. Checked again under the lock: another run may have filled it meanwhile."""
    try:
        out.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise InputError(f"{what} {out}: cannot create the folder ({exc.strerror or exc})") from None
    busy = f"{what} {out}: another run is writing to it; wait for it to end or choose another folder"
    lock = lock_exclusive(out, busy)
    try:
        check_out_dir(out, what, overwrite)
    except BaseException:
        unlock(lock)
        raise
    return lock


def _keep_latest(config: DeployConfig) -> bool:
    """Whether only the newest frame is kept when processing falls behind (live or real-time sources)."""
    live = get_source_type(config.source.type).live or bool(config.source.options.get("realtime"))
    return {"always": True, "never": False, "auto": live}[config.runtime.keep_latest_only]


def _load_calibration(config: DeployConfig):
    """deploy.yaml's ``calibration``, matched to each frame's image size (scaled for a uniform resize)."""
    if config.calibration is None:
        return None
    from dinoreg_edge.runtime.intrinsics import ImageCalibration

    return ImageCalibration(config.resolve(config.calibration))


def _check_calibration_fits(source: Any, calibration: Any) -> None:
    """Refuse a calibration that cannot be for the opened source's frames, where the source knows their
    size (replays, synthetic); other sources' frames are matched one by one (a misfit is a bad frame)."""
    size = getattr(getattr(source, "camera", None), "image_size", None)
    if calibration is not None and size is not None:
        calibration.camera_for(size)


def _make_recorder(config: DeployConfig, out: Path):
    """The opened recorder of ``outputs.record`` (a new recording: it refuses a folder with recorded frames)."""
    if not config.outputs.record:
        return None
    from dinoreg_edge.app.deploy_config import RECORDING_DIR
    from dinoreg_edge.devices.recorder import Recorder

    return Recorder(out / RECORDING_DIR, resume=False).open()


@contextlib.contextmanager
def _stop_on_signals(stop: threading.Event, stats: RunStats) -> Iterator[None]:
    """SIGINT / SIGTERM set ``stop`` (the stream ends after the frame in flight and flushes its outputs)."""
    previous = {}

    def handle(signum, _frame):
        stats.stopped_by = signal.Signals(signum).name
        stop.set()

    if threading.current_thread() is threading.main_thread():
        for sig in (signal.SIGINT, signal.SIGTERM):
            previous[sig] = signal.signal(sig, handle)
    try:
        yield
    finally:
        for sig, handler in previous.items():
            signal.signal(sig, handler)


@dataclass
class _Run:
    """One run's open parts: the source, the outputs, the recorder and the stream session."""

    bundle: Any
    out: Path
    source: Any
    outputs: RunOutputs
    recorder: Any
    session: StreamSession
    stats: RunStats
    lock: int | None  # the output folder's (run_stream releases it once the summary is written)


def run_stream(
    config: DeployConfig,
    max_frames: int | None = None,
    out_dir: Path | None = None,
    say: Callable[[str], None] = print,
    on_frame: Callable[[int], None] | None = None,
    overwrite: bool = True,
) -> dict[str, Any]:
    """Run the deployment; returns the summary (also written to ``outputs.summary``).

    Args:
        out_dir: output folder instead of ``outputs.dir``.
        overwrite: replace an earlier run in the output folder; False refuses a non-empty folder
            (:class:`InputError`), as ``run`` does without ``--overwrite``.

    Raises:
        InputError for bad input, before any output is touched. Once the stream has started,
        failures (source lost, disk full, no frame processed) end in the summary (``ok: false``).
    """
    out = out_dir if out_dir is not None else config.resolve(config.outputs.dir)
    what = "--out" if out_dir is not None else "outputs.dir"
    check_out_dir(out, what, overwrite)
    run = _start(config, out, what, overwrite, say)
    try:
        stop = threading.Event()
        with _stop_on_signals(stop, run.stats):
            t_start = time.perf_counter()
            feeder = LatestFrameFeeder(run.source, stop) if _keep_latest(config) else None
            drops = SourceDrops(run.source, feeder)
            outputs_ok = True
            try:
                outputs_ok = _stream_frames(run, feeder, drops, stop, max_frames, on_frame)
            finally:
                stop.set()
                run.stats.wall_s = time.perf_counter() - t_start
                _close(run, feeder, drops, outputs_ok)
        return _summary(run, config, say)
    finally:
        unlock(run.lock)


def _start(config: DeployConfig, out: Path, what: str, overwrite: bool, say: Callable[[str], None]) -> _Run:
    """Load the bundle, open the source, lock the output folder (``what`` names it), then open the
    outputs; anything raised here (bad input, Ctrl-C) closes what was opened and leaves the output
    folder as it was."""
    from dinoreg_edge.runtime.pipeline import Registrar
    from dinoreg_edge.runtime.stream import KeyframePolicy, StreamRegistrar

    source_type = get_source_type(config.source.type)
    source = make_source(config)
    outputs = recorder = lock = None
    try:
        bundle = resolve_bundle(config, say)
        registrar = Registrar(bundle, config.runtime)
        _check_source_fits_bundle(config, source_type, registrar, bundle)
        calibration, stats = _load_calibration(config), RunStats()
        source.open()
        _check_calibration_fits(source, calibration)
        lock = _lock_out_dir(out, what, overwrite)
        outputs = RunOutputs(out, config.outputs, overwrite)  # only now: an earlier run's files are replaced
        recorder = _make_recorder(config, out)
        stream = StreamRegistrar(registrar, KeyframePolicy.from_config(config.keyframe), capacity=3)
        session = StreamSession(stream, stats, config.runtime.latency_budget_ms, calibration, recorder)
    except BaseException:
        try:
            source.close()
        finally:
            if recorder is not None:
                recorder.close()
            if outputs is not None:
                with contextlib.suppress(OutputError):
                    outputs.close()
            unlock(lock)
        raise
    return _Run(bundle, out, source, outputs, recorder, session, stats, lock)


def _stream_frames(run: _Run, feeder, drops, stop: threading.Event, max_frames, on_frame) -> bool:
    """Each frame through the session into the outputs until the source ends, ``stop`` is set or
    ``max_frames`` came in; False when an output could not be written (the run stopped there)."""
    stats, trim, written = run.stats, _release_freed_memory(), True
    frames = iter(feeder if feeder is not None else run.source)
    while not stop.is_set() and (max_frames is None or stats.frames_in < max_frames):
        frame = _next_frame(frames, stats)
        if frame is None or stop.is_set():
            break
        written = _process_frame(run, frame, drops)
        if not written:
            break
        trim()
        if on_frame is not None:
            on_frame(stats.frames_in)
    if feeder is not None and feeder.error is not None and not isinstance(feeder.error, GeneratorExit):
        stats.fail(f"source lost: {type(feeder.error).__name__}: {feeder.error}")
    return written


def _next_frame(frames: Iterator[Any], stats: RunStats) -> Any:
    """The source's next frame, or None when it ended or was lost (a reconnect gave up, a recording broke)."""
    try:
        return next(frames)
    except StopIteration:
        return None
    except Exception as exc:
        stats.fail(f"source lost: {type(exc).__name__}: {exc}")
        return None


def _process_frame(run: _Run, frame: Any, drops: SourceDrops) -> bool:
    """One frame registered and written with the drops before it; False on an output error (disk
    full: nothing of this frame landed, its counts are undone)."""
    stats = run.stats
    before, poses, dropped = stats.snapshot(), [], drops.records()  # drops before this frame came
    try:
        record = run.session.process(frame, lambda ts, T: poses.append((ts, T)))
        run.outputs.write_frame(dropped + [record], poses[-1] if poses else None)
    except OutputError as exc:
        stats.restore(before)
        stats.frames_in, stats.unwritten = stats.frames_in + 1, stats.unwritten + 1
        stats.fail(f"output error: {exc}")
        return False
    return True


def _close(run: _Run, feeder, drops: SourceDrops, outputs_ok: bool) -> None:
    """Close the source, write the last drops, close the outputs and the recorder (each even when
    the one before fails)."""
    stats = run.stats
    if feeder is not None:
        stats.skipped_latest = feeder.skipped
    try:
        run.source.close()
    finally:
        stats.source_stats = dict(getattr(run.source, "stats", lambda: {})())
        try:
            last_drops = drops.final_records()  # the drops after the last frame
            if outputs_ok:
                run.outputs.write_frame(last_drops)
            run.outputs.close()
        except OutputError as exc:
            if stats.failure is None:
                stats.fail(f"output error: {exc}")
        finally:
            if run.recorder is not None and hasattr(run.recorder, "close"):
                run.recorder.close()


def _summary(run: _Run, config: DeployConfig, say: Callable[[str], None]) -> dict[str, Any]:
    """The run's summary, written to ``outputs.summary`` (a write error is said, the summary still returned)."""
    summary = {"bundle": str(run.bundle), "source": config.source.type, "out": str(run.out), **run.stats.to_json()}
    try:
        write_summary(run.out / config.outputs.summary, summary)
    except OutputError as exc:  # the stream's outputs are in place; say why the summary is not
        summary.update(ok=False, failure=summary["failure"] or f"output error: {exc}")
        say(f"summary not written: {exc}")
    return summary
