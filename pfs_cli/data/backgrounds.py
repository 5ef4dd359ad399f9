"""Procedural backgrounds and textures, and the images shipped in ``pybullet_data``.

All generators take a ``numpy.random.Generator`` and return ``(H, W, 3) uint8`` arrays,
so a seed reproduces an image exactly. Nothing is downloaded.

Train / test separation (the synthetic test set must use backgrounds and textures
never seen in training):

* procedural families :data:`TRAIN_FAMILIES` are used in training; :data:`TEST_FAMILIES`
  only by :mod:`pfs_cli.evaluate.synthetic`;
* the pybullet_data images are split by a hash of their relative path
  (:func:`image_split`): about 25% are test-only.
"""

from __future__ import annotations

import hashlib
import math
from functools import lru_cache
from pathlib import Path

import numpy as np

TRAIN_FAMILIES = ("noise", "gradient", "shapes", "stripes", "checker", "image")
TEST_FAMILIES = ("cells", "plaid", "image")
IMAGE_SUFFIXES = (".png", ".jpg", ".jpeg", ".tga", ".bmp")
TEST_IMAGE_SHARE = 0.25


def _colour(rng, lo: int = 0, hi: int = 256) -> np.ndarray:
    return rng.integers(lo, hi, size=3).astype(np.float32)


def value_noise(rng, h: int, w: int, octaves: int = 4, base: int | None = None) -> np.ndarray:
    """Multi-octave value noise in [0, 1], (h, w) float32 (bilinear upsampling of random grids)."""
    from PIL import Image

    base = base or int(rng.integers(2, 6))
    out = np.zeros((h, w), np.float32)
    amp, total = 1.0, 0.0
    for o in range(octaves):
        n = base * (2**o)
        grid = rng.random((n + 1, n + 1)).astype(np.float32)
        up = np.asarray(Image.fromarray(grid, mode="F").resize((w, h), Image.BILINEAR), dtype=np.float32)
        out += amp * up
        total += amp
        amp *= float(rng.uniform(0.4, 0.7))
    out /= total
    lo, hi = float(out.min()), float(out.max())
    return (out - lo) / max(hi - lo, 1e-6)


def _palette_map(rng, t: np.ndarray, n_colours: int | None = None) -> np.ndarray:
    """Map a [0, 1] field to colours by interpolating a random palette."""
    n = n_colours or int(rng.integers(2, 5))
    pal = np.stack([_colour(rng) for _ in range(n)])
    x = np.clip(t, 0, 1) * (n - 1)
    i0 = np.floor(x).astype(np.int64).clip(0, n - 2) if n > 1 else np.zeros_like(x, np.int64)
    f = (x - i0)[..., None]
    return (pal[i0] * (1 - f) + pal[np.minimum(i0 + 1, n - 1)] * f).clip(0, 255).astype(np.uint8)


def noise(rng, h: int, w: int) -> np.ndarray:
    return _palette_map(rng, value_noise(rng, h, w, octaves=int(rng.integers(2, 6))))


def gradient(rng, h: int, w: int) -> np.ndarray:
    yy, xx = np.mgrid[0:h, 0:w].astype(np.float32)
    if rng.random() < 0.5:
        t = math.radians(rng.uniform(0, 360))
        f = (xx * math.cos(t) + yy * math.sin(t)) / max(h, w)
    else:
        cx, cy = rng.uniform(0, w), rng.uniform(0, h)
        f = np.hypot(xx - cx, yy - cy) / max(h, w)
    f = (f - f.min()) / max(float(f.max() - f.min()), 1e-6)
    return _palette_map(rng, f, 2)


def shapes(rng, h: int, w: int) -> np.ndarray:
    from PIL import Image, ImageDraw

    img = Image.fromarray(noise(rng, h, w) if rng.random() < 0.5 else np.full((h, w, 3), _colour(rng), np.uint8))
    d = ImageDraw.Draw(img)
    for _ in range(int(rng.integers(3, 15))):
        c = tuple(int(v) for v in _colour(rng))
        x0, y0 = rng.uniform(-0.2, 1.0) * w, rng.uniform(-0.2, 1.0) * h
        x1, y1 = x0 + rng.uniform(0.05, 0.6) * w, y0 + rng.uniform(0.05, 0.6) * h
        kind = rng.integers(0, 4)
        if kind == 0:
            d.rectangle([x0, y0, x1, y1], fill=c)
        elif kind == 1:
            d.ellipse([x0, y0, x1, y1], fill=c)
        elif kind == 2:
            d.line([x0, y0, x1, y1], fill=c, width=int(rng.integers(1, max(2, w // 12))))
        else:
            pts = [(rng.uniform(0, w), rng.uniform(0, h)) for _ in range(int(rng.integers(3, 6)))]
            d.polygon(pts, fill=c)
    return np.asarray(img)


def stripes(rng, h: int, w: int) -> np.ndarray:
    yy, xx = np.mgrid[0:h, 0:w].astype(np.float32)
    t = math.radians(rng.uniform(0, 180))
    period = rng.uniform(4, max(6, max(h, w) / 3))
    f = ((xx * math.cos(t) + yy * math.sin(t)) / period) % 1.0
    f = (f < rng.uniform(0.3, 0.7)).astype(np.float32) if rng.random() < 0.6 else 0.5 + 0.5 * np.sin(2 * math.pi * f)
    return _palette_map(rng, f, 2)


def checker(rng, h: int, w: int) -> np.ndarray:
    yy, xx = np.mgrid[0:h, 0:w].astype(np.float32)
    t = math.radians(rng.uniform(0, 90))
    cell = rng.uniform(4, max(6, max(h, w) / 4))
    u, v = (xx * math.cos(t) + yy * math.sin(t)) / cell, (-xx * math.sin(t) + yy * math.cos(t)) / cell
    f = ((np.floor(u) + np.floor(v)) % 2).astype(np.float32)
    return _palette_map(rng, f, 2)


def cells(rng, h: int, w: int) -> np.ndarray:
    """Voronoi cells with flat random colours (a TEST-only family)."""
    n = int(rng.integers(6, 40))
    pts = rng.uniform(0, 1, size=(n, 2)) * [w, h]
    cols = rng.integers(0, 256, size=(n, 3)).astype(np.uint8)
    yy, xx = np.mgrid[0:h, 0:w].astype(np.float32)
    d = (xx[..., None] - pts[:, 0]) ** 2 + (yy[..., None] - pts[:, 1]) ** 2
    return cols[np.argmin(d, axis=2)]


def plaid(rng, h: int, w: int) -> np.ndarray:
    """Two crossing sine gratings in random colours (a TEST-only family)."""
    yy, xx = np.mgrid[0:h, 0:w].astype(np.float32)
    fx, fy = rng.uniform(2, 12, size=2) / max(h, w)
    f = 0.5 + 0.25 * np.sin(2 * math.pi * xx * fx) + 0.25 * np.sin(2 * math.pi * yy * fy + rng.uniform(0, 6))
    return _palette_map(rng, f, 3)


# --- pybullet_data images ------------------------------------------------------------------------


def image_split(rel_path: str) -> str:
    """'train' or 'test' for a bundled image, by a fixed hash of its relative path."""
    u = int(hashlib.sha256(f"pfs-bg:{rel_path}".encode()).hexdigest()[:8], 16) / 0xFFFFFFFF
    return "test" if u < TEST_IMAGE_SHARE else "train"


@lru_cache(maxsize=1)
def _pybullet_root() -> Path | None:
    try:
        import pybullet_data
    except ImportError:
        return None
    return Path(pybullet_data.getDataPath())


@lru_cache(maxsize=4)
def bundled_images(split: str) -> tuple[str, ...]:
    """Paths of the pybullet_data images of a split ('train' / 'test'); empty without pybullet."""
    root = _pybullet_root()
    if root is None:
        return ()
    files = sorted(p for p in root.rglob("*") if p.suffix.lower() in IMAGE_SUFFIXES and p.stat().st_size > 2000)
    return tuple(str(p) for p in files if image_split(str(p.relative_to(root))) == split)


@lru_cache(maxsize=64)
def _load_small(path: str, max_side: int = 512) -> np.ndarray | None:
    from PIL import Image

    try:
        with Image.open(path) as im:
            im = im.convert("RGB")
            s = max_side / max(im.size)
            if s < 1:
                im = im.resize((max(1, int(im.width * s)), max(1, int(im.height * s))), Image.BILINEAR)
            return np.asarray(im)
    except Exception:
        return None


def image_crop(rng, h: int, w: int, split: str = "train") -> np.ndarray:
    """A random crop (random scale, flips) of a bundled image; noise when none is available."""
    from PIL import Image

    paths = bundled_images(split)
    img = _load_small(paths[int(rng.integers(len(paths)))]) if paths else None
    if img is None:
        return noise(rng, h, w)
    H, W = img.shape[:2]
    side = rng.uniform(0.3, 1.0) * min(H, W)
    x0, y0 = rng.uniform(0, W - side), rng.uniform(0, H - side)
    crop = Image.fromarray(img).resize((w, h), Image.BILINEAR, box=(x0, y0, x0 + side, y0 + side))
    a = np.asarray(crop)
    if rng.random() < 0.5:
        a = a[:, ::-1]
    if rng.random() < 0.3:
        a = a[::-1]
    return np.ascontiguousarray(a)


GENERATORS = {
    "noise": noise,
    "gradient": gradient,
    "shapes": shapes,
    "stripes": stripes,
    "checker": checker,
    "cells": cells,
    "plaid": plaid,
}


def background(rng, h: int, w: int, split: str = "train", families: tuple[str, ...] | None = None) -> np.ndarray:
    """A random background of a split's families ('train' or 'test'), (h, w, 3) uint8."""
    fams = families or (TRAIN_FAMILIES if split == "train" else TEST_FAMILIES)
    fam = fams[int(rng.integers(len(fams)))]
    if fam == "image":
        return image_crop(rng, h, w, split)
    return GENERATORS[fam](rng, h, w)


def texture(rng, size: int = 128, split: str = "train") -> np.ndarray:
    """A texture image for a material (same families as backgrounds, often low contrast)."""
    img = background(rng, size, size, split).astype(np.float32)
    if rng.random() < 0.5:  # soften: blend towards the mean colour
        k = rng.uniform(0.3, 0.8)
        img = img * (1 - k) + img.mean(axis=(0, 1), keepdims=True) * k
    return img.clip(0, 255).astype(np.uint8)
