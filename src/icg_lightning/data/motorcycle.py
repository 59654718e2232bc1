"""The real Middlebury 2014 "Motorcycle" pair that scikit-image ships, as an offline test set.

``skimage.data.stereo_motorcycle()`` returns the rectified pair (500x741, uint8 RGB) and the
left-view ground truth disparity in pixels at that resolution (about 7-60 px), with ``inf``
where Middlebury has no ground truth (about 7% of the pixels). No occlusion mask ships with it,
so the samples carry no ``occ`` / ``noc_valid`` (a dataset has an optional key for all samples
or for none).
"""

from __future__ import annotations

import functools
from collections.abc import Callable
from pathlib import Path

import numpy as np
import torch
from torch.utils.data import Dataset

__all__ = ["MotorcycleDataset"]


@functools.lru_cache(maxsize=1)
def _load() -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    import skimage.data

    left, right, disp = skimage.data.stereo_motorcycle()
    return left, right, np.asarray(disp, dtype=np.float32)


class MotorcycleDataset(Dataset):
    """One sample: the Middlebury 2014 Motorcycle pair at 500x741.

    Args:
        root: accepted and ignored (the data comes from the scikit-image package), so that the
            class fits :class:`~icg_lightning.data.datamodule.StereoDataModule`'s ``root=`` call.
        transform: sample -> sample callable applied last.
        max_disp_valid: if set, ``valid`` also requires ``disp < max_disp_valid``.
    """

    def __init__(
        self,
        root: object = None,
        transform: Callable[[dict], dict] | None = None,
        max_disp_valid: float | None = None,
    ) -> None:
        self.transform = transform
        self.max_disp_valid = max_disp_valid

    def __len__(self) -> int:
        return 1

    def files(self, index: int) -> dict[str, Path]:
        """No files: the pair comes from the scikit-image package (nothing to verify)."""
        return {}

    def __getitem__(self, index: int) -> dict:
        if not -1 <= index < 1:
            raise IndexError(f"MotorcycleDataset has one sample, got index {index}")
        left, right, disp = _load()
        valid = np.isfinite(disp) & (disp > 0)
        if self.max_disp_valid is not None:
            valid &= disp < self.max_disp_valid
        sample = {
            "left": torch.from_numpy(left).permute(2, 0, 1).float() / 255.0,
            "right": torch.from_numpy(right).permute(2, 0, 1).float() / 255.0,
            "disp": torch.from_numpy(np.where(valid, disp, 0.0).astype(np.float32))[None],
            "valid": torch.from_numpy(valid)[None],
            "meta": {
                "dataset": "motorcycle",
                "id": "Motorcycle",
                "size": torch.tensor(disp.shape, dtype=torch.long),
            },
        }
        return self.transform(sample) if self.transform is not None else sample
