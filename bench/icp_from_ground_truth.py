"""How far ICP moves away from the ground truth: does a dataset's depth agree with its poses?

    dinoreg-edge bench icp-from-ground-truth PAIRS.json [--root DIR] [--threads 2] [--json-out OUT]

Per pair of a pairs file, both depth images are back-projected and voxelised at 5 cm (about the
tiny preset's fine level, which the runtime's ICP aligns), then the runtime's point-to-plane ICP
(:func:`runtime.icp.point_to_plane_icp`, max distances 0.1 m then 0.05 m, as the refinement runs)
starts *at* the ground-truth pose. On depth that is consistent with the poses it stays put; how far
it moves (RRE / RTE between the ICP pose and the ground truth) is the accuracy against that ground
truth that any depth-fitting refinement gives up. Prints JSON and a table of medians per bin.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

from dinoreg_edge.bench.common import emit, moved_to_cli
from dinoreg_edge.core.threads import pin_threads

VOXEL_M = 0.05
DISTANCES_M = (0.1, 0.05)


def icp_from_ground_truth(
    pairs_file: Path, root: Path | None = None, threads: int = 2, json_out: Path | None = None
) -> dict[str, Any]:
    """ICP started at each pair's ground truth, and how far it moved; print JSON and a table per bin."""
    pin_threads(threads)
    import numpy as np
    from scipy.spatial.transform import Rotation

    from dinoreg_edge.core.depth import depth_to_points
    from dinoreg_edge.core.image_io import read_depth
    from dinoreg_edge.core.transforms import relative_rotation_error_deg, relative_translation_error
    from dinoreg_edge.core.voxel import voxel_subsample
    from dinoreg_edge.data.pairs import load_pairs
    from dinoreg_edge.runtime.icp import estimate_normals, point_to_plane_icp

    doc = load_pairs(pairs_file, root)
    per_bin: dict[str, list[tuple[float, float, float]]] = {}
    pairs = []
    for p in doc.pairs:
        ref = voxel_subsample(depth_to_points(read_depth(p.ref_depth, p.depth_scale), p.K), VOXEL_M).astype(np.float64)
        src = voxel_subsample(depth_to_points(read_depth(p.src_depth, p.depth_scale), p.K), VOXEL_M).astype(np.float64)
        T_gt = np.array(p.T, dtype=np.float64)
        # pose files hold rotations orthonormal to ~1e-5 only, which alone reads as ~0.2 deg near zero
        T_gt[:3, :3] = Rotation.from_matrix(T_gt[:3, :3]).as_matrix()
        normals = estimate_normals(ref, DISTANCES_M[0], workers=threads)
        T, fitness = T_gt, 0.0
        for dist in DISTANCES_M:
            T, fitness, _ = point_to_plane_icp(ref, src, T, dist, ref_normals=normals, workers=threads)
        rre = float(relative_rotation_error_deg(T[:3, :3], T_gt[:3, :3]))
        rte = float(relative_translation_error(T[:3, 3], T_gt[:3, 3]))
        per_bin.setdefault(p.bin or "unbinned", []).append((rre, rte, fitness))
        pairs.append(
            {"name": p.name, "bin": p.bin, "overlap": p.overlap, "RRE_deg": rre, "RTE_m": rte, "fitness": fitness}
        )
    summary = {}
    rows = []
    for name, values in sorted(per_bin.items()):
        v = np.array(values)
        summary[name] = {
            "n": len(v),
            "RRE_median_deg": float(np.median(v[:, 0])),
            "RTE_median_m": float(np.median(v[:, 1])),
            "RRE_max_deg": float(v[:, 0].max()),
            "fitness_median": float(np.median(v[:, 2])),
        }
        s = summary[name]
        rows.append(
            (
                name,
                str(s["n"]),
                f"{s['RRE_median_deg']:.2f}",
                f"{s['RTE_median_m']:.3f}",
                f"{s['RRE_max_deg']:.2f}",
                f"{s['fitness_median']:.2f}",
            )
        )
    result = {
        "pairs_file": str(pairs_file),
        "voxel_m": VOXEL_M,
        "distances_m": list(DISTANCES_M),
        "threads": threads,
        "bins": summary,
        "pairs": pairs,
    }
    emit(
        result,
        rows,
        ("bin", "n", "ICP-vs-GT RRE median (deg)", "RTE median (m)", "RRE max (deg)", "fitness"),
        json_out,
    )
    return result


if __name__ == "__main__":
    moved_to_cli("icp-from-ground-truth")
