"""Procedural textures of the synthetic scene (:mod:`transcamp.synth`): multi-scale noise, bricks,
planks, tiles and stripes, with posters, shapes and text on top, distinct per surface and
deterministic for a random generator's state. Rich in corners and blobs, so that SIFT finds
features everywhere in the room.
"""

from __future__ import annotations

import cv2
import numpy as np

PIXELS_PER_METRE = 180.0  # texture resolution on every surface
_WORDS = ("KITCHEN", "EXIT", "LAB 7", "TRANSCAMP", "NOTICE", "ROOM 42", "POSE", "GRAPH", "SIFT",
          "OPEN", "PUSH", "CAMERA", "WINDOW", "MEETING", "LOBBY", "DANGER", "FRAGILE", "THIS WAY UP",
          "SCENE", "NORTH", "OFFICE", "LIBRARY", "2024", "A-113", "B12", "PRINT", "COFFEE", "MAP")


def _noise(rng: np.random.Generator, h: int, w: int, cells=(160, 60, 22, 8, 3),
           weights=(1.0, 0.7, 0.5, 0.35, 0.25)) -> np.ndarray:
    """Multi-scale value noise in about [-1, 1] (bicubic upsampled random grids)."""
    out = np.zeros((h, w), np.float32)
    for cell, wt in zip(cells, weights):
        gh, gw = h // cell + 3, w // cell + 3
        grid = rng.random((gh, gw), dtype=np.float32) * 2 - 1
        up = cv2.resize(grid, (gw * cell, gh * cell), interpolation=cv2.INTER_CUBIC)
        oy, ox = rng.integers(0, cell, size=2)
        out += wt * up[oy:oy + h, ox:ox + w]
    return out / sum(weights) * 1.8


def _colour(rng: np.random.Generator, sat=(0.2, 0.8), val=(90, 230)) -> np.ndarray:
    """A random RGB colour (float32, 0..255) from HSV ranges."""
    hsv = np.array([[[rng.integers(0, 180), rng.uniform(*sat) * 255, rng.uniform(*val)]]], np.uint8)
    return cv2.cvtColor(hsv, cv2.COLOR_HSV2RGB)[0, 0].astype(np.float32)


def _tint(base: np.ndarray, rng: np.random.Generator, h: int, w: int, amp: float) -> np.ndarray:
    lum = _noise(rng, h, w)
    col = _noise(rng, h, w, cells=(200, 70), weights=(1.0, 0.5))
    img = base[None, None, :] * (1 + amp * lum[..., None])
    img += 18 * col[..., None] * (rng.random(3, dtype=np.float32) * 2 - 1)
    return img


def _bricks(rng, h, w, ppm) -> np.ndarray:
    mortar = _colour(rng, sat=(0.0, 0.15), val=(150, 200))
    img = np.empty((h, w, 3), np.float32)
    img[:] = mortar
    bh, bw, gap = int(0.075 * ppm), int(0.22 * ppm), max(1, int(0.012 * ppm))
    base = _colour(rng, sat=(0.35, 0.7), val=(110, 180))
    for row, y in enumerate(range(0, h, bh)):
        shift = (bw // 2) * (row % 2) + int(rng.integers(-3, 4))
        for x in range(-shift, w, bw):
            c = base * rng.uniform(0.75, 1.25) + rng.normal(0, 8, 3)
            cv2.rectangle(img, (x + gap, y + gap), (x + bw - gap, y + bh - gap), c.tolist(), -1)
    return img * (1 + 0.18 * _noise(rng, h, w)[..., None])


def _planks(rng, h, w, ppm) -> np.ndarray:
    img = np.empty((h, w, 3), np.float32)
    base = _colour(rng, sat=(0.4, 0.7), val=(100, 190))
    pw = int(0.16 * ppm)
    grain = _noise(rng, h, w, cells=(300, 90, 30, 6), weights=(0.3, 0.5, 0.5, 0.6))
    for x in range(0, w, pw):
        length = int(rng.uniform(0.8, 2.0) * ppm)
        for y in range(-int(rng.integers(0, length)), h, length):
            img[max(y, 0):y + length, x:x + pw] = base * rng.uniform(0.7, 1.25)
            cv2.line(img, (x, max(y, 0)), (x + pw, max(y, 0)), (base * 0.4).tolist(), 2)
        cv2.line(img, (x, 0), (x, h), (base * 0.4).tolist(), 2)
    stretched = cv2.resize(grain[:, : max(1, w // 6)], (w, h), interpolation=cv2.INTER_LINEAR)
    return img * (1 + 0.25 * stretched[..., None] + 0.1 * grain[..., None])


def _tiles(rng, h, w, ppm) -> np.ndarray:
    img = np.empty((h, w, 3), np.float32)
    a, b = _colour(rng, val=(150, 230)), _colour(rng, val=(70, 150))
    size = int(rng.uniform(0.25, 0.45) * ppm)
    for i, y in enumerate(range(0, h, size)):
        for j, x in enumerate(range(0, w, size)):
            c = (a if (i + j) % 2 else b) * rng.uniform(0.8, 1.2) + rng.normal(0, 10, 3)
            img[y:y + size, x:x + size] = c
    img[::size, :] = 60
    img[:, ::size] = 60
    return img * (1 + 0.2 * _noise(rng, h, w)[..., None])


def _stripes(rng, h, w, ppm) -> np.ndarray:
    img = np.empty((h, w, 3), np.float32)
    x = 0
    base = _colour(rng)
    while x < w:
        sw = int(rng.uniform(0.02, 0.15) * ppm) + 1
        img[:, x:x + sw] = base * rng.uniform(0.6, 1.3) + rng.normal(0, 12, 3)
        x += sw
    return img * (1 + 0.3 * _noise(rng, h, w)[..., None])


def _shapes(img: np.ndarray, rng: np.random.Generator, ppm: float, count: int) -> None:
    h, w = img.shape[:2]
    for _ in range(count):
        c = _colour(rng, sat=(0.0, 1.0), val=(20, 250)).tolist()
        x, y = int(rng.integers(0, w)), int(rng.integers(0, h))
        r = int(rng.uniform(0.015, 0.12) * ppm) + 1
        kind = rng.integers(0, 5)
        thick = -1 if rng.random() < 0.6 else int(rng.integers(1, 4))
        if kind == 0:
            cv2.circle(img, (x, y), r, c, thick, cv2.LINE_AA)
        elif kind == 1:
            cv2.rectangle(img, (x, y), (x + r * int(rng.integers(1, 3)), y + r), c, thick, cv2.LINE_AA)
        elif kind == 2:
            cv2.ellipse(img, (x, y), (r, max(1, r // 2)), float(rng.uniform(0, 180)), 0, 360, c, thick,
                        cv2.LINE_AA)
        elif kind == 3:
            pts = (np.array([x, y]) + rng.normal(0, r, (int(rng.integers(3, 7)), 2))).astype(np.int32)
            cv2.fillPoly(img, [pts], c, cv2.LINE_AA)
        else:
            x2, y2 = x + int(rng.normal(0, 3 * r)), y + int(rng.normal(0, 3 * r))
            cv2.line(img, (x, y), (x2, y2), c, int(rng.integers(1, 4)), cv2.LINE_AA)


def _text(img: np.ndarray, rng: np.random.Generator, ppm: float, count: int) -> None:
    h, w = img.shape[:2]
    fonts = (cv2.FONT_HERSHEY_SIMPLEX, cv2.FONT_HERSHEY_DUPLEX, cv2.FONT_HERSHEY_COMPLEX,
             cv2.FONT_HERSHEY_TRIPLEX, cv2.FONT_HERSHEY_PLAIN)
    for _ in range(count):
        word = str(rng.choice(_WORDS))
        if rng.random() < 0.4:
            word += f" {int(rng.integers(0, 1000))}"
        scale = rng.uniform(0.03, 0.12) * ppm / 22.0
        c = _colour(rng, sat=(0.0, 1.0), val=(0, 255)).tolist()
        org = (int(rng.integers(-20, w)), int(rng.integers(10, h + 10)))
        cv2.putText(img, word, org, fonts[int(rng.integers(0, len(fonts)))], scale, c,
                    int(rng.integers(1, 4)), cv2.LINE_AA)


def _poster(img: np.ndarray, rng: np.random.Generator, ppm: float) -> None:
    h, w = img.shape[:2]
    pw, ph = int(rng.uniform(0.35, 0.9) * ppm), int(rng.uniform(0.3, 0.8) * ppm)
    if pw >= w - 4 or ph >= h - 4:
        return
    x, y = int(rng.integers(2, w - pw - 2)), int(rng.integers(2, h - ph - 2))
    style = rng.integers(0, 3)
    if style == 0:
        art = _tint(_colour(rng), rng, ph, pw, 0.6)
    elif style == 1:
        art = _stripes(rng, ph, pw, ppm)
    else:
        art = np.empty((ph, pw, 3), np.float32)
        art[:] = _colour(rng, val=(180, 250))
    art = np.ascontiguousarray(np.clip(art, 0, 255).astype(np.uint8))
    _shapes(art, rng, ppm, int(rng.integers(8, 25)))
    _text(art, rng, ppm, int(rng.integers(1, 4)))
    border = int(rng.integers(2, 7))
    cv2.rectangle(art, (0, 0), (pw - 1, ph - 1), _colour(rng, val=(10, 90)).tolist(), border)
    img[y:y + ph, x:x + pw] = art


def make_texture(rng: np.random.Generator, width_m: float, height_m: float, style: str,
                 ppm: float = PIXELS_PER_METRE) -> np.ndarray:
    """A feature-rich texture (HxWx3 uint8 RGB) for a surface of the given size and style."""
    w, h = max(4, int(round(width_m * ppm))), max(4, int(round(height_m * ppm)))
    if style == "bricks":
        img = _bricks(rng, h, w, ppm)
    elif style == "planks":
        img = _planks(rng, h, w, ppm)
    elif style == "tiles":
        img = _tiles(rng, h, w, ppm)
    elif style == "stripes":
        img = _stripes(rng, h, w, ppm)
    else:
        img = _tint(_colour(rng), rng, h, w, 0.35)
    img = np.ascontiguousarray(np.clip(img, 0, 255).astype(np.uint8))
    area = width_m * height_m
    if style in ("plaster", "stripes", "bricks"):
        for _ in range(int(area // 2.5) + 1):
            _poster(img, rng, ppm)
    _shapes(img, rng, ppm, int(10 * area) + 2)
    _text(img, rng, ppm, int(2.5 * area) + 1)
    img = img + 6 * _noise(rng, h, w, cells=(6, 2), weights=(1.0, 1.0))[..., None]
    return np.clip(img, 0, 255).astype(np.uint8)
