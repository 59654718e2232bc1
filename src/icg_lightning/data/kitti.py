"""KITTI 2012 / 2015 stereo, read as the benchmarks ship them.

Layouts (``root`` is the folder that holds ``training/`` and ``testing/``)::

    KITTI 2015: {training,testing}/image_2/000000_10.png   left
                {training,testing}/image_3/000000_10.png   right
                training/disp_occ_0/000000_10.png          all pixels with ground truth
                training/disp_noc_0/000000_10.png          non-occluded pixels only
    KITTI 2012: colored_0 / colored_1 / disp_occ / disp_noc, same file names.

Only the ``*_10.png`` frames are stereo pairs with ground truth; the ``_11`` frames (scene flow)
are ignored. Ground truth is sparse 16-bit PNG (``d * 256``, 0 = none): ``disp``/``valid`` come
from ``disp_occ``, ``noc_valid`` from ``disp_noc`` (``valid`` also requires
``d < max_disp_valid`` when that is set).

Splits of the training folder (200 pairs in 2015, 194 in 2012):
    * ``"val"``: ``val_ids`` when given — frame numbers (``1``), ids (``"000001_10"``) or
      ``"gwcnet"`` for GwcNet's published lists (20 scattered 2015 frames, 2012 frames 180–193) —
      otherwise the last ``num_val`` pairs in sorted order; ``"train"`` is the rest;
    * ``"all"``: every training pair (the paper's SceneFlow -> KITTI cross-domain protocol);
    * ``"test"``: the ``testing/`` folder, which has no ground truth: ``disp`` is zeros and
      ``valid``/``noc_valid`` are all False, so the sample keeps the contract's keys and the
      predictions can be written as submission files at ``meta["size"]``.
"""

from __future__ import annotations

import logging
from collections.abc import Mapping, Sequence
from pathlib import Path

import numpy as np
import torch
from torch.utils.data import ConcatDataset, Dataset

from icg_lightning.data.io import StereoFileError, read_image, read_kitti_disparity

__all__ = ["KittiDataset", "KittiMixDataset", "KITTI_LAYOUTS", "GWCNET_VAL_FRAMES"]

log = logging.getLogger(__name__)

KITTI_LAYOUTS = {
    2015: {"left": "image_2", "right": "image_3", "disp": "disp_occ_0", "noc": "disp_noc_0"},
    2012: {"left": "colored_0", "right": "colored_1", "disp": "disp_occ", "noc": "disp_noc"},
}

# GwcNet's filenames/kitti{15,12}_val.txt, as frame numbers.
GWCNET_VAL_FRAMES = {
    2015: (1, 6, 26, 38, 43, 49, 67, 81, 89, 109, 122, 129, 132, 141, 152, 159, 171, 179, 184, 187),
    2012: tuple(range(180, 194)),
}

SPLITS = ("train", "val", "all", "test")


def _as_id(value: int | str) -> str:
    return f"{value:06d}_10" if isinstance(value, int) else str(value)


class KittiDataset(Dataset):
    """KITTI 2012 or 2015 stereo pairs as contract samples.

    Args:
        root: folder holding ``training/`` (and ``testing/`` for ``split="test"``).
        year: 2015 or 2012.
        split: ``"train"``, ``"val"``, ``"all"`` or ``"test"`` (see the module docstring).
        val_ids: validation frames (ints, ids or ``"gwcnet"``); ``None`` = the last ``num_val``.
        num_val: size of the default validation split.
        max_disp_valid: optional exclusive upper limit for ``valid``; ``None`` keeps all GT.
        transform: optional ``sample -> sample`` callable applied last.
        subdir: optional folder below ``root`` (for configs whose ``root`` holds both years).
        check_files: check here that every left image has its right image and ground truth.
            False leaves that to the caller, which can then report every missing file at once
            (:class:`~icg_lightning.data.datamodule.StereoDataModule` does, via :meth:`files`).

    Sample: ``left``/``right`` float32 ``[3, H, W]`` in ``[0, 1]``, ``disp`` float32 ``[1, H, W]``,
    ``valid``/``noc_valid`` bool ``[1, H, W]``, ``meta = {"dataset": "kitti2015", "id":
    "000000_10", "size": LongTensor([H, W])}`` (size of the files, before any transform).
    """

    def __init__(
        self,
        root: str | Path,
        year: int = 2015,
        split: str = "train",
        val_ids: Sequence[int | str] | str | None = None,
        num_val: int = 20,
        max_disp_valid: float | None = None,
        transform=None,
        subdir: str | None = None,
        check_files: bool = True,
    ) -> None:
        if year not in KITTI_LAYOUTS:
            raise ValueError(f"KITTI year must be 2012 or 2015, got {year!r}")
        if split not in SPLITS:
            raise ValueError(f"KITTI split must be one of {SPLITS}, got {split!r}")
        self.root = Path(root) / subdir if subdir else Path(root)
        self.year, self.split = int(year), split
        self.name = f"kitti{self.year}"
        self.layout = KITTI_LAYOUTS[self.year]
        self.max_disp_valid, self.transform = max_disp_valid, transform
        folder = self.root / ("testing" if split == "test" else "training")
        self.folder, self.check_files = folder, check_files
        ids = self._scan(folder, with_gt=split != "test")
        if split in ("train", "val"):
            val = self._val_ids(ids, val_ids, num_val)
            counts = f"train {len(ids) - len(val)}, val {len(val)}"
            ids = sorted(val) if split == "val" else [i for i in ids if i not in val]
        else:
            counts = f"{split} {len(ids)}"
        if not ids:
            raise StereoFileError(
                f"KITTI {self.year} split {split!r} is empty: {folder} holds "
                f"{len(self._all_ids)} pairs ({counts})"
            )
        self.ids = ids
        log.info("KITTI %d %s at %s: %d pairs (%s)", self.year, split, folder, len(ids), counts)

    def _scan(self, folder: Path, with_gt: bool) -> list[str]:
        if not self.root.is_dir():
            raise FileNotFoundError(f"KITTI {self.year} root does not exist: {self.root}")
        left_dir = folder / self.layout["left"]
        if not left_dir.is_dir():
            raise FileNotFoundError(
                f"KITTI {self.year}: missing folder {left_dir} (expected "
                f"{folder}/{{{','.join(self.layout.values())}}}/NNNNNN_10.png)"
            )
        ids = sorted(p.stem for p in left_dir.glob("*_10.png"))
        self._all_ids = ids
        if not ids:
            raise StereoFileError(f"KITTI {self.year}: no *_10.png left images in {left_dir}")
        kinds = ("right", "disp", "noc") if with_gt else ("right",)
        for kind in kinds if self.check_files else ():
            missing = [i for i in ids if not (folder / self.layout[kind] / f"{i}.png").is_file()]
            if missing:
                where = folder / self.layout[kind]
                raise StereoFileError(
                    f"KITTI {self.year}: {len(missing)} of {len(ids)} left images in {left_dir} "
                    f"have no {kind} file in {where}, e.g. {where / (missing[0] + '.png')}"
                )
        return ids

    def _val_ids(self, ids: list[str], val_ids, num_val: int) -> set[str]:
        if val_ids is None:
            if not 0 <= num_val <= len(ids):
                raise ValueError(f"num_val={num_val} but {self.folder} holds {len(ids)} pairs")
            return set(ids[len(ids) - num_val :])
        if isinstance(val_ids, str):
            if val_ids != "gwcnet":
                raise ValueError(f"val_ids must be a list of frames or 'gwcnet', got {val_ids!r}")
            val_ids = GWCNET_VAL_FRAMES[self.year]
        wanted = {_as_id(v) for v in val_ids}
        unknown = sorted(wanted - set(ids))
        if unknown:
            raise StereoFileError(
                f"KITTI {self.year}: val_ids {unknown[:5]} ({len(unknown)} in all) "
                f"are not in {self.folder}"
            )
        return wanted

    def __len__(self) -> int:
        return len(self.ids)

    def _path(self, kind: str, sample_id: str) -> Path:
        return self.folder / self.layout[kind] / f"{sample_id}.png"

    #: Format of each role of :meth:`files` (see :mod:`icg_lightning.data.verify`).
    file_formats = {"left": "image", "right": "image", "disp": "png16", "noc": "png16"}

    def files(self, index: int) -> dict[str, Path]:
        """The files sample ``index`` reads: role -> path (no ground truth for ``"test"``)."""
        kinds = ("left", "right") if self.split == "test" else ("left", "right", "disp", "noc")
        return {kind: self._path(kind, self.ids[index]) for kind in kinds}

    def __getitem__(self, index: int) -> dict:
        sample_id = self.ids[index]
        left = read_image(self._path("left", sample_id))
        right = read_image(self._path("right", sample_id))
        if left.shape != right.shape:
            raise StereoFileError(
                f"KITTI {self.year} {sample_id}: left {left.shape[:2]} and right "
                f"{right.shape[:2]} sizes differ ({self._path('right', sample_id)})"
            )
        height, width = left.shape[:2]
        if self.split == "test":
            disp = np.zeros((height, width), np.float32)
            valid = noc = np.zeros((height, width), bool)
        else:
            disp, valid = read_kitti_disparity(self._path("disp", sample_id))
            _, noc = read_kitti_disparity(self._path("noc", sample_id))
            for kind, array in (("disp", disp), ("noc", noc)):
                if array.shape != (height, width):
                    raise StereoFileError(
                        f"KITTI {self.year} {sample_id}: ground truth {array.shape} does not "
                        f"match the image {(height, width)}: {self._path(kind, sample_id)}"
                    )
            if self.max_disp_valid is not None:
                valid = valid & (disp < self.max_disp_valid)
            noc = noc & valid
        sample = {
            "left": torch.from_numpy(left).permute(2, 0, 1).contiguous(),
            "right": torch.from_numpy(right).permute(2, 0, 1).contiguous(),
            "disp": torch.from_numpy(np.where(valid, disp, 0.0).astype(np.float32))[None],
            "valid": torch.from_numpy(valid)[None],
            "noc_valid": torch.from_numpy(noc)[None],
            "meta": {
                "dataset": self.name,
                "id": sample_id,
                "size": torch.tensor([height, width], dtype=torch.long),
            },
        }
        return self.transform(sample) if self.transform is not None else sample


class KittiMixDataset(ConcatDataset):
    """KITTI 2012 followed by KITTI 2015 (the paper's fine-tuning set), same split for both.

    Args:
        root: folder holding both datasets.
        kitti12_dir, kitti15_dir: their folders, relative to ``root`` (absolute paths work too).
        split, num_val, max_disp_valid, transform, check_files: passed to both
            :class:`KittiDataset`.
        val_ids: ``None``, ``"gwcnet"``, or a dict ``{2012: [...], 2015: [...]}``.

    Its files are those of its two parts (:func:`icg_lightning.data.verify.dataset_files`
    unpacks a ``ConcatDataset``).
    """

    def __init__(
        self,
        root: str | Path,
        split: str = "train",
        kitti12_dir: str = "kitti12",
        kitti15_dir: str = "kitti15",
        val_ids: Mapping | str | None = None,
        num_val: int = 20,
        max_disp_valid: float | None = None,
        transform=None,
        check_files: bool = True,
    ) -> None:
        parts = []
        for year, sub in ((2012, kitti12_dir), (2015, kitti15_dir)):
            ids = val_ids.get(year) if isinstance(val_ids, Mapping) else val_ids
            parts.append(
                KittiDataset(
                    Path(root) / sub, year, split, ids, num_val, max_disp_valid, transform,
                    check_files=check_files,
                )
            )  # fmt: skip
        super().__init__(parts)
