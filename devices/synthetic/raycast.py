"""The ray caster: nearest hit per pixel (float32 camera-frame z) against the room and its primitives,
each primitive intersected only over the pixel rectangle that can see it."""

from __future__ import annotations

import math

import numpy as np

from dinoreg_edge.devices.synthetic.shapes import Box, Cylinder, Sphere
from dinoreg_edge.devices.synthetic.validation import SyntheticError

EPS_T = 1e-4  # metres: ignore hits closer than this along the ray (self-intersection guard)


def local_dirs(M: np.ndarray, aa: np.ndarray, bb: np.ndarray) -> list[np.ndarray]:
    """Ray directions M @ (a, b, 1) as three (h, w) float32 arrays (a: (1, w), b: (h, 1))."""
    return [np.float32(M[i, 0]) * aa + np.float32(M[i, 1]) * bb + np.float32(M[i, 2]) for i in range(3)]


def box_hit(box: Box, R: np.ndarray, o: np.ndarray, aa: np.ndarray, bb: np.ndarray) -> np.ndarray:
    """Slab test in the box frame: entry t (h, w) float32, inf where missed or camera inside."""
    Rb = box.rotation
    d = local_dirs(Rb.T @ R, aa, bb)
    ol = Rb.T @ (o - box.centre)
    tnear = np.full(d[0].shape, -np.inf, np.float32)
    tfar = np.full(d[0].shape, np.inf, np.float32)
    with np.errstate(divide="ignore", invalid="ignore"):
        for i in range(3):
            inv = np.float32(1.0) / d[i]
            t1 = (np.float32(-box.half[i] - ol[i])) * inv
            t2 = (np.float32(box.half[i] - ol[i])) * inv
            np.maximum(tnear, np.minimum(t1, t2), out=tnear)
            np.minimum(tfar, np.maximum(t1, t2), out=tfar)
    hit = (tnear <= tfar) & (tnear > EPS_T)
    return np.where(hit, tnear, np.float32(np.inf))


def sphere_hit(sp: Sphere, R: np.ndarray, o: np.ndarray, aa: np.ndarray, bb: np.ndarray) -> np.ndarray:
    d = local_dirs(R, aa, bb)
    oc = (o - sp.centre).astype(np.float32)
    A = d[0] * d[0] + d[1] * d[1] + d[2] * d[2]
    B = d[0] * oc[0] + d[1] * oc[1] + d[2] * oc[2]
    C = np.float32(oc @ oc - sp.radius**2)
    disc = B * B - A * C
    with np.errstate(invalid="ignore"):
        t = (-B - np.sqrt(disc)) / A
    hit = (disc >= 0) & (t > EPS_T)
    return np.where(hit, t, np.float32(np.inf))


def cylinder_hit(cy: Cylinder, R: np.ndarray, o: np.ndarray, aa: np.ndarray, bb: np.ndarray) -> np.ndarray:
    d = local_dirs(R, aa, bb)
    ox, oy = np.float32(o[0] - cy.centre_xy[0]), np.float32(o[1] - cy.centre_xy[1])
    A = d[0] * d[0] + d[1] * d[1]
    B = d[0] * ox + d[1] * oy
    C = np.float32(ox * ox + oy * oy - cy.radius**2)
    disc = B * B - A * C
    with np.errstate(invalid="ignore", divide="ignore"):
        ts = (-B - np.sqrt(disc)) / A
        zs = np.float32(o[2]) + ts * d[2]
        side = (disc >= 0) & (ts > EPS_T) & (zs >= cy.z0) & (zs <= cy.z1)
        t = np.where(side, ts, np.float32(np.inf))
        # Only one cap can face a camera outside the cylinder: the top if above it, else the bottom.
        if o[2] > cy.z1 or o[2] < cy.z0:
            zc = cy.z1 if o[2] > cy.z1 else cy.z0
            tc = np.float32(zc - o[2]) / d[2]
            xc, yc = ox + tc * d[0], oy + tc * d[1]
            cap = (tc > EPS_T) & (xc * xc + yc * yc <= np.float32(cy.radius**2))
            t = np.where(cap & (tc < t), tc, t)
    return t


HITS = {"box": box_hit, "sphere": sphere_hit, "cylinder": cylinder_hit}


def pixel_rect(
    corners_world: np.ndarray, pose: np.ndarray, K: np.ndarray, width: int, height: int
) -> tuple[int, int, int, int] | None:
    """Image rectangle (u0, u1, v0, v1) covering a convex primitive (from its bounding corners),
    the whole image if it straddles the camera plane, None if it is entirely behind."""
    R, t = pose[:3, :3], pose[:3, 3]
    pc = (corners_world - t) @ R  # world -> camera
    z = pc[:, 2]
    if np.all(z <= EPS_T):
        return None
    if np.any(z <= 1e-3):
        return 0, width, 0, height
    u = K[0, 0] * pc[:, 0] / z + K[0, 1] * pc[:, 1] / z + K[0, 2]
    v = K[1, 1] * pc[:, 1] / z + K[1, 2]
    u0, u1 = max(0, int(math.floor(u.min())) - 1), min(width, int(math.ceil(u.max())) + 2)
    v0, v1 = max(0, int(math.floor(v.min())) - 1), min(height, int(math.ceil(v.max())) + 2)
    if u0 >= u1 or v0 >= v1:
        return None
    return u0, u1, v0, v1


def cast(
    room_size: np.ndarray, prims: list, pose: np.ndarray, K: np.ndarray, a: np.ndarray, b: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """Nearest hit per pixel of the rays a (W,) = (u - cx) / fx, b (H,) = (v - cy) / fy: t (H, W)
    float32 = camera z of the hit (rays have d_cam.z = 1), and primitive id (H, W) int16 (-1 = room,
    k = ``prims[k]``, a ``(kind, primitive, face ids)``)."""
    width, height = a.shape[0], b.shape[0]
    R = pose[:3, :3]
    o = pose[:3, 3]
    if np.any(o <= 0) or np.any(o >= room_size):
        raise SyntheticError(
            f"pose: camera position {np.round(o, 3).tolist()} is outside the room "
            f"[0, {room_size.round(3).tolist()}] m (the renderer sees the room from inside)"
        )
    # Room (camera inside): exit distance through the axis-aligned walls.
    L = room_size
    best = None
    with np.errstate(divide="ignore", invalid="ignore"):
        for i in range(3):
            d = R[i, 0] * a[None, :] + R[i, 1] * b[:, None] + np.float32(R[i, 2])
            ti = np.where(d > 0, (L[i] - o[i]) / d, -o[i] / d).astype(np.float32)
            ti[d == 0] = np.inf
            best = ti if best is None else np.minimum(best, ti)
    best_t = best
    best_id = np.full((height, width), -1, dtype=np.int16)
    for k, (kind, prim, _faces) in enumerate(prims):
        rect = pixel_rect(prim.corners(), pose, K, width, height)
        if rect is None:
            continue
        u0, u1, v0, v1 = rect
        t = HITS[kind](prim, R, o, a[None, u0:u1], b[v0:v1, None])
        view_t = best_t[v0:v1, u0:u1]
        closer = t < view_t
        view_t[closer] = t[closer]
        best_id[v0:v1, u0:u1][closer] = k
    return best_t, best_id
