"""Textures of the synthetic set: the photos scikit-image ships, and procedural ones.

Photo crops are down-scaled with anti-aliasing (later magnified by 1.15-2.2 px per texel so the
bilinear warp stays accurate), rotated and colour-jittered; procedural value noise, smooth stripes
and nearly flat gradients (about 7% of layers: texture-poor regions are rare but present) fill
the rest.
"""

from __future__ import annotations

import functools
from collections.abc import Sequence

import cv2
import numpy as np

__all__ = ["PHOTO_NAMES", "jitter", "photo_textures", "random_texture", "sample_texture"]

# Photos that ship inside the scikit-image wheel (no download needed). rocket, moon, cell, clock
# and colorwheel are left out: more than 60% (20% for colorwheel) of them is nearly flat.
PHOTO_NAMES = ("astronaut", "coffee", "chelsea", "coins", "camera", "brick", "grass", "gravel",
               "text", "page", "hubble_deep_field", "immunohistochemistry", "cat")  # fmt: skip


@functools.lru_cache(maxsize=1)
def photo_textures() -> tuple[np.ndarray, ...]:
    """The scikit-image photos as float32 ``HxWx3`` RGB in ``[0, 1]`` (loaded once, offline)."""
    import skimage.data

    photos = []
    for name in PHOTO_NAMES:
        img = np.asarray(getattr(skimage.data, name)(), dtype=np.float32)
        img = img / (255.0 if img.max() > 1.0 else 1.0)
        if img.ndim == 2:
            img = np.repeat(img[..., None], 3, axis=2)
        photos.append(np.ascontiguousarray(img[..., :3]))
    return tuple(photos)


def jitter(tex: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    """Random channel order, contrast, per-channel gain and brightness."""
    tex = tex[..., rng.permutation(3)] if rng.random() < 0.3 else tex
    mean = tex.mean(axis=(0, 1), keepdims=True)
    tex = (tex - mean) * rng.uniform(0.6, 1.3) + mean
    tex = tex * rng.uniform(0.75, 1.25, size=3) + rng.uniform(-0.1, 0.1)
    return np.clip(tex, 0.0, 1.0).astype(np.float32)


def random_texture(
    rng: np.random.Generator, photos: Sequence[np.ndarray], flat_ok: bool
) -> np.ndarray:
    """One texture image ``HtxWtx3``; it is later magnified by >= 1.15 px per texel.

    ``flat_ok=False`` (the background) rules out the nearly flat kind, which would otherwise
    make a whole scene texture-poor.
    """
    kind = rng.choice(4, p=(0.7, 0.15, 0.1, 0.05) if flat_ok else (0.7, 0.18, 0.12, 0.0))
    if kind == 0:  # photo crop, anti-aliased down-scaling keeps it band-limited
        for _ in range(4):  # prefer crops with some texture; flat layers come from kind 3
            photo = photos[rng.integers(len(photos))]
            ph, pw = photo.shape[:2]
            ch, cw = rng.integers(min(ph, 160), ph + 1), rng.integers(min(pw, 160), pw + 1)
            y0, x0 = rng.integers(ph - ch + 1), rng.integers(pw - cw + 1)
            if photo[y0 : y0 + ch, x0 : x0 + cw].std() > 0.08:
                break
        scale = rng.uniform(min(1.0, max(0.3, 128 / min(ch, cw))), 1.0)  # >= 128 texels a side
        size = (max(8, round(cw * scale)), max(8, round(ch * scale)))
        tex = cv2.resize(photo[y0 : y0 + ch, x0 : x0 + cw], size, interpolation=cv2.INTER_AREA)
        return jitter(tex, rng)
    size = 320
    colours = rng.uniform(0.0, 1.0, size=(2, 3)).astype(np.float32)
    if kind == 1:  # value noise over several octaves
        field = np.zeros((size, size), np.float32)
        for cells in (3, 6, 12, 24):  # fine octaves keep enough weight to be matchable
            grid = rng.random((cells, cells), dtype=np.float32)
            field += cv2.resize(grid, (size, size), interpolation=cv2.INTER_CUBIC) / cells**0.25
    elif kind == 2:  # smooth stripes (period >= 6 texels, well above the sampling limit)
        yy, xx = np.mgrid[0:size, 0:size].astype(np.float32)
        angle, period = rng.uniform(0, np.pi), rng.uniform(6.0, 24.0)
        field = np.sin(2 * np.pi * (xx * np.cos(angle) + yy * np.sin(angle)) / period)
    else:  # nearly flat: a faint gradient plus sensor-like noise -> texture-poor
        yy, xx = np.mgrid[0:size, 0:size].astype(np.float32) / size
        field = 0.05 * (xx * rng.uniform(-1, 1) + yy * rng.uniform(-1, 1))
        field += 0.005 * rng.standard_normal((size, size)).astype(np.float32)
        colours[1] = colours[0] + 1.0
    field = (field - field.min()) / max(float(np.ptp(field)), 1e-6)
    if kind == 3:
        field *= 0.05
    return np.clip(colours[0] + field[..., None] * (colours[1] - colours[0]), 0, 1)


def sample_texture(tex: np.ndarray, u: np.ndarray, v: np.ndarray) -> np.ndarray:
    """Bilinear lookup of ``tex`` at float texel coordinates, mirrored outside: ``[N,3]``."""
    out = []
    for coord, n in ((u, tex.shape[1]), (v, tex.shape[0])):
        period = 2.0 * (n - 1)
        coord = np.mod(coord, period)
        coord = np.where(coord > n - 1, period - coord, coord)
        i0 = np.minimum(np.floor(coord).astype(np.int64), n - 2)
        out.append((i0, (coord - i0)[:, None].astype(np.float32)))
    (x0, fx), (y0, fy) = out
    top = tex[y0, x0] * (1 - fx) + tex[y0, x0 + 1] * fx
    bottom = tex[y0 + 1, x0] * (1 - fx) + tex[y0 + 1, x0 + 1] * fx
    return top * (1 - fy) + bottom * fy
