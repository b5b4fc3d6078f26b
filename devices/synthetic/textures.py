"""Procedural surface textures: multi-octave value noise on a base colour plus random "posters"
(stripes, blobs, polygons, colour grids, text) and small marks, so that every patch has detail."""

from __future__ import annotations

import math
import string

import cv2
import numpy as np


def hsv_to_bgr(h: float, s: float, v: float) -> np.ndarray:
    """(3,) float BGR in [0, 255] from hue [0, 1), saturation, value in [0, 1]."""
    px = np.array([[[h * 180.0, s * 255.0, v * 255.0]]], dtype=np.float32)
    return cv2.cvtColor(px.astype(np.uint8), cv2.COLOR_HSV2BGR)[0, 0].astype(np.float64)


def fbm(
    rng: np.random.Generator,
    h: int,
    w: int,
    texel: float,
    cells: tuple[float, ...],
    amps: tuple[float, ...],
    channels: int,
) -> np.ndarray:
    """(h, w, channels) float32 multi-octave value noise: random lattices (cell sizes in metres)
    cubic-upsampled to the texture and summed with the given amplitudes."""
    out = np.zeros((h, w, channels), dtype=np.float32)
    for cell, amp in zip(cells, amps):
        gh = max(2, int(math.ceil(h * texel / cell)) + 1)
        gw = max(2, int(math.ceil(w * texel / cell)) + 1)
        g = rng.standard_normal((gh, gw, channels)).astype(np.float32)
        up = cv2.resize(g, (w, h), interpolation=cv2.INTER_CUBIC)
        out += amp * up.reshape(h, w, channels)
    return out


def random_color(rng: np.random.Generator) -> tuple[int, int, int]:
    c = hsv_to_bgr(rng.random(), rng.uniform(0.3, 1.0), rng.uniform(0.25, 1.0))
    return int(c[0]), int(c[1]), int(c[2])


def poster(rng: np.random.Generator, ph: int, pw: int) -> np.ndarray:
    """(ph, pw, 3) uint8 BGR picture with sharp, non-repeating content."""
    kind = int(rng.integers(6))
    img = np.empty((ph, pw, 3), dtype=np.uint8)
    img[:] = random_color(rng)
    aa = cv2.LINE_AA
    if kind == 0:  # stripes of random colour and width at a random angle
        ang = rng.uniform(0, math.pi)
        d = np.array([math.cos(ang), math.sin(ang)])
        n = np.array([-d[1], d[0]])
        L = ph + pw
        pos = -L / 2.0
        while pos < L / 2.0:
            thick = int(rng.integers(2, max(3, min(ph, pw) // 6)))
            c = np.array([pw / 2, ph / 2]) + n * pos
            p0, p1 = (c - d * L).astype(int), (c + d * L).astype(int)
            cv2.line(img, tuple(int(v) for v in p0), tuple(int(v) for v in p1), random_color(rng), thick, aa)
            pos += thick + rng.integers(1, max(2, min(ph, pw) // 5))
    elif kind == 1:  # blobs: circles and ellipses
        for _ in range(int(rng.integers(4, 14))):
            ctr = (int(rng.integers(pw)), int(rng.integers(ph)))
            axes = (int(rng.integers(2, max(3, pw // 3))), int(rng.integers(2, max(3, ph // 3))))
            cv2.ellipse(img, ctr, axes, float(rng.uniform(0, 180)), 0, 360, random_color(rng), -1, aa)
    elif kind == 2:  # random polygons (strong corners)
        for _ in range(int(rng.integers(3, 9))):
            k = 3 + int(rng.integers(3))
            pts = np.stack([rng.integers(0, pw, k), rng.integers(0, ph, k)], axis=1).astype(np.int32)
            cv2.fillPoly(img, [pts], random_color(rng), aa)
    elif kind == 3:  # grid of random-colour cells (each cell different: no repetition)
        cell = int(rng.integers(max(3, min(ph, pw) // 10), max(4, min(ph, pw) // 3)))
        for y in range(0, ph, cell):
            for x in range(0, pw, cell):
                img[y : y + cell, x : x + cell] = random_color(rng)
    elif kind == 4:  # text lines
        img[:] = hsv_to_bgr(rng.random(), rng.uniform(0, 0.2), rng.uniform(0.8, 1.0)).astype(np.uint8)
        scale = max(0.3, ph / 160.0)
        y = int(30 * scale)
        letters = string.ascii_uppercase + string.digits
        while y < ph:
            txt = "".join(letters[int(i)] for i in rng.integers(0, len(letters), int(rng.integers(3, 12))))
            cv2.putText(
                img,
                txt,
                (int(rng.integers(0, max(1, pw // 4))), y),
                int(rng.integers(0, 8)),
                scale * rng.uniform(0.6, 1.2),
                random_color(rng),
                max(1, int(2 * scale)),
                aa,
            )
            y += int(rng.uniform(22, 40) * scale)
    else:  # a smooth colourful "photo"
        noise = fbm(rng, ph, pw, 1.0 / max(ph, pw), (0.5, 0.2, 0.08), (1.0, 0.5, 0.25), 3)
        img[:] = np.clip(128 + 60 * noise, 0, 255).astype(np.uint8)
    cv2.rectangle(img, (0, 0), (pw - 1, ph - 1), random_color(rng), max(1, min(ph, pw) // 25))
    return img


def face_texture(rng: np.random.Generator, w: int, h: int, texel: float, base: np.ndarray, style: str) -> np.ndarray:
    """(h, w, 3) uint8 BGR albedo of one face: base colour x value noise, plus decorations."""
    contrast = {"wall": 0.25, "floor": 0.3, "ceiling": 0.08, "furniture": 0.25, "round": 0.3}[style]
    n = fbm(rng, h, w, texel, (0.9, 0.35, 0.12, 0.04, 0.015), (0.45, 0.3, 0.22, 0.16, 0.12), 3)
    mix = rng.normal(0.0, 0.35, size=(2, 3)).astype(np.float32)  # chroma noise -> BGR shifts
    albedo = base.astype(np.float32) * (1.0 + contrast * n[..., :1]) + 40.0 * contrast * (n[..., 1:] @ mix)
    img = np.clip(albedo, 0, 255).astype(np.uint8)
    area = w * h * texel * texel
    if style in ("wall", "floor"):
        count = int(rng.poisson(area * (0.8 if style == "wall" else 0.25))) + 1
        size = (0.15, 0.8) if style == "wall" else (0.3, 1.6)
    elif style == "furniture":
        count = int(rng.poisson(area * 1.2))
        size = (0.05, 0.35)
    elif style == "ceiling":
        count = int(rng.poisson(area * 0.05))
        size = (0.2, 0.6)
    else:
        count = int(rng.poisson(area * 2.0))
        size = (0.03, 0.15)
    for _ in range(count):
        pw = max(3, min(w, int(rng.uniform(*size) / texel)))
        ph = max(3, min(h, int(rng.uniform(*size) / texel)))
        x0, y0 = int(rng.integers(0, w - pw + 1)), int(rng.integers(0, h - ph + 1))
        img[y0 : y0 + ph, x0 : x0 + pw] = poster(rng, ph, pw)
    if style in ("wall", "floor", "furniture"):
        # Small sharp marks of modest contrast (scuffs, dots, strokes) everywhere, so that no patch
        # of a large surface is a featureless smooth gradient.
        aa = cv2.LINE_AA
        for _ in range(int(rng.poisson(area * 6.0))):
            x, y = int(rng.integers(0, w)), int(rng.integers(0, h))
            shade = base * rng.uniform(0.5, 1.4) + rng.normal(0, 25, 3)
            col = tuple(int(v) for v in np.clip(shade, 0, 255))
            r = max(1, int(rng.uniform(0.005, 0.04) / texel))
            kind = int(rng.integers(3))
            if kind == 0:
                cv2.circle(img, (x, y), r, col, -1, aa)
            elif kind == 1:
                ang = rng.uniform(0, 2 * math.pi)
                x2, y2 = int(x + 3 * r * math.cos(ang)), int(y + 3 * r * math.sin(ang))
                cv2.line(img, (x, y), (x2, y2), col, max(1, r // 3), aa)
            else:
                jitter = rng.integers(-2 * r, 2 * r + 1, (3, 2))
                pts = (np.array([x, y]) + jitter).astype(np.int32)
                cv2.fillPoly(img, [pts], col, aa)
    if style == "furniture" and rng.random() < 0.6:  # panel seams and a handle
        for _ in range(int(rng.integers(1, 4))):
            if rng.random() < 0.5:
                x = int(rng.integers(0, w))
                cv2.line(img, (x, 0), (x, h - 1), (30, 30, 30), 1)
            else:
                y = int(rng.integers(0, h))
                cv2.line(img, (0, y), (w - 1, y), (30, 30, 30), 1)
        hx, hy = int(rng.integers(0, w)), int(rng.integers(0, h))
        cv2.rectangle(img, (hx, hy), (hx + max(2, w // 12), hy + max(1, h // 30)), random_color(rng), -1)
    return img
