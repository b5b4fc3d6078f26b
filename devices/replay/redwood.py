"""Redwood / Open3D-style RGB-D folders (Open3D's reconstruction system input layout).

Layout::

    color/ (or image/, rgb/)   *.jpg | *.png colour images
    depth/                     *.png uint16 depth, depth_scale units per metre (default 1000: mm)
    trajectory.log             optional Redwood trajectory: per frame one "id id frame" line and
                               4 lines of the 4x4 camera-to-world matrix (p_world = T p_camera);
                               the third number is the 1-based frame number (Redwood spec)
    camera_intrinsic.json      optional Open3D PinholeCameraIntrinsic JSON:
                               {"width": W, "height": H, "intrinsic_matrix": [9 numbers, column-major]}

Colour and depth are paired by file stem when the two folders use the same names, otherwise by
sorted order (Open3D's own convention; the counts must then be equal). Without an intrinsics file
the camera is Open3D's ``PrimeSenseDefault``: fx = fy = 525, cx = 319.5, cy = 239.5 at 640 x 480
(the Redwood / ICL-NUIM sensor model); images of another size then need ``camera=``.
Timestamps: ``index / fps`` (default 30 Hz; the layout stores none). A TUM RGB-D folder (its
``rgb/`` and ``depth/`` look alike, but ``rgb.txt`` / ``depth.txt`` mark it, and its depth is 5000 units
per metre) is refused, naming source type ``tum``.
"""

from __future__ import annotations

import json
import os
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from dinoreg_edge.calib.camera import Camera
from dinoreg_edge.calib.formats import image_size_of
from dinoreg_edge.data.tum import DEPTH_LIST, RGB_LIST, TUM_DEPTH_FACTOR, is_tum
from dinoreg_edge.devices.base import Frame
from dinoreg_edge.devices.replay._base import (
    ReplayError,
    ReplaySource,
    camera_from_spec,
    find_calibration,
    parse_floats,
    read_numeric_lines,
    require_dir,
)

__all__ = ["RedwoodSource", "read_trajectory_log", "read_open3d_intrinsics", "PRIMESENSE_DEFAULT"]

COLOR_DIRS = ("color", "image", "rgb")
INTRINSICS_NAMES = ("camera_intrinsic.json", "intrinsic.json", "intrinsics.json", "camera-intrinsics.json")
PRIMESENSE_DEFAULT = Camera(
    K=np.array([[525.0, 0.0, 319.5], [0.0, 525.0, 239.5], [0.0, 0.0, 1.0]]),
    image_size=(640, 480),
    name="primesense_default",
)
_IMAGE_EXT = (".jpg", ".jpeg", ".png")


def read_trajectory_log(path: Path) -> dict[int, np.ndarray]:
    """Redwood ``.log`` trajectory: {0-based frame number: (4, 4) float64 camera-to-world}.

    Each block is a metadata line of 3 integers (the third is the 1-based frame number) followed
    by 4 rows of 4 numbers.
    """
    rows = read_numeric_lines(path, "redwood trajectory", columns=(3, 4))
    if len(rows) % 5:
        raise ReplayError(
            f"redwood trajectory {path}: {len(rows)} lines is not a whole number of "
            "5-line blocks (metadata line + 4x4 matrix)"
        )
    out: dict[int, np.ndarray] = {}
    for b in range(0, len(rows), 5):
        no, meta = rows[b]
        if len(meta) != 3:
            raise ReplayError(f"redwood trajectory {path}, line {no}: expected the 3-number metadata line")
        try:
            frame = int(meta[2])
        except ValueError:
            raise ReplayError(f"redwood trajectory {path}, line {no}: metadata must be integers, got {meta}") from None
        M = np.empty((4, 4))
        for r in range(4):
            rno, tokens = rows[b + 1 + r]
            if len(tokens) != 4:
                raise ReplayError(f"redwood trajectory {path}, line {rno}: expected 4 numbers of the matrix")
            M[r] = parse_floats(tokens, path, rno, "redwood trajectory")
        out[frame - 1] = M
    return out


def read_open3d_intrinsics(path: Path) -> Camera:
    """Camera of an Open3D ``PinholeCameraIntrinsic`` JSON file (intrinsic_matrix is column-major)."""
    try:
        data = json.loads(path.read_text())
    except (OSError, ValueError) as exc:
        raise ReplayError(f"open3d intrinsics {path}: cannot read it as JSON ({exc})") from None
    if not isinstance(data, dict) or not all(k in data for k in ("width", "height", "intrinsic_matrix")):
        raise ReplayError(f"open3d intrinsics {path}: expected keys 'width', 'height', 'intrinsic_matrix'")
    try:
        K = np.array(data["intrinsic_matrix"], dtype=np.float64).reshape(3, 3).T  # column-major
    except (TypeError, ValueError):
        raise ReplayError(f"open3d intrinsics {path}: 'intrinsic_matrix' must be 9 numbers") from None
    try:
        return Camera(K=K, image_size=(data["width"], data["height"]))
    except ValueError as exc:
        raise ReplayError(f"open3d intrinsics {path}: {exc}") from None


@dataclass
class _Entry:
    color: Path
    depth: Path
    timestamp: float

    def __str__(self) -> str:
        return f"{self.color.name} + {self.depth.name}"


def _list_images(folder: Path) -> list[Path]:
    return sorted(p for p in folder.iterdir() if p.suffix.lower() in _IMAGE_EXT and p.is_file())


class RedwoodSource(ReplaySource):
    """Replay a Redwood / Open3D RGB-D folder (see the module docstring).

    Args:
        folder: holds color/ (or image/, rgb/) and depth/.
        depth_scale: raw depth units per metre (1000 = millimetres).
        camera: override the intrinsics: Camera, calibration file (3DMatch / YAML / Open3D JSON)
            or (3, 3) K.
        fps: frame rate for timestamps.
        start, stop, step, realtime, speed: see :class:`ReplaySource`.

    Frames: ``color`` BGR uint8, ``depth`` float32 metres, ``camera``, ``pose`` camera-to-world
    from trajectory.log (None for frames it does not list), ``index`` = position in the folder.
    """

    name = "redwood"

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
        self.poses: dict[int, np.ndarray] = {}

    def _scan(self) -> list[_Entry]:
        folder = require_dir(self.folder, "Redwood folder")
        if is_tum(folder):  # its rgb/ + depth/ would pass for this layout, read at the wrong depth scale
            raise ReplayError(
                f"Redwood folder {folder}: is a TUM RGB-D sequence ({RGB_LIST} and {DEPTH_LIST}; depth at "
                f"{TUM_DEPTH_FACTOR:g} units per metre, not {self.depth_scale:g}): use source type 'tum'"
            )
        color_dir = next((folder / d for d in COLOR_DIRS if (folder / d).is_dir()), None)
        if color_dir is None:
            raise ReplayError(
                f"Redwood folder {folder}: missing colour folder {folder / 'color'} "
                f"(also accepted: {', '.join(COLOR_DIRS[1:])})"
            )
        depth_dir = require_dir(folder / "depth", "Redwood depth folder")
        colors, depths = _list_images(color_dir), [p for p in _list_images(depth_dir) if p.suffix.lower() == ".png"]
        by_stem = {p.stem: p for p in depths}
        if colors and all(p.stem in by_stem for p in colors) and len(colors) == len(depths):
            pairs = [(c, by_stem[c.stem]) for c in colors]
        elif len(colors) == len(depths):
            pairs = list(zip(colors, depths))
        else:
            raise ReplayError(
                f"Redwood folder {folder}: {len(colors)} colour images in {color_dir} but "
                f"{len(depths)} depth images in {depth_dir}, and their names do not match"
            )
        if not pairs:
            raise ReplayError(f"Redwood folder {folder}: no images in {color_dir} / {depth_dir}")
        log_path = folder / "trajectory.log"
        self.poses = read_trajectory_log(log_path) if log_path.is_file() else {}
        entries = [_Entry(c, d, k / self.fps) for k, (c, d) in enumerate(pairs)]
        self.camera = self._resolve_camera(folder, entries)
        return entries

    def _resolve_camera(self, folder: Path, entries: list[_Entry]) -> Camera:
        size = None
        for e in entries:
            try:
                size = image_size_of(e.color)
                break
            except ValueError:
                continue
        spec = self._camera_spec
        if isinstance(spec, (str, os.PathLike)) and str(spec).lower().endswith(".json"):
            cam = read_open3d_intrinsics(Path(spec))
        elif spec is not None:
            cam = camera_from_spec(spec, size, "redwood camera")
        else:
            js = next((folder / n for n in INTRINSICS_NAMES if (folder / n).is_file()), None)
            calib = find_calibration(folder)
            if js is not None:
                cam = read_open3d_intrinsics(js)
            elif calib is not None:
                cam = camera_from_spec(calib, size, "redwood camera")
            else:
                cam = PRIMESENSE_DEFAULT
        if size is not None and cam.image_size != size:
            which = "PrimeSense default" if cam is PRIMESENSE_DEFAULT else "calibration"
            raise ReplayError(
                f"Redwood folder {folder}: the camera ({which}) is for {cam.width}x{cam.height} "
                f"images but the images are {size[0]}x{size[1]}; "
                "pass camera=... or add camera_intrinsic.json"
            )
        return cam

    def _timestamp(self, position: int, entry: _Entry) -> float:
        return entry.timestamp

    def _load(self, position: int, entry: _Entry) -> Frame:
        color, depth = self._read_registered_rgbd(entry.color, entry.depth, self.depth_scale, entry)
        pose = self.poses.get(position)
        return Frame(
            index=position,
            timestamp=entry.timestamp,
            color=color,
            depth=depth,
            camera=self.camera,
            pose=None if pose is None else pose.copy(),
            source=str(entry.color),
            meta={"color_file": str(entry.color), "depth_file": str(entry.depth)},
        )
