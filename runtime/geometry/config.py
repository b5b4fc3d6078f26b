"""Configuration of the KPConv multi-stage point pyramid (shared by the model and the runtime)."""

from __future__ import annotations

from dataclasses import asdict, dataclass
from typing import Any

from dinoreg_edge.errors import ConfigError


@dataclass(frozen=True)
class PyramidConfig:
    """Voxel sizes, radii and neighbour limits of the KPConv pyramid.

    Stage ``i`` uses voxel ``voxel_size * 2**i`` metres and neighbour radius ``init_radius * 2**i``
    metres (GeoTransformer's convention: ``init_radius = base_radius * voxel_size``, base 2.5 indoors,
    4.25 for KITTI). ``neighbor_limits[i]`` caps the neighbours kept per point at stage ``i``.
    """

    num_stages: int
    voxel_size: float
    init_radius: float
    neighbor_limits: tuple[int, ...]

    def __post_init__(self) -> None:
        if self.num_stages < 2:
            raise ConfigError(f"PyramidConfig.num_stages must be >= 2, got {self.num_stages}")
        if not self.voxel_size > 0:
            raise ConfigError(f"PyramidConfig.voxel_size must be > 0 metres, got {self.voxel_size}")
        if not self.init_radius > 0:
            raise ConfigError(f"PyramidConfig.init_radius must be > 0 metres, got {self.init_radius}")
        limits = tuple(int(n) for n in self.neighbor_limits)
        if len(limits) != self.num_stages or min(limits) < 1:
            raise ConfigError(
                f"PyramidConfig.neighbor_limits must hold {self.num_stages} positive integers, "
                f"got {self.neighbor_limits}"
            )
        object.__setattr__(self, "neighbor_limits", limits)

    def stage_voxel(self, stage: int) -> float:
        """Voxel size (m) of ``stage``."""
        return self.voxel_size * 2.0**stage

    def stage_radius(self, stage: int) -> float:
        """Neighbour search radius (m) of ``stage``."""
        return self.init_radius * 2.0**stage

    def to_dict(self) -> dict[str, Any]:
        d = asdict(self)
        d["neighbor_limits"] = list(self.neighbor_limits)
        return d

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> PyramidConfig:
        return cls(
            num_stages=int(d["num_stages"]),
            voxel_size=float(d["voxel_size"]),
            init_radius=float(d["init_radius"]),
            neighbor_limits=tuple(int(n) for n in d["neighbor_limits"]),
        )


# GeoTransformer's 3DMatch geometry (4 stages, 2.5 cm voxels, base radius 2.5) and KITTI geometry
# (5 stages, 30 cm voxels, base radius 4.25). GeoTransformer calibrates the neighbour limits on its
# training data (80 % of points keep all their radius neighbours); ours were calibrated the same way
# with `calibrate_neighbor_limits` on single real frames (`bench/calibrate_neighbors.py`): indoor on
# redkitchen frames 0-380 (every 20th), outdoor on the two shared KITTI velodyne scans.
INDOOR_PYRAMID = PyramidConfig(
    num_stages=4, voxel_size=0.025, init_radius=2.5 * 0.025, neighbor_limits=(34, 34, 34, 35)
)
OUTDOOR_PYRAMID = PyramidConfig(
    num_stages=5, voxel_size=0.3, init_radius=4.25 * 0.3, neighbor_limits=(86, 101, 100, 84, 76)
)
# The tiny preset's coarser indoor pyramid (3 cm voxels: ~0.6x the points and ~0.7x the superpoints
# of 2.5 cm, which makes CPU training and 2-core inference affordable); limits calibrated as above.
TINY_INDOOR_PYRAMID = PyramidConfig(
    num_stages=4, voxel_size=0.03, init_radius=2.5 * 0.03, neighbor_limits=(34, 34, 34, 35)
)
