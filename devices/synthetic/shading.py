"""Surface parameterisation of the hit points (face, texture coordinates, normal) and their shading."""

from __future__ import annotations

import math

import numpy as np

from dinoreg_edge.core.transforms import transform_points
from dinoreg_edge.devices.synthetic.atlas import TextureAtlas
from dinoreg_edge.devices.synthetic.shapes import Box, Cylinder, Sphere

# Light: a fixed directional key light from above plus a weak opposite fill, so that the faces of
# a box get different brightness (edges stay visible) and colour does not depend on the viewpoint.
_LIGHT = np.array([0.35, 0.2, 1.0]) / np.linalg.norm([0.35, 0.2, 1.0])
_FILL = np.array([-0.6, -0.8, 0.3]) / np.linalg.norm([-0.6, -0.8, 0.3])
_AMBIENT, _KEY, _FILL_W = 0.45, 0.55, 0.15


def box_surface(box: Box, p: np.ndarray, faces: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Face id, surface coordinates s, t (metres) and outward world normal (N, 3) of points on a box."""
    Rb = box.rotation
    q = (p - box.centre) @ Rb  # world -> box frame
    ratio = np.abs(q) / box.half
    axis = np.argmax(ratio, axis=1)
    pos = q[np.arange(q.shape[0]), axis] > 0
    face = faces[2 * axis + pos]
    # surface axes: the two axes other than the normal's, in increasing order
    other = np.array([[1, 2], [0, 2], [0, 1]])[axis]
    rows = np.arange(q.shape[0])
    s = q[rows, other[:, 0]] + box.half[other[:, 0]]
    t = q[rows, other[:, 1]] + box.half[other[:, 1]]
    n_local = np.zeros_like(q)
    n_local[rows, axis] = np.where(pos, 1.0, -1.0)
    return face, s, t, n_local @ Rb.T


def sphere_surface(
    sp: Sphere, p: np.ndarray, faces: np.ndarray
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    n = (p - sp.centre) / sp.radius
    lon = np.arctan2(n[:, 1], n[:, 0]) + math.pi
    lat = np.arccos(np.clip(n[:, 2], -1.0, 1.0))
    return np.full(p.shape[0], faces[0]), lon * sp.radius, lat * sp.radius, n


def cylinder_surface(
    cy: Cylinder, p: np.ndarray, faces: np.ndarray
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    dx, dy = p[:, 0] - cy.centre_xy[0], p[:, 1] - cy.centre_xy[1]
    rxy = np.hypot(dx, dy)
    dtop, dbot, dside = np.abs(p[:, 2] - cy.z1), np.abs(p[:, 2] - cy.z0), np.abs(rxy - cy.radius)
    on_top = (dtop < dside) & (dtop <= dbot)
    on_bot = (dbot < dside) & ~on_top
    side = ~(on_top | on_bot)
    face = np.where(on_top, faces[1], np.where(on_bot, faces[2], faces[0]))
    s = np.where(side, (np.arctan2(dy, dx) + math.pi) * cy.radius, dx + cy.radius)
    t = np.where(side, p[:, 2] - cy.z0, dy + cy.radius)
    n = np.zeros_like(p)
    safe = np.maximum(rxy, 1e-12)
    n[:, 0] = np.where(side, dx / safe, 0.0)
    n[:, 1] = np.where(side, dy / safe, 0.0)
    n[:, 2] = np.where(on_top, 1.0, np.where(on_bot, -1.0, 0.0))
    return face, s, t, n


SURFACES = {"box": box_surface, "sphere": sphere_surface, "cylinder": cylinder_surface}


def shade(
    pose: np.ndarray,
    t: np.ndarray,
    ids: np.ndarray,
    a: np.ndarray,
    b: np.ndarray,
    room: Box,
    room_faces: np.ndarray,
    prims: list,
    atlas: TextureAtlas,
) -> np.ndarray:
    """(H, W, 3) uint8 BGR of a cast (t, ids from :func:`raycast.cast` with rays a, b): texture
    albedo x (ambient + Lambertian key + fill)."""
    H, W = t.shape
    R = pose[:3, :3]
    dcam = np.stack(
        [
            np.broadcast_to(a[None, :], (H, W)).ravel(),
            np.broadcast_to(b[:, None], (H, W)).ravel(),
            np.ones(H * W, np.float32),
        ],
        axis=1,
    )
    tf = t.ravel().astype(np.float64)
    idf = ids.ravel()
    face = np.empty(H * W, np.int64)
    s = np.empty(H * W, np.float64)
    tt = np.empty(H * W, np.float64)
    normal = np.empty((H * W, 3), np.float64)
    order = np.argsort(idf, kind="stable")
    bounds = np.searchsorted(idf[order], np.arange(-1, len(prims) + 1))
    for k in range(-1, len(prims)):
        sel = order[bounds[k + 1] : bounds[k + 2]]
        if sel.size == 0:
            continue
        p = transform_points(pose, dcam[sel].astype(np.float64) * tf[sel, None])  # world hit points
        if k < 0:
            f, ss, st, n = box_surface(room, p, room_faces)
        else:
            kind, prim, faces = prims[k]
            f, ss, st, n = SURFACES[kind](prim, p, faces)
        face[sel], s[sel], tt[sel], normal[sel] = f, ss, st, n
    albedo = atlas.sample(face, s, tt)
    # Normals face the camera (room walls are seen from inside, objects from outside).
    dworld = dcam @ R.T.astype(np.float32)
    flip = np.sum(normal * dworld, axis=1) > 0
    normal[flip] *= -1
    light = _AMBIENT + _KEY * np.maximum(normal @ _LIGHT, 0) + _FILL_W * np.maximum(normal @ _FILL, 0)
    col = albedo * light[:, None].astype(np.float32)
    return np.clip(col + 0.5, 0, 255).astype(np.uint8).reshape(H, W, 3)
