"""Scenes with ground truth in the layouts users record in, for pairs, training and benchmarks.

A *scene* is one recorded sequence whose frames have camera-to-world poses: a 3DMatch / 7-Scenes
scan folder (what :mod:`dinoreg_edge.devices.recorder` writes, too) or a TUM RGB-D folder. Each
scene carries its own intrinsics and depth units, so a folder of sequences from different sensors
(``apc-shelf``: one K per sequence) becomes one set of scenes. Layouts are a registry
(:data:`SCENE_LAYOUTS`): a new layout is a detector and an opener.

Lens distortion: the pairs builder and the trainer back-project depth with the pinhole K only;
a scene whose camera has distortion coefficients (TUM freiburg1 / 2) says so in ``distortion``.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from dinoreg_edge.data.scans import ScanFrame, is_scan, list_frames, read_scene_intrinsics
from dinoreg_edge.data.tum import TUM_DEPTH_FACTOR, is_tum, list_tum_frames, no_intrinsics_message, tum_camera
from dinoreg_edge.errors import InputError


@dataclass(frozen=True)
class Scene:
    """One sequence with ground truth.

    Attributes:
        name: the folder's name (unique among the scenes of one build).
        folder: the sequence folder.
        layout: a key of :data:`SCENE_LAYOUTS`.
        K: (3, 3) float64 pinhole intrinsics, pixels.
        depth_scale: raw depth units per metre (3DMatch: 1000, TUM: 5000).
        intrinsics_source: where K came from (a file, or the published calibration).
        frames: frames with a finite pose, in order; ``ScanFrame.index`` is the frame number
            (3DMatch) or the position in the associated list (TUM).
        skipped: frame indices without a usable pose.
        distortion: (5,) OpenCV coefficients of the camera (not applied; zeros when none).
    """

    name: str
    folder: Path
    layout: str
    K: np.ndarray
    depth_scale: float
    intrinsics_source: str
    frames: list[ScanFrame]
    skipped: list[int]
    distortion: np.ndarray = field(default_factory=lambda: np.zeros(5))

    def with_poses(self, poses: Mapping[int, np.ndarray]) -> Scene:
        """The scene with other camera-to-world poses (frame index -> (4, 4)): the frames that have
        one, in order, each with it (e.g. the poses ``adapt`` estimated for a recording)."""
        frames = [
            dataclasses.replace(f, pose=np.asarray(poses[f.index], np.float64)) for f in self.frames if f.index in poses
        ]
        skipped = sorted(set(self.skipped) | {f.index for f in self.frames if f.index not in poses})
        return dataclasses.replace(self, frames=frames, skipped=skipped)


@dataclass(frozen=True)
class SceneLayout:
    """How to recognise a folder of one layout and read it as a :class:`Scene`."""

    detect: Callable[[Path], bool]
    open: Callable[..., Scene]  # (name, folder, require_pose=True) -> Scene
    description: str


def _open_scan(name: str, folder: Path, require_pose: bool = True) -> Scene:
    frames, skipped = list_frames(folder, require_pose)
    return Scene(
        name,
        folder,
        "3dmatch",
        read_scene_intrinsics(folder),
        1000.0,
        str(folder / "camera-intrinsics.txt"),
        frames,
        skipped,
    )


def _open_tum(name: str, folder: Path, require_pose: bool = True) -> Scene:
    seq, frames, skipped = list_tum_frames(folder, require_pose=require_pose)
    found = tum_camera(folder, seq.image_size())
    if found is None:
        raise InputError(no_intrinsics_message(folder))
    camera, source = found
    return Scene(
        name,
        folder,
        "tum",
        np.array(camera.K, np.float64),
        TUM_DEPTH_FACTOR,
        source,
        frames,
        skipped,
        np.array(camera.distortion, np.float64),
    )


# Most specific first: a TUM folder may carry a camera-intrinsics.txt (its calibration), which is
# all a 3DMatch scan is recognised by.
SCENE_LAYOUTS: dict[str, SceneLayout] = {
    "tum": SceneLayout(is_tum, _open_tum, "TUM RGB-D sequence (rgb.txt, depth.txt, groundtruth.txt)"),
    "3dmatch": SceneLayout(is_scan, _open_scan, "3DMatch / 7-Scenes scan (camera-intrinsics.txt, frame-*.pose.txt)"),
}


def layout_of(folder: Path) -> str | None:
    """The first layout of :data:`SCENE_LAYOUTS` that recognises ``folder``, or None."""
    for name, layout in SCENE_LAYOUTS.items():
        if layout.detect(folder):
            return name
    return None


def _scene_folders(path: Path) -> list[Path]:
    if layout_of(path) is not None:
        return [path]
    return [p for p in sorted(path.iterdir()) if p.is_dir() and layout_of(p) is not None]


def find_scenes(
    paths: str | Path | Sequence[str | Path],
    include: Sequence[str] | None = None,
    exclude: Sequence[str] | None = None,
    require_pose: bool = True,
) -> list[Scene]:
    """The scenes under ``paths``: each path is a scene folder of any layout or a folder of them.

    Args:
        paths: one path or several; their scenes are listed in the given order (sub-folders sorted).
        include: keep only scenes with these names (each must exist).
        exclude: drop scenes with these names (each must exist).
        require_pose: False lists frames without a ground-truth pose too (NaN pose; see
            :meth:`Scene.with_poses`).

    Raises:
        InputError: a path that does not exist or holds no scene, two scenes with one name, an
        unknown name in ``include`` / ``exclude``, or a scene that cannot be read.
    """
    if isinstance(paths, (str, Path)):
        paths = [paths]
    if not paths:
        raise InputError("no scene folder given")
    folders: list[Path] = []
    for raw in paths:
        path = Path(raw)
        if not path.is_dir():
            raise InputError(f"scene folder not found: {path}")
        found = _scene_folders(path)
        if not found:
            kinds = "; ".join(f"{k}: {v.description}" for k, v in SCENE_LAYOUTS.items())
            raise InputError(f"{path}: no scene in it or in its sub-folders (expected one of: {kinds})")
        folders.extend(found)
    names = [f.resolve().name for f in folders]
    for n in set(names):
        if names.count(n) > 1:
            raise InputError(
                f"two scenes are named {n!r} ({', '.join(str(f) for f, m in zip(folders, names) if m == n)}); "
                "build them into separate pairs files"
            )
    for option, wanted in (("--scenes", include), ("--exclude-scenes", exclude)):
        unknown = sorted(set(wanted or ()) - set(names))
        if unknown:
            raise InputError(f"{option}: no scene named {', '.join(unknown)} (scenes: {', '.join(names)})")
    chosen = [
        (n, f)
        for n, f in zip(names, folders)
        if (include is None or n in include) and (exclude is None or n not in exclude)
    ]
    if not chosen:
        raise InputError("--scenes / --exclude-scenes left no scene")
    return [SCENE_LAYOUTS[layout_of(f)].open(n, f, require_pose) for n, f in chosen]
