"""Middlebury 2014 (MiddEval3) training pairs at full, half or quarter resolution.

Layout (``root`` is the ``MiddEval3`` folder)::

    training{F,H,Q}/<scene>/im0.png         left
                            im1.png         right
                            disp0GT.pfm     left disparity, inf = unknown
                            mask0nocc.png   255 non-occluded, 128 occluded, 0 unknown
                            calib.txt       cam0, cam1, doffs, baseline, width, height, ndisp, ...
                            disp1GT.pfm     right disparity (optional, read when present)

``calib.txt`` in the official ``trainingH``/``trainingQ`` folders already describes that
resolution (e.g. Adirondack: ``width=2880, ndisp=290`` in F, ``width=718, ndisp=73`` in Q), so
``ndisp`` is used as written; should a calib's ``width`` differ from the image (a full-size
calib copied into a smaller folder), ``ndisp`` is rescaled by ``image width / calib width``
and a warning is logged.

``valid`` = finite and > 0 (and ``< max_disp_valid`` when set); ``noc_valid`` = ``valid`` and
``mask0nocc == 255``. ``disp1GT.pfm`` becomes ``disp_right`` only when every scene of the split
has it (the contract wants an optional key in all samples or none).
"""

from __future__ import annotations

import logging
from collections.abc import Sequence
from pathlib import Path

import numpy as np
import torch
from torch.utils.data import Dataset

from icg_lightning.data.io import StereoFileError, read_image, read_mask_png, read_pfm

__all__ = ["MiddleburyDataset", "read_middlebury_calib"]

log = logging.getLogger(__name__)

REQUIRED_FILES = ("im0.png", "im1.png", "disp0GT.pfm", "mask0nocc.png", "calib.txt")


def read_middlebury_calib(path: str | Path) -> dict[str, float | str]:
    """Parse a Middlebury ``calib.txt`` (``key=value`` lines, spaces allowed around both).

    Returns:
        Numbers as float (``width``, ``height``, ``ndisp``, ``vmin``, ... as int when integral);
        the ``cam0``/``cam1`` matrices as their raw ``[...]`` strings.
    """
    path = Path(path)
    if not path.is_file():
        raise StereoFileError(f"missing file: {path}")
    calib: dict[str, float | str] = {}
    for line in path.read_text().splitlines():
        if "=" not in line:
            continue
        key, value = (part.strip() for part in line.split("=", 1))
        try:
            number = float(value)
        except ValueError:
            calib[key] = value
        else:
            calib[key] = int(number) if number.is_integer() else number
    if "ndisp" not in calib:
        raise StereoFileError(f"calib.txt has no ndisp entry: {path}")
    return calib


class MiddleburyDataset(Dataset):
    """Middlebury 2014 training scenes as contract samples.

    Args:
        root: the ``MiddEval3`` folder holding ``training{F,H,Q}``.
        resolution: ``"F"``, ``"H"`` (the paper's protocol) or ``"Q"``.
        split: only ``"training"`` has ground truth.
        scenes: subset of scene names; ``None`` = every scene folder.
        max_disp_valid: optional exclusive upper limit for ``valid``.
        transform: optional ``sample -> sample`` callable applied last.

    Sample: ``left``/``right`` float32 ``[3, H, W]``, ``disp`` float32 ``[1, H, W]`` (0 where
    unknown), ``valid``/``noc_valid`` bool ``[1, H, W]``, optional ``disp_right``, and ``meta =
    {"dataset": "middlebury2014H", "id": scene, "size": LongTensor([H, W]), "ndisp": int}``.
    """

    def __init__(
        self,
        root: str | Path,
        resolution: str = "H",
        split: str = "training",
        scenes: Sequence[str] | None = None,
        max_disp_valid: float | None = None,
        transform=None,
    ) -> None:
        if resolution not in ("F", "H", "Q"):
            raise ValueError(f"Middlebury resolution must be 'F', 'H' or 'Q', got {resolution!r}")
        if split != "training":
            raise ValueError(
                f"Middlebury split must be 'training' (the test set has no GT), got {split!r}"
            )
        self.root, self.resolution = Path(root), resolution
        self.max_disp_valid, self.transform = max_disp_valid, transform
        self.name = f"middlebury2014{resolution}"
        self.folder = self.root / f"training{resolution}"
        if not self.root.is_dir():
            raise FileNotFoundError(f"Middlebury root does not exist: {self.root}")
        if not self.folder.is_dir():
            raise FileNotFoundError(
                f"Middlebury: missing folder {self.folder} (expected "
                f"{self.folder}/<scene>/{{{','.join(REQUIRED_FILES)}}})"
            )
        found = sorted(p.name for p in self.folder.iterdir() if p.is_dir())
        if scenes is not None:
            unknown = sorted(set(scenes) - set(found))
            if unknown:
                raise StereoFileError(f"Middlebury: scenes {unknown} not in {self.folder}")
            found = [s for s in found if s in set(scenes)]
        for scene in found:
            missing = [f for f in REQUIRED_FILES if not (self.folder / scene / f).is_file()]
            if missing:
                raise StereoFileError(
                    f"Middlebury: scene {self.folder / scene} lacks {', '.join(missing)} "
                    f"({len(found)} scene folders in {self.folder})"
                )
        if not found:
            raise StereoFileError(f"Middlebury split training{resolution} is empty: {self.folder}")
        self.scenes = found
        self.with_right = all((self.folder / s / "disp1GT.pfm").is_file() for s in found)
        log.info("Middlebury %s at %s: %d scenes", resolution, self.folder, len(found))

    def __len__(self) -> int:
        return len(self.scenes)

    def _ndisp(self, calib: dict, width: int, path: Path) -> int:
        ndisp = int(calib["ndisp"])
        calib_width = calib.get("width")
        if isinstance(calib_width, int) and calib_width != width:
            log.warning(
                "%s: calib width %d != image width %d, rescaling ndisp", path, calib_width, width
            )
            ndisp = int(round(ndisp * width / calib_width))
        return ndisp

    def __getitem__(self, index: int) -> dict:
        scene = self.scenes[index]
        folder = self.folder / scene
        left, right = read_image(folder / "im0.png"), read_image(folder / "im1.png")
        disp = read_pfm(folder / "disp0GT.pfm")
        mask = read_mask_png(folder / "mask0nocc.png", threshold=255)
        height, width = left.shape[:2]
        for name, array in (("im1.png", right), ("disp0GT.pfm", disp), ("mask0nocc.png", mask)):
            if array.shape[:2] != (height, width):
                raise StereoFileError(
                    f"Middlebury {scene}: {name} is {array.shape[:2]}, im0.png is "
                    f"{(height, width)}: {folder / name}"
                )
        if disp.ndim != 2:
            raise StereoFileError(
                f"Middlebury {scene}: disparity PFM must be one channel: {folder}"
            )
        valid = np.isfinite(disp) & (disp > 0)
        if self.max_disp_valid is not None:
            valid &= disp < self.max_disp_valid
        sample = {
            "left": torch.from_numpy(left).permute(2, 0, 1).contiguous(),
            "right": torch.from_numpy(right).permute(2, 0, 1).contiguous(),
            "disp": torch.from_numpy(np.where(valid, disp, 0.0).astype(np.float32))[None],
            "valid": torch.from_numpy(valid)[None],
            "noc_valid": torch.from_numpy(valid & mask)[None],
            "meta": {
                "dataset": self.name,
                "id": scene,
                "size": torch.tensor([height, width], dtype=torch.long),
                "ndisp": self._ndisp(read_middlebury_calib(folder / "calib.txt"), width, folder),
            },
        }
        if self.with_right:
            disp_r = read_pfm(folder / "disp1GT.pfm")
            disp_r = np.where(np.isfinite(disp_r) & (disp_r > 0), disp_r, 0.0)
            sample["disp_right"] = torch.from_numpy(disp_r.astype(np.float32))[None]
        return self.transform(sample) if self.transform is not None else sample
