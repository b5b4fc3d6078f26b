"""Calibrate KPConv neighbour limits on real frames (prints JSON and a table).

    dinoreg-edge bench calibrate-neighbors [--data ../shared/data]

Indoor: redkitchen depth frames 0-380 (every 20th), at 2.5 cm voxels (``INDOOR_PYRAMID``) and at the
tiny preset's 3 cm voxels (``TINY_INDOOR_PYRAMID``). Outdoor: KITTI velodyne scans, 30 cm voxels.
The results are the limits written in ``runtime/geometry/config.py``.
"""

from __future__ import annotations

import json
from pathlib import Path

from dinoreg_edge.bench.common import moved_to_cli
from dinoreg_edge.core.depth import depth_to_points
from dinoreg_edge.core.voxel import voxel_subsample
from dinoreg_edge.data.locations import SHARED_DATA
from dinoreg_edge.data.scans import read_scan_rgbd, read_scene_intrinsics
from dinoreg_edge.devices.replay.kitti import read_velodyne_bin
from dinoreg_edge.runtime.geometry.config import INDOOR_PYRAMID, OUTDOOR_PYRAMID, TINY_INDOOR_PYRAMID, PyramidConfig
from dinoreg_edge.runtime.geometry.pyramid import calibrate_neighbor_limits


def calibrate_neighbors(data: Path = SHARED_DATA) -> dict:
    """The neighbour limits of the indoor, tiny indoor and outdoor pyramids on ``data``'s frames (printed)."""
    scan = data / "redkitchen"
    K = read_scene_intrinsics(scan)
    depth_points = [depth_to_points(read_scan_rgbd(scan, i)[1], K) for i in range(0, 400, 20)]
    indoor = [voxel_subsample(p, INDOOR_PYRAMID.voxel_size) for p in depth_points]
    tiny = [voxel_subsample(p, TINY_INDOOR_PYRAMID.voxel_size) for p in depth_points]
    outdoor = [
        voxel_subsample(read_velodyne_bin(f)[:, :3], OUTDOOR_PYRAMID.voxel_size)
        for f in sorted((data / "kitti-object" / "velodyne").glob("*.bin"))
    ]
    wide = 128
    result = {
        "indoor": calibrate_neighbor_limits(
            indoor, PyramidConfig(4, INDOOR_PYRAMID.voxel_size, INDOOR_PYRAMID.init_radius, (wide,) * 4)
        ),
        "indoor_tiny": calibrate_neighbor_limits(
            tiny, PyramidConfig(4, TINY_INDOOR_PYRAMID.voxel_size, TINY_INDOOR_PYRAMID.init_radius, (wide,) * 4)
        ),
        "outdoor": calibrate_neighbor_limits(
            outdoor, PyramidConfig(5, OUTDOOR_PYRAMID.voxel_size, OUTDOOR_PYRAMID.init_radius, (wide,) * 5)
        ),
        "indoor_frames": len(indoor),
        "outdoor_frames": len(outdoor),
    }
    print(json.dumps(result))
    print(f"{'set':8s} {'frames':>6s}  limits per stage")
    print(f"{'indoor':8s} {len(indoor):6d}  {result['indoor']}")
    print(f"{'tiny':8s} {len(tiny):6d}  {result['indoor_tiny']}")
    print(f"{'outdoor':8s} {len(outdoor):6d}  {result['outdoor']}")
    return result


if __name__ == "__main__":
    moved_to_cli("calibrate-neighbors")
