"""TUM RGB-D benchmark sequences (``rgbd_dataset_freiburg*``) replayed as a frame source.

The layout, the rgb <-> depth association, the ground-truth interpolation and the cameras are
:mod:`dinoreg_edge.data.tum` (one reader of the layout for replay and for the pairs builder).

Intrinsics, first found: the ``K`` argument (a Camera, a calibration file or a (3, 3) matrix: what
``deploy.yaml``'s ``calibration:`` passes), a calibration file in the folder, then the benchmark's
published calibration of the sensor the folder name gives (``freiburg1`` / ``fr1`` ..., logged).
Otherwise the source refuses to open, saying how to give them.
"""

from __future__ import annotations

import os
from pathlib import Path
from typing import Any

import numpy as np
from pydantic import StrictFloat, StrictStr

from dinoreg_edge.calib.camera import Camera
from dinoreg_edge.data.tum import (
    TUM_DEPTH_FACTOR,
    TUM_MAX_DT,
    TUMEntry,
    associate,
    interpolate_pose,
    no_intrinsics_message,
    read_tum_list,
    read_tum_sequence,
    read_tum_trajectory,
    tum_camera,
)
from dinoreg_edge.devices.base import Frame
from dinoreg_edge.devices.replay._base import ReplayError, ReplayOptions, ReplaySource, camera_from_spec, require_dir
from dinoreg_edge.errors import InputError

__all__ = ["TUMSource", "associate", "read_tum_list", "read_tum_trajectory", "interpolate_pose"]


class TUMOptions(ReplayOptions):
    """``source.options`` of ``tum`` (``K``: a calibration file, or the 3x3 matrix as rows)."""

    depth_factor: StrictFloat = TUM_DEPTH_FACTOR
    max_dt: StrictFloat = TUM_MAX_DT
    K: StrictStr | list[list[StrictFloat]] | None = None


class TUMSource(ReplaySource):
    """Replay a TUM RGB-D sequence folder (see the module docstring).

    Args:
        folder: the sequence folder (holding rgb.txt, depth.txt).
        depth_factor: raw depth units per metre (TUM: 5000).
        max_dt: association tolerance in seconds for rgb <-> depth and for ground truth.
        K: intrinsics: a :class:`Camera`, a calibration file, a (3, 3) matrix, or None to use the
            folder's ``calibration.yaml`` / ``camera-intrinsics.txt``, else the published calibration of
            the sensor the folder name gives (ReplayError if neither).
        start, stop, step, realtime, speed: see :class:`ReplaySource`.

    Frames: ``color`` (H, W, 3) uint8 BGR, ``depth`` (H, W) float32 metres, ``camera``, ``pose``
    (4, 4) camera-to-world or None, ``timestamp`` the rgb time, ``index`` the position in the
    associated list, ``meta`` rgb/depth file names, ``depth_timestamp``.
    """

    name = "tum"

    def __init__(
        self,
        folder: str | os.PathLike[str],
        depth_factor: float = TUM_DEPTH_FACTOR,
        max_dt: float = TUM_MAX_DT,
        K: Any = None,
        **kw: Any,
    ) -> None:
        super().__init__(**kw)
        if not (depth_factor > 0):
            raise ReplayError(f"depth_factor must be > 0 (raw units per metre), got {depth_factor!r}")
        if not (max_dt >= 0):
            raise ReplayError(f"max_dt must be >= 0 seconds, got {max_dt!r}")
        self.folder = Path(folder)
        self.depth_factor = float(depth_factor)
        self.max_dt = float(max_dt)
        self._camera_spec = K
        self.camera: Camera | None = None
        self.camera_source = "given"  # or the calibration file / published calibration used
        self.gt_times = np.zeros(0)
        self.gt_poses = np.zeros((0, 4, 4))
        self.unmatched = (0, 0)  # (rgb, depth) images left without a partner

    def _scan(self) -> list[TUMEntry]:
        folder = require_dir(self.folder, "TUM sequence folder")
        try:
            seq = read_tum_sequence(folder, self.max_dt)
        except InputError as exc:  # the layout reader's errors, as this source's kind
            raise ReplayError(str(exc)) from None
        self.gt_times, self.gt_poses, self.unmatched = seq.gt_times, seq.gt_poses, seq.unmatched
        size = seq.image_size()
        if self._camera_spec is not None:
            self.camera = camera_from_spec(self._camera_spec, size, "tum K")
        else:
            found = tum_camera(folder, size)
            if found is None:
                raise ReplayError(no_intrinsics_message(folder))
            self.camera, self.camera_source = found
        if size is not None and self.camera.image_size != size:
            raise ReplayError(
                f"TUM sequence {folder}: the calibration is for {self.camera.width}x"
                f"{self.camera.height} images but the images are {size[0]}x{size[1]}"
            )
        return list(seq.entries)

    def _timestamp(self, position: int, entry: TUMEntry) -> float:
        return entry.rgb_t

    def _load(self, position: int, entry: TUMEntry) -> Frame:
        color, depth = self._read_registered_rgbd(entry.rgb, entry.depth, self.depth_factor, entry)
        pose = interpolate_pose(entry.rgb_t, self.gt_times, self.gt_poses, self.max_dt)
        meta = {"rgb_file": str(entry.rgb), "depth_file": str(entry.depth), "depth_timestamp": entry.depth_t}
        return Frame(
            index=position,
            timestamp=entry.rgb_t,
            color=color,
            depth=depth,
            camera=self.camera,
            pose=pose,
            source=str(entry.rgb),
            meta=meta,
        )
