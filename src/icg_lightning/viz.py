"""Pictures: colour-coded disparity and error maps (uint8 ``HxWx3`` RGB numpy arrays)."""

from __future__ import annotations

import cv2
import numpy as np
import torch
from torch import Tensor

__all__ = ["disparity_image", "error_image", "side_by_side"]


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
