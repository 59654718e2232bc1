"""A synthetic stereo set with exact ground truth, written in the SceneFlow layout.

A scene is a stack of planar layers: a slanted background plane that fills the view plus several
shapes (ellipses, star polygons, large slanted quadrilaterals) floating in front of it. Layer ``k``
carries a disparity plane ``d_k(x, y) = a_k x + b_k y + c_k`` in LEFT pixel coordinates (pixel
centres at integers, ``x_right = x_left - d``) and a texture glued to it, so a surface point is
named by its left coordinates. Both views are ray-cast, never warped:

* left pixel ``(x, y)``: every layer whose analytic mask holds ``(x, y)`` is a candidate;
* right pixel ``(x_r, y)``: layer ``k`` is hit at ``x = (x_r + b_k y + c_k) / (1 - a_k)``;

and the candidate with the largest disparity (nearest) wins in both views, which is the physical
z-order. The texture is then sampled bilinearly at the hit point. Hence warping the right image by
the left ground truth reproduces the left image on visible pixels up to bilinear resampling error,
and ``occ_left`` is exact: a left pixel is occluded when ``x - d < 0`` or a nearer layer covers
the continuous point ``(x - d, y)`` in the right view.

Textures are crops of the photos scikit-image ships (anti-aliased down-scaling, then magnified by
1.15-2.2 px per texel so the bilinear warp stays accurate), rotated and colour-jittered, plus
procedural value noise, smooth stripes and nearly flat gradients (about 7% of layers: texture-poor
regions are rare but present). Edges are point-sampled (no anti-aliasing) so that every pixel
belongs to exactly one surface and the ground truth stays exact.
"""

from __future__ import annotations

import fcntl
import functools
import json
import logging
import os
import shutil
import tempfile
from collections.abc import Sequence
from pathlib import Path

import cv2
import numpy as np
from tqdm import tqdm

from icg_lightning.data.io import write_image, write_pfm

__all__ = ["SYNTHETIC_VERSION", "make_pair", "ensure_synthetic", "photo_textures"]

log = logging.getLogger(__name__)

#: Bump when the generator changes so that cached sets are regenerated.
SYNTHETIC_VERSION = 1
MANIFEST_NAME = "synthetic_manifest.json"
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


def _jitter(tex: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    """Random channel order, contrast, per-channel gain and brightness."""
    tex = tex[..., rng.permutation(3)] if rng.random() < 0.3 else tex
    mean = tex.mean(axis=(0, 1), keepdims=True)
    tex = (tex - mean) * rng.uniform(0.6, 1.3) + mean
    tex = tex * rng.uniform(0.75, 1.25, size=3) + rng.uniform(-0.1, 0.1)
    return np.clip(tex, 0.0, 1.0).astype(np.float32)


def _texture(rng: np.random.Generator, photos: Sequence[np.ndarray], flat_ok: bool) -> np.ndarray:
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
        return _jitter(tex, rng)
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


def _sample(tex: np.ndarray, u: np.ndarray, v: np.ndarray) -> np.ndarray:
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


class _Layer:
    """A planar surface: disparity plane, analytic outline, attached texture."""

    def __init__(self, plane, kind, params, bbox, texture, tex_affine):
        self.a, self.b, self.c = plane
        self.kind, self.params, self.bbox = kind, params, bbox  # bbox: x0, x1, y0, y1 (left)
        self.texture, self.tex_affine = texture, tex_affine  # (x, y, 1) -> texel (u, v)

    def contains(self, x: np.ndarray, y: np.ndarray) -> np.ndarray:
        """Analytic inside test at continuous left coordinates."""
        if self.kind == "plane":
            return np.ones(x.shape, bool)
        if self.kind == "ellipse":
            cx, cy, rx, ry, cos_t, sin_t = self.params
            dx, dy = x - cx, y - cy
            return ((dx * cos_t + dy * sin_t) / rx) ** 2 + (
                (dy * cos_t - dx * sin_t) / ry
            ) ** 2 <= 1
        inside = np.zeros(x.shape, bool)  # even-odd rule over the polygon edges
        verts = self.params
        for (x1, y1), (x2, y2) in zip(verts, np.roll(verts, -1, axis=0)):
            crosses = (y1 > y) != (y2 > y)
            x_cross = x1 + (y - y1) * (x2 - x1) / (y2 - y1 + 1e-12)
            inside ^= crosses & (x < x_cross)
        return inside


def _front(layers, xq: np.ndarray, yq: np.ndarray, right_view: bool):
    """Ray-cast query points of one view; returns (layer index, left x of the hit, disparity)."""
    best_k = np.full(xq.shape, -1, np.int64)
    best_x = np.zeros(xq.shape)
    best_d = np.full(xq.shape, -np.inf)
    for k, layer in enumerate(layers):
        xl = (xq + layer.b * yq + layer.c) / (1.0 - layer.a) if right_view else xq
        x0, x1, y0, y1 = layer.bbox
        cand = np.flatnonzero((xl >= x0) & (xl <= x1) & (yq >= y0) & (yq <= y1))
        xs, ys = xl.flat[cand], yq.flat[cand]
        disp = layer.a * xs + layer.b * ys + layer.c
        hit = layer.contains(xs, ys) & (disp > best_d.flat[cand])
        idx = cand[hit]
        best_k.flat[idx], best_x.flat[idx], best_d.flat[idx] = k, xs[hit], disp[hit]
    return best_k, best_x, best_d


def _outline(rng, width: int, height: int, max_disp: float):
    """A random shape: (kind, params, bbox, radius, slant) in left coordinates."""
    # Shapes may stick out of the left image; the right view sees up to max_disp beyond it.
    cx = rng.uniform(-0.05, 1.0) * width + rng.uniform(0.0, 0.5) * max_disp
    cy = rng.uniform(-0.1, 1.1) * height
    kind = rng.choice(("ellipse", "polygon", "quad"), p=(0.4, 0.4, 0.2))
    radius = rng.uniform(0.08, 0.6 if kind == "quad" else 0.35) * min(height, width)
    bbox = (cx - radius, cx + radius, cy - radius, cy + radius)
    # The big quads are the strongly slanted planes.
    slant = 1.0 if kind == "quad" else 0.3
    if kind == "ellipse":
        theta = rng.uniform(0, np.pi)
        params = (cx, cy, radius, radius * rng.uniform(0.3, 1.0), np.cos(theta), np.sin(theta))
        return "ellipse", params, bbox, radius, slant
    if kind == "polygon":  # star-shaped, hence simple
        n = rng.integers(3, 9)
        angles = np.sort(rng.uniform(0, 2 * np.pi, n))
        radii = radius * rng.uniform(0.35, 1.0, n)
    else:  # a jittered rectangle
        angles = rng.uniform(0, 2 * np.pi) + np.pi * (np.arange(4) / 2 + rng.uniform(-0.1, 0.1, 4))
        radii = radius * rng.uniform(0.7, 1.0, 4)
    verts = np.stack([cx + radii * np.cos(angles), cy + radii * np.sin(angles)], axis=1)
    return "polygon", verts, bbox, radius, slant


def _random_layers(rng, height, width, max_disp, num_shapes, photos) -> list[_Layer]:
    """Background plane (disparity in ``[1, 0.4 max_disp]``) plus shapes nearer than all of it."""
    inf = np.inf
    bg_hi = rng.uniform(0.08, 0.4) * max_disp
    # The background's box is the left image plus what the right view sees beyond it.
    ext_x = (width + max_disp) / 2
    specs = [("plane", None, (-inf, inf, -inf, inf), ext_x, height / 2, ext_x, height / 2, 1.0,
              max(1.0, bg_hi / 3), bg_hi)]  # fmt: skip
    for _ in range(rng.integers(num_shapes[0], num_shapes[1] + 1)):
        kind, params, bbox, radius, slant = _outline(rng, width, height, max_disp)
        cx, cy = (bbox[0] + bbox[1]) / 2, (bbox[2] + bbox[3]) / 2
        specs.append((kind, params, bbox, cx, cy, radius, radius, slant, bg_hi + 1.0, max_disp))
    layers = []
    for kind, params, bbox, cx, cy, ext_x, ext_y, slant, low, high in specs:
        # |d - centre| <= spread over the layer's box: split the spread between the x and y
        # slopes, and keep |a| <= 0.3 so that 1 - a stays far from 0 in the right-view cast.
        spread = rng.uniform(0.0, slant) * (high - low) / 2
        centre = rng.uniform(low + spread, high - spread)
        share, signs = rng.random(), rng.choice((-1.0, 1.0), size=2)
        a = float(np.clip(signs[0] * share * spread / ext_x, -0.3, 0.3))
        b = signs[1] * (1.0 - share) * spread / ext_y
        plane = (a, b, centre - a * cx - b * cy)
        zoom = rng.uniform(1.15, 2.2)  # image pixels per texel
        rot = rng.uniform(0, 2 * np.pi)
        lin = np.array([[np.cos(rot), np.sin(rot)], [-np.sin(rot), np.cos(rot)]]) / zoom
        affine = np.concatenate([lin, rng.uniform(0, 500, (2, 1))], axis=1)
        texture = _texture(rng, photos, flat_ok=kind != "plane")
        layers.append(_Layer(plane, kind, params, bbox, texture, affine))
    return layers


def make_pair(
    seed,
    height: int,
    width: int,
    max_disp: float,
    textures: Sequence[np.ndarray] | None = None,
    num_shapes: int | tuple[int, int] = (5, 12),
) -> dict[str, np.ndarray]:
    """Render one synthetic stereo pair with exact disparities and occlusions.

    Args:
        seed: anything ``numpy.random.default_rng`` takes (an int or a sequence of ints).
        height, width: image size in pixels.
        max_disp: every disparity lies in ``[1, max_disp]``; at least 8.
        textures: source photos (float ``HxWx3`` in ``[0, 1]``); default: :func:`photo_textures`.
        num_shapes: number of shapes in front of the background, or an inclusive ``(min, max)``.

    Returns:
        ``left``, ``right``: float32 ``HxWx3`` in ``[0, 1]``; ``disp_left``, ``disp_right``:
        float32 ``HxW``, positive everywhere; ``occ_left``: bool ``HxW``, left pixels not visible
        in the right view (exact, see the module docstring).
    """
    if max_disp < 8:
        raise ValueError(f"make_pair needs max_disp >= 8 to layer shapes in depth, got {max_disp}")
    rng = np.random.default_rng(seed)
    photos = photo_textures() if textures is None else textures
    if isinstance(num_shapes, int):
        num_shapes = (num_shapes, num_shapes)
    layers = _random_layers(rng, height, width, float(max_disp), num_shapes, photos)

    ys, xs = np.mgrid[0:height, 0:width].astype(np.float64)
    out = {}
    for view, right_view in (("left", False), ("right", True)):
        k_map, x_hit, d_map = _front(layers, xs, ys, right_view)
        image = np.zeros((height, width, 3), np.float32)
        for k, layer in enumerate(layers):
            sel = np.flatnonzero(k_map == k)
            uv = layer.tex_affine @ np.stack([x_hit.flat[sel], ys.flat[sel], np.ones(sel.size)])
            image.reshape(-1, 3)[sel] = _sample(layer.texture, uv[0], uv[1])
        out[view], out[f"disp_{view}"] = image, d_map.astype(np.float32)
        if not right_view:
            left_k, left_d = k_map, d_map
    # Occlusion: is the left pixel's own surface the nearest one at (x - d, y) in the right view?
    x_r = xs - left_d
    k_r, _, _ = _front(layers, x_r, ys, right_view=True)
    out["occ_left"] = (x_r < 0) | (k_r != left_k)
    assert out["disp_left"].min() > 0 and out["disp_right"].min() > 0
    return out


def _settings_path(root: Path) -> Path:
    return root / MANIFEST_NAME


def ensure_synthetic(root, num_train: int = 400, num_test: int = 40, height: int = 160,
                     width: int = 320, max_disp: float = 64, seed: int = 0,
                     num_shapes: int | tuple[int, int] = (5, 12), frames_per_sequence: int = 10,
                     progress: bool = True) -> Path:  # fmt: skip
    """Write the synthetic set once into ``root`` in the FlyingThings3D finalpass layout.

    Pair ``i`` of a split goes to sequence ``i // frames_per_sequence`` of letter ``A``, frame
    ``6 + i % frames_per_sequence`` (FlyingThings3D numbers its ten frames 0006-0015)::

        root/FlyingThings3D/frames_finalpass/{TRAIN,TEST}/A/0000/{left,right}/0006.png
        root/FlyingThings3D/disparity/{TRAIN,TEST}/A/0000/{left,right}/0006.pfm
        root/synthetic_manifest.json  (version + settings; written last = "complete")

    The set is generated in a temporary folder inside ``root`` and renamed into place, and the
    manifest is written after that, so an interrupted run never leaves a set that looks complete.
    An unchanged manifest makes the call a no-op; any changed setting regenerates. Pair ``i``'s
    seed is ``(seed, split, i)``, so a pair does not depend on the split sizes.

    Returns:
        ``root`` as a Path.
    """
    root = Path(root)
    settings = {"version": SYNTHETIC_VERSION, "num_train": int(num_train),
                "num_test": int(num_test), "height": int(height), "width": int(width),
                "max_disp": float(max_disp), "seed": int(seed), "num_shapes": num_shapes
                if isinstance(num_shapes, int) else [int(n) for n in num_shapes],
                "frames_per_sequence": int(frames_per_sequence)}  # fmt: skip
    manifest = _settings_path(root)
    if _up_to_date(root, settings):
        return root
    root.mkdir(parents=True, exist_ok=True)
    # Several runs started at once on one root (a sweep, a study) must not generate into each
    # other's folders: the first takes the lock and generates, the others wait, then find the
    # set up to date.
    with open(root / ".synthetic.lock", "w") as lock:
        fcntl.flock(lock, fcntl.LOCK_EX)
        if _up_to_date(root, settings):
            return root
        for stale in root.glob(".synthetic-tmp-*"):  # left behind by an interrupted run
            shutil.rmtree(stale, ignore_errors=True)
        log.info("generating synthetic stereo set in %s: %s", root, settings)
        tmp = Path(tempfile.mkdtemp(prefix=".synthetic-tmp-", dir=root))
        jobs = [("TRAIN", 0, i) for i in range(num_train)] + [
            ("TEST", 1, i) for i in range(num_test)
        ]
        for split, split_id, i in tqdm(jobs, desc="synthetic stereo", disable=not progress):
            pair = make_pair((seed, split_id, i), height, width, max_disp, num_shapes=num_shapes)
            seq = f"{i // frames_per_sequence:04d}"
            name = f"{6 + i % frames_per_sequence:04d}"
            for view in ("left", "right"):
                rel = Path(split, "A", seq, view)
                write_image(
                    tmp / "FlyingThings3D/frames_finalpass" / rel / f"{name}.png", pair[view]
                )
                write_pfm(
                    tmp / "FlyingThings3D/disparity" / rel / f"{name}.pfm", pair[f"disp_{view}"]
                )
        manifest.unlink(missing_ok=True)  # from here on the old set is no longer "complete"
        if (root / "FlyingThings3D").exists():
            os.replace(root / "FlyingThings3D", tmp / "old")
        os.replace(tmp / "FlyingThings3D", root / "FlyingThings3D")
        (tmp / MANIFEST_NAME).write_text(json.dumps({"settings": settings, "pairs": len(jobs)}))
        os.replace(tmp / MANIFEST_NAME, manifest)
        shutil.rmtree(tmp, ignore_errors=True)
    log.info("synthetic set ready: %d train / %d test pairs in %s", num_train, num_test, root)
    return root


def _up_to_date(root: Path, settings: dict) -> bool:
    """Whether ``root`` holds a complete set generated with exactly ``settings``."""
    manifest = _settings_path(root)
    if manifest.is_file() and (root / "FlyingThings3D").is_dir():
        try:
            if json.loads(manifest.read_text()).get("settings") == settings:
                log.info("synthetic set up to date in %s", root)
                return True
        except json.JSONDecodeError:
            pass
    return False
