"""Random furnished rooms: a :class:`RoomLayout` drawn from a numpy generator."""

from __future__ import annotations

import math

import numpy as np

from dinoreg_edge.devices.synthetic.shapes import Box, Cylinder, RoomLayout, Sphere
from dinoreg_edge.devices.synthetic.validation import SyntheticError


def random_layout(rng: np.random.Generator, num_furniture: tuple[int, int] = (5, 9)) -> RoomLayout:
    """Draw a furnished room: 4-7 x 3-5 x 2.5-3 m, ``num_furniture`` (inclusive range) floor-standing
    boxes (against walls or free-standing, yaw-rotated), small boxes / spheres / vases on top of some,
    1-3 floor cylinders, an optional wall cabinet and thin picture frames on the walls."""
    lo, hi = int(num_furniture[0]), int(num_furniture[1])
    if lo < 0 or hi < lo:
        raise SyntheticError(f"num_furniture must be (min, max) with 0 <= min <= max, got {num_furniture}")
    L = np.array([rng.uniform(4.0, 7.0), rng.uniform(3.0, 5.0), rng.uniform(2.5, 3.0)])
    boxes: list[Box] = []
    spheres: list[Sphere] = []
    cylinders: list[Cylinder] = []
    footprints: list[tuple[float, float, float]] = []  # (x, y, radius) discs, for non-overlap

    def free_disc(x: float, y: float, r: float) -> bool:
        return all(math.hypot(x - a, y - b) > r + c for a, b, c in footprints)

    n_boxes = int(rng.integers(lo, hi + 1))
    heights = [(0.35, 0.55), (0.7, 0.8), (0.9, 1.3), (1.6, 2.1)]
    for _ in range(n_boxes):
        for _attempt in range(60):
            w, d = rng.uniform(0.4, 1.5), rng.uniform(0.3, 0.85)
            hmin, hmax = heights[int(rng.integers(len(heights)))]
            h = min(rng.uniform(hmin, hmax), L[2] - 0.3)
            if rng.random() < 0.65:  # against a wall, facing into the room
                wall = int(rng.integers(4))
                if wall < 2:  # walls x = 0 / x = Lx: box width runs along y
                    along = rng.uniform(w / 2 + 0.05, L[1] - w / 2 - 0.05) if L[1] > w + 0.1 else L[1] / 2
                    x = d / 2 + 0.02 if wall == 0 else L[0] - d / 2 - 0.02
                    cx, cy, yaw = x, along, math.pi / 2
                else:
                    along = rng.uniform(w / 2 + 0.05, L[0] - w / 2 - 0.05)
                    y = d / 2 + 0.02 if wall == 2 else L[1] - d / 2 - 0.02
                    cx, cy, yaw = along, y, 0.0
                yaw += rng.uniform(-0.03, 0.03)
            else:
                cx, cy = rng.uniform(0.8, L[0] - 0.8), rng.uniform(0.8, L[1] - 0.8)
                yaw = rng.uniform(0.0, math.pi)
            r = 0.5 * math.hypot(w, d)
            if free_disc(cx, cy, r * 0.85):
                boxes.append(Box([cx, cy, h / 2], [w / 2, d / 2, h / 2], yaw))
                footprints.append((cx, cy, r * 0.85))
                break

    # Things on top of the lower boxes: a small box, a ball or a vase.
    for b in list(boxes):
        top = b.centre[2] + b.half[2]
        if top > 1.35 or rng.random() < 0.35:
            continue
        kind = rng.random()
        R = b.rotation
        off = R @ np.array([rng.uniform(-0.5, 0.5) * b.half[0], rng.uniform(-0.5, 0.5) * b.half[1], 0.0])
        top_half = min(b.half[0], b.half[1])
        if kind < 0.45:
            s = np.array(
                [
                    rng.uniform(0.07, min(0.25, b.half[0])),
                    rng.uniform(0.07, min(0.2, b.half[1])),
                    rng.uniform(0.05, 0.22),
                ]
            )
            boxes.append(
                Box([b.centre[0] + off[0], b.centre[1] + off[1], top + s[2]], s, b.yaw + rng.uniform(-0.6, 0.6))
            )
        elif kind < 0.75:
            rad = rng.uniform(0.07, min(0.22, top_half))
            spheres.append(Sphere([b.centre[0] + off[0], b.centre[1] + off[1], top + rad], rad))
        else:
            rad = rng.uniform(0.04, min(0.12, top_half))
            cylinders.append(
                Cylinder([b.centre[0] + off[0], b.centre[1] + off[1]], top, top + rng.uniform(0.12, 0.4), rad)
            )

    # Floor cylinders (bins, pillars, plant pots) and the occasional floor ball.
    for _ in range(int(rng.integers(1, 4))):
        for _attempt in range(40):
            rad = rng.uniform(0.1, 0.3)
            x, y = rng.uniform(rad + 0.05, L[0] - rad - 0.05), rng.uniform(rad + 0.05, L[1] - rad - 0.05)
            if free_disc(x, y, rad):
                cylinders.append(Cylinder([x, y], 0.0, rng.uniform(0.3, 1.2), rad))
                footprints.append((x, y, rad))
                break
    if rng.random() < 0.5:
        for _attempt in range(40):
            rad = rng.uniform(0.15, 0.35)
            x, y = rng.uniform(rad + 0.05, L[0] - rad - 0.05), rng.uniform(rad + 0.05, L[1] - rad - 0.05)
            if free_disc(x, y, rad):
                spheres.append(Sphere([x, y, rad], rad))
                footprints.append((x, y, rad))
                break

    # Wall-mounted items: a cabinet high up and thin picture frames (geometric relief on walls).
    wall_items = [("cabinet", 1)] if rng.random() < 0.5 else []
    wall_items += [("frame", int(rng.integers(1, 4)))]
    for kind, count in wall_items:
        for _ in range(count):
            wall = int(rng.integers(4))
            span = L[1] if wall < 2 else L[0]
            if kind == "cabinet":
                w, d, h = rng.uniform(0.6, 1.4), rng.uniform(0.25, 0.4), rng.uniform(0.4, 0.7)
                zc = min(rng.uniform(1.9, 2.3), L[2] - h / 2 - 0.05)
            else:
                w, d, h = rng.uniform(0.3, 1.0), rng.uniform(0.02, 0.05), rng.uniform(0.25, 0.8)
                zc = rng.uniform(1.0 + h / 2, min(2.1, L[2] - 0.1) - h / 2 + 1e-3)
            along = rng.uniform(w / 2 + 0.1, span - w / 2 - 0.1) if span > w + 0.2 else span / 2
            if wall < 2:
                x = d / 2 if wall == 0 else L[0] - d / 2
                boxes.append(Box([x, along, zc], [w / 2, d / 2, h / 2], math.pi / 2))
            else:
                y = d / 2 if wall == 2 else L[1] - d / 2
                boxes.append(Box([along, y, zc], [w / 2, d / 2, h / 2], 0.0))
    return RoomLayout(L, boxes, spheres, cylinders)
