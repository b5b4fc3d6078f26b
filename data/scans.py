"""The 3DMatch / 7-Scenes scan folder layout (``shared/data/README.md``): frames, poses, intrinsics.

A scan folder holds ``camera-intrinsics.txt`` (3x3 K) and per frame ``frame-XXXXXX.color.jpg``
(or ``.color.png``), ``frame-XXXXXX.depth.png`` (16-bit millimetres) and ``frame-XXXXXX.pose.txt``
(4x4 camera -> world). This module is the one reader of that layout for pairs, training,
quantization calibration and benchmarks; the replay source and the recorder use its names too.
"""

from __future__ import annotations

import re
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from dinoreg_edge.core.depth import check_intrinsics
from dinoreg_edge.data.pairs import read_rgbd
from dinoreg_edge.errors import InputError

# The layout's names, the one definition for every reader and writer of it (replay, recorder).
INTRINSICS_FILE = "camera-intrinsics.txt"
FRAME_PREFIX = "frame-"  # + the frame number: frame-000012 (six digits as written)
COLOR_EXTENSIONS = ("jpg", "png")
DEPTH_SUFFIX = ".depth.png"
POSE_SUFFIX = ".pose.txt"
TIMESTAMPS_FILE = "timestamps.txt"  # the recorder's commit log: one "index timestamp" line per complete frame
DEPTH_FRAME_RE = re.compile(rf"^{FRAME_PREFIX}(\d+){re.escape(DEPTH_SUFFIX)}$")
# Any frame file: frame-000012.color.jpg -> (12, "color", "jpg")
FRAME_FILE_RE = re.compile(rf"^{FRAME_PREFIX}(\d+)\.(color|depth|pose)\.(jpg|jpeg|png|txt)$")


def frame_stem(index: int) -> str:
    """The file-name stem of frame ``index`` as written: ``frame-000012``."""
    return f"{FRAME_PREFIX}{index:06d}"


def color_suffix(extension: str) -> str:
    """``.color.jpg`` / ``.color.png``: the colour image's suffix for one of :data:`COLOR_EXTENSIONS`."""
    return f".color.{extension}"


def read_timestamps_file(path: Path) -> list[tuple[int, float]]:
    """Committed ``(index, timestamp)`` pairs of a recorder ``timestamps.txt``, in file order.

    Blank lines and ``#`` comments are skipped. A final line without its newline is an
    interrupted commit (the recorder writes each line with its newline in one call) and is
    ignored; so are unparseable lines and repeated indices (first wins). Timestamps: seconds.
    """
    try:
        data = path.read_bytes()
    except OSError as exc:
        raise InputError(f"3dmatch {path}: cannot read it ({exc.strerror or exc})") from None
    end = data.rfind(b"\n")
    text = data[: end + 1].decode("utf-8", errors="replace")
    out: list[tuple[int, float]] = []
    seen: set[int] = set()
    for line in text.splitlines():
        tokens = line.split()
        if not tokens or tokens[0].startswith("#") or len(tokens) < 2:
            continue
        try:
            index, ts = int(tokens[0]), float(tokens[1])
        except ValueError:
            continue
        if index < 0 or index in seen:
            continue
        seen.add(index)
        out.append((index, ts))
    return out


@dataclass(frozen=True)
class ScanFrame:
    """One frame of a 3DMatch / 7-Scenes scan: ``pose`` (4, 4) float64 camera -> world."""

    index: int
    color: Path
    depth: Path
    pose: np.ndarray


def is_scan(folder: Path) -> bool:
    """Whether ``folder`` is a 3DMatch / 7-Scenes scan (it holds ``camera-intrinsics.txt``)."""
    return (folder / INTRINSICS_FILE).is_file()


def read_scene_intrinsics(scene_dir: Path) -> np.ndarray:
    """K (3, 3) float64 from a scan's ``camera-intrinsics.txt``."""
    path = Path(scene_dir) / INTRINSICS_FILE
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


def list_frames(scene_dir: str | Path, require_pose: bool = True) -> tuple[list[ScanFrame], list[int]]:
    """Frames of one scan that have a ground-truth pose, in index order, and the indices skipped.

    With ``require_pose=False`` every whole frame is listed (a frame without a usable pose gets a
    NaN pose) and nothing is skipped: ``adapt`` gives such a recording its own poses.

    A frame is skipped (and its index reported) when it has no pose file (a recording of a live
    camera stores a pose only when the source gave one) or a non-finite pose (7-Scenes / 3DMatch
    mark frames whose tracking failed with ``inf`` / ``nan``): neither has a ground truth. In a
    recorder's folder (it holds :data:`TIMESTAMPS_FILE`) only the committed frames count; files of
    an interrupted frame are ignored.

    Raises:
        InputError: no ``frame-*.depth.png``, or a frame without its colour image.
    """
    scene_dir = Path(scene_dir)
    found = []
    for p in scene_dir.iterdir():
        m = DEPTH_FRAME_RE.match(p.name)
        if m:
            found.append((int(m.group(1)), m.group(1)))
    if not found:
        raise InputError(f"{scene_dir}: no frame-XXXXXX.depth.png files")
    log_path = scene_dir / TIMESTAMPS_FILE
    if log_path.is_file():
        committed = {index for index, _ in read_timestamps_file(log_path)}
        found = [(index, digits) for index, digits in found if index in committed]
    frames, skipped = [], []
    for index, digits in sorted(found):
        stem = scene_dir / f"{FRAME_PREFIX}{digits}"
        if not Path(f"{stem}{POSE_SUFFIX}").is_file():
            colour = _colour_file(scene_dir, stem)  # a frame must still be whole
            if require_pose:
                skipped.append(index)
            else:
                frames.append(ScanFrame(index, colour, Path(f"{stem}{DEPTH_SUFFIX}"), np.full((4, 4), np.nan)))
            continue
        frame = _frame_files(scene_dir, index, stem)
        if require_pose and not np.isfinite(frame.pose).all():
            skipped.append(index)
            continue
        frames.append(frame)
    return frames, skipped


def scan_frame(scene_dir: str | Path, index: int) -> ScanFrame:
    """Frame ``index`` of a scan: its colour, depth and pose files (the pose may be non-finite: tracking lost).

    Raises:
        InputError: the frame's depth image, colour image or pose file is missing.
    """
    scene_dir = Path(scene_dir)
    stem = scene_dir / frame_stem(index)
    if not Path(f"{stem}{DEPTH_SUFFIX}").is_file():
        raise InputError(f"{scene_dir}: no frame {index} ({stem.name}{DEPTH_SUFFIX} not found)")
    return _frame_files(scene_dir, index, stem)


def _colour_file(scene_dir: Path, stem: Path) -> Path:
    color = Path(f"{stem}{color_suffix('jpg')}")
    if color.is_file():
        return color
    alt = Path(f"{stem}{color_suffix('png')}")
    if not alt.is_file():
        raise InputError(f"{scene_dir}: {stem.name} has a depth image but no colour image ({color.name})")
    return alt


def _frame_files(scene_dir: Path, index: int, stem: Path) -> ScanFrame:
    color = _colour_file(scene_dir, stem)
    pose_path = Path(f"{stem}{POSE_SUFFIX}")
    if not pose_path.is_file():
        raise InputError(f"{scene_dir}: {stem.name} has no pose file ({pose_path.name})")
    return ScanFrame(index, color, Path(f"{stem}{DEPTH_SUFFIX}"), _read_pose(pose_path))


def read_scan_rgbd(
    scene_dir: str | Path, index: int, depth_scale: float = 1000.0
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Frame ``index`` of a scan, loaded: colour (H, W, 3) uint8 BGR, depth (H, W) float32 metres, pose (4, 4)."""
    frame = scan_frame(scene_dir, index)
    color, depth = read_rgbd(frame.color, frame.depth, depth_scale)
    return color, depth, frame.pose
