"""Replay recorded RGB-D and camera + LiDAR sequences as :class:`~dinoreg_edge.devices.base.FrameSource` s.

One module per format: :mod:`.threedmatch` (3DMatch / 7-Scenes, and the recorder's output),
:mod:`.tum` (TUM RGB-D), :mod:`.kitti` (KITTI object split and odometry), :mod:`.redwood`
(Redwood / Open3D). :func:`open_source` picks the reader from a folder's contents; the formats and
their readers are the replay entries of :mod:`dinoreg_edge.devices.registry`.

Every reader takes ``start``, ``stop``, ``step`` (slice of the recording), ``realtime`` and
``speed`` (pacing by recorded timestamps); raises :class:`ReplayError` (an ``InputError``) naming
the path when the folder or a required file is missing at ``open()``; and skips a corrupt or
missing frame file with ``skip_bad`` (counted in ``bad_frames``) instead of raising mid-stream.
"""

from __future__ import annotations

import os
import re
from pathlib import Path
from typing import Any

from dinoreg_edge.devices.registry import replay_formats, replay_prefixes
from dinoreg_edge.devices.replay._base import FrameDecodeError, ReplayError, ReplaySource
from dinoreg_edge.devices.replay.kitti import KittiSource, read_kitti_poses, read_velodyne_bin
from dinoreg_edge.devices.replay.redwood import (
    PRIMESENSE_DEFAULT,
    RedwoodSource,
    read_open3d_intrinsics,
    read_trajectory_log,
)
from dinoreg_edge.devices.replay.threedmatch import FRAME_FILE, TIMESTAMPS_FILE, ThreeDMatchSource, read_timestamps_file
from dinoreg_edge.devices.replay.tum import TUMSource, associate, interpolate_pose, read_tum_list, read_tum_trajectory

__all__ = [
    "FORMATS",
    "FrameDecodeError",
    "KittiSource",
    "PRIMESENSE_DEFAULT",
    "RedwoodSource",
    "ReplayError",
    "ReplaySource",
    "TUMSource",
    "ThreeDMatchSource",
    "associate",
    "detect_format",
    "interpolate_pose",
    "open_source",
    "read_kitti_poses",
    "read_open3d_intrinsics",
    "read_timestamps_file",
    "read_trajectory_log",
    "read_tum_list",
    "read_tum_trajectory",
    "read_velodyne_bin",
]

FORMATS = tuple(replay_formats())  # ("3dmatch", "tum", "kitti-object", "kitti-odometry", "redwood")
_PREFIXES = replay_prefixes()  # format or alias ("7scenes", "kitti") -> format
_SCHEME = re.compile(
    r"^(" + "|".join(map(re.escape, sorted(_PREFIXES, key=len, reverse=True))) + r"):(?://)?(.*)$", re.IGNORECASE
)
_LAYOUTS = (
    "3dmatch: frame-XXXXXX.color.jpg / frame-XXXXXX.depth.png (+ camera-intrinsics.txt); "
    "tum: rgb.txt + depth.txt; kitti-object: image_2/ + velodyne/ + calib/ (or training/); "
    "kitti-odometry: sequences/ (pass sequence=) or a sequence folder with calib.txt + velodyne/; "
    "redwood: color/ (or image/, rgb/) + depth/"
)


def _has_frame_files(folder: Path) -> bool:
    with os.scandir(folder) as it:
        return any(FRAME_FILE.match(e.name) for e in it)


def detect_format(folder: str | os.PathLike[str]) -> str:
    """Which of :data:`FORMATS` a recording folder is, from its contents.

    Raises:
        ReplayError if the folder is missing or matches no known layout.
    """
    p = Path(folder)
    if not p.is_dir():
        raise ReplayError(
            f"recording folder {p} does not exist" if not p.exists() else f"recording {p} is not a folder"
        )
    if (p / "rgb.txt").is_file() and (p / "depth.txt").is_file():
        return "tum"
    if _has_frame_files(p) or ((p / TIMESTAMPS_FILE).is_file() and (p / "camera-intrinsics.txt").is_file()):
        return "3dmatch"
    if (p / "sequences").is_dir() or ((p / "calib.txt").is_file() and (p / "velodyne").is_dir()):
        return "kitti-odometry"
    if ((p / "velodyne").is_dir() and (p / "calib").is_dir()) or (p / "training" / "velodyne").is_dir():
        return "kitti-object"
    if (p / "depth").is_dir() and any((p / d).is_dir() for d in ("color", "image", "rgb")):
        return "redwood"
    raise ReplayError(f"recording folder {p}: unknown layout; expected one of: {_LAYOUTS}")


def open_source(path_or_uri: str | os.PathLike[str], **kw: Any) -> ReplaySource:
    """A replay source for a folder, format detected from its contents (:func:`detect_format`).

    ``path_or_uri`` may carry a format prefix to skip detection: ``tum:/data/fr1_desk``,
    ``kitti-odometry:///data/kitti`` (``kitti:`` = object split, ``7scenes:`` = 3dmatch).
    Keyword arguments go to the reader (``start``, ``step``, ``realtime``, ``K``, ``sequence``...).
    The source is returned unopened (open it, or use it in a ``with`` block).
    """
    text = os.fspath(path_or_uri)
    m = _SCHEME.match(text) if isinstance(text, str) else None
    if m:
        fmt = _PREFIXES[m.group(1).lower()]
        folder = Path(m.group(2))
        if not folder.is_dir():
            raise ReplayError(
                f"recording folder {folder} does not exist"
                if not folder.exists()
                else f"recording {folder} is not a folder"
            )
    else:
        folder = Path(text)
        fmt = detect_format(folder)
    source_type, format_kw = replay_formats()[fmt]
    return source_type.create(folder, **format_kw, **kw)
