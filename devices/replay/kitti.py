"""KITTI camera + LiDAR recordings: the object-detection split and the odometry benchmark.

Object split (``root`` or ``root/training``)::

    image_2/000000.png     left colour camera (image_3: right); sizes vary per drive
    velodyne/000000.bin    float32 (x, y, z, reflectance) per point, LiDAR frame, metres
    calib/000000.txt       P0..P3, R0_rect, Tr_velo_to_cam (per frame); no poses, no timestamps

Odometry (``root/sequences/NN`` and ``root/poses/NN.txt``; ``root`` may also be the sequence folder)::

    image_2/000000.png, velodyne/000000.bin
    calib.txt              P0..P3, Tr (LiDAR -> rectified camera 0), one file per sequence
    times.txt              one timestamp (seconds) per frame
    poses/NN.txt           one 3x4 camera-0-to-world matrix per line (world = camera 0 at frame 0)

Frames carry ``points`` (N, 3) float32 in the LiDAR frame (``meta['reflectance']`` (N,)),
``color`` (H, W, 3) uint8 BGR, ``camera`` (the rectified camera ``camera``, image size read from
the frame's image), ``T_cam_lidar`` (4, 4) LiDAR -> that camera, exactly as
:meth:`dinoreg_edge.calib.formats.KittiCalib.camera_lidar` builds it, and for odometry the
ground-truth **LiDAR** pose ``pose = pose_cam0 @ Tr`` (LiDAR -> world: Tr takes LiDAR points into
camera 0, the poses file takes camera 0 into the world). Object-split frames have no pose and
timestamps ``index / 10`` s (the LiDAR's 10 Hz).
"""

from __future__ import annotations

import os
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Literal

import numpy as np
from pydantic import StrictInt, StrictStr

from dinoreg_edge.calib.extrinsics import CameraLidarCalibration
from dinoreg_edge.calib.formats import KittiCalib, read_kitti_calib
from dinoreg_edge.devices.base import Frame
from dinoreg_edge.devices.replay._base import (
    FrameDecodeError,
    ReplayError,
    ReplayOptions,
    ReplaySource,
    parse_floats,
    read_color,
    read_numeric_lines,
    require_dir,
    require_file,
)

__all__ = ["KittiSource", "read_velodyne_bin", "read_kitti_poses"]

KITTI_LIDAR_HZ = 10.0


def read_velodyne_bin(path: Path) -> np.ndarray:
    """(N, 4) float32 x, y, z (metres, LiDAR frame), reflectance of a KITTI ``.bin`` scan.

    Raises:
        FrameDecodeError if missing, empty, truncated (size not a multiple of 16 bytes) or non-finite.
    """
    try:
        data = path.read_bytes()
    except FileNotFoundError:
        raise FrameDecodeError(f"{path}: file is missing") from None
    except OSError as exc:
        raise FrameDecodeError(f"{path}: cannot read it ({exc.strerror or exc})") from None
    if not data or len(data) % 16:
        raise FrameDecodeError(
            f"{path}: {len(data)} bytes is not a whole number of (x, y, z, r) float32 "
            "points (16 bytes each): truncated or not a KITTI scan"
        )
    pts = np.frombuffer(data, dtype="<f4").reshape(-1, 4)
    if not np.isfinite(pts).all():
        raise FrameDecodeError(f"{path}: contains non-finite coordinates")
    return pts


def read_kitti_poses(path: Path) -> np.ndarray:
    """(N, 4, 4) float64 poses of a KITTI odometry ``poses/NN.txt`` (3x4 row-major per line)."""
    rows = read_numeric_lines(path, "kitti poses", columns=12)
    poses = np.tile(np.eye(4), (len(rows), 1, 1))
    for k, (no, tokens) in enumerate(rows):
        poses[k, :3, :] = parse_floats(tokens, path, no, "kitti poses").reshape(3, 4)
    if not np.isfinite(poses).all():
        raise ReplayError(f"kitti poses {path}: contains non-finite values")
    return poses


@dataclass
class _Entry:
    frame_id: str
    image: Path
    velodyne: Path
    calib: Path | None  # per-frame calib (object split)
    timestamp: float
    pose: np.ndarray | None

    def __str__(self) -> str:
        return self.frame_id


class KittiOptions(ReplayOptions):
    """``source.options`` of ``kitti``."""

    split: Literal["object", "odometry"] = "object"
    sequence: StrictInt | StrictStr | None = None
    camera: StrictInt = 2


class KittiSource(ReplaySource):
    """Replay KITTI camera + LiDAR frames (see the module docstring).

    Args:
        root: the object split folder (with image_2/, velodyne/, calib/; or its parent holding
            ``training/``), or the odometry dataset root (with sequences/, poses/), or a sequence folder.
        split: ``"object"`` or ``"odometry"``.
        sequence: odometry sequence (``0`` or ``"00"``); None when ``root`` is the sequence folder.
        camera: KITTI camera index 0..3 (2 = left colour).
        start, stop, step, realtime, speed: see :class:`ReplaySource`.
    """

    name = "kitti"

    def __init__(
        self,
        root: str | os.PathLike[str],
        split: str = "object",
        sequence: int | str | None = None,
        camera: int = 2,
        **kw: Any,
    ) -> None:
        super().__init__(**kw)
        if split not in ("object", "odometry"):
            raise ReplayError(f"split must be 'object' or 'odometry', got {split!r}")
        if isinstance(camera, bool) or camera not in (0, 1, 2, 3):
            raise ReplayError(f"camera must be a KITTI camera index 0..3, got {camera!r}")
        if split == "object" and sequence is not None:
            raise ReplayError("sequence is for split='odometry' only")
        self.root = Path(root)
        self.split = split
        self.sequence = (
            None if sequence is None else (f"{int(sequence):02d}" if str(sequence).isdigit() else str(sequence))
        )
        self.camera_index = int(camera)
        self._calib: KittiCalib | None = None  # odometry: one file per sequence
        self._calib_cache: dict[tuple[str, tuple[int, int]], CameraLidarCalibration] = {}
        self.folder: Path | None = None

    # -- listing
    def _scan(self) -> list[_Entry]:
        root = require_dir(self.root, f"KITTI {self.split} folder")
        return self._scan_object(root) if self.split == "object" else self._scan_odometry(root)

    def _images(self, folder: Path) -> tuple[Path, Path, list[str]]:
        img_dir = require_dir(folder / f"image_{self.camera_index}", f"KITTI camera {self.camera_index} image folder")
        velo_dir = require_dir(folder / "velodyne", "KITTI velodyne folder")
        ids = sorted(p.stem for p in img_dir.iterdir() if p.suffix.lower() == ".png")
        if not ids:
            raise ReplayError(f"KITTI image folder {img_dir}: no .png images")
        return img_dir, velo_dir, ids

    def _scan_object(self, root: Path) -> list[_Entry]:
        folder = root / "training" if not (root / "velodyne").exists() and (root / "training").is_dir() else root
        self.folder = folder
        img_dir, velo_dir, ids = self._images(folder)
        calib_dir = require_dir(folder / "calib", "KITTI calib folder")
        return [
            _Entry(i, img_dir / f"{i}.png", velo_dir / f"{i}.bin", calib_dir / f"{i}.txt", k / KITTI_LIDAR_HZ, None)
            for k, i in enumerate(ids)
        ]

    def _scan_odometry(self, root: Path) -> list[_Entry]:
        if self.sequence is not None:
            seq_dir = require_dir(root / "sequences" / self.sequence, "KITTI odometry sequence folder")
            pose_candidates = [root / "poses" / f"{self.sequence}.txt", seq_dir / "poses.txt"]
        else:
            if not (root / "calib.txt").is_file():
                raise ReplayError(
                    f"KITTI odometry: {root} is not a sequence folder (no calib.txt); "
                    "pass sequence=NN with the dataset root"
                )
            seq_dir = root
            pose_candidates = [root.parent.parent / "poses" / f"{root.name}.txt", root / "poses.txt"]
        self.folder = seq_dir
        img_dir, velo_dir, ids = self._images(seq_dir)
        self._calib = read_kitti_calib(require_file(seq_dir / "calib.txt", "KITTI odometry sequence"))
        times_path = seq_dir / "times.txt"
        if times_path.is_file():
            rows = read_numeric_lines(times_path, "kitti times", columns=1)
            times = [float(parse_floats(t, times_path, no, "kitti times")[0]) for no, t in rows]
            if len(times) < len(ids):
                raise ReplayError(f"kitti times {times_path}: {len(times)} timestamps for {len(ids)} images")
        else:
            times = [k / KITTI_LIDAR_HZ for k in range(len(ids))]
        poses = None
        pose_path = next((p for p in pose_candidates if p.is_file()), None)
        if pose_path is not None:
            poses = read_kitti_poses(pose_path)
            if len(poses) < len(ids):
                raise ReplayError(f"kitti poses {pose_path}: {len(poses)} poses for {len(ids)} images")
            Tr = np.vstack([self._calib.Tr_velo_to_cam, [0.0, 0.0, 0.0, 1.0]])
            poses = poses @ Tr  # camera-0 pose -> LiDAR pose (see the module docstring)
        entries = []
        for k, i in enumerate(ids):
            # Frame numbers index times.txt / poses (ids are 000000, 000001, ... in a sequence).
            n = int(i) if i.isdigit() else k
            if n >= len(times) or (poses is not None and n >= len(poses)):
                raise ReplayError(f"KITTI odometry {seq_dir}: image {i}.png has no timestamp / pose line")
            entries.append(
                _Entry(
                    i, img_dir / f"{i}.png", velo_dir / f"{i}.bin", None, times[n], None if poses is None else poses[n]
                )
            )
        return entries

    # -- loading
    def _timestamp(self, position: int, entry: _Entry) -> float:
        return entry.timestamp

    def _calibration(self, entry: _Entry, size: tuple[int, int]) -> CameraLidarCalibration:
        key = (str(entry.calib), size)
        if key not in self._calib_cache:
            calib = self._calib if entry.calib is None else read_kitti_calib(entry.calib)
            self._calib_cache[key] = calib.camera_lidar(self.camera_index, size, entry.calib or "calib.txt")
            if len(self._calib_cache) > 64:  # object split: one file per frame; keep memory bounded
                self._calib_cache.pop(next(iter(self._calib_cache)))
        return self._calib_cache[key]

    def _load(self, position: int, entry: _Entry) -> Frame:
        color = read_color(entry.image)
        scan = read_velodyne_bin(entry.velodyne)
        if entry.calib is not None and not entry.calib.is_file():
            raise FrameDecodeError(f"{entry.calib}: file is missing")
        cl = self._calibration(entry, (color.shape[1], color.shape[0]))
        meta = {
            "reflectance": np.ascontiguousarray(scan[:, 3]),
            "frame_id": entry.frame_id,
            "files": [str(entry.image), str(entry.velodyne)] + ([str(entry.calib)] if entry.calib else []),
        }
        return Frame(
            index=position,
            timestamp=entry.timestamp,
            color=color,
            points=np.ascontiguousarray(scan[:, :3]),
            camera=cl.camera,
            T_cam_lidar=np.array(cl.T_cam_lidar),
            pose=None if entry.pose is None else entry.pose.copy(),
            source=str(entry.image),
            meta=meta,
        )
