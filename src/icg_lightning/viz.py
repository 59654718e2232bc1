"""Pictures (uint8 ``HxWx3`` RGB numpy arrays): disparity and error maps, and what the ICG heads
learned, the interest maps and the matches.

Every function here draws; none runs a network. :meth:`StereoLitModule.icg_pictures
<icg_lightning.module.StereoLitModule.icg_pictures>` runs the heads and calls them.
"""

from __future__ import annotations

import cv2
import numpy as np
import torch
from torch import Tensor

__all__ = [
    "MATCH_COLOURS",
    "annotate",
    "disparity_image",
    "disparity_panel",
    "error_image",
    "interest_image",
    "matches_image",
    "side_by_side",
]

# RGB of the match picture: a GT-correct match, a wrong one, one the GT cannot judge (the left
# keypoint has no GT label: invalid or out-of-range disparity), and a keypoint left unmatched.
MATCH_COLOURS = {
    "correct": (0, 220, 0),
    "wrong": (255, 0, 0),
    "unjudged": (160, 160, 160),
    "unmatched": (0, 160, 255),
}


def _numpy(x: Tensor | np.ndarray) -> np.ndarray:
    if isinstance(x, Tensor):
        x = x.detach().float().cpu().numpy()
    return np.asarray(x, dtype=np.float32).squeeze()


def disparity_image(
    disp: Tensor | np.ndarray, vmax: float | None = None, valid: Tensor | np.ndarray | None = None
) -> np.ndarray:
    """Colour-code a disparity map ``[H,W]`` with the magma colour map (near = bright).

    Args:
        disp: disparity in pixels.
        vmax: the disparity shown brightest; default: the 99th percentile of finite values.
        valid: optional mask; invalid pixels are black.
    """
    d = _numpy(disp)
    finite = np.isfinite(d)
    if vmax is None:
        vmax = float(np.percentile(d[finite], 99)) if finite.any() else 1.0
    scaled = np.clip(np.where(finite, d, 0.0) / max(vmax, 1e-6), 0.0, 1.0)
    rgb = cv2.applyColorMap((scaled * 255).astype(np.uint8), cv2.COLORMAP_MAGMA)[..., ::-1]
    mask = finite if valid is None else finite & _numpy(valid).astype(bool)
    return np.where(mask[..., None], rgb, 0).astype(np.uint8)


def error_image(
    pred: Tensor | np.ndarray,
    gt: Tensor | np.ndarray,
    valid: Tensor | np.ndarray,
    max_error: float = 4.0,
) -> np.ndarray:
    """Absolute error ``|pred - gt|`` in ``[0, max_error]`` px, blue (0) to red; invalid black."""
    p, g, v = _numpy(pred), _numpy(gt), _numpy(valid).astype(bool)
    err = np.clip(np.abs(np.where(v, p - g, 0.0)) / max_error, 0.0, 1.0)
    rgb = cv2.applyColorMap((err * 255).astype(np.uint8), cv2.COLORMAP_JET)[..., ::-1]
    return np.where(v[..., None], rgb, 0).astype(np.uint8)


def side_by_side(*images: np.ndarray) -> np.ndarray:
    """Stack images of equal height horizontally (float [0,1] images are converted to uint8)."""
    rows = []
    for img in images:
        if isinstance(img, torch.Tensor):
            img = img.detach().cpu().permute(1, 2, 0).numpy()
        if img.dtype != np.uint8:
            img = (np.clip(img, 0, 1) * 255 + 0.5).astype(np.uint8)
        rows.append(img)
    return np.concatenate(rows, axis=1)


def _rgb(image: Tensor | np.ndarray) -> np.ndarray:
    """``[3,H,W]`` / ``[H,W,3]`` / ``[H,W]``, float in [0, 1] or uint8 -> uint8 ``[H,W,3]``."""
    if isinstance(image, Tensor):
        image = image.detach().float().cpu()
        image = image.permute(1, 2, 0).numpy() if image.ndim == 3 else image.numpy()
    image = np.asarray(image)
    if image.dtype != np.uint8:
        image = (np.clip(image, 0, 1) * 255 + 0.5).astype(np.uint8)
    if image.ndim == 2:
        image = np.repeat(image[..., None], 3, axis=2)
    return np.ascontiguousarray(image[..., :3])


def _dim_gray(image: np.ndarray, factor: float = 0.5) -> np.ndarray:
    """The image as a darkened gray ``[H,W,3]`` float, a backdrop that lets colours stand out."""
    gray = image.astype(np.float32).mean(axis=2, keepdims=True) * factor
    return np.repeat(gray, 3, axis=2)


def disparity_panel(
    left: Tensor | np.ndarray,
    pred: Tensor | np.ndarray,
    gt: Tensor | np.ndarray | None = None,
    valid: Tensor | np.ndarray | None = None,
) -> np.ndarray:
    """``left | GT | prediction | error`` (``left | prediction`` without a GT), one colour scale.

    Returns:
        uint8 ``[H, 4W, 3]`` (``[H, 2W, 3]`` without a GT).
    """
    if gt is None:
        return side_by_side(_rgb(left), disparity_image(pred))
    v = _numpy(valid).astype(bool) if valid is not None else np.isfinite(_numpy(gt))
    g = _numpy(gt)
    vmax = float(g[v].max()) if v.any() else None
    return side_by_side(
        _rgb(left),
        disparity_image(g, vmax, v),
        disparity_image(pred, vmax),
        error_image(pred, g, v),
    )


def annotate(image: np.ndarray, text: str) -> np.ndarray:
    """A copy of ``image`` with ``text`` written in its top-left corner (white on a black band)."""
    out = image.copy()
    scale = max(0.4, min(out.shape[0], out.shape[1]) / 400)
    thickness = max(1, round(scale * 1.5))
    (tw, th), base = cv2.getTextSize(text, cv2.FONT_HERSHEY_SIMPLEX, scale, thickness)
    cv2.rectangle(out, (0, 0), (tw + 8, th + base + 8), (0, 0, 0), -1)
    cv2.putText(out, text, (4, th + 4), cv2.FONT_HERSHEY_SIMPLEX, scale, (255, 255, 255), thickness)
    return out


def interest_image(
    image: Tensor | np.ndarray, target: Tensor | np.ndarray, prob: Tensor | np.ndarray
) -> np.ndarray:
    """The teacher's interest map beside the student's, over the image.

    Left panel: the target map (the pixels ``L_intra`` calls interest points) in green over the
    darkened image. Right panel: the student's interest probability on a fixed [0, 1] magma
    scale (not stretched to its maximum, so that pictures of different steps compare and a
    timid student looks timid), blended over the same backdrop by the probability itself.

    Args:
        image: the view, ``[3,H,W]`` or ``[H,W,3]``.
        target: ``[H,W]`` (or ``[1,H,W]``), nonzero on interest pixels.
        prob: ``[H,W]`` (or ``[1,H,W]``) probabilities in [0, 1].

    Returns:
        uint8 ``[H, 2W, 3]``.
    """
    backdrop = _dim_gray(_rgb(image))
    t = _numpy(target) > 0
    p = np.clip(_numpy(prob), 0.0, 1.0)
    if t.shape != backdrop.shape[:2] or p.shape != backdrop.shape[:2]:
        raise ValueError(
            f"image {backdrop.shape[:2]}, target {t.shape} and prob {p.shape} must share H, W"
        )
    teacher = np.where(t[..., None], np.array([0.0, 255.0, 0.0]), backdrop)
    colour = cv2.applyColorMap((p * 255).astype(np.uint8), cv2.COLORMAP_MAGMA)[..., ::-1]
    student = backdrop * (1 - p[..., None]) + colour.astype(np.float32) * p[..., None]
    return side_by_side(
        np.round(teacher).astype(np.uint8), np.round(student).clip(0, 255).astype(np.uint8)
    )


def matches_image(
    left: Tensor | np.ndarray,
    right: Tensor | np.ndarray,
    keypoints_l: Tensor | np.ndarray,
    keypoints_r: Tensor | np.ndarray,
    matches: Tensor | np.ndarray,
    status: Tensor | np.ndarray,
    radius: int = 2,
) -> np.ndarray:
    """Both views' keypoints with the matches drawn between them.

    The left view is on top of the right one, not beside it: stereo matches are horizontal,
    so side by side their lines would run along the rows and over each other; stacked, each
    line is nearly vertical and leans by its disparity. Lines and their end points take the
    colour of their ``status`` (:data:`MATCH_COLOURS`); keypoints of either view that are in no
    match are drawn as rings in the ``unmatched`` colour.

    Args:
        left, right: the views, ``[3,H,W]`` or ``[H,W,3]``.
        keypoints_l, keypoints_r: ``[K,2]``, ``[N,2]`` (x, y) pixels of the real keypoints.
        matches: ``[M,2]`` long, pairs ``(i, j)`` of a left and a right keypoint index.
        status: ``[M]`` int: 1 GT-correct, 0 wrong, -1 not judged by the GT.

    Returns:
        uint8 ``[2H, W, 3]``.
    """
    top, bottom = _rgb(left), _rgb(right)
    if top.shape != bottom.shape:
        raise ValueError(f"left {top.shape} and right {bottom.shape} views differ in size")
    h = top.shape[0]
    canvas = np.round(np.concatenate([_dim_gray(top, 0.7), _dim_gray(bottom, 0.7)])).astype(
        np.uint8
    )
    kl = np.asarray(_as_numpy(keypoints_l), dtype=np.float64).reshape(-1, 2)
    kr = np.asarray(_as_numpy(keypoints_r), dtype=np.float64).reshape(-1, 2)
    pairs = np.asarray(_as_numpy(matches), dtype=np.int64).reshape(-1, 2)
    codes = np.asarray(_as_numpy(status), dtype=np.int64).reshape(-1)
    if len(codes) != len(pairs):
        raise ValueError(f"{len(pairs)} matches but {len(codes)} status values")
    names = {1: "correct", 0: "wrong", -1: "unjudged"}
    for side, points in (("l", kl), ("r", kr)):
        used = set(pairs[:, 0 if side == "l" else 1].tolist())
        for k, (x, y) in enumerate(points):
            if k not in used:
                centre = (round(x), round(y) + (h if side == "r" else 0))
                cv2.circle(canvas, centre, radius + 1, MATCH_COLOURS["unmatched"], 1)
    for (i, j), code in zip(pairs, codes):
        colour = MATCH_COLOURS[names[int(code)]]
        a = (round(kl[i, 0]), round(kl[i, 1]))
        b = (round(kr[j, 0]), round(kr[j, 1]) + h)
        cv2.line(canvas, a, b, colour, 1)
        cv2.circle(canvas, a, radius, colour, -1)
        cv2.circle(canvas, b, radius, colour, -1)
    return canvas


def _as_numpy(x: Tensor | np.ndarray) -> np.ndarray:
    return x.detach().cpu().numpy() if isinstance(x, Tensor) else np.asarray(x)
