"""The files ``run`` writes: the TUM trajectory and ``frames.jsonl`` line by line, and ``summary.json`` at the end.

A frame's lines (its ``frames.jsonl`` records and its trajectory line) land together or not at all:
each file gets one ``write`` of whole lines per frame (unbuffered), and when one fails (disk full) both are
truncated back to where the frame began and :class:`OutputError` stops the stream. So a crash loses
at most the frame in flight, and the files never hold a torn line or a pose without its record.
:meth:`RunOutputs.close` fsyncs them; ``summary.json`` is written to a temporary file and renamed.
"""

from __future__ import annotations

import contextlib
import json
import os
import shutil
from pathlib import Path
from typing import Any, BinaryIO

import numpy as np

from dinoreg_edge.app.deploy_config import RECORDING_DIR, OutputsConfig
from dinoreg_edge.core.paths import check_output_file
from dinoreg_edge.errors import InputError

OUTPUT_FIELDS = ("trajectory", "frames", "summary")  # the files of outputs.<field>, all in the output folder


class OutputError(Exception):
    """An output file could not be written (disk full, I/O error): the stream stops and ``run`` exits 1."""


def _open_output(path: Path) -> BinaryIO:
    """A run output, truncated, unbuffered: every ``write`` goes straight to the file (replaceable in tests)."""
    return open(path, "wb", buffering=0)


def _write_all(f: BinaryIO, data: bytes) -> None:
    """One ``write`` of whole lines; a short write (the disk filling up) is continued, and then raises."""
    view = memoryview(data)
    while view:
        n = f.write(view)
        view = view[n:]


def tum_line(timestamp: float, T: np.ndarray) -> str:
    """One TUM trajectory line: ``timestamp tx ty tz qx qy qz qw``."""
    from scipy.spatial.transform import Rotation

    q = Rotation.from_matrix(T[:3, :3]).as_quat()  # x, y, z, w
    t = T[:3, 3]
    return f"{timestamp:.6f} {t[0]:.6f} {t[1]:.6f} {t[2]:.6f} {q[0]:.8f} {q[1]:.8f} {q[2]:.8f} {q[3]:.8f}\n"


class RunOutputs:
    """The trajectory and the per-frame log of one run, in ``out`` (created here).

    Open it only once the source is open: opening truncates the files of an earlier run. With
    ``overwrite`` the earlier run's summary and recording (``out/recording``, when it is a recorder's
    folder) are removed as well, so nothing of it is left to be taken for this run's.
    """

    def __init__(self, out: Path, outputs: OutputsConfig, overwrite: bool = False) -> None:
        try:
            out.mkdir(parents=True, exist_ok=True)
        except OSError as exc:
            raise InputError(f"outputs.dir {out}: cannot create the folder ({exc.strerror or exc})") from None
        check_output_paths(out, outputs)
        if overwrite:
            remove_previous_run(out, outputs)
        self.paths = {"trajectory": out / outputs.trajectory, "frames": out / outputs.frames}
        self._files: dict[str, BinaryIO] = {}
        try:
            for name, path in self.paths.items():
                self._files[name] = _open_output(path)
        except OSError as exc:
            with contextlib.suppress(OutputError):
                self.close()
            raise InputError(f"outputs.{name}: cannot write {path} ({exc.strerror or exc})") from None
        self.trajectory, self.frames = self._files["trajectory"], self._files["frames"]

    def write_frame(self, records: list[dict[str, Any]], pose: tuple[float, np.ndarray] | None = None) -> None:
        """A frame's ``frames.jsonl`` records and (``(timestamp, T_world)``) its trajectory line, all or nothing.

        Raises:
            OutputError naming the file, with both files truncated back to where this frame began.
        """
        lines = [(self.frames, "".join(json.dumps(r) + "\n" for r in records).encode())]
        if pose is not None:
            lines.append((self.trajectory, tum_line(*pose).encode()))
        starts = [(f, f.tell()) for f, _ in lines]
        written = None
        try:
            for f, data in lines:
                written = f
                _write_all(f, data)
        except OSError as exc:
            for f, start in starts:  # shrinking a file needs no space: this works on a full disk
                with contextlib.suppress(OSError):
                    f.truncate(start)
                    f.seek(start)
            name = next(n for n, f in self._files.items() if f is written)
            raise OutputError(f"{self.paths[name]}: {exc.strerror or exc}") from None

    def write_pose(self, timestamp: float, T_world: np.ndarray) -> None:
        self.write_frame([], (timestamp, T_world))

    def write_record(self, record: dict[str, Any]) -> None:
        self.write_frame([record])

    def close(self) -> None:
        """fsync and close both files; :class:`OutputError` if the data may not have reached the disk."""
        failed = None
        for name, f in self._files.items():
            try:
                if not f.closed:
                    os.fsync(f.fileno())
            except OSError as exc:
                failed = failed or f"{self.paths[name]}: {exc.strerror or exc}"
            finally:
                with contextlib.suppress(OSError):
                    f.close()
        if failed:
            raise OutputError(failed)


def check_output_paths(out: Path, outputs: OutputsConfig) -> None:
    """Each output's path, checked before the stream starts (the summary is written only at its end):
    inside ``out`` also through links, not a folder, its folder created now and writable.

    Raises:
        InputError naming ``outputs.<field>``.
    """
    root = out.resolve()
    for field in OUTPUT_FIELDS:
        path = out / getattr(outputs, field)
        if not path.resolve().is_relative_to(root):
            raise InputError(
                f"outputs.{field} {path}: leads out of the output folder {out} (through a link); "
                "expected a file inside it"
            )
        check_output_file(path, f"outputs.{field}")
        if not os.access(path.parent, os.W_OK):
            raise InputError(f"outputs.{field} {path}: its folder {path.parent} is not writable")


def remove_previous_run(out: Path, outputs: OutputsConfig) -> None:
    """Delete what an earlier run left in ``out`` under this configuration's names (``--overwrite``).

    The recording folder is removed only when it is a recorder's (it has ``timestamps.txt``) or empty;
    other files in ``out`` are left alone.
    """
    from dinoreg_edge.devices.replay.threedmatch import TIMESTAMPS_FILE

    recording = out / RECORDING_DIR
    ours = recording.is_dir() and ((recording / TIMESTAMPS_FILE).is_file() or not any(recording.iterdir()))
    if recording.exists() and not ours and outputs.record:  # refused before anything is deleted
        raise InputError(
            f"{recording} exists and is not a recording of this tool (no {TIMESTAMPS_FILE}); "
            "refusing to delete it: move it away or choose another output folder"
        )
    for name in (outputs.trajectory, outputs.frames, outputs.summary):
        path = out / name
        if path.is_file() or path.is_symlink():
            path.unlink()
    if ours:
        shutil.rmtree(recording)


def write_summary(path: Path, summary: dict[str, Any]) -> None:
    """Write ``summary.json`` whole: to a temporary file beside it, fsync'ed, then renamed over it.

    Raises:
        OutputError naming the file (the temporary file is removed).
    """
    tmp = path.with_name(f".{path.name}.tmp")
    try:
        with open(tmp, "w") as f:
            f.write(json.dumps(summary, indent=2) + "\n")
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except OSError as exc:
        with contextlib.suppress(OSError):
            tmp.unlink()
        raise OutputError(f"{path}: {exc.strerror or exc}") from None
