"""Benchmark pairs from RGB-D scans: RGBD-3DMatch / RGBD-3DLoMatch construction, pairs file I/O.

The construction follows the DINOReg paper (appendix "Details About Construction of RGBD-3DMatch &
RGBD-3DLoMatch"), which follows 3DMatch / 3DLoMatch (Predator) without the fusion step:

1. **Single frames.** Each sample is one RGB-D frame (its depth back-projected with K), not a fusion
   of 50 consecutive frames as in 3DMatch; so every sample has exactly one image.
2. **Sampling.** Every ``sample_every``-th frame of a scene is a sample. 3DMatch samples every 50
   frames (100 for some scenes), which is the default here; the paper keeps that step. A scan with
   few frames (the 500-frame redkitchen excerpt in ``shared/data``) needs a smaller step to yield
   enough pairs: see the README / report of the pairs that were actually built.
3. **Test-set cap.** At most ``max_samples_per_scene`` samples per scene (the paper: 100), the first
   ones in frame order.
4. **Group sampling.** The samples of a scene are cut into consecutive groups of ``group_size`` (60)
   and every pair inside a group is traversed (``ref`` = the earlier frame, ``src`` = the later).
5. **Overlap under ground truth** (see :func:`pair_overlap`) on clouds voxelised at ``voxel``;
   pairs with overlap >= ``min_overlap`` (5 %) are kept and each gets the bin whose half-open range
   ``[lo, hi)`` holds its overlap: 3DMatch [0.3, 0.7), 3DLoMatch [0.1, 0.3), or None.

It writes the pairs document of :mod:`dinoreg_edge.data.pairs`.
"""

from __future__ import annotations

import re
from collections.abc import Callable, Iterator, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from dinoreg_edge.core.depth import depth_to_points
from dinoreg_edge.core.image_io import read_depth
from dinoreg_edge.core.overlap import OVERLAP_MODE_TEXT, OVERLAP_MODES, pair_overlap
from dinoreg_edge.core.voxel import voxel_subsample
from dinoreg_edge.data.pairs import DEFAULT_BINS, assign_bin, check_bins, positive_float
from dinoreg_edge.data.scans import ScanFrame
from dinoreg_edge.data.scenes import Scene, find_scenes
from dinoreg_edge.errors import GeometryError, InputError

ProgressFn = Callable[[int, int], None]

# The training construction of a scene folder (``train --pairs FOLDER``, ``adapt``): every 2nd frame,
# groups of 100, all pairs with at least 10 % overlap (the default model's redkitchen recipe used
# every 4th of 400).
TRAIN_CONSTRUCTION = {"sample_every": 2, "group_size": 100, "max_samples_per_scene": None, "min_overlap": 0.1}


def parse_frame_range(text: str | None) -> tuple[int, int] | None:
    """``"A:B"`` -> (A, B): frame indices A <= i < B (half-open, like a Python slice); ``"A:"`` = from A."""
    if text is None or text == "":
        return None
    m = re.fullmatch(r"\s*(\d*)\s*:\s*(\d*)\s*", text)
    if not m or (m.group(1) == "" and m.group(2) == ""):
        raise InputError(f"--frames: expected A:B (frame indices, B exclusive, e.g. 0:200), got {text!r}")
    lo = int(m.group(1)) if m.group(1) else 0
    hi = int(m.group(2)) if m.group(2) else 2**62
    if hi <= lo:
        raise InputError(f"--frames {text!r}: the end ({hi}) must be greater than the start ({lo})")
    return lo, hi


def frame_cloud(
    depth_path: str | Path,
    K: np.ndarray,
    voxel: float,
    depth_scale: float = 1000.0,
    min_depth: float = 0.1,
    max_depth: float = 6.0,
) -> np.ndarray:
    """A depth image back-projected with K and voxelised (barycentres): (N, 3) float32 metres, camera frame."""
    depth = read_depth(depth_path, depth_scale)
    return voxel_subsample(depth_to_points(depth, K, min_depth, max_depth), voxel)


def _positive_int(value: Any, name: str) -> int:
    if isinstance(value, bool) or not isinstance(value, (int, np.integer)) or value < 1:
        raise InputError(f"{name} must be a positive integer, got {value!r}")
    return int(value)


def build_pairs(
    scan_dir: str | Path | Sequence[str | Path] | Sequence[Scene],
    sample_every: int = 50,
    group_size: int = 60,
    max_samples_per_scene: int | None = 100,
    min_overlap: float = 0.05,
    bins: Mapping[str, tuple[float, float]] | None = None,
    voxel: float = 0.025,
    overlap_radius: float = 0.0375,
    frame_range: tuple[int, int] | None = None,
    progress: ProgressFn | None = None,
    overlap_mode: str = "src",
    min_depth: float = 0.1,
    max_depth: float = 6.0,
    scenes: Sequence[str] | None = None,
    exclude_scenes: Sequence[str] | None = None,
) -> dict[str, Any]:
    """Build RGBD-3DMatch-style pairs from a scan folder (see the module docstring for the steps).

    Args:
        scan_dir: one scene folder (a 3DMatch / 7-Scenes scan, a recorder folder, a TUM RGB-D
            sequence) or a folder of them, or a list of such paths (:func:`data.scenes.find_scenes`),
            or a list of :class:`Scene` s already opened (e.g. with poses of their own,
            :meth:`Scene.with_poses`; ``scenes`` / ``exclude_scenes`` are then ignored).
        sample_every: frame step between samples (3DMatch: 50).
        group_size: samples per group; all pairs inside a group are traversed (paper: 60).
        max_samples_per_scene: cap on samples per scene, first in frame order (paper: 100; None = no cap).
        min_overlap: keep pairs with overlap >= this (paper: 0.05).
        bins: name -> (lo, hi) half-open overlap ranges (default 3DMatch [0.3, 0.7), 3DLoMatch [0.1, 0.3)).
        voxel: voxel size of the clouds the overlap is computed on, metres.
        overlap_radius: neighbour radius of the overlap, metres.
        frame_range: (A, B) keep frames A <= index < B before sampling.
        progress: ``progress(done, total)`` after each traversed pair.
        overlap_mode: direction of the overlap (:func:`pair_overlap`).
        min_depth, max_depth: the valid depth range, metres (each scene has its own depth units).
        scenes, exclude_scenes: keep only / drop the scenes with these names.

    Returns:
        The pairs document with absolute paths (write it with :func:`write_pairs`); a pair carries
        its own ``K`` / ``depth_scale`` where its scene's differ from the first scene's.
        Deterministic: the same inputs give the same document.
    """
    settings = _BuildSettings.checked(
        sample_every,
        group_size,
        max_samples_per_scene,
        min_overlap,
        bins,
        voxel,
        overlap_radius,
        frame_range,
        overlap_mode,
        min_depth,
        max_depth,
    )
    if not isinstance(scan_dir, (str, Path)) and scan_dir and all(isinstance(s, Scene) for s in scan_dir):
        opened = list(scan_dir)
        scan_dir = [s.folder for s in opened]
    else:
        opened = find_scenes(scan_dir, scenes, exclude_scenes)
    plan = [_plan_scene(scene, settings) for scene in opened]
    total = sum(scene.num_traversed for scene in plan)
    if total == 0:
        fr = settings.frame_range
        raise InputError(
            f"{scan_dir}: no pair to traverse with --every {settings.sample_every} --group-size {settings.group_size}"
            + (f" --frames {fr[0]}:{fr[1]}" if fr else "")
            + f" ({sum(scene.num_samples for scene in plan)} samples); use a smaller step or a wider frame range"
        )
    top_K, top_scale = plan[0].scene.K, plan[0].scene.depth_scale
    pairs: list[dict[str, Any]] = []
    no_depth: dict[str, list[int]] = {}
    done = 0
    for scene in plan:
        for entry in _scene_pairs(scene, settings, no_depth):
            done += 1
            if progress is not None:
                progress(done, total)
            if entry is None:
                continue
            if not np.array_equal(scene.scene.K, top_K):
                entry["K"] = scene.scene.K.tolist()
            if scene.scene.depth_scale != top_scale:
                entry["depth_scale"] = scene.scene.depth_scale
            pairs.append(entry)
    counts = {
        "total": len(pairs),
        **{b: sum(p["bin"] == b for p in pairs) for b in settings.bins},
        "none": sum(p["bin"] is None for p in pairs),
        "traversed": total,
    }
    params = settings.describe(scan_dir, plan, no_depth)
    return {"K": top_K.tolist(), "depth_scale": top_scale, "pairs": pairs, "params": params, "counts": counts}


@dataclass(frozen=True)
class _BuildSettings:
    """The construction parameters of :func:`build_pairs`, checked (errors name the option)."""

    sample_every: int
    group_size: int
    max_samples_per_scene: int | None
    min_overlap: float
    bins: dict[str, tuple[float, float]]
    voxel: float
    overlap_radius: float
    frame_range: tuple[int, int] | None
    overlap_mode: str
    min_depth: float
    max_depth: float

    @classmethod
    def checked(
        cls,
        sample_every: Any,
        group_size: Any,
        max_samples: Any,
        min_overlap: Any,
        bins: Any,
        voxel: Any,
        overlap_radius: Any,
        frame_range: Any,
        overlap_mode: str,
        min_depth: float,
        max_depth: float,
    ) -> _BuildSettings:
        sample_every = _positive_int(sample_every, "sample_every (--every)")
        group_size = _positive_int(group_size, "group_size (--group-size)")
        if group_size < 2:
            raise InputError("group_size (--group-size) must be >= 2: a group of one frame has no pair")
        if max_samples is not None:
            max_samples = _positive_int(max_samples, "max_samples_per_scene (--max-samples)")
        try:
            min_overlap = float(min_overlap)
        except (TypeError, ValueError):
            raise InputError(f"min_overlap must be a number in [0, 1], got {min_overlap!r}") from None
        if not 0.0 <= min_overlap <= 1.0:
            raise InputError(f"min_overlap must be in [0, 1], got {min_overlap}")
        voxel = positive_float(voxel, "voxel")
        overlap_radius = positive_float(overlap_radius, "overlap_radius")
        if overlap_mode not in OVERLAP_MODES:
            raise InputError(f"overlap mode must be one of {', '.join(OVERLAP_MODES)}, got {overlap_mode!r}")
        bins = check_bins(DEFAULT_BINS if bins is None else bins)
        if frame_range is not None:
            lo, hi = (int(v) for v in frame_range)
            if hi <= lo or lo < 0:
                raise InputError(f"frame_range must be (A, B) with 0 <= A < B, got {tuple(frame_range)}")
            frame_range = (lo, hi)
        return cls(
            sample_every,
            group_size,
            max_samples,
            min_overlap,
            bins,
            voxel,
            overlap_radius,
            frame_range,
            overlap_mode,
            min_depth,
            max_depth,
        )

    def describe(self, scan_dir: str | Path, plan: list[_ScenePlan], no_depth: dict[str, list[int]]) -> dict[str, Any]:
        """The pairs document's ``params``: every construction parameter and what was skipped."""
        return {
            "scan": _describe_paths(scan_dir),
            "scenes": [p.scene.name for p in plan],
            "scene_info": {
                p.scene.name: {
                    "layout": p.scene.layout,
                    "folder": str(p.scene.folder.resolve()),
                    "K": p.scene.K.tolist(),
                    "intrinsics": p.scene.intrinsics_source,
                    "depth_scale": p.scene.depth_scale,
                    "distortion_not_applied": p.scene.distortion.tolist() if np.any(p.scene.distortion) else None,
                }
                for p in plan
            },
            "sample_every": self.sample_every,
            "group_size": self.group_size,
            "max_samples_per_scene": self.max_samples_per_scene,
            "min_overlap": self.min_overlap,
            "bins": {k: list(v) for k, v in self.bins.items()},
            "bin_ranges": "[lo, hi)",
            "voxel": self.voxel,
            "overlap_radius": self.overlap_radius,
            "overlap_mode": self.overlap_mode,
            "frame_range": None if self.frame_range is None else list(self.frame_range),
            "samples_per_scene": {p.scene.name: p.num_samples for p in plan},
            "min_depth": self.min_depth,
            "max_depth": self.max_depth,
            "skipped_frames_invalid_pose": {p.scene.name: p.scene.skipped for p in plan if p.scene.skipped},
            "frames_without_valid_depth": no_depth,
            "definition": "single frames, every N-th frame, groups of group_size samples, all pairs within a group "
            "(ref = earlier frame); overlap (Predator's cal_overlap, as in the DINOReg appendix) = "
            + OVERLAP_MODE_TEXT[self.overlap_mode],
        }


@dataclass(frozen=True)
class _ScenePlan:
    """One scene's samples cut into groups (each of at least two frames)."""

    scene: Scene
    groups: list[list[ScanFrame]]
    num_samples: int

    @property
    def num_traversed(self) -> int:
        return sum(len(g) * (len(g) - 1) // 2 for g in self.groups)


def _describe_paths(paths: str | Path | Sequence[str | Path]) -> str | list[str]:
    if isinstance(paths, (str, Path)):
        return str(Path(paths).resolve())
    return [str(Path(p).resolve()) for p in paths]


def _plan_scene(scene: Scene, settings: _BuildSettings) -> _ScenePlan:
    """Steps 2-4 of the construction for one scene: frame range, every N-th frame, cap, groups."""
    frames = scene.frames
    if settings.frame_range is not None:
        lo, hi = settings.frame_range
        frames = [f for f in frames if lo <= f.index < hi]
    samples = frames[:: settings.sample_every]
    if settings.max_samples_per_scene is not None:
        samples = samples[: settings.max_samples_per_scene]
    size = settings.group_size
    groups = [samples[g : g + size] for g in range(0, len(samples), size)]
    return _ScenePlan(scene, [g for g in groups if len(g) >= 2], len(samples))


def _scene_pairs(
    scene: _ScenePlan, settings: _BuildSettings, no_depth: dict[str, list[int]]
) -> Iterator[dict[str, Any] | None]:
    """Step 5 for one scene: every pair of every group, as a pairs-file entry, or None below ``min_overlap``.

    Each frame's voxelised cloud (and its KD-tree) is computed once per scene; a frame without valid
    depth (sensor dropout) has no cloud, takes part in no pair, and is listed in ``no_depth``.
    """
    from scipy.spatial import cKDTree

    clouds: dict[int, np.ndarray | None] = {}
    trees: dict[int, Any] = {}

    def cloud(frame: ScanFrame) -> np.ndarray | None:
        if frame.index not in clouds:
            try:
                clouds[frame.index] = frame_cloud(
                    frame.depth,
                    scene.scene.K,
                    settings.voxel,
                    scene.scene.depth_scale,
                    settings.min_depth,
                    settings.max_depth,
                )
            except GeometryError:
                clouds[frame.index] = None
                no_depth.setdefault(scene.scene.name, []).append(frame.index)
        return clouds[frame.index]

    def tree(frame: ScanFrame):
        if frame.index not in trees:
            trees[frame.index] = cKDTree(cloud(frame).astype(np.float64))
        return trees[frame.index]

    for group in scene.groups:
        for a in range(len(group)):
            for b in range(a + 1, len(group)):
                ref, src = group[a], group[b]
                T = np.linalg.solve(ref.pose, src.pose)  # inv(pose_ref) @ pose_src
                if cloud(ref) is None or cloud(src) is None:
                    ov = 0.0
                else:
                    ov = pair_overlap(
                        cloud(ref),
                        cloud(src),
                        T,
                        settings.overlap_radius,
                        settings.overlap_mode,
                        tree(ref) if settings.overlap_mode != "ref" else None,
                    )
                if ov < settings.min_overlap:
                    yield None
                    continue
                yield {
                    "ref": {"color": str(ref.color.resolve()), "depth": str(ref.depth.resolve())},
                    "src": {"color": str(src.color.resolve()), "depth": str(src.depth.resolve())},
                    "T": T.tolist(),
                    "overlap": ov,
                    "bin": assign_bin(ov, settings.bins),
                    "scene": scene.scene.name,
                    "ref_index": ref.index,
                    "src_index": src.index,
                }
