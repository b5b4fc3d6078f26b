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

The pairs file (DESIGN.md, "Files users bring or get")::

    {"K": 3x3, "depth_scale": 1000.0,
     "pairs": [{"ref": {"color": p, "depth": p}, "src": {"color": p, "depth": p},
                "T": 4x4 src -> ref, "overlap": f, "bin": "3DMatch" | "3DLoMatch" | null,
                "scene": name, "ref_index": i, "src_index": j}, ...],
     "params": {every construction parameter}, "counts": {"total": n, "<bin>": n, "none": n}}

Paths are relative to the pairs file's folder (or to a root given when writing and reading). A pair
may carry its own ``"K"`` when its scene's intrinsics differ from the top-level one.
"""
from __future__ import annotations

import json
import math
import os
import re
import sys
from dataclasses import dataclass, field
from pathlib import Path
from typing import Annotated, Any, Callable, Mapping, Optional, Sequence

import numpy as np
import typer

from ..errors import GeometryError, InputError

DEFAULT_BINS: dict[str, tuple[float, float]] = {"3DMatch": (0.3, 0.7), "3DLoMatch": (0.1, 0.3)}
OVERLAP_MODES = ("src", "ref", "max", "mean")
_FRAME_RE = re.compile(r"^frame-(\d+)\.depth\.png$")

ProgressFn = Callable[[int, int], None]
_MODE_TEXT = {
    "src": "fraction of the voxelised src points with a ref point within overlap_radius under T",
    "ref": "fraction of the voxelised ref points with a src point (under T) within overlap_radius",
    "max": "max of the src-side and ref-side fractions of points within overlap_radius under T",
    "mean": "mean of the src-side and ref-side fractions of points within overlap_radius under T",
}


# --------------------------------------------------------------------------------------------------
# scan folders


@dataclass(frozen=True)
class ScanFrame:
    """One frame of a 3DMatch / 7-Scenes scan: ``pose`` (4, 4) float64 camera -> world."""

    index: int
    color: Path
    depth: Path
    pose: np.ndarray


def _is_scene(folder: Path) -> bool:
    return (folder / "camera-intrinsics.txt").is_file()


def find_scenes(scan_dir: str | Path) -> list[tuple[str, Path]]:
    """``[(scene name, folder)]``: the folder itself when it is a scan, else its scan sub-folders (sorted).

    Raises:
        InputError: the folder does not exist or holds no scan (no ``camera-intrinsics.txt``).
    """
    scan_dir = Path(scan_dir)
    if not scan_dir.is_dir():
        raise InputError(f"scan folder not found: {scan_dir}")
    if _is_scene(scan_dir):
        return [(scan_dir.resolve().name, scan_dir)]
    scenes = [(p.name, p) for p in sorted(scan_dir.iterdir()) if p.is_dir() and _is_scene(p)]
    if not scenes:
        raise InputError(
            f"{scan_dir}: not a 3DMatch / 7-Scenes scan folder (no camera-intrinsics.txt in it or in any "
            "sub-folder); expected frame-XXXXXX.{color.jpg,depth.png,pose.txt} next to camera-intrinsics.txt"
        )
    return scenes


def read_scene_intrinsics(scene_dir: Path) -> np.ndarray:
    """K (3, 3) float64 from a scan's ``camera-intrinsics.txt``."""
    from ..runtime.geometry.depth import check_intrinsics

    path = Path(scene_dir) / "camera-intrinsics.txt"
    try:
        K = np.loadtxt(path, dtype=np.float64)
    except (OSError, ValueError) as exc:
        raise InputError(f"{path}: not a readable 3x3 matrix of numbers ({exc})") from None
    return check_intrinsics(K, str(path))


def _read_pose(path: Path) -> np.ndarray:
    try:
        pose = np.loadtxt(path, dtype=np.float64)
    except (OSError, ValueError) as exc:
        raise InputError(f"{path}: not a readable 4x4 pose matrix ({exc})") from None
    if pose.shape != (4, 4):
        raise InputError(f"{path}: expected a 4x4 camera-to-world pose, got shape {pose.shape}")
    return pose


def list_frames(scene_dir: str | Path) -> tuple[list[ScanFrame], list[int]]:
    """Frames of one scan in index order, and the indices skipped for an invalid (non-finite) pose.

    7-Scenes / 3DMatch mark frames whose tracking failed with ``inf`` / ``nan`` poses; those have no
    ground truth and are skipped (and reported) rather than failing the build.

    Raises:
        InputError: no ``frame-*.depth.png``, or a frame without its colour image / pose file.
    """
    scene_dir = Path(scene_dir)
    found = []
    for p in scene_dir.iterdir():
        m = _FRAME_RE.match(p.name)
        if m:
            found.append((int(m.group(1)), m.group(1)))
    if not found:
        raise InputError(f"{scene_dir}: no frame-XXXXXX.depth.png files")
    frames, skipped = [], []
    for index, digits in sorted(found):
        stem = scene_dir / f"frame-{digits}"
        color = Path(f"{stem}.color.jpg")
        if not color.is_file():
            alt = Path(f"{stem}.color.png")
            if not alt.is_file():
                raise InputError(f"{scene_dir}: frame {digits} has a depth image but no colour image ({color.name})")
            color = alt
        pose_path = Path(f"{stem}.pose.txt")
        if not pose_path.is_file():
            raise InputError(f"{scene_dir}: frame {digits} has no pose file ({pose_path.name})")
        pose = _read_pose(pose_path)
        if not np.isfinite(pose).all():
            skipped.append(index)
            continue
        frames.append(ScanFrame(index, color, Path(f"{stem}.depth.png"), pose))
    return frames, skipped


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


def parse_bins(text: str | None) -> dict[str, tuple[float, float]]:
    """``"3DMatch=0.3:0.7,3DLoMatch=0.1:0.3"`` -> bins dict (None / empty -> :data:`DEFAULT_BINS`)."""
    if text is None or text.strip() == "":
        return dict(DEFAULT_BINS)
    bins: dict[str, tuple[float, float]] = {}
    for item in text.split(","):
        m = re.fullmatch(r"\s*([A-Za-z0-9_.-]+)\s*=\s*([0-9.eE+-]+)\s*:\s*([0-9.eE+-]+)\s*", item)
        if not m:
            raise InputError(f"--bins: expected NAME=LO:HI[,NAME=LO:HI...], got {item.strip()!r}")
        try:
            bins[m.group(1)] = (float(m.group(2)), float(m.group(3)))
        except ValueError:
            raise InputError(f"--bins: {item.strip()!r} has a bound that is not a number") from None
    return _check_bins(bins)


def _check_bins(bins: Mapping[str, Sequence[float]]) -> dict[str, tuple[float, float]]:
    out: dict[str, tuple[float, float]] = {}
    for name, rng in bins.items():
        try:
            lo, hi = (float(v) for v in rng)
        except (TypeError, ValueError):
            raise InputError(f"bin {name!r}: expected a (low, high) pair of overlaps, got {rng!r}") from None
        if not (0.0 <= lo < hi <= 1.0):
            raise InputError(f"bin {name!r}: expected 0 <= low < high <= 1, got ({lo}, {hi})")
        out[str(name)] = (lo, hi)
    return out


# --------------------------------------------------------------------------------------------------
# clouds and overlap


def frame_cloud(depth_path: str | Path, K: np.ndarray, voxel: float, depth_scale: float = 1000.0,
                min_depth: float = 0.1, max_depth: float = 6.0) -> np.ndarray:
    """A depth image back-projected with K and voxelised (barycentres): (N, 3) float32 metres, camera frame."""
    from ..runtime.geometry.depth import depth_to_points
    from ..runtime.geometry.voxel import voxel_subsample
    from ..image_io import read_depth

    depth = read_depth(depth_path, depth_scale)
    return voxel_subsample(depth_to_points(depth, K, min_depth, max_depth), voxel)


def _apply(T: np.ndarray, points: np.ndarray) -> np.ndarray:
    # float64 so a brute-force reference doing the same arithmetic gets the same distances
    return points.astype(np.float64) @ T[:3, :3].T + T[:3, 3]


def directional_overlap(query: np.ndarray, tree, radius: float) -> float:
    """Fraction of ``query`` points (M, 3) with a point of ``tree``'s cloud within ``radius`` (<=)."""
    dist, _ = tree.query(query, k=1, distance_upper_bound=radius * (1.0 + 1e-12))
    return float(np.count_nonzero(dist <= radius)) / float(query.shape[0])


def pair_overlap(ref_points: np.ndarray, src_points: np.ndarray, T: np.ndarray, radius: float = 0.0375,
                 mode: str = "src", ref_tree=None) -> float:
    """Overlap ratio of a pair under its ground-truth transform.

    Predator's definition (``scripts/cal_overlap.py`` of prs-eth/OverlapPredator, used for 3DMatch /
    3DLoMatch and so by GeoTransformer and DINOReg): the fraction of one cloud's points that have a
    point of the other cloud within ``radius`` once both are in one frame. It is one-directional;
    ``mode`` picks the direction:

    * ``"src"`` (default): fraction of source points p with ``min_q ||T p - q|| <= radius`` over
      reference points q (the source cloud is the one being registered);
    * ``"ref"``: the same from the reference side; ``"max"`` / ``"mean"``: of both directions.

    Args:
        ref_points: (N, 3) reference cloud, metres, reference camera frame (already voxelised).
        src_points: (M, 3) source cloud, metres, source camera frame.
        T: (4, 4) ground truth src -> ref.
        radius: metres (default 0.0375 = 1.5 x the 2.5 cm voxel, Predator's ``overlap_radius``).
        ref_tree: optional prebuilt ``scipy.spatial.cKDTree`` of ``ref_points`` (a cache).

    Returns:
        overlap in [0, 1].
    """
    from scipy.spatial import cKDTree

    if mode not in OVERLAP_MODES:
        raise InputError(f"overlap mode must be one of {', '.join(OVERLAP_MODES)}, got {mode!r}")
    src_in_ref = _apply(T, src_points)
    values = []
    if mode in ("src", "max", "mean"):
        tree = ref_tree if ref_tree is not None else cKDTree(ref_points.astype(np.float64))
        values.append(directional_overlap(src_in_ref, tree, radius))
    if mode in ("ref", "max", "mean"):
        values.append(directional_overlap(ref_points.astype(np.float64), cKDTree(src_in_ref), radius))
    if mode == "max":
        return max(values)
    if mode == "mean":
        return 0.5 * (values[0] + values[1])
    return values[0]


def assign_bin(overlap: float, bins: Mapping[str, tuple[float, float]]) -> str | None:
    """Name of the first bin with ``lo <= overlap < hi``, or None."""
    for name, (lo, hi) in bins.items():
        if lo <= overlap < hi:
            return name
    return None


# --------------------------------------------------------------------------------------------------
# building


def _positive_int(value: Any, name: str) -> int:
    if isinstance(value, bool) or not isinstance(value, (int, np.integer)) or value < 1:
        raise InputError(f"{name} must be a positive integer, got {value!r}")
    return int(value)


def _positive_float(value: Any, name: str) -> float:
    try:
        v = float(value)
    except (TypeError, ValueError):
        raise InputError(f"{name} must be a number, got {value!r}") from None
    if not (v > 0 and math.isfinite(v)):
        raise InputError(f"{name} must be > 0, got {value!r}")
    return v


def build_pairs(
    scan_dir: str | Path,
    sample_every: int = 50,
    group_size: int = 60,
    max_samples_per_scene: int | None = 100,
    min_overlap: float = 0.05,
    bins: Mapping[str, tuple[float, float]] | None = None,
    voxel: float = 0.025,
    overlap_radius: float = 0.0375,
    frame_range: tuple[int, int] | None = None,
    progress: Optional[ProgressFn] = None,
    overlap_mode: str = "src",
    depth_scale: float = 1000.0,
    min_depth: float = 0.1,
    max_depth: float = 6.0,
) -> dict[str, Any]:
    """Build RGBD-3DMatch-style pairs from a scan folder (see the module docstring for the steps).

    Args:
        scan_dir: one 3DMatch / 7-Scenes scan, or a folder of scans (one scene each).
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
        depth_scale, min_depth, max_depth: depth PNG units per metre and the valid range (metres).

    Returns:
        The pairs document with absolute paths (write it with :func:`write_pairs`). Deterministic:
        the same inputs give the same document.
    """
    from scipy.spatial import cKDTree

    sample_every = _positive_int(sample_every, "sample_every (--every)")
    group_size = _positive_int(group_size, "group_size (--group-size)")
    if group_size < 2:
        raise InputError("group_size (--group-size) must be >= 2: a group of one frame has no pair")
    if max_samples_per_scene is not None:
        max_samples_per_scene = _positive_int(max_samples_per_scene, "max_samples_per_scene (--max-samples)")
    try:
        min_overlap = float(min_overlap)
    except (TypeError, ValueError):
        raise InputError(f"min_overlap must be a number in [0, 1], got {min_overlap!r}") from None
    if not 0.0 <= min_overlap <= 1.0:
        raise InputError(f"min_overlap must be in [0, 1], got {min_overlap}")
    voxel = _positive_float(voxel, "voxel")
    overlap_radius = _positive_float(overlap_radius, "overlap_radius")
    depth_scale = _positive_float(depth_scale, "depth_scale")
    if overlap_mode not in OVERLAP_MODES:
        raise InputError(f"overlap mode must be one of {', '.join(OVERLAP_MODES)}, got {overlap_mode!r}")
    bins = _check_bins(DEFAULT_BINS if bins is None else bins)
    if frame_range is not None:
        lo, hi = (int(v) for v in frame_range)
        if hi <= lo or lo < 0:
            raise InputError(f"frame_range must be (A, B) with 0 <= A < B, got {tuple(frame_range)}")
        frame_range = (lo, hi)

    scenes = find_scenes(scan_dir)
    plan = []  # (scene name, K, groups of ScanFrame)
    skipped_all: dict[str, list[int]] = {}
    for name, folder in scenes:
        K = read_scene_intrinsics(folder)
        frames, skipped = list_frames(folder)
        if skipped:
            skipped_all[name] = skipped
        if frame_range is not None:
            frames = [f for f in frames if frame_range[0] <= f.index < frame_range[1]]
        samples = frames[::sample_every]
        if max_samples_per_scene is not None:
            samples = samples[:max_samples_per_scene]
        groups = [samples[g:g + group_size] for g in range(0, len(samples), group_size)]
        plan.append((name, K, [g for g in groups if len(g) >= 2], len(samples)))
    total = sum(len(g) * (len(g) - 1) // 2 for _, _, groups, _ in plan for g in groups)
    if total == 0:
        raise InputError(
            f"{scan_dir}: no pair to traverse with --every {sample_every} --group-size {group_size}"
            + (f" --frames {frame_range[0]}:{frame_range[1]}" if frame_range else "")
            + f" ({sum(p[3] for p in plan)} samples); use a smaller step or a wider frame range"
        )

    top_K = plan[0][1]
    pairs: list[dict[str, Any]] = []
    no_depth: dict[str, list[int]] = {}
    done = 0
    for name, K, groups, _ in plan:
        clouds: dict[int, np.ndarray | None] = {}
        trees: dict[int, Any] = {}

        def cloud(frame: ScanFrame) -> np.ndarray | None:
            # each frame's voxelised cloud (and its KD-tree) is computed once per scene; a frame
            # without valid depth (sensor dropout) has no cloud and takes part in no pair
            if frame.index not in clouds:
                try:
                    clouds[frame.index] = frame_cloud(frame.depth, K, voxel, depth_scale, min_depth, max_depth)
                except GeometryError:
                    clouds[frame.index] = None
                    no_depth.setdefault(name, []).append(frame.index)
            return clouds[frame.index]

        def tree(frame: ScanFrame):
            if frame.index not in trees:
                trees[frame.index] = cKDTree(cloud(frame).astype(np.float64))
            return trees[frame.index]

        for group in groups:
            for a in range(len(group)):
                for b in range(a + 1, len(group)):
                    ref, src = group[a], group[b]
                    T = np.linalg.solve(ref.pose, src.pose)  # inv(pose_ref) @ pose_src
                    if cloud(ref) is None or cloud(src) is None:
                        ov = 0.0
                    else:
                        ov = pair_overlap(cloud(ref), cloud(src), T, overlap_radius, overlap_mode,
                                          tree(ref) if overlap_mode != "ref" else None)
                    done += 1
                    if progress is not None:
                        progress(done, total)
                    if ov < min_overlap:
                        continue
                    entry: dict[str, Any] = {
                        "ref": {"color": str(ref.color.resolve()), "depth": str(ref.depth.resolve())},
                        "src": {"color": str(src.color.resolve()), "depth": str(src.depth.resolve())},
                        "T": T.tolist(),
                        "overlap": ov,
                        "bin": assign_bin(ov, bins),
                        "scene": name,
                        "ref_index": ref.index,
                        "src_index": src.index,
                    }
                    if not np.array_equal(K, top_K):
                        entry["K"] = K.tolist()
                    pairs.append(entry)

    counts = {"total": len(pairs), **{b: sum(p["bin"] == b for p in pairs) for b in bins},
              "none": sum(p["bin"] is None for p in pairs), "traversed": total}
    params = {
        "scan": str(Path(scan_dir).resolve()), "scenes": [n for n, _ in scenes],
        "sample_every": sample_every, "group_size": group_size, "max_samples_per_scene": max_samples_per_scene,
        "min_overlap": min_overlap, "bins": {k: list(v) for k, v in bins.items()}, "bin_ranges": "[lo, hi)",
        "voxel": voxel, "overlap_radius": overlap_radius, "overlap_mode": overlap_mode,
        "frame_range": None if frame_range is None else list(frame_range),
        "samples_per_scene": {n: s for n, _, _, s in plan},
        "depth_scale": depth_scale, "min_depth": min_depth, "max_depth": max_depth,
        "skipped_frames_invalid_pose": skipped_all, "frames_without_valid_depth": no_depth,
        "definition": "single frames, every N-th frame, groups of group_size samples, all pairs within a group "
                      "(ref = earlier frame); overlap (Predator's cal_overlap, as in the DINOReg appendix) = "
                      + _MODE_TEXT[overlap_mode],
    }
    return {"K": top_K.tolist(), "depth_scale": depth_scale, "pairs": pairs, "params": params, "counts": counts}


# --------------------------------------------------------------------------------------------------
# pairs file I/O


def _rel(path: str, root: Path) -> str:
    return Path(os.path.relpath(Path(path).resolve(), root.resolve())).as_posix()


def write_pairs(doc: Mapping[str, Any], path: str | Path, root: str | Path | None = None) -> Path:
    """Write a pairs document as JSON, image paths made relative to ``root`` (default: the file's folder)."""
    path = Path(path)
    base = Path(root) if root is not None else path.parent
    out = dict(doc)
    out["pairs"] = []
    for p in doc["pairs"]:
        q = dict(p)
        q["ref"] = {k: _rel(v, base) for k, v in p["ref"].items()}
        q["src"] = {k: _rel(v, base) for k, v in p["src"].items()}
        out["pairs"].append(q)
    path.parent.mkdir(parents=True, exist_ok=True)
    # one pair per line: readable, diffable and small (an indented 4x4 matrix takes 24 lines)
    head = {k: v for k, v in out.items() if k != "pairs"}
    lines = ["{"]
    for k, v in head.items():
        lines.append(f"  {json.dumps(k)}: {json.dumps(v)},")
    body = ",\n".join("    " + json.dumps(p) for p in out["pairs"])
    lines.append('  "pairs": [\n' + body + "\n  ]")
    lines.append("}")
    path.write_text("\n".join(lines) + "\n")
    return path


@dataclass
class PairSpec:
    """One pair of a pairs file: resolved image paths, ``T`` (4, 4) float64 src -> ref, ``K`` (3, 3)."""

    ref_color: Path
    ref_depth: Path
    src_color: Path
    src_depth: Path
    T: np.ndarray
    K: np.ndarray
    overlap: float | None = None
    bin: str | None = None
    scene: str = "scene"
    ref_index: int | None = None
    src_index: int | None = None

    @property
    def name(self) -> str:
        if self.ref_index is not None and self.src_index is not None:
            return f"{self.scene}:{self.ref_index}-{self.src_index}"
        return f"{self.scene}:{self.ref_depth.stem}-{self.src_depth.stem}"


@dataclass
class PairsFile:
    """A loaded pairs file."""

    path: Path
    root: Path
    K: np.ndarray
    pairs: list[PairSpec]
    depth_scale: float = 1000.0
    params: dict[str, Any] = field(default_factory=dict)


@dataclass
class RGBDPair:
    """Two loaded RGB-D frames: colour (H, W, 3) uint8 BGR, depth (H, W) float32 metres, K (3, 3);
    ``T`` (4, 4) src -> ref ground truth and ``overlap`` when known (None otherwise)."""

    name: str
    ref_color: np.ndarray
    ref_depth: np.ndarray
    src_color: np.ndarray
    src_depth: np.ndarray
    K: np.ndarray
    T: np.ndarray | None = None
    overlap: float | None = None


def read_pair(spec: PairSpec, depth_scale: float) -> RGBDPair:
    """Read the four images of one pairs-file pair."""
    from ..image_io import read_color, read_depth

    return RGBDPair(spec.name, read_color(spec.ref_color), read_depth(spec.ref_depth, depth_scale),
                    read_color(spec.src_color), read_depth(spec.src_depth, depth_scale), spec.K, spec.T, spec.overlap)


def _matrix(value: Any, shape: tuple[int, int], where: str) -> np.ndarray:
    try:
        m = np.asarray(value, dtype=np.float64)
    except (TypeError, ValueError):
        raise InputError(f"{where}: expected a {shape[0]}x{shape[1]} matrix of numbers, got {value!r:.80}") from None
    if m.shape != shape:
        raise InputError(f"{where}: expected a {shape[0]}x{shape[1]} matrix, got shape {m.shape}")
    if not np.isfinite(m).all():
        raise InputError(f"{where}: contains NaN or inf")
    return m


def _check_rigid(T: np.ndarray, where: str) -> None:
    if not np.allclose(T[3], [0.0, 0.0, 0.0, 1.0], atol=1e-6):
        raise InputError(f"{where}: the last row of a rigid transform must be [0, 0, 0, 1], got {T[3].tolist()}")
    R = T[:3, :3]
    err = float(np.abs(R.T @ R - np.eye(3)).max())
    if err > 1e-3 or np.linalg.det(R) <= 0:
        raise InputError(f"{where}: the 3x3 block is not a rotation (|R^T R - I| = {err:.2g}, "
                         f"det = {np.linalg.det(R):.3g})")


def load_pairs(path: str | Path, root: str | Path | None = None, check_files: bool = True) -> PairsFile:
    """Read and validate a pairs file.

    Args:
        path: the JSON pairs file.
        root: folder relative image paths are resolved against (default: the pairs file's folder).
        check_files: fail when an image does not exist (the error names the first missing files).

    Raises:
        InputError: unreadable / malformed JSON, a missing key, a bad matrix (named by pair index and
        key), a non-rigid T, or missing image files.
    """
    from ..runtime.geometry.depth import check_intrinsics

    path = Path(path)
    if not path.is_file():
        raise InputError(f"pairs file not found: {path}")
    try:
        doc = json.loads(path.read_text())
    except json.JSONDecodeError as exc:
        raise InputError(f"{path}: not valid JSON (line {exc.lineno}, column {exc.colno}: {exc.msg})") from None
    except (OSError, UnicodeDecodeError) as exc:
        raise InputError(f"{path}: cannot be read ({exc})") from None
    if not isinstance(doc, dict):
        raise InputError(f"{path}: expected a JSON object with keys 'K' and 'pairs', got a {type(doc).__name__}")
    for key in ("K", "pairs"):
        if key not in doc:
            raise InputError(f"{path}: missing key '{key}' (a pairs file is {{\"K\": 3x3, \"pairs\": [...]}})")
    base = Path(root) if root is not None else path.parent
    if not base.is_dir():
        raise InputError(f"pairs root folder not found: {base}")
    K = check_intrinsics(_matrix(doc["K"], (3, 3), f"{path}: K"), f"{path}: K")
    depth_scale = _positive_float(doc.get("depth_scale", 1000.0), f"{path}: depth_scale")
    if not isinstance(doc["pairs"], list):
        raise InputError(f"{path}: 'pairs' must be a list, got {type(doc['pairs']).__name__}")
    if not doc["pairs"]:
        raise InputError(f"{path}: 'pairs' is empty")
    specs: list[PairSpec] = []
    missing: list[str] = []
    for i, p in enumerate(doc["pairs"]):
        where = f"{path}: pairs[{i}]"
        if not isinstance(p, dict):
            raise InputError(f"{where}: expected an object, got {type(p).__name__}")
        for key in ("ref", "src", "T"):
            if key not in p:
                raise InputError(f"{where}: missing key '{key}'")
        files = {}
        for side in ("ref", "src"):
            s = p[side]
            if not isinstance(s, dict):
                raise InputError(f"{where}.{side}: expected {{\"color\": path, \"depth\": path}}, got {s!r:.80}")
            for kind in ("color", "depth"):
                if kind not in s:
                    raise InputError(f"{where}.{side}: missing key '{kind}'")
                if not isinstance(s[kind], str) or not s[kind]:
                    raise InputError(f"{where}.{side}.{kind}: expected a path string, got {s[kind]!r}")
                f = Path(s[kind])
                f = (f if f.is_absolute() else base / f).resolve()
                files[f"{side}_{kind}"] = f
                if check_files and not f.is_file():
                    missing.append(f"pairs[{i}].{side}.{kind} = {f}")
        T = _matrix(p["T"], (4, 4), f"{where}.T")
        _check_rigid(T, f"{where}.T")
        Kp = K if "K" not in p else check_intrinsics(_matrix(p["K"], (3, 3), f"{where}.K"), f"{where}.K")
        overlap = p.get("overlap")
        if overlap is not None:
            if isinstance(overlap, bool) or not isinstance(overlap, (int, float)) or not 0.0 <= overlap <= 1.0:
                raise InputError(f"{where}.overlap: expected a number in [0, 1] or null, got {overlap!r}")
        b = p.get("bin")
        if b is not None and not isinstance(b, str):
            raise InputError(f"{where}.bin: expected a bin name or null, got {b!r}")
        idx = {}
        for key in ("ref_index", "src_index"):
            v = p.get(key)
            if v is not None and (isinstance(v, bool) or not isinstance(v, int)):
                raise InputError(f"{where}.{key}: expected an integer frame index or null, got {v!r}")
            idx[key] = v
        specs.append(PairSpec(files["ref_color"], files["ref_depth"], files["src_color"], files["src_depth"], T, Kp,
                              None if overlap is None else float(overlap), b, str(p.get("scene", "scene")),
                              idx["ref_index"], idx["src_index"]))
    if missing:
        shown = "; ".join(missing[:5]) + (f"; ... and {len(missing) - 5} more" if len(missing) > 5 else "")
        raise InputError(f"{path}: {len(missing)} image file(s) not found (paths are relative to {base}; "
                         f"pass the right root): {shown}")
    params = doc.get("params") if isinstance(doc.get("params"), dict) else {}
    return PairsFile(path, base, K, specs, depth_scale, params)


# --------------------------------------------------------------------------------------------------
# command line


def pairs_command(
    scan: Annotated[Path, typer.Argument(help="3DMatch / 7-Scenes scan folder (or a folder of scans).")],
    out: Annotated[Path, typer.Option("--out", help="Pairs file (JSON) to write.")],
    every: Annotated[int, typer.Option("--every", help="Frame step between samples (3DMatch: 50).")] = 50,
    group_size: Annotated[int, typer.Option("--group-size", help="Samples per group; all pairs in a group are traversed.")] = 60,
    max_samples: Annotated[int, typer.Option("--max-samples", help="Cap on samples per scene (test set: 100).")] = 100,
    frames: Annotated[Optional[str], typer.Option("--frames", help="Frame index range A:B (B exclusive) before sampling.")] = None,
    min_overlap: Annotated[float, typer.Option("--min-overlap", help="Keep pairs with at least this overlap.")] = 0.05,
    voxel: Annotated[float, typer.Option("--voxel", help="Voxel size (m) of the clouds the overlap is computed on.")] = 0.025,
    overlap_radius: Annotated[float, typer.Option("--overlap-radius", help="Overlap neighbour radius (m).")] = 0.0375,
    overlap_mode: Annotated[str, typer.Option("--overlap-mode", help="Overlap direction: src, ref, max or mean.")] = "src",
    bins: Annotated[Optional[str], typer.Option("--bins", help="NAME=LO:HI,... (default 3DMatch=0.3:0.7,3DLoMatch=0.1:0.3).")] = None,
    root: Annotated[Optional[Path], typer.Option("--root", help="Write image paths relative to this folder (default: the pairs file's).")] = None,
) -> None:
    """Build a pairs file (RGBD-3DMatch / RGBD-3DLoMatch construction) from a 3DMatch-format scan."""
    from rich.console import Console
    from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeRemainingColumn
    from rich.table import Table

    bins_ = parse_bins(bins)
    frame_range = parse_frame_range(frames)
    err = Console(stderr=True)
    with Progress(TextColumn("pair overlaps"), BarColumn(), MofNCompleteColumn(), TimeRemainingColumn(),
                  console=err, transient=True) as bar:
        task = bar.add_task("overlaps", total=None)
        doc = build_pairs(scan, every, group_size, max_samples, min_overlap, bins_, voxel, overlap_radius,
                          frame_range, lambda d, t: bar.update(task, completed=d, total=t), overlap_mode=overlap_mode)
    write_pairs(doc, out, root)
    table = Table(title=f"pairs written to {out}")
    for col in ("traversed", "kept (>= min overlap)", *doc["params"]["bins"], "no bin"):
        table.add_column(col)
    c = doc["counts"]
    table.add_row(str(c["traversed"]), str(c["total"]), *[str(c[b]) for b in doc["params"]["bins"]], str(c["none"]))
    Console(width=None if sys.stdout.isatty() else 120).print(table)
