"""Geometry preprocessing speed (torch-free) for 2k / 10k / 30k-point clouds on pinned threads.

    dinoreg-edge bench geometry-speed [--threads 2] [--repeats 5] [--json-out OUT]

Per size: a real redkitchen frame back-projected, voxelised at the voxel size that gives about
that many points, then the 4-stage KPConv pyramid, the superpoint mapping and the patch partition
(``runtime.frame_geometry.prepare_frame_geometry``). Prints JSON and a table of medians (ms).
"""

from __future__ import annotations

import time
from pathlib import Path
from typing import Any

from dinoreg_edge.bench.common import DEFAULT_DATA, emit, moved_to_cli, summarize
from dinoreg_edge.core.threads import pin_threads


def geometry_speed(
    threads: int = 2, repeats: int = 5, data: Path = DEFAULT_DATA, json_out: Path | None = None
) -> dict[str, Any]:
    """Median times of back-projection, voxelisation and the pyramid per cloud size; print JSON and a table."""
    pin_threads(threads)
    import numpy as np

    from dinoreg_edge.core.depth import depth_to_points
    from dinoreg_edge.core.voxel import voxel_subsample
    from dinoreg_edge.data.scans import read_scan_rgbd, read_scene_intrinsics
    from dinoreg_edge.runtime.frame_geometry import prepare_frame_geometry
    from dinoreg_edge.runtime.geometry.config import INDOOR_PYRAMID

    scan = data / "redkitchen"
    K = read_scene_intrinsics(scan)
    depth = read_scan_rgbd(scan, 0)[1]
    dense = depth_to_points(depth, K)
    result = {"threads": threads, "sizes": {}}
    rows = []
    for target in (2000, 10000, 30000):
        # choose the voxel whose cloud is closest to the target size (the pyramid keeps 2.5 cm radii)
        voxels = np.geomspace(0.005, 0.08, 40)
        counts = np.array([voxel_subsample(dense, v).shape[0] for v in voxels])
        voxel = float(voxels[np.argmin(np.abs(counts - target))])
        backproject, vox, geom = [], [], []
        for _ in range(repeats):
            t0 = time.perf_counter()
            pts = depth_to_points(depth, K)
            t1 = time.perf_counter()
            cloud = voxel_subsample(pts, voxel)
            t2 = time.perf_counter()
            g = prepare_frame_geometry(cloud, INDOOR_PYRAMID, 64, 8, K, depth.shape, (24, 32), 3, workers=threads)
            t3 = time.perf_counter()
            backproject.append((t1 - t0) * 1e3)
            vox.append((t2 - t1) * 1e3)
            geom.append((t3 - t2) * 1e3)
        entry = {
            "points": int(cloud.shape[0]),
            "voxel_m": voxel,
            "superpoints": g.num_superpoints,
            "backproject_ms": summarize(backproject),
            "voxelise_ms": summarize(vox),
            "pyramid_mapping_partition_ms": summarize(geom),
        }
        result["sizes"][str(target)] = entry
        rows.append(
            (
                str(entry["points"]),
                f"{voxel * 100:.2f}",
                f"{np.median(backproject):.1f}",
                f"{np.median(vox):.1f}",
                f"{np.median(geom):.1f}",
                f"{np.median(backproject) + np.median(vox) + np.median(geom):.1f}",
            )
        )
    emit(
        result,
        rows,
        ("points", "voxel cm", "back-project ms", "voxelise ms", "pyramid+map+partition ms", "total ms"),
        json_out,
    )
    return result


if __name__ == "__main__":
    moved_to_cli("geometry-speed")
