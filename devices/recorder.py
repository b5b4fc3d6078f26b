"""Crash-safe recorder: any RGB-D :class:`FrameSource` to a 3DMatch-format scan folder.

Output (readable by :class:`~dinoreg_edge.devices.replay.ThreeDMatchSource` and 3DMatch tools)::

    camera-intrinsics.txt          3x3 K (3DMatch format; K only: for a distorted camera the
                                   distortion lives in calibration.yaml only)
    calibration.yaml               ROS camera_info: K, image size, distortion, name (what replay reads)
    frame-000000.color.png | .jpg  8-bit BGR colour (PNG lossless by default)
    frame-000000.depth.png         uint16 millimetres; invalid, <= 0, non-finite and beyond
                                   65.534 m -> 0 (65535 is reserved as "invalid" by 7-Scenes)
    frame-000000.pose.txt          4x4 camera-to-world, exact float text (only when the frame has one)
    timestamps.txt                 the commit log: one "index timestamp" line per complete frame

Crash safety (power loss or SIGKILL at any instant):

* every file is written to a temporary ``.tmp-<name>`` in the same folder, flushed, fsync'ed and
  renamed over its final name with ``os.replace`` (atomic on POSIX), then the folder is fsync'ed;
* a frame is *complete* only once its line is appended to ``timestamps.txt`` -- written LAST,
  after all its files are in place, in one ``write`` with its newline, then flushed and fsync'ed;
  readers only read listed frames, and ignore a final line without its newline;
* on (re)open the recorder truncates such a torn last line, deletes leftover ``.tmp-*`` files and
  frame files not listed in ``timestamps.txt`` (an interrupted frame), and numbers new frames
  after the last complete one. Listed frames are never modified, deleted or overwritten; a
  folder holding frame files but no ``timestamps.txt`` (a dataset, not a recording) is refused.

One recorder per folder at a time (an advisory ``fcntl`` lock on ``.recorder.lock`` where available).

LiDAR frames are not supported (the 3DMatch layout has no place for scans): a frame without depth
raises :class:`RecorderError`; a frame with both depth and points records the RGB-D part only
(logged once).
"""

from __future__ import annotations

import logging
import os
from collections.abc import Iterable
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from dinoreg_edge.calib.camera import Camera
from dinoreg_edge.calib.formats import read_ros_camera_info, write_ros_camera_info
from dinoreg_edge.calib.formats._common import num_str
from dinoreg_edge.core.paths import lock_exclusive, unlock
from dinoreg_edge.data.scans import (
    COLOR_EXTENSIONS,
    DEPTH_SUFFIX,
    INTRINSICS_FILE,
    POSE_SUFFIX,
    color_suffix,
    frame_stem,
)
from dinoreg_edge.devices.base import Frame, FrameSource
from dinoreg_edge.devices.replay.threedmatch import FRAME_FILE, TIMESTAMPS_FILE, read_timestamps_file
from dinoreg_edge.errors import InputError

__all__ = ["Recorder", "RecorderError", "DEPTH_SCALE", "MAX_DEPTH_M", "depth_to_mm"]

log = logging.getLogger("dinoreg_edge.devices")

DEPTH_SCALE = 1000.0  # raw units per metre: millimetres, the 3DMatch convention
MAX_RAW_DEPTH = 65534  # 65535 means "invalid" in 7-Scenes, so the largest storable depth is 65.534 m
MAX_DEPTH_M = MAX_RAW_DEPTH / DEPTH_SCALE
TMP_PREFIX = ".tmp-"
LOCK_FILE = ".recorder.lock"
CALIB_YAML = "calibration.yaml"
INTRINSICS_TXT = INTRINSICS_FILE
_HEADER = "# dinoreg-edge recording: frame index, timestamp (s); a frame is complete once listed here\n"


class RecorderError(InputError):
    """The recorder cannot write this frame / into this folder (named in the message)."""


def depth_to_mm(depth: np.ndarray) -> np.ndarray:
    """(H, W) float metres -> (H, W) uint16 millimetres (rounded); invalid / <= 0 / > 65.534 m -> 0."""
    d = np.asarray(depth, dtype=np.float64)
    with np.errstate(invalid="ignore"):
        mm = np.round(d * DEPTH_SCALE)
        bad = ~np.isfinite(mm) | (mm <= 0) | (mm > MAX_RAW_DEPTH)
    mm[bad] = 0
    return mm.astype(np.uint16)


def _fsync_dir(folder: Path) -> None:
    """Make renames / deletions in ``folder`` durable (no-op where directories cannot be opened)."""
    try:
        fd = os.open(folder, os.O_RDONLY)
    except OSError:
        return
    try:
        os.fsync(fd)
    except OSError:
        pass
    finally:
        os.close(fd)


class Recorder:
    """Write RGB-D frames to a 3DMatch-format folder, crash-safely (see the module docstring).

    Args:
        folder: output folder (created with its parents).
        camera: calibration of the frames; None = take the first frame's camera (or the one a
            resumed folder already holds). Every frame's camera must equal it.
        resume: continue an existing recording in ``folder`` (numbering after its last complete
            frame). With False a folder already holding complete frames raises RecorderError.
        color_format: ``"png"`` (lossless) or ``"jpg"``.
        jpg_quality: 0..100 for ``"jpg"``.
        fsync: fsync files and the folder (turn off only for throw-away recordings on slow media).

    Use as a context manager, or call :meth:`open` / :meth:`close`.
    """

    def __init__(
        self,
        folder: str | os.PathLike[str],
        camera: Camera | None = None,
        resume: bool = True,
        color_format: str = "png",
        jpg_quality: int = 95,
        fsync: bool = True,
    ) -> None:
        if color_format not in COLOR_EXTENSIONS:
            raise RecorderError(f"color_format must be 'png' or 'jpg', got {color_format!r}")
        if not (isinstance(jpg_quality, int) and 0 <= jpg_quality <= 100):
            raise RecorderError(f"jpg_quality must be an integer 0..100, got {jpg_quality!r}")
        if camera is not None and not isinstance(camera, Camera):
            raise RecorderError(f"camera must be a calib Camera or None, got {type(camera).__name__}")
        self.folder = Path(folder)
        self.camera = camera
        self.resume = bool(resume)
        self.color_format = color_format
        self.jpg_quality = int(jpg_quality)
        self.fsync = bool(fsync)
        self.next_index = 0
        self.committed: list[int] = []  # frame numbers listed in timestamps.txt
        self.cleaned: list[str] = []  # names removed on open (interrupted frames, temp files)
        self._ts_file: Any = None
        self._lock_fd: int | None = None
        self._calib_written = False
        self._warned_points = False

    # ------------------------------------------------------------------ lifecycle
    def open(self) -> Recorder:
        if self._ts_file is not None:
            return self
        folder = self.folder
        if folder.exists() and not folder.is_dir():
            raise RecorderError(f"recorder folder {folder} exists and is not a folder")
        folder.mkdir(parents=True, exist_ok=True)
        self._refuse_foreign_folder()  # before the lock file: a refused folder is left untouched
        self._lock()
        try:
            self._recover()
            ts_path = folder / TIMESTAMPS_FILE
            if not ts_path.exists():
                self._atomic_write(TIMESTAMPS_FILE, _HEADER.encode())
            self._ts_file = open(ts_path, "ab")
            if self.camera is not None and not self._calib_written:
                self._write_calibration(self.camera)
        except BaseException:
            self._unlock()
            raise
        return self

    def close(self) -> None:
        if self._ts_file is not None:
            try:
                self._ts_file.close()
            finally:
                self._ts_file = None
                self._unlock()

    def __enter__(self) -> Recorder:
        return self.open()

    def __exit__(self, *exc: object) -> None:
        self.close()

    @property
    def num_frames(self) -> int:
        """Complete frames in the folder (including those of earlier sessions)."""
        return len(self.committed)

    # ------------------------------------------------------------------ writing
    def record(self, source: FrameSource | Iterable[Frame], max_frames: int | None = None) -> int:
        """Write frames of ``source`` until it ends or ``max_frames`` were written; returns the count.

        A :class:`FrameSource` that is not open yet is opened here and closed at the end.
        """
        if max_frames is not None and max_frames < 0:
            raise RecorderError(f"max_frames must be None or >= 0, got {max_frames}")
        self.open()
        opened_here = isinstance(source, FrameSource) and not getattr(source, "_opened", False)
        written = 0
        try:
            if max_frames == 0:
                return 0
            for frame in source:
                self.write(frame)
                written += 1
                if max_frames is not None and written >= max_frames:
                    break
        finally:
            if opened_here:
                source.close()
        return written

    def write(self, frame: Frame) -> int:
        """Write one frame and commit it; returns its frame number in the folder."""
        self.open()
        if not isinstance(frame, Frame):
            raise RecorderError(f"write: expected a devices.base.Frame, got {type(frame).__name__}")
        if frame.depth is None:
            what = "a LiDAR frame" if frame.points is not None else "a frame without depth"
            raise RecorderError(
                f"write: {what} ({frame.source or 'frame ' + str(frame.index)}): the 3DMatch "
                "layout stores RGB-D frames only; LiDAR recording is not supported"
            )
        if frame.points is not None and not self._warned_points:
            log.warning("recorder %s: frames carry LiDAR points; only colour / depth / pose are recorded", self.folder)
            self._warned_points = True
        depth = np.asarray(frame.depth)
        if depth.ndim != 2:
            raise RecorderError(f"write: depth must be (H, W) metres, got shape {depth.shape}")
        cam = frame.camera if frame.camera is not None else self.camera
        if cam is None:
            raise RecorderError("write: the frame has no camera and the recorder was given none")
        if self.camera is None:
            self.camera = cam
        elif cam != self.camera:
            raise RecorderError(
                f"write: frame {frame.index} has camera {cam}, but this recording's camera is "
                f"{self.camera} (one calibration per folder)"
            )
        if depth.shape != self.camera.image_hw:
            raise RecorderError(
                f"write: depth is {depth.shape[1]}x{depth.shape[0]}, the camera is "
                f"{self.camera.width}x{self.camera.height}"
            )
        color = None if frame.color is None else np.asarray(frame.color)
        if color is not None:
            if (
                color.dtype != np.uint8
                or color.shape[:2] != depth.shape
                or color.ndim not in (2, 3)
                or (color.ndim == 3 and color.shape[2] != 3)
            ):
                raise RecorderError(
                    f"write: colour must be uint8 (H, W, 3) BGR on the depth grid {depth.shape}, "
                    f"got {color.dtype} {color.shape}"
                )
        pose = None
        if frame.pose is not None:
            pose = np.asarray(frame.pose, dtype=np.float64)
            if pose.shape != (4, 4):
                raise RecorderError(f"write: pose must be (4, 4) camera-to-world, got shape {pose.shape}")
        ts = float(frame.timestamp)
        if not np.isfinite(ts):
            raise RecorderError(f"write: frame {frame.index} has a non-finite timestamp {frame.timestamp!r}")

        if not self._calib_written:
            self._write_calibration(self.camera)
        n = self.next_index
        stem = frame_stem(n)
        if color is not None:
            if self.color_format == "png":
                ok, buf = cv2.imencode(".png", color)
            else:
                ok, buf = cv2.imencode(".jpg", color, [cv2.IMWRITE_JPEG_QUALITY, self.jpg_quality])
            if not ok:
                raise RecorderError(f"write: OpenCV could not encode the colour image of frame {frame.index}")
            self._atomic_write(f"{stem}{color_suffix(self.color_format)}", buf.tobytes(), durable_dir=False)
        ok, buf = cv2.imencode(".png", depth_to_mm(depth))
        if not ok:
            raise RecorderError(f"write: OpenCV could not encode the depth image of frame {frame.index}")
        self._atomic_write(f"{stem}{DEPTH_SUFFIX}", buf.tobytes(), durable_dir=False)
        if pose is not None:
            text = "\n".join(" ".join(num_str(v) for v in row) for row in pose) + "\n"
            self._atomic_write(f"{stem}{POSE_SUFFIX}", text.encode(), durable_dir=False)
        if self.fsync:
            _fsync_dir(self.folder)  # the renames above must be durable before the commit line
        # Commit: one write of the whole line (with its newline), then flush + fsync.
        self._ts_file.write(f"{n} {num_str(ts)}\n".encode())
        self._ts_file.flush()
        if self.fsync:
            os.fsync(self._ts_file.fileno())
        self.committed.append(n)
        self.next_index = n + 1
        return n

    # ------------------------------------------------------------------ internals
    def _atomic_write(self, name: str, data: bytes, durable_dir: bool = True) -> None:
        final = self.folder / name
        tmp = self.folder / f"{TMP_PREFIX}{name}"
        with open(tmp, "wb") as f:
            f.write(data)
            f.flush()
            if self.fsync:
                os.fsync(f.fileno())
        os.replace(tmp, final)
        if durable_dir and self.fsync:
            _fsync_dir(self.folder)

    def _write_calibration(self, camera: Camera) -> None:
        # Written before the first frame's commit, so every complete frame has its calibration.
        import tempfile

        K_text = "\n".join(" ".join(num_str(v) for v in row) for row in camera.K) + "\n"
        self._atomic_write(INTRINSICS_TXT, K_text.encode(), durable_dir=False)
        # The YAML writer takes a path: write it to a scratch file in the folder, then move it.
        fd, scratch = tempfile.mkstemp(prefix=f"{TMP_PREFIX}calib-", suffix=".yaml", dir=self.folder)
        os.close(fd)
        try:
            write_ros_camera_info(scratch, camera)
            data = Path(scratch).read_bytes()
        finally:
            os.unlink(scratch)
        self._atomic_write(CALIB_YAML, data)
        self._calib_written = True

    def _lock(self) -> None:
        busy = f"recorder folder {self.folder}: another recorder is writing to it"
        self._lock_fd = lock_exclusive(self.folder / LOCK_FILE, busy, RecorderError)

    def _unlock(self) -> None:
        unlock(self._lock_fd)
        self._lock_fd = None

    def _refuse_foreign_folder(self) -> None:
        if (self.folder / TIMESTAMPS_FILE).is_file():
            return
        if any(FRAME_FILE.match(n) for n in os.listdir(self.folder)):
            raise RecorderError(
                f"recorder folder {self.folder} holds frame-XXXXXX files but no {TIMESTAMPS_FILE}: "
                "it is not a recording of this recorder; refusing to touch it (use another folder)"
            )

    def _recover(self) -> None:
        """Repair the commit log, drop interrupted frames / temp files, find the next frame number."""
        folder = self.folder
        ts_path = folder / TIMESTAMPS_FILE
        names = os.listdir(folder)
        if ts_path.is_file():
            data = ts_path.read_bytes()
            cut = data.rfind(b"\n") + 1
            if cut < len(data):  # a torn last line: that frame never committed
                with open(ts_path, "r+b") as f:
                    f.truncate(cut)
                    f.flush()
                    os.fsync(f.fileno())
                self.cleaned.append(f"{TIMESTAMPS_FILE} (torn last line {data[cut:]!r})")
            committed = [n for n, _ in read_timestamps_file(ts_path)]
        else:
            self._refuse_foreign_folder()  # (checked again under the lock)
            committed = []
        if committed and not self.resume:
            raise RecorderError(
                f"recorder folder {folder} already holds {len(committed)} recorded frames; "
                "pass resume=True to append to it, or choose another folder"
            )
        keep = set(committed)
        for name in names:
            m = FRAME_FILE.match(name)
            if name.startswith(TMP_PREFIX) or (m and int(m.group(1)) not in keep):
                try:
                    os.unlink(folder / name)
                except FileNotFoundError:
                    pass
                self.cleaned.append(name)
        if self.cleaned:
            log.warning("recorder %s: removed an interrupted frame / temp files: %s", folder, self.cleaned)
            if self.fsync:
                _fsync_dir(folder)
        self.committed = committed
        self.next_index = max(committed) + 1 if committed else 0
        self._load_existing_calibration(bool(committed))

    def _load_existing_calibration(self, has_frames: bool) -> None:
        yaml_path = self.folder / CALIB_YAML
        if not has_frames:
            return  # nothing depends on an old calibration yet: (re)write it with the first frame
        if not yaml_path.is_file():
            # Never write a new calibration next to frames recorded with an unknown one.
            raise RecorderError(
                f"recorder folder {self.folder}: holds recorded frames but {yaml_path} is missing; "
                "cannot resume it safely (restore the file or use another folder)"
            )
        existing = read_ros_camera_info(yaml_path)
        if self.camera is not None and self.camera != existing:
            raise RecorderError(
                f"recorder folder {self.folder}: it was recorded with camera {existing}, "
                f"cannot resume it with camera {self.camera}"
            )
        self.camera = existing
        self._calib_written = True
