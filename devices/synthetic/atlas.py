"""The scene's textures: one procedural texture per face of the room and of every primitive, drawn
in a fixed order and packed into one atlas for single-gather lookups."""

from __future__ import annotations

import math

import numpy as np

from dinoreg_edge.devices.synthetic.shapes import Box, RoomLayout
from dinoreg_edge.devices.synthetic.textures import face_texture, hsv_to_bgr


class TextureAtlas:
    """All face textures packed into one flat (texels, 3) uint8 array for single-gather lookups."""

    def __init__(self, texel: float) -> None:
        self.texel = texel
        self._chunks: list[np.ndarray] = []
        self._meta: list[tuple[int, int, int, bool]] = []  # offset, width, height, wrap_s
        self._size = 0

    def add(self, img: np.ndarray, wrap_s: bool = False) -> int:
        h, w = img.shape[:2]
        self._chunks.append(img.reshape(-1, 3))
        self._meta.append((self._size, w, h, wrap_s))
        self._size += h * w
        return len(self._meta) - 1

    def finish(self) -> None:
        self.data = np.concatenate(self._chunks, axis=0)
        self._chunks = []
        m = np.array(self._meta, dtype=np.int64)
        self.offset, self.width, self.height, self.wrap = m[:, 0], m[:, 1], m[:, 2], m[:, 3].astype(bool)

    def sample(self, face: np.ndarray, s: np.ndarray, t: np.ndarray) -> np.ndarray:
        """Bilinear albedo (N, 3) float32 BGR at surface coordinates s, t (metres) of faces (N,)."""
        w, h, off, wrap = self.width[face], self.height[face], self.offset[face], self.wrap[face]
        fs = s / self.texel - 0.5
        ft = t / self.texel - 0.5
        i0 = np.floor(fs)
        j0 = np.floor(ft)
        a = (fs - i0).astype(np.float32)[:, None]
        b = (ft - j0).astype(np.float32)[:, None]
        i0 = i0.astype(np.int64)
        j0 = j0.astype(np.int64)
        i1, j1 = i0 + 1, j0 + 1
        i0 = np.where(wrap, np.mod(i0, w), np.clip(i0, 0, w - 1))
        i1 = np.where(wrap, np.mod(i1, w), np.clip(i1, 0, w - 1))
        j0 = np.clip(j0, 0, h - 1)
        j1 = np.clip(j1, 0, h - 1)
        A = self.data
        r0 = off + j0 * w
        r1 = off + j1 * w
        c00, c10 = A[r0 + i0].astype(np.float32), A[r0 + i1].astype(np.float32)
        c01, c11 = A[r1 + i0].astype(np.float32), A[r1 + i1].astype(np.float32)
        top = c00 + (c10 - c00) * a
        bot = c01 + (c11 - c01) * a
        return top + (bot - top) * b


def build_textures(
    layout: RoomLayout, rng: np.random.Generator, texel: float
) -> tuple[TextureAtlas, np.ndarray, list[tuple[str, object, np.ndarray]]]:
    """Texture every face of ``layout`` (room first, then boxes, spheres, cylinders): the atlas,
    the room's six face ids and the primitives as ``(kind, primitive, face ids)`` in render order."""
    atlas = TextureAtlas(texel)

    def tex(wm: float, hm: float, base: np.ndarray, style: str, wrap: bool = False) -> int:
        w, h = max(4, int(math.ceil(wm / texel))), max(4, int(math.ceil(hm / texel)))
        return atlas.add(face_texture(rng, w, h, texel, base, style), wrap)

    # Face ids of a box: 2 * axis + (positive side); surface axes (b, c) = the other two axes.
    def box_faces(b: Box, base: np.ndarray, style_side: str, style_top: str) -> list[int]:
        ids = []
        for axis in range(3):
            bb, cc = [a for a in range(3) if a != axis]
            for _side in range(2):
                style = style_side if axis < 2 else style_top
                col = np.clip(base * rng.uniform(0.9, 1.1, 3), 0, 255)
                ids.append(tex(2 * b.half[bb], 2 * b.half[cc], col, style))
        return ids

    L = layout.room_size
    wall = hsv_to_bgr(rng.random(), rng.uniform(0.05, 0.35), rng.uniform(0.6, 0.95))
    floor = hsv_to_bgr(rng.uniform(0.02, 0.15), rng.uniform(0.2, 0.6), rng.uniform(0.3, 0.7))
    ceil = hsv_to_bgr(rng.random(), rng.uniform(0.0, 0.1), rng.uniform(0.8, 0.95))
    faces = []
    for axis in range(3):
        bb, cc = [a for a in range(3) if a != axis]
        for side in range(2):
            if axis < 2:
                base, style = np.clip(wall * rng.uniform(0.85, 1.15, 3), 0, 255), "wall"
            else:
                base, style = (floor, "floor") if side == 0 else (ceil, "ceiling")
            faces.append(tex(L[bb], L[cc], base, style))
    prims: list[tuple[str, object, np.ndarray]] = []
    for b in layout.boxes:
        base = hsv_to_bgr(rng.random(), rng.uniform(0.1, 0.9), rng.uniform(0.3, 0.95))
        prims.append(("box", b, np.array(box_faces(b, base, "furniture", "furniture"))))
    for s in layout.spheres:
        base = hsv_to_bgr(rng.random(), rng.uniform(0.3, 1.0), rng.uniform(0.4, 0.95))
        fid = tex(2 * math.pi * s.radius, math.pi * s.radius, base, "round", wrap=True)
        prims.append(("sphere", s, np.array([fid])))
    for c in layout.cylinders:
        base = hsv_to_bgr(rng.random(), rng.uniform(0.2, 1.0), rng.uniform(0.3, 0.95))
        side = tex(2 * math.pi * c.radius, c.z1 - c.z0, base, "round", wrap=True)
        top = tex(2 * c.radius, 2 * c.radius, base, "round")
        bot = tex(2 * c.radius, 2 * c.radius, base, "round")
        prims.append(("cylinder", c, np.array([side, top, bot])))
    atlas.finish()
    return atlas, np.array(faces), prims
