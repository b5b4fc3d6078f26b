"""The pairs file (docs/design.md, "File formats"): schema, reader, writer, overlap bins.

::

    {"K": 3x3, "depth_scale": 1000.0,
     "pairs": [{"ref": {"color": p, "depth": p}, "src": {"color": p, "depth": p},
                "T": 4x4 src -> ref, "overlap": f, "bin": "3DMatch" | "3DLoMatch" | null,
                "scene": name, "ref_index": i, "src_index": j}, ...],
     "params": {every construction parameter}, "counts": {"total": n, "<bin>": n, "none": n}}

Paths are relative to the pairs file's folder (or to a root given when writing and reading). A pair
may carry its own ``"K"`` and ``"depth_scale"`` when its scene's intrinsics or depth units differ
from the top-level ones (a file over several scenes and sensors). Overlap bins
are half-open ranges ``[lo, hi)``: RGBD-3DMatch [0.3, 0.7), RGBD-3DLoMatch [0.1, 0.3).
"""

from __future__ import annotations

import json
import math
import os
import re
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from dinoreg_edge.core.depth import check_intrinsics
from dinoreg_edge.core.documents import load_json
from dinoreg_edge.core.image_io import read_color, read_depth
from dinoreg_edge.errors import InputError

# A pairs file takes ~500 bytes a pair: 128 MiB is ~250 000 pairs, far more than a benchmark lists
# (3DMatch's test set has 1 623), yet a bound on what is read into memory.
MAX_PAIRS_BYTES = 128 * 1024 * 1024
DEFAULT_BINS: dict[str, tuple[float, float]] = {"3DMatch": (0.3, 0.7), "3DLoMatch": (0.1, 0.3)}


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
    return check_bins(bins)


def check_bins(bins: Mapping[str, Sequence[float]]) -> dict[str, tuple[float, float]]:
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


def assign_bin(overlap: float, bins: Mapping[str, tuple[float, float]]) -> str | None:
    """Name of the first bin with ``lo <= overlap < hi``, or None."""
    for name, (lo, hi) in bins.items():
        if lo <= overlap < hi:
            return name
    return None


def positive_float(value: Any, name: str) -> float:
    try:
        v = float(value)
    except (TypeError, ValueError):
        raise InputError(f"{name} must be a number, got {value!r}") from None
    if not (v > 0 and math.isfinite(v)):
        raise InputError(f"{name} must be > 0, got {value!r}")
    return v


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
    """One pair of a pairs file: resolved image paths, ``T`` (4, 4) float64 src -> ref, ``K`` (3, 3),
    ``depth_scale`` raw depth units per metre of both frames."""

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
    depth_scale: float = 1000.0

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


def read_rgbd(
    color_path: str | Path, depth_path: str | Path, depth_scale: float = 1000.0
) -> tuple[np.ndarray, np.ndarray]:
    """One RGB-D frame: colour (H, W, 3) uint8 BGR and depth (H, W) float32 metres (raw / ``depth_scale``).

    Raises:
        InputError: an unreadable image, or a depth image not registered to the colour one (other size).
    """
    color, depth = read_color(color_path), read_depth(depth_path, depth_scale)
    if color.shape[:2] != depth.shape[:2]:
        raise InputError(
            f"{depth_path} is {depth.shape[1]}x{depth.shape[0]} but {color_path} is "
            f"{color.shape[1]}x{color.shape[0]}: depth must be registered to the colour image (same size)"
        )
    return color, depth


def read_pair(spec: PairSpec) -> RGBDPair:
    """Read the four images of one pairs-file pair (depth in the pair's own units)."""
    (rc, rd) = read_rgbd(spec.ref_color, spec.ref_depth, spec.depth_scale)
    (sc, sd) = read_rgbd(spec.src_color, spec.src_depth, spec.depth_scale)
    return RGBDPair(spec.name, rc, rd, sc, sd, spec.K, spec.T, spec.overlap)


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
        raise InputError(
            f"{where}: the 3x3 block is not a rotation (|R^T R - I| = {err:.2g}, det = {np.linalg.det(R):.3g})"
        )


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
    path = Path(path)
    if not path.is_file():
        raise InputError(f"pairs file not found: {path}")
    doc = load_json(path, MAX_PAIRS_BYTES)  # a DocumentError (an InputError) names the file and the problem
    if not isinstance(doc, dict):
        raise InputError(f"{path}: expected a JSON object with keys 'K' and 'pairs', got a {type(doc).__name__}")
    for key in ("K", "pairs"):
        if key not in doc:
            raise InputError(f'{path}: missing key \'{key}\' (a pairs file is {{"K": 3x3, "pairs": [...]}})')
    base = Path(root) if root is not None else path.parent
    if not base.is_dir():
        raise InputError(f"pairs root folder not found: {base}")
    K = check_intrinsics(_matrix(doc["K"], (3, 3), f"{path}: K"), f"{path}: K")
    depth_scale = positive_float(doc.get("depth_scale", 1000.0), f"{path}: depth_scale")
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
                raise InputError(f'{where}.{side}: expected {{"color": path, "depth": path}}, got {s!r:.80}')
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
        scale = depth_scale if "depth_scale" not in p else positive_float(p["depth_scale"], f"{where}.depth_scale")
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
        specs.append(
            PairSpec(
                files["ref_color"],
                files["ref_depth"],
                files["src_color"],
                files["src_depth"],
                T,
                Kp,
                None if overlap is None else float(overlap),
                b,
                str(p.get("scene", "scene")),
                idx["ref_index"],
                idx["src_index"],
                scale,
            )
        )
    if missing:
        shown = "; ".join(missing[:5]) + (f"; ... and {len(missing) - 5} more" if len(missing) > 5 else "")
        raise InputError(
            f"{path}: {len(missing)} image file(s) not found (paths are relative to {base}; "
            f"pass the right root): {shown}"
        )
    params = doc.get("params") if isinstance(doc.get("params"), dict) else {}
    return PairsFile(path, base, K, specs, depth_scale, params)
