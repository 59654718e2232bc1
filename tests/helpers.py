"""Helpers shared by several test files (fixtures live in ``conftest.py``)."""

from __future__ import annotations

import torch
from skimage import data as skdata


def make_motorcycle_batch() -> dict[str, torch.Tensor]:
    """Two 128x256 crops of the real Motorcycle pair with its ground truth (no augmentation)."""
    left, right, disp = skdata.stereo_motorcycle()

    def planes(image):
        return torch.from_numpy(image).permute(2, 0, 1).float() / 255

    disp = torch.from_numpy(disp.astype("float32"))[None]
    crops = [(100, 300), (250, 420)]
    batch = {
        "left": torch.stack([planes(left)[:, t : t + 128, x : x + 256] for t, x in crops]),
        "right": torch.stack([planes(right)[:, t : t + 128, x : x + 256] for t, x in crops]),
        "disp": torch.stack([disp[:, t : t + 128, x : x + 256] for t, x in crops]),
    }
    batch["disp"] = torch.nan_to_num(batch["disp"], nan=0.0, posinf=0.0)
    batch["valid"] = (batch["disp"] > 0) & (batch["disp"] < 192)
    return batch
