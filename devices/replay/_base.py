"""Shared machinery of the replay readers: frame selection, real-time pacing, safe file decoding.

Every reader is a :class:`ReplaySource`: it lists the recording's frames once at ``open()``
(raising :class:`ReplayError` naming the path when the recording itself is unusable) and loads one
frame at a time while iterating. A frame whose files are missing or corrupt is skipped through
:meth:`FrameSource.skip_bad` (logged, counted in ``bad_frames``); iteration never raises for it.
"""

from __future__ import annotations

import abc
import math
import os
import re
import time
from collections.abc import Iterator, Sequence
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np
from pydantic import StrictBool, StrictFloat, StrictInt, StrictStr

from dinoreg_edge.calib.formats.discovery import CALIBRATION_NAMES, find_calibration  # noqa: F401  (re-exported)
from dinoreg_edge.core import text_rows
from dinoreg_edge.core.image_io import INVALID_DEPTH_RAW, read_color, read_depth  # noqa: F401  (re-exported)
from dinoreg_edge.devices.base import Frame, FrameSource, SourceOptions
from dinoreg_edge.errors import InputError

if TYPE_CHECKING:
    from dinoreg_edge.calib.camera import Camera

__all__ = [
    "FrameDecodeError",
    "ReplayError",
    "ReplaySource",
    "read_color",
    "read_depth",
    "read_matrix_file",
    "read_numeric_lines",
    "require_dir",
    "require_file",
]


class ReplayError(InputError):
    """A recording that cannot be replayed: missing folder / index file, bad argument, unknown format."""


class FrameDecodeError(InputError):
    """One frame's file is missing, truncated or undecodable (the frame is skipped, not fatal)."""


# ---------------------------------------------------------------------------------------------
# Path and file helpers
# ---------------------------------------------------------------------------------------------


def require_dir(path: str | os.PathLike[str], what: str) -> Path:
    """``path`` as a Path, or ReplayError ``"<what> <path> does not exist / is not a folder"``."""
    p = Path(path)
    if not p.exists():
        raise ReplayError(f"{what} {p} does not exist")
    if not p.is_dir():
        raise ReplayError(f"{what} {p} is not a folder")
    return p


def require_file(path: Path, what: str) -> Path:
    if not path.is_file():
        raise ReplayError(f"{what}: missing required file {path}")
    return path


def read_numeric_lines(
    path: Path,
    what: str,
    columns: int | Sequence[int] | None = None,
) -> list[tuple[int, list[str]]]:
    """:func:`core.text_rows.read_numeric_lines`, raising :class:`ReplayError`."""
    return text_rows.read_numeric_lines(path, what, columns, ReplayError)


def parse_floats(tokens: Sequence[str], path: Path, no: int, what: str) -> np.ndarray:
    """:func:`core.text_rows.parse_floats`, raising :class:`ReplayError`."""
    return text_rows.parse_floats(tokens, path, no, what, ReplayError)


def read_matrix_file(path: Path, shape: tuple[int, int] = (4, 4)) -> np.ndarray:
    """A whitespace-separated matrix file (e.g. 3DMatch ``frame-*.pose.txt``) as float64 ``shape``.

    Raises:
        FrameDecodeError if the file is missing, unreadable or does not hold exactly the numbers.
    """
    try:
        data = path.read_bytes()
    except OSError as exc:
        raise FrameDecodeError(f"{path}: cannot read it ({exc.strerror or exc})") from None
    try:
        values = np.array([float(t) for t in data.decode("ascii").split()], dtype=np.float64)
    except (UnicodeDecodeError, ValueError):
        raise FrameDecodeError(f"{path}: expected {shape[0]}x{shape[1]} numbers, found non-numeric text") from None
    if values.size != shape[0] * shape[1]:
        raise FrameDecodeError(f"{path}: expected {shape[0] * shape[1]} numbers, got {values.size}")
    return values.reshape(shape)


_FRAME_NUMBER = re.compile(r"(\d+)")


def frame_number(name: str) -> int | None:
    """The last run of digits in a file stem (``frame-000012`` -> 12, ``00012`` -> 12), or None."""
    found = _FRAME_NUMBER.findall(name)
    return int(found[-1]) if found else None


# ---------------------------------------------------------------------------------------------
# Base class
# ---------------------------------------------------------------------------------------------


class ReplayOptions(SourceOptions):
    """``source.options`` every replay reader takes (:class:`ReplaySource`'s)."""

    start: StrictInt = 0
    stop: StrictInt | None = None
    step: StrictInt = 1
    realtime: StrictBool = False
    speed: StrictFloat = 1.0


class RgbdFolderOptions(ReplayOptions):
    """``source.options`` of the RGB-D folder readers (3DMatch, Redwood): ``camera`` is a calibration file."""

    depth_scale: StrictFloat = 1000.0
    camera: StrictStr | None = None
    fps: StrictFloat = 30.0


class ReplaySource(FrameSource):
    """A recorded sequence replayed as a :class:`FrameSource`.

    Args:
        start, stop, step: which frames of the recording to yield, as the Python slice
            ``frames[start:stop:step]`` over the recording's frame list (positions, not file
            numbers). ``Frame.index`` stays the frame's position in the full recording.
        realtime: pace the output by the recorded timestamps: frame k is yielded no earlier than
            ``(t_k - t_first) / speed`` seconds after the first one (sleeping when ahead; never
            dropping frames when behind).
        speed: playback speed factor for ``realtime`` (2.0 = twice as fast).

    Subclasses implement :meth:`_scan` (list the recording, called once by ``open``) and
    :meth:`_load` (read one listed frame; raise :class:`FrameDecodeError` for a bad one).
    """

    name = "replay"

    def __init__(
        self, start: int = 0, stop: int | None = None, step: int = 1, realtime: bool = False, speed: float = 1.0
    ) -> None:
        super().__init__()
        if isinstance(start, bool) or not isinstance(start, (int, np.integer)) or start < 0:
            raise ReplayError(f"start must be an integer >= 0, got {start!r}")
        if stop is not None and (isinstance(stop, bool) or not isinstance(stop, (int, np.integer)) or stop < 0):
            raise ReplayError(f"stop must be None or an integer >= 0, got {stop!r}")
        if isinstance(step, bool) or not isinstance(step, (int, np.integer)) or step < 1:
            raise ReplayError(f"step must be an integer >= 1, got {step!r}")
        if not (isinstance(speed, (int, float)) and math.isfinite(speed) and speed > 0):
            raise ReplayError(f"speed must be a finite number > 0, got {speed!r}")
        self.start, self.stop, self.step = int(start), None if stop is None else int(stop), int(step)
        self.realtime = bool(realtime)
        self.speed = float(speed)
        self._entries: list[Any] = []
        self._sleep = time.sleep  # replaceable in tests
        self._clock = time.monotonic

    # -- for subclasses
    @abc.abstractmethod
    def _scan(self) -> list[Any]:
        """List the recording's frames (any per-frame record); raise ReplayError if unusable."""

    @abc.abstractmethod
    def _load(self, position: int, entry: Any) -> Frame:
        """Read one frame (``position`` = its index in the full list)."""

    @abc.abstractmethod
    def _timestamp(self, position: int, entry: Any) -> float:
        """Recorded timestamp (seconds) of an entry, without loading it (for pacing)."""

    def _read_registered_rgbd(
        self, color_path: Path, depth_path: Path, depth_scale: float, what: object
    ) -> tuple[np.ndarray, np.ndarray]:
        """Colour + depth (metres) of one frame, checked against ``self.camera``'s image size."""
        color = read_color(color_path)
        depth = read_depth(depth_path, depth_scale)
        hw = self.camera.image_hw
        if color.shape[:2] != hw or depth.shape != hw:
            raise FrameDecodeError(
                f"{what}: colour {color.shape[1]}x{color.shape[0]} / depth "
                f"{depth.shape[1]}x{depth.shape[0]} differ from the camera {hw[1]}x{hw[0]}"
            )
        return color, depth

    # -- FrameSource
    def _open(self) -> None:
        self._entries = list(self._scan())

    @property
    def num_recorded(self) -> int:
        """Frames in the whole recording (after ``open``)."""
        self.open()
        return len(self._entries)

    def selected(self) -> range:
        """Positions that iteration visits (the ``start:stop:step`` slice)."""
        self.open()
        return range(len(self._entries))[self.start : self.stop : self.step]

    def __len__(self) -> int:
        return len(self.selected())

    def _frames(self) -> Iterator[Frame]:
        t0 = w0 = None
        for pos in self.selected():
            entry = self._entries[pos]
            if self.realtime:
                ts = self._timestamp(pos, entry)
                if t0 is None:
                    t0, w0 = ts, self._clock()
                else:
                    wait = w0 + (ts - t0) / self.speed - self._clock()
                    if wait > 0:
                        self._sleep(wait)
            try:
                frame = self._load(pos, entry)
            except (OSError, ValueError) as exc:  # FrameDecodeError / CalibrationError are ValueErrors
                self.skip_bad(f"frame {pos} ({self._describe(entry)})", str(exc), self._index_of(pos, entry))
                continue
            yield frame

    def _describe(self, entry: Any) -> str:
        return str(entry)

    def _index_of(self, position: int, entry: Any) -> int:
        """The ``Frame.index`` of a listed frame (its position; a reader numbering frames otherwise overrides it)."""
        return position


# ---------------------------------------------------------------------------------------------
# Cameras
# ---------------------------------------------------------------------------------------------


def camera_from_spec(spec: Any, image_size: tuple[int, int] | None, what: str) -> Camera:
    """A :class:`Camera` from a Camera, a calibration file path, or a (3, 3) K (needs ``image_size``).

    ``image_size`` (width, height) is used for files without one (3DMatch text) and checked
    against files that have one (a mismatch raises CalibrationError naming both sizes).
    """
    from dinoreg_edge.calib.camera import Camera
    from dinoreg_edge.calib.formats import detect_format, load_camera

    if isinstance(spec, Camera):
        return spec
    if isinstance(spec, (str, os.PathLike)):
        path = Path(spec)
        if not path.is_file():
            raise ReplayError(f"{what}: calibration file {path} does not exist")
        if detect_format(path) in ("3dmatch", "kitti"):
            return load_camera(path, image_size=image_size)
        return load_camera(path)
    try:
        K = np.asarray(spec, dtype=np.float64)
    except (TypeError, ValueError):
        K = None
    if K is None or K.shape != (3, 3):
        raise ReplayError(
            f"{what}: expected a Camera, a calibration file path or a (3, 3) K matrix, got {type(spec).__name__}"
        )
    if image_size is None:
        raise ReplayError(f"{what}: a bare K matrix needs the image size (no image found to read it from)")
    return Camera(K=K, image_size=image_size)
