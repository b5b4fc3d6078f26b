"""3DMatch / 7-Scenes scan folders (also what :class:`~dinoreg_edge.devices.recorder.Recorder` writes).

Layout::

    camera-intrinsics.txt              3x3 K (no image size: taken from the first image)
    calibration.yaml                   optional ROS camera_info (size, distortion); preferred if present
    frame-000000.color.jpg | .png      8-bit colour
    frame-000000.depth.png             uint16 depth, depth_scale units per metre (1000: millimetres);
                                       0 and 65535 are invalid
    frame-000000.pose.txt              optional 4x4 camera-to-world pose (non-finite = unknown)
    timestamps.txt                     optional "index timestamp" lines (the recorder's commit log)

When ``timestamps.txt`` exists it is authoritative: only the frames it lists are read, in its
order, with its timestamps (a final line without its newline is an interrupted commit and is
ignored); this is what makes a folder that is still being recorded, or whose recorder crashed,
safe to replay. Without it every ``frame-XXXXXX`` with a colour or depth file is read, in number
order, at ``index / fps`` seconds (default 30 Hz, the Kinect rate).
"""

from __future__ import annotations

import os
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from dinoreg_edge.calib.camera import Camera
from dinoreg_edge.calib.formats import image_size_of
from dinoreg_edge.data.scans import (
    DEPTH_SUFFIX,
    FRAME_FILE_RE,
    INTRINSICS_FILE,
    TIMESTAMPS_FILE,
    frame_stem,
    read_timestamps_file,
)
from dinoreg_edge.devices.base import Frame
from dinoreg_edge.devices.replay._base import (
    FrameDecodeError,
    ReplayError,
    ReplaySource,
    camera_from_spec,
    find_calibration,
    read_color,
    read_depth,
    read_matrix_file,
    require_dir,
)

__all__ = ["ThreeDMatchSource", "read_timestamps_file", "TIMESTAMPS_FILE", "FRAME_FILE"]

FRAME_FILE = FRAME_FILE_RE  # frame-000012.color.jpg -> (12, "color", "jpg"); the names live in data.scans


@dataclass
class _Entry:
    number: int
    timestamp: float
    color: Path | None
    depth: Path | None
    pose: Path | None

    def __str__(self) -> str:
        return frame_stem(self.number)


class ThreeDMatchSource(ReplaySource):
    """Replay a 3DMatch / 7-Scenes scan folder (see the module docstring for the layout).

    Args:
        folder: the scan folder.
        depth_scale: raw depth units per metre (1000 = millimetres).
        camera: override the folder's calibration: a :class:`Camera`, a calibration file, or a
            (3, 3) K (image size from the first image).
        fps: frame rate for timestamps when there is no ``timestamps.txt``.
        start, stop, step, realtime, speed: see :class:`ReplaySource`.

    Frames: ``color`` (H, W, 3) uint8 BGR, ``depth`` (H, W) float32 metres (0 = invalid),
    ``camera``, ``pose`` (4, 4) camera-to-world or None, ``index`` = the file's frame number,
    ``meta['files']`` the files read.
    """

    name = "3dmatch"

    def __init__(
        self,
        folder: str | os.PathLike[str],
        depth_scale: float = 1000.0,
        camera: Any = None,
        fps: float = 30.0,
        **kw: Any,
    ) -> None:
        super().__init__(**kw)
        if not (depth_scale > 0):
            raise ReplayError(f"depth_scale must be > 0 (raw units per metre), got {depth_scale!r}")
        if not (fps > 0):
            raise ReplayError(f"fps must be > 0, got {fps!r}")
        self.folder = Path(folder)
        self.depth_scale = float(depth_scale)
        self.fps = float(fps)
        self._camera_spec = camera
        self.camera: Camera | None = None
        self._has_color = self._has_depth = False
        self._color_optional = False

    def _scan(self) -> list[_Entry]:
        folder = require_dir(self.folder, "3DMatch scan folder")
        # The commit log is read BEFORE the folder is listed: a recorder writes a frame's files
        # before its line, so every frame listed here already has its files in the listing below.
        ts_path = folder / TIMESTAMPS_FILE
        listed = read_timestamps_file(ts_path) if ts_path.is_file() else None
        files: dict[int, dict[str, Path]] = {}
        with os.scandir(folder) as it:
            for e in it:
                m = FRAME_FILE.match(e.name)
                if not m:
                    continue
                kind, ext = m.group(2), m.group(3)
                if (kind == "pose") != (ext == "txt"):
                    continue
                slot = files.setdefault(int(m.group(1)), {})
                # Prefer .png colour over .jpg if both exist (lossless, what the recorder writes).
                if kind not in slot or ext == "png":
                    slot[kind] = Path(e.path)
        # A recorder-committed frame may lack colour (a depth-only write) and is still complete;
        # without the commit log a frame missing a file its neighbours have is a damaged frame.
        self._color_optional = listed is not None
        if listed is None:
            numbers = sorted(n for n, s in files.items() if "color" in s or "depth" in s)
            if not numbers:
                raise ReplayError(
                    f"3DMatch scan folder {folder}: no frame-XXXXXX.color.(jpg|png) / frame-XXXXXX.depth.png files"
                )
            listed = [(n, n / self.fps) for n in numbers]
        entries = []
        for n, ts in listed:
            s = files.get(n, {})
            entries.append(_Entry(n, ts, s.get("color"), s.get("depth"), s.get("pose")))
        self._has_color = any(e.color is not None for e in entries)
        self._has_depth = any(e.depth is not None for e in entries) or listed is not None
        self.camera = self._resolve_camera(folder, entries)
        return entries

    def _resolve_camera(self, folder: Path, entries: list[_Entry]) -> Camera | None:
        size = None
        for e in entries:  # the first image that can be read gives the size
            path = e.color or e.depth
            if path is None:
                continue
            try:
                size = image_size_of(path)
                break
            except ValueError:
                continue
        if self._camera_spec is not None:
            cam = camera_from_spec(self._camera_spec, size, "3dmatch camera")
        else:
            calib = find_calibration(folder)
            if calib is None:
                if not entries:
                    return None  # an empty recording: nothing to calibrate yet
                raise ReplayError(
                    f"3DMatch scan folder {folder}: missing required file "
                    f"{folder / INTRINSICS_FILE} (or pass camera=...)"
                )
            cam = camera_from_spec(calib, size, "3dmatch camera")
        if size is not None and cam.image_size != size:
            raise ReplayError(
                f"3DMatch scan folder {folder}: the calibration is for {cam.width}x{cam.height} "
                f"images but the images are {size[0]}x{size[1]}"
            )
        return cam

    def _timestamp(self, position: int, entry: _Entry) -> float:
        return entry.timestamp

    def _index_of(self, position: int, entry: _Entry) -> int:
        return entry.number  # the file's frame number (frame-000012 is frame 12)

    def _load(self, position: int, entry: _Entry) -> Frame:
        name = frame_stem(entry.number)
        color = depth = pose = None
        if entry.color is not None:
            color = read_color(entry.color)
        elif self._has_color and not self._color_optional:
            raise FrameDecodeError(f"{self.folder / name}.color.(jpg|png) is missing")
        if self._has_depth:
            if entry.depth is None:
                raise FrameDecodeError(f"{self.folder / name}{DEPTH_SUFFIX} is missing")
            depth = read_depth(entry.depth, self.depth_scale)
        hw = self.camera.image_hw if self.camera is not None else None
        for what, img in (("colour", color), ("depth", depth)):
            if img is not None and hw is not None and img.shape[:2] != hw:
                raise FrameDecodeError(
                    f"{name}: {what} image is {img.shape[1]}x{img.shape[0]}, the camera is {hw[1]}x{hw[0]}"
                )
        meta: dict[str, Any] = {"files": [str(p) for p in (entry.color, entry.depth, entry.pose) if p]}
        if entry.pose is not None:
            pose = read_matrix_file(entry.pose, (4, 4))
            if not np.isfinite(pose).all():  # 3DMatch marks frames without a pose with -inf
                pose = None
                meta["pose_invalid"] = True
        return Frame(
            index=self._index_of(position, entry),
            timestamp=entry.timestamp,
            color=color,
            depth=depth,
            camera=self.camera,
            pose=pose,
            source=str(self.folder / name),
            meta=meta,
        )
