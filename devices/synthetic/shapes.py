"""Scene geometry: yaw-rotated boxes, spheres, vertical cylinders and the room that holds them.

World frame: metres, z up, room floor at z = 0, room spanning ``[0, Lx] x [0, Ly] x [0, Lz]``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from dinoreg_edge.devices.synthetic.validation import SyntheticError, vec3


def rot_z(yaw: float) -> np.ndarray:
    c, s = math.cos(yaw), math.sin(yaw)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


@dataclass
class Box:
    """Box rotated by ``yaw`` (radians) about the world z axis.

    centre (3,) metres; half (3,) half-extents along the box's local x, y, z (metres).
    """

    centre: np.ndarray
    half: np.ndarray
    yaw: float = 0.0

    def __post_init__(self) -> None:
        self.centre = vec3(self.centre, "Box.centre")
        self.half = vec3(self.half, "Box.half")
        if np.any(self.half <= 0):
            raise SyntheticError(f"Box.half must be > 0 on every axis, got {self.half.tolist()}")

    @property
    def rotation(self) -> np.ndarray:
        """(3, 3) box-to-world rotation."""
        return rot_z(self.yaw)

    def corners(self) -> np.ndarray:
        """(8, 3) world corners."""
        s = np.array([[x, y, z] for x in (-1, 1) for y in (-1, 1) for z in (-1, 1)], dtype=np.float64)
        return (s * self.half) @ self.rotation.T + self.centre

    def distance(self, p: np.ndarray) -> float:
        """Euclidean distance from a world point (3,) to the solid box (0 inside)."""
        q = self.rotation.T @ (np.asarray(p, dtype=np.float64) - self.centre)
        return float(np.linalg.norm(np.maximum(np.abs(q) - self.half, 0.0)))


@dataclass
class Sphere:
    """Sphere: centre (3,) metres, radius metres."""

    centre: np.ndarray
    radius: float

    def __post_init__(self) -> None:
        self.centre = vec3(self.centre, "Sphere.centre")
        if not self.radius > 0:
            raise SyntheticError(f"Sphere.radius must be > 0, got {self.radius}")

    def corners(self) -> np.ndarray:
        s = np.array([[x, y, z] for x in (-1, 1) for y in (-1, 1) for z in (-1, 1)], dtype=np.float64)
        return s * self.radius + self.centre

    def distance(self, p: np.ndarray) -> float:
        return float(max(np.linalg.norm(np.asarray(p, dtype=np.float64) - self.centre) - self.radius, 0.0))


@dataclass
class Cylinder:
    """Vertical (world z) capped cylinder: axis through ``centre_xy`` (2,), from z0 to z1, radius."""

    centre_xy: np.ndarray
    z0: float
    z1: float
    radius: float

    def __post_init__(self) -> None:
        self.centre_xy = np.asarray(self.centre_xy, dtype=np.float64).reshape(-1)
        if self.centre_xy.shape != (2,) or not np.all(np.isfinite(self.centre_xy)):
            raise SyntheticError(f"Cylinder.centre_xy must be 2 finite numbers, got {self.centre_xy}")
        if not (self.radius > 0 and self.z1 > self.z0):
            raise SyntheticError(
                f"Cylinder needs radius > 0 and z1 > z0, got radius={self.radius}, z0={self.z0}, z1={self.z1}"
            )

    def corners(self) -> np.ndarray:
        c = self.centre_xy
        return np.array(
            [
                [c[0] + x * self.radius, c[1] + y * self.radius, z]
                for x in (-1, 1)
                for y in (-1, 1)
                for z in (self.z0, self.z1)
            ]
        )

    def distance(self, p: np.ndarray) -> float:
        p = np.asarray(p, dtype=np.float64)
        dxy = max(float(np.linalg.norm(p[:2] - self.centre_xy)) - self.radius, 0.0)
        dz = max(self.z0 - p[2], p[2] - self.z1, 0.0)
        return float(math.hypot(dxy, dz))


@dataclass
class RoomLayout:
    """Geometry of a scene: room size (Lx, Ly, Lz) metres and the furniture primitives inside it."""

    room_size: np.ndarray
    boxes: list[Box] = field(default_factory=list)
    spheres: list[Sphere] = field(default_factory=list)
    cylinders: list[Cylinder] = field(default_factory=list)

    def __post_init__(self) -> None:
        self.room_size = vec3(self.room_size, "RoomLayout.room_size")
        if np.any(self.room_size <= 0):
            raise SyntheticError(f"RoomLayout.room_size must be > 0, got {self.room_size.tolist()}")

    @property
    def room(self) -> Box:
        """The room as a Box (seen from inside)."""
        return Box(self.room_size / 2.0, self.room_size / 2.0, 0.0)

    def objects(self) -> list[Box | Sphere | Cylinder]:
        """Furniture primitives in render order (boxes, spheres, cylinders)."""
        return [*self.boxes, *self.spheres, *self.cylinders]
