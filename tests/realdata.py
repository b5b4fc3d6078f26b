"""Helpers for tests on the real shared data (importable from tests: pytest adds tests/ to sys.path)."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

DATA = Path(__file__).resolve().parents[2] / "shared" / "data"
REDKITCHEN = DATA / "redkitchen"
KITTI = DATA / "kitti-object"
TINY_SEED = 7  # seed of the session-wide random-init tiny bundle (conftest.tiny_bundle)


def require(path: Path) -> Path:
    if not path.exists():
        pytest.skip(f"real data not available: {path} is absent (see shared/data/README.md)")
    return path


def load_rgbd(scan: Path, index: int) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """(color BGR uint8 (H,W,3), depth (H,W) float32 m, K (3,3), pose (4,4) cam->world) of a 3DMatch frame."""
    import cv2

    color = cv2.imread(str(scan / f"frame-{index:06d}.color.jpg"), cv2.IMREAD_COLOR)
    depth = cv2.imread(str(scan / f"frame-{index:06d}.depth.png"), cv2.IMREAD_UNCHANGED).astype(np.float32) / 1000.0
    K = np.loadtxt(scan / "camera-intrinsics.txt")
    pose = np.loadtxt(scan / f"frame-{index:06d}.pose.txt")
    return color, depth, K, pose


def scan_pairs_file(
    scan: Path, frames: tuple[tuple[int, int], ...], path: Path, scene: str, bin_: str = "3DMatch"
) -> Path:
    """A pairs file of a 3DMatch-layout scan: one pair per (ref, src) frame index, T from the scan's poses."""
    from dinoreg_edge.data.pairs import write_pairs

    K = np.loadtxt(scan / "camera-intrinsics.txt")

    def side(k: int) -> dict:
        return {"color": str(scan / f"frame-{k:06d}.color.jpg"), "depth": str(scan / f"frame-{k:06d}.depth.png")}

    pairs = []
    for i, j in frames:
        pi, pj = (np.loadtxt(scan / f"frame-{k:06d}.pose.txt") for k in (i, j))
        T = (np.linalg.inv(pi) @ pj).tolist()
        pairs.append({"ref": side(i), "src": side(j), "T": T, "overlap": 0.5, "bin": bin_, "scene": scene})
    return write_pairs({"K": K.tolist(), "pairs": pairs, "params": {}}, path)
