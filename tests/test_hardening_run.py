"""M8 hardening of ``dinoreg-edge run``: earlier runs are never lost, a full disk stops the stream
cleanly, exit codes say whether the stream worked, bad input is one line, every dropped frame is
counted once by cause."""

from __future__ import annotations

import errno
import json
from pathlib import Path

import numpy as np
import pytest
import yaml
from typer.testing import CliRunner

import dinoreg_edge.app.run as run_mod
import dinoreg_edge.app.run_outputs as run_outputs
from dinoreg_edge.app.deploy_config import load_deploy_config
from dinoreg_edge.cli import app
from dinoreg_edge.cli.errors import EXIT_BAD_INPUT, EXIT_FAILED, EXIT_OK
from dinoreg_edge.devices.base import Frame, FrameSource
from dinoreg_edge.errors import InputError

SYNTHETIC = {"type": "synthetic", "options": {"num_frames": 3, "seed": 3, "width": 160, "height": 120}}


def _deploy(tmp_path: Path, bundle: Path | str, **overrides) -> Path:
    cfg = {"bundle": str(bundle), "source": SYNTHETIC, "outputs": {"dir": str(tmp_path / "out")}}
    cfg.update(overrides)
    path = tmp_path / "deploy.yaml"
    path.write_text(yaml.safe_dump(cfg))
    return path


def _run(*args) -> object:
    return CliRunner().invoke(app, ["run", *map(str, args)])


def _one_error_line(result, says: str) -> str:
    assert "Traceback" not in result.output, result.output
    errors = [line for line in result.stderr.splitlines() if line.startswith("error: ")]
    assert len(errors) == 1 and says in errors[0], result.output
    return errors[0]


def _records(out: Path) -> list[dict]:
    return [json.loads(line) for line in (out / "frames.jsonl").read_text().splitlines()]


def _snapshot(out: Path) -> dict[str, str]:
    return {p.name: p.read_text() for p in sorted(out.iterdir()) if p.is_file()}


def _synthetic_frames(n: int, seed: int = 1) -> list[Frame]:
    from dinoreg_edge.devices.synthetic import SyntheticSource

    return list(SyntheticSource(num_frames=n, seed=seed, width=160, height=120))


def _zero_depth(f: Frame) -> Frame:
    return Frame(index=f.index, timestamp=f.timestamp, color=f.color, depth=np.zeros_like(f.depth), camera=f.camera)


class _ListSource(FrameSource):
    """Yields the given frames; ``then`` is raised after them (a device lost for good)."""

    name = "list"

    def __init__(self, frames: list[Frame], then: BaseException | None = None) -> None:
        super().__init__()
        self.frames, self.then = frames, then

    def _frames(self):
        yield from self.frames
        if self.then is not None:
            raise self.then


# -- item 1 --------------------------------------------------------------------------------------


def test_item1_a_failed_run_never_wipes_the_previous_outputs(tmp_path, tiny_bundle):
    bundle, _ = tiny_bundle
    out = tmp_path / "out"
    first = _run(_deploy(tmp_path, bundle), "--json")
    assert first.exit_code == EXIT_OK, first.output
    before = _snapshot(out)
    assert len(before["trajectory.txt"].splitlines()) == 3 and json.loads(before["summary.json"])["processed"] == 3

    # the same folder again: refused, untouched
    again = _run(_deploy(tmp_path, bundle))
    assert again.exit_code == EXIT_BAD_INPUT
    _one_error_line(again, "--overwrite")
    assert _snapshot(out) == before

    # --overwrite, but a typo in the source path: the source does not open, the old run stays whole
    typo = _deploy(tmp_path, bundle, source={"type": "3dmatch", "path": str(tmp_path / "no-such-scan")})
    failed = _run(typo, "--overwrite")
    assert failed.exit_code == EXIT_BAD_INPUT
    _one_error_line(failed, "no-such-scan")
    assert _snapshot(out) == before

    # --overwrite with a source that opens: replaced, and everything in the folder is this run's
    replaced = _run(_deploy(tmp_path, bundle), "--overwrite", "--max-frames", "2")
    assert replaced.exit_code == EXIT_OK, replaced.output
    now = _snapshot(out)
    assert len(now["trajectory.txt"].splitlines()) == 2 == len(now["frames.jsonl"].splitlines())
    assert json.loads(now["summary.json"])["processed"] == 2

    # a new folder needs nothing
    fresh = _run(_deploy(tmp_path, bundle), "--out", tmp_path / "second", "--max-frames", "1")
    assert fresh.exit_code == EXIT_OK and (tmp_path / "second" / "summary.json").is_file()


# -- item 6 --------------------------------------------------------------------------------------


class _Disk:
    """A disk with ``free`` bytes left, shared by every file opened on it."""

    def __init__(self, free: int) -> None:
        self.free = free


class _FullingFile:
    """A real unbuffered file that, like write(2) on a filling disk, writes short once and then raises ENOSPC."""

    def __init__(self, path: Path, disk: _Disk) -> None:
        self.f, self.disk = open(path, "wb", buffering=0), disk

    def write(self, data) -> int:
        data = bytes(data)
        if self.disk.free <= 0:
            raise OSError(errno.ENOSPC, "No space left on device")
        n = min(len(data), self.disk.free)
        self.disk.free -= n
        return self.f.write(data[:n])

    def __getattr__(self, name):  # tell, seek, truncate, fileno, close, closed
        return getattr(self.f, name)


def test_item6_disk_full_stops_cleanly_with_whole_lines_a_summary_and_exit_1(tmp_path, tiny_bundle, monkeypatch):
    # unit: a frame's record and pose land together or not at all
    disk = _Disk(free=400)
    monkeypatch.setattr(run_outputs, "_open_output", lambda path: _FullingFile(path, disk))
    config = load_deploy_config(_deploy(tmp_path, "b"))
    outputs = run_outputs.RunOutputs(tmp_path / "unit", config.outputs)
    outputs.write_frame([{"index": 0, "pad": "x" * 150}], (0.0, np.eye(4)))  # ~180 + 83 bytes: fits
    with pytest.raises(run_outputs.OutputError, match="No space left on device"):
        outputs.write_frame([{"index": 1, "pad": "x" * 150}], (0.1, np.eye(4)))
    outputs.close()
    assert [json.loads(x)["index"] for x in (tmp_path / "unit" / "frames.jsonl").read_text().splitlines()] == [0]
    assert len((tmp_path / "unit" / "trajectory.txt").read_text().splitlines()) == 1

    # the run: stops at the full disk, says so in the summary, exits 1; the files stay consistent
    bundle, _ = tiny_bundle
    disk.free = 1500
    source = {"type": "synthetic", "options": {"num_frames": 8, "seed": 3, "width": 160, "height": 120}}
    result = _run(_deploy(tmp_path, bundle, source=source), "--json")
    assert result.exit_code == EXIT_FAILED, result.output
    _one_error_line(result, "No space left on device")
    out = tmp_path / "out"
    summary = json.loads((out / "summary.json").read_text())
    assert json.loads(result.stdout) == summary
    assert summary["stopped_by"].startswith("output error") and "No space left on device" in summary["stopped_by"]
    assert summary["ok"] is False and summary["dropped"]["unwritten"] == 1
    records = _records(out)  # every line parses: no torn line
    trajectory = (out / "trajectory.txt").read_text().splitlines()
    assert all(len(line.split()) == 8 for line in trajectory)
    assert len(trajectory) == len(records) == summary["processed"] >= 1
    assert summary["frames_in"] == summary["processed"] + 1 < 8


# -- item 7b -------------------------------------------------------------------------------------


def test_item7b_exit_codes_say_whether_the_stream_worked(tmp_path, tiny_bundle, monkeypatch):
    from dinoreg_edge.devices.lidar import LidarError

    bundle, _ = tiny_bundle
    frames = _synthetic_frames(3)

    # every frame bad: nothing processed -> 1, with a summary that says so
    monkeypatch.setattr(run_mod, "make_source", lambda config: _ListSource([_zero_depth(f) for f in frames]))
    result = _run(_deploy(tmp_path, bundle), "--out", tmp_path / "bad")
    assert result.exit_code == EXIT_FAILED, result.output
    _one_error_line(result, "no frame was processed")
    summary = json.loads((tmp_path / "bad" / "summary.json").read_text())
    assert summary["ok"] is False and summary["processed"] == 0 and summary["dropped"]["bad_frame"] == 3

    # the source lost for good after two frames -> 1 (the two frames are kept)
    lost = LidarError("/dev/ttyUSB0: LiDAR did not come back after 3 attempts")
    monkeypatch.setattr(run_mod, "make_source", lambda config: _ListSource(frames[:2], then=lost))
    result = _run(_deploy(tmp_path, bundle), "--out", tmp_path / "lost")
    assert result.exit_code == EXIT_FAILED, result.output
    _one_error_line(result, "did not come back")
    summary = json.loads((tmp_path / "lost" / "summary.json").read_text())
    assert summary["stopped_by"].startswith("source lost") and summary["processed"] == 2
    assert len((tmp_path / "lost" / "trajectory.txt").read_text().splitlines()) == 2
    monkeypatch.undo()

    # a LiDAR source (no colour) for a bundle with a visual branch: refused up front, as bad input
    lidar = {"type": "serial_lidar", "options": {"port": str(tmp_path / "ttyNONE")}}
    result = _run(_deploy(tmp_path, bundle, source=lidar, calibration="camera.yaml"), "--out", tmp_path / "lidar")
    assert result.exit_code == EXIT_BAD_INPUT, result.output
    _one_error_line(result, "colour")
    assert not (tmp_path / "lidar").exists()

    # a stream that worked -> 0
    result = _run(_deploy(tmp_path, bundle), "--out", tmp_path / "good", "--max-frames", "2")
    assert result.exit_code == EXIT_OK, result.output


# -- item 8 --------------------------------------------------------------------------------------


@pytest.mark.parametrize("case", ["unknown option", "baudrate", "--out file", "outputs.dir file", "ctrl-c"])
def test_item8_bad_run_input_is_one_line_not_a_traceback(tmp_path, monkeypatch, case):
    (tmp_path / "a-file").write_text("not a folder\n")
    args, says, code = [], None, EXIT_BAD_INPUT
    if case == "unknown option":
        deploy = _deploy(tmp_path, "nowhere", source={"type": "synthetic", "options": {"num_frame": 3}})
        says = "source.options.num_frame"
    elif case == "baudrate":
        deploy = _deploy(
            tmp_path, "nowhere", source={"type": "serial_lidar", "options": {"port": "/dev/ttyUSB9", "baudrate": -5}}
        )
        says = "source.options.baudrate: expected a positive integer"
    elif case == "--out file":
        deploy, args, says = _deploy(tmp_path, "nowhere"), ["--out", tmp_path / "a-file"], "--out"
    elif case == "outputs.dir file":
        deploy, says = _deploy(tmp_path, "nowhere", outputs={"dir": str(tmp_path / "a-file")}), "outputs.dir"
    else:

        def interrupted(*a, **k):
            raise KeyboardInterrupt

        monkeypatch.setattr(run_mod, "resolve_bundle", interrupted)
        deploy, says, code = _deploy(tmp_path, "nowhere"), "interrupted", 130
    result = _run(deploy, *args)
    assert result.exit_code == code, (result.output, result.exception)
    line = _one_error_line(result, says)
    if case == "unknown option":
        assert "accepted: num_frames, seed" in line
    if case in ("--out file", "outputs.dir file"):
        assert "is a file" in line
    assert not (tmp_path / "out").exists()


# -- item 12 -------------------------------------------------------------------------------------


@pytest.mark.parametrize(
    "outputs, field",
    [
        ({"trajectory": "run.txt", "frames": "run.txt"}, "outputs.frames"),
        ({"summary": "trajectory.txt"}, "outputs.summary"),
        ({"frames": "log.jsonl", "summary": "./log.jsonl"}, "outputs.summary"),
    ],
)
def test_item12_outputs_must_name_distinct_files(tmp_path, outputs, field):
    with pytest.raises(InputError, match=rf"field '{field}'.*same file"):
        load_deploy_config(_deploy(tmp_path, "b", outputs={"dir": "out", **outputs}))


# -- item 13 -------------------------------------------------------------------------------------


def test_item13_rerun_with_record_never_appends_to_the_old_recording(tmp_path, tiny_bundle):
    from dinoreg_edge.devices.replay.threedmatch import read_timestamps_file

    bundle, _ = tiny_bundle
    deploy = _deploy(tmp_path, bundle, outputs={"dir": str(tmp_path / "out"), "record": True})
    stamps = tmp_path / "out" / "recording" / "timestamps.txt"
    assert _run(deploy).exit_code == EXIT_OK
    first = stamps.read_text()
    assert len(read_timestamps_file(stamps)) == 3

    result = _run(deploy)  # refused: the recording (and the run) would be mixed with the new one
    assert result.exit_code == EXIT_BAD_INPUT
    _one_error_line(result, "--overwrite")
    assert stamps.read_text() == first

    result = _run(deploy, "--overwrite", "--max-frames", "2")
    assert result.exit_code == EXIT_OK, result.output
    listed = read_timestamps_file(stamps)
    assert [n for n, _ in listed] == [0, 1] and listed[0][1] == 0.0  # a new recording, not appended


# -- item 14 -------------------------------------------------------------------------------------


class _LossySource(FrameSource):
    """Frames with every kind of source-side drop: undecodable ones (skip_bad), device gaps, a bad frame."""

    name = "lossy"

    def __init__(self, frames: list[Frame]) -> None:
        super().__init__()
        self.frames = frames

    def _frames(self):
        yield self.frames[0]
        for k in range(4):
            self.skip_bad(f"frame {10 + k}", "truncated PNG", 10 + k)
        yield self.frames[1]
        self.dropped_frames += 2  # a sequence-number gap of two frames
        yield _zero_depth(self.frames[2])
        self.skip_bad("frame 20", "missing depth file", 20)
        yield self.frames[3]


class _FastSource(FrameSource):
    """The same few frames as fast as they can be yielded (processing falls behind: stale frames)."""

    name = "fast"

    def __init__(self, frames: list[Frame], n: int) -> None:
        super().__init__()
        self.frames, self.n = frames, n

    def _frames(self):
        for i in range(self.n):
            f = self.frames[i % len(self.frames)]
            yield Frame(index=i, timestamp=i / 30, color=f.color, depth=f.depth, camera=f.camera)


def _dropped_in_records(records: list[dict]) -> dict[str, int]:
    counts: dict[str, int] = {}
    for r in records:
        if "dropped" in r:
            counts[r["dropped"]] = counts.get(r["dropped"], 0) + r.get("count", 1)
    return counts


def test_item14_every_dropped_frame_is_counted_once_by_cause(tmp_path, tiny_bundle, monkeypatch):
    bundle, _ = tiny_bundle
    frames = _synthetic_frames(4)
    monkeypatch.setattr(run_mod, "make_source", lambda config: _LossySource(frames))
    result = _run(_deploy(tmp_path, bundle), "--out", tmp_path / "lossy")
    assert result.exit_code == EXIT_OK, result.output
    assert "8 dropped" in result.stdout  # not "1 bad"
    summary = json.loads((tmp_path / "lossy" / "summary.json").read_text())
    assert summary["dropped"] == {
        "bad_frame": 1,
        "error": 0,
        "unwritten": 0,
        "source_skipped": 5,
        "source_lost": 2,
        "stale": 0,
    }
    assert summary["dropped_total"] == 8 and summary["processed"] == 3
    records = _records(tmp_path / "lossy")
    assert _dropped_in_records(records) == {k: v for k, v in summary["dropped"].items() if v}
    skipped = [r for r in records if r.get("dropped") == "source_skipped"]
    assert [r["index"] for r in skipped] == [10, 11, 12, 13, 20]  # one key for every frame (M14 item 21a)
    assert skipped[0]["reason"] == "frame 10: truncated PNG"
    # in stream order: the four undecodable frames come between frames 0 and 1
    order = [r.get("index") if "dropped" not in r else r["dropped"] for r in records]
    assert order[:6] == [0, "source_skipped", "source_skipped", "source_skipped", "source_skipped", 1]

    # stale frames of a source faster than processing: one record each, with index and timestamp
    monkeypatch.setattr(run_mod, "make_source", lambda config: _FastSource(frames, 200))
    deploy = _deploy(tmp_path, bundle, runtime={"keep_latest_only": "always"})
    result = _run(deploy, "--out", tmp_path / "fast")
    assert result.exit_code == EXIT_OK, result.output
    summary = json.loads((tmp_path / "fast" / "summary.json").read_text())
    records = _records(tmp_path / "fast")
    assert summary["dropped"]["stale"] == summary["skipped_latest"] > 0
    assert _dropped_in_records(records) == {k: v for k, v in summary["dropped"].items() if v}
    processed = sorted(r["index"] for r in records if "dropped" not in r)
    stale = sorted(r["index"] for r in records if r.get("dropped") == "stale" and "index" in r)
    assert not set(processed) & set(stale) and len(processed) == summary["processed"]
