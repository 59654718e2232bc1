"""StereoDataModule: datasets from partial constructors, loaders with the contract's batches.

Hydra builds the module from ``conf/data/<name>.yaml``; the ``*_dataset`` entries are
``_partial_: true`` dataset constructors that the module calls with ``root=``, so one ``root``
key (``data.root=PATH``) moves a whole data set. ``prepare`` (optional, also partial) runs in
:meth:`prepare_data`, once per node, before any dataset is built: the synthetic set is generated
there.

Batches are ``torch.utils.data.default_collate`` of contract samples: ``left``/``right``
``[B,3,H,W]`` float32, ``disp`` ``[B,1,H,W]``, ``valid`` ``[B,1,H,W]`` bool, optional planes
likewise, ``meta`` a dict of lists (``dataset``, ``id``) and stacked tensors (``size`` ``[B,2]``).

``val_dataset`` / ``test_dataset`` may also be a mapping ``name -> partial``: the loader method
then returns one loader per entry, in that order (``val_names`` / ``test_names`` hold the names,
Lightning passes the index as ``dataloader_idx``).
"""

from __future__ import annotations

import logging
import random
from collections.abc import Callable, Mapping
from pathlib import Path
from typing import Any

import lightning as L
import numpy as np
import torch
from torch.utils.data import DataLoader, Dataset
from torchdata.stateful_dataloader import StatefulDataLoader

__all__ = ["RandomStateDataset", "StereoDataModule"]

log = logging.getLogger(__name__)

DatasetFactory = Callable[..., Dataset]


class RandomStateDataset(Dataset):
    """A dataset whose ``state_dict`` is the random state of the process that reads it.

    Augmentations draw from the global generators of the loader's worker processes (torch,
    NumPy, ``random``). ``StatefulDataLoader`` asks each worker's dataset for its state with
    every batch and gives it back on resume, so wrapping the training set in this class makes a
    resumed run draw the same crops as the run it continues. Indexing is passed through.
    """

    def __init__(self, dataset: Dataset) -> None:
        self.dataset = dataset

    def __len__(self) -> int:
        return len(self.dataset)

    def __getitem__(self, index: int) -> Any:
        return self.dataset[index]

    def state_dict(self) -> dict[str, Any]:
        # Plain lists and tensors only: checkpoints are read with torch.load(weights_only=True).
        kind, keys, pos, has_gauss, gauss = np.random.get_state()
        version, internal, gauss_next = random.getstate()
        return {
            "torch": torch.get_rng_state(),
            "numpy": [kind, keys.tolist(), int(pos), int(has_gauss), float(gauss)],
            "python": [version, list(internal), gauss_next],
        }

    def load_state_dict(self, state: dict[str, Any]) -> None:
        torch.set_rng_state(state["torch"])
        kind, keys, pos, has_gauss, gauss = state["numpy"]
        np.random.set_state((kind, np.asarray(keys, dtype=np.uint32), pos, has_gauss, gauss))
        version, internal, gauss_next = state["python"]
        random.setstate((version, tuple(internal), gauss_next))


class StereoDataModule(L.LightningDataModule):
    """Train / val / test loaders over stereo datasets that follow the sample contract.

    Args:
        root: data folder passed as ``root=`` to ``prepare`` and every dataset (may be None for
            sets that need none, e.g. the Motorcycle pair).
        train_dataset, val_dataset, test_dataset: partial dataset constructors (or, for val/test,
            a mapping name -> partial); None = that split is not configured.
        prepare: partial called as ``prepare(root=root)`` in :meth:`prepare_data`.
        batch_size: training batch size (per device).
        eval_batch_size: validation / test batch size.
        num_workers: loader worker processes.
        pin_memory: pin host memory (useful on GPU).
        persistent_workers: keep workers between epochs; default: when ``num_workers > 0``.
        seed: seeds the training loader's own generator, which draws the shuffling order and
            the workers' base seed (hence the random crops). ``None``: torch's global
            generator, as a plain DataLoader does. With a seed, the training data stream
            depends on nothing else: two runs whose models consume different amounts of
            randomness (with and without ICG heads) still see the same batches in the same
            order with the same crops, which is what makes a paired study paired.
            ``python -m icg_lightning.train`` passes the run's ``seed``.
    """

    def __init__(
        self,
        root: str | Path | None,
        train_dataset: DatasetFactory | None = None,
        val_dataset: DatasetFactory | Mapping[str, DatasetFactory] | None = None,
        test_dataset: DatasetFactory | Mapping[str, DatasetFactory] | None = None,
        prepare: Callable[..., object] | None = None,
        batch_size: int = 2,
        eval_batch_size: int = 1,
        num_workers: int = 2,
        pin_memory: bool = False,
        persistent_workers: bool | None = None,
        seed: int | None = None,
    ) -> None:
        super().__init__()
        self.root = None if root is None else str(root)
        self.factories = {"train": train_dataset, "val": val_dataset, "test": test_dataset}
        self.prepare = prepare
        self.batch_size, self.eval_batch_size = int(batch_size), int(eval_batch_size)
        self.num_workers, self.pin_memory = int(num_workers), bool(pin_memory)
        self.persistent_workers = (
            self.num_workers > 0 if persistent_workers is None else bool(persistent_workers)
        )
        self.seed = None if seed is None else int(seed)
        self.datasets: dict[str, dict[str, Dataset]] = {}

    def prepare_data(self) -> None:
        if self.prepare is not None:
            self.prepare(root=self.root)

    def setup(self, stage: str | None = None) -> None:
        """Build the datasets the stage needs (all configured ones for ``stage=None``)."""
        wanted = {
            "fit": ("train", "val"),
            "validate": ("val",),
            "test": ("test",),
            "predict": ("test",),
        }.get(stage, ("train", "val", "test"))
        for split in wanted:
            factory = self.factories[split]
            if factory is None or split in self.datasets:
                continue
            named = factory if isinstance(factory, Mapping) else {split: factory}
            self.datasets[split] = {name: make(root=self.root) for name, make in named.items()}
            for name, dataset in self.datasets[split].items():
                if len(dataset) == 0:
                    raise ValueError(f"{split} dataset {name!r} under {self.root} is empty")
                log.info("%s split: %s has %d samples", split, name, len(dataset))

    def _get(self, split: str) -> dict[str, Dataset]:
        if self.factories[split] is None:
            raise RuntimeError(
                f"no {split} dataset configured: set data.{split}_dataset in the data config "
                f"(root={self.root})"
            )
        if split not in self.datasets:
            self.setup({"train": "fit", "val": "validate", "test": "test"}[split])
        return self.datasets[split]

    def _loader(self, dataset: Dataset, batch_size: int, train: bool) -> DataLoader:
        if not train:
            loader_class = DataLoader
        else:
            # A resumed run continues the stream where it stopped: StatefulDataLoader saves the
            # sampler's position in the checkpoint (Lightning stores any loader's state_dict),
            # and RandomStateDataset its workers' random state (the crops).
            loader_class, dataset = StatefulDataLoader, RandomStateDataset(dataset)
        generator = None
        if train and self.seed is not None:
            generator = torch.Generator().manual_seed(self.seed)
        return loader_class(
            dataset,
            batch_size=batch_size,
            shuffle=train,
            drop_last=train,  # GwcNet drops the last partial training batch
            num_workers=self.num_workers,
            pin_memory=self.pin_memory,
            persistent_workers=self.persistent_workers and self.num_workers > 0,
            generator=generator,
        )

    def _eval_loaders(self, split: str):
        loaders = [self._loader(d, self.eval_batch_size, False) for d in self._get(split).values()]
        return loaders if isinstance(self.factories[split], Mapping) else loaders[0]

    def train_dataloader(self) -> DataLoader:
        return self._loader(self._get("train")["train"], self.batch_size, True)

    def val_dataloader(self):
        return self._eval_loaders("val")

    def test_dataloader(self):
        return self._eval_loaders("test")

    @property
    def val_names(self) -> list[str]:
        return list(self._get("val"))

    @property
    def test_names(self) -> list[str]:
        return list(self._get("test"))
