"""Sample -> sample transforms that keep the data contract.

Every ``[C,H,W]`` tensor of a sample whose ``H, W`` equal those of ``left`` is treated as an image
plane (``left``, ``right``, ``disp``, ``valid``, ``disp_right``, ``occ``, ``noc_valid``, ...), so
all of them are cropped or padded together and stay pixel-aligned. ``meta`` is carried along; the
original size in ``meta["size"]`` is never changed, the crop offset / padding is recorded.

Cropping keeps disparities valid as they are: a horizontal crop of both views by the same offset
leaves ``x_right = x_left - d`` unchanged.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence

import torch
import torch.nn.functional as F

from .geometry import with_shift

__all__ = ["Compose", "RandomCrop", "CenterCrop", "BottomRightCrop", "PadTo", "crop_sample"]

IMAGE_KEYS = ("left", "right")


def _planes(sample: dict) -> list[str]:
    """Keys of the ``[C,H,W]`` tensors aligned with ``left``."""
    size = sample["left"].shape[-2:]
    return [
        key
        for key, value in sample.items()
        if isinstance(value, torch.Tensor) and value.ndim == 3 and value.shape[-2:] == size
    ]


def crop_sample(sample: dict, top: int, left: int, height: int, width: int) -> dict:
    """Crop every image plane of ``sample`` to ``[top:top+height, left:left+width]``.

    The offset is added to ``meta["crop"]`` (LongTensor ``[2]``: top, left in the untransformed
    sample), so chained crops still point into the original frame, and composed onto
    ``meta["geometry"]`` (:mod:`~icg_lightning.data.geometry`).
    """
    out = dict(sample)
    for key in _planes(sample):
        out[key] = sample[key][:, top : top + height, left : left + width].contiguous()
    if "meta" in sample:
        meta = dict(sample["meta"])
        offset = torch.tensor([top, left], dtype=torch.long)
        meta["crop"] = meta["crop"] + offset if "crop" in meta else offset
        out["meta"] = with_shift(meta, -left, -top)
    return out


def _check_fits(sample: dict, height: int, width: int, who: str) -> tuple[int, int]:
    h, w = sample["left"].shape[-2:]
    if h < height or w < width:
        raise ValueError(f"{who}: sample {h}x{w} is smaller than the crop {height}x{width}")
    return h, w


class Compose:
    """Apply transforms in order."""

    def __init__(self, transforms: Sequence[Callable[[dict], dict]]) -> None:
        self.transforms = list(transforms)

    def __call__(self, sample: dict) -> dict:
        for transform in self.transforms:
            sample = transform(sample)
        return sample

    def __repr__(self) -> str:
        return f"Compose({self.transforms})"


class RandomCrop:
    """GwcNet's training crop: a uniformly random ``height x width`` window (offsets inclusive).

    Uses torch's global generator, which Lightning's ``seed_everything`` seeds and the DataLoader
    reseeds per worker, so crops differ between workers yet repeat between seeded runs.
    """

    def __init__(self, height: int, width: int) -> None:
        self.height, self.width = int(height), int(width)

    def __call__(self, sample: dict) -> dict:
        h, w = _check_fits(sample, self.height, self.width, "RandomCrop")
        top = int(torch.randint(0, h - self.height + 1, ()).item())
        left = int(torch.randint(0, w - self.width + 1, ()).item())
        return crop_sample(sample, top, left, self.height, self.width)

    def __repr__(self) -> str:
        return f"RandomCrop({self.height}, {self.width})"


class CenterCrop:
    """The central ``height x width`` window (rounding the offset down)."""

    def __init__(self, height: int, width: int) -> None:
        self.height, self.width = int(height), int(width)

    def __call__(self, sample: dict) -> dict:
        h, w = _check_fits(sample, self.height, self.width, "CenterCrop")
        top, left = (h - self.height) // 2, (w - self.width) // 2
        return crop_sample(sample, top, left, self.height, self.width)

    def __repr__(self) -> str:
        return f"CenterCrop({self.height}, {self.width})"


class BottomRightCrop:
    """The last ``height`` rows and ``width`` columns: GwcNet's SceneFlow test input (its
    ``datasets/sceneflow_dataset.py`` crops each 540x960 test pair to the bottom-right 512x960,
    dropping the top 28 rows)."""

    def __init__(self, height: int, width: int) -> None:
        self.height, self.width = int(height), int(width)

    def __call__(self, sample: dict) -> dict:
        h, w = _check_fits(sample, self.height, self.width, "BottomRightCrop")
        return crop_sample(sample, h - self.height, w - self.width, self.height, self.width)

    def __repr__(self) -> str:
        return f"BottomRightCrop({self.height}, {self.width})"


class PadTo:
    """Pad on the top and the right to ``height x width`` (to batch samples of unequal sizes).

    Top/right padding matches :func:`icg_lightning.padding.pad_to_multiple`. Images are padded by
    edge replication, every other plane with zeros (``disp`` 0, masks False: padded pixels have
    no ground truth). ``meta["pad"]`` is LongTensor ``[4]`` ``(left, right, top, bottom)``, as
    :func:`icg_lightning.padding.unpad` takes it; ``meta["geometry"]`` gets the top shift. Samples larger than the target are an error.
    """

    def __init__(self, height: int, width: int) -> None:
        self.height, self.width = int(height), int(width)

    def __call__(self, sample: dict) -> dict:
        h, w = sample["left"].shape[-2:]
        if h > self.height or w > self.width:
            raise ValueError(f"PadTo: sample {h}x{w} is larger than {self.height}x{self.width}")
        pads = (0, self.width - w, self.height - h, 0)
        out = dict(sample)
        for key in _planes(sample):
            value = sample[key]
            if key in IMAGE_KEYS:
                out[key] = F.pad(value[None], pads, mode="replicate")[0]
            else:  # F.pad has no bool support for constant mode on every backend
                out[key] = F.pad(value.to(torch.float32), pads, value=0.0).to(value.dtype)
        if "meta" in sample:
            meta = with_shift(sample["meta"], 0, pads[2])  # the top rows push the content down
            out["meta"] = dict(meta, pad=torch.tensor(pads, dtype=torch.long))
        return out

    def __repr__(self) -> str:
        return f"PadTo({self.height}, {self.width})"
