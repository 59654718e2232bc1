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

Bad files (see :mod:`icg_lightning.data.verify`):

* ``verify`` (``data.verify=true|false|auto``): at :meth:`~StereoDataModule.setup`, every file of
  each dataset built is opened once and its header checked (PNG signature/IHDR/IEND, PFM header
  against the file's length, KITTI disparities 16-bit gray, one size per sample), and ALL bad
  files are reported in one :class:`~icg_lightning.data.verify.VerificationError` (a
  ``StereoFileError``) that lists each with what is wrong. ``auto`` (the default) verifies a
  dataset with fewer than :data:`~icg_lightning.data.verify.AUTO_VERIFY_MAX_FILES` (10,000)
  files: KITTI, Middlebury, the synthetic set, not SceneFlow (141,816 files). Whatever
  ``verify`` says, a missing file stops set-up (a ``stat`` per file, as the datasets always
  did), every missing file listed at once.
* ``on_error`` (``data.on_error=raise|skip``): what a ``StereoFileError`` raised when a training
  sample is drawn does (a file damaged inside, a value a header cannot show, a file that went
  bad after set-up). ``raise`` (default) stops training as before; ``skip`` replaces the sample
  by the next index that reads, logs a warning naming the file, and counts it:
  :meth:`~StereoDataModule.skipped` returns the count and the files, and the module logs them at
  the end of every training epoch that skipped one and at teardown. Validation and test loaders
  never skip: a metric over a silently changed set would not be the benchmark's, so a bad
  evaluation file raises with either setting.
"""

from __future__ import annotations

import dataclasses
import inspect
import logging
import multiprocessing
import random
from collections.abc import Callable, Iterator, Mapping
from pathlib import Path
from typing import Any

import lightning.pytorch as pl
import numpy as np
import torch
from torch.utils.data import DataLoader, Dataset, DistributedSampler
from torchdata.stateful_dataloader import StatefulDataLoader

from icg_lightning.data.io import StereoFileError
from icg_lightning.data.verify import FileProblem, VerificationError, verify_dataset

__all__ = ["RandomStateDataset", "SkipBadSamples", "SkipCounter", "StereoDataModule"]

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


def _seed_process(seed: int) -> None:
    """Seed this process's torch, NumPy and ``random`` generators."""
    torch.manual_seed(seed)
    np.random.seed(seed % 2**32)
    random.seed(seed)


def rank_loader_state(state: Mapping[str, Any], rank: int, world: int, marked: bool = True) -> Any:
    """Rank ``rank``'s training loader state in a :meth:`StereoDataModule.state_dict`.

    ``marked``: as the data module loads it (a state saved at an epoch's last batch marked
    finished); ``False``: raw, as Lightning's own copy is. A single process resuming a DDP
    checkpoint takes rank 0's state. Several ranks resuming a checkpoint of one process, or of
    another number of ranks, start their loaders afresh, with a warning: a single process's
    state holds a random sampler's position, which the ranks' distributed samplers cannot take.
    """
    per_rank = state.get("train_loader_per_rank")
    if world == 1 and not per_rank:
        return state.get("train_loader")
    if per_rank and (world == 1 or len(per_rank) == world):
        raw = per_rank[rank]
        finished = marked and state.get("iterator_finished")
        return {**raw, "_iterator_finished": True} if finished else raw
    if rank == 0 and (per_rank or state.get("train_loader") is not None):
        log.warning(
            "the checkpoint holds the training loader state of %s, not of %d ranks: every rank "
            "starts its loader afresh (the batches are not the ones an uninterrupted run draws)",
            f"{len(per_rank)} ranks" if per_rank else "one process",
            world,
        )
    return None


def use_rank_loader_state(checkpoint: dict[str, Any], rank: int, world: int) -> None:
    """Give Lightning's copy of the training loader state in ``checkpoint`` (the one it loads
    into a run restored inside an epoch, ``loops.fit_loop.state_dict.combined_loader``) this
    rank's raw state from the data module's (:meth:`StereoDataModule.state_dict`), in place."""
    module_state = checkpoint.get(StereoDataModule.__qualname__)
    fit_loop = checkpoint.get("loops", {}).get("fit_loop", {}).get("state_dict", {})
    if world == 1 or not module_state or "combined_loader" not in fit_loop:
        return
    state = rank_loader_state(module_state, rank, world, marked=False)
    fit_loop["combined_loader"] = [state] if state is not None else []


class SkipCounter:
    """Skipped training samples, counted across the loader's worker processes.

    The workers are separate processes, so the count and the names live in shared memory
    (``multiprocessing.Array``), handed to the workers with the dataset like any of its
    attributes; the main process reads them with :meth:`count` and :meth:`files`.

    Args:
        capacity: bytes for the file names (UTF-8, one per line); names beyond it are counted
            but not kept (:meth:`files` then ends with a note).
    """

    def __init__(self, capacity: int = 64 * 1024) -> None:
        self._names = multiprocessing.Array("c", capacity)  # its lock also guards the counters
        self._used = multiprocessing.RawValue("q", 0)
        self._count = multiprocessing.RawValue("q", 0)
        self._dropped = multiprocessing.RawValue("q", 0)

    def add(self, name: str) -> None:
        """Count one skip of the sample that read ``name``; keep the name once."""
        line = name.replace("\n", " ").encode("utf-8", "replace") + b"\n"
        with self._names.get_lock():
            self._count.value += 1
            used = self._used.value
            if (b"\n" + line) in b"\n" + self._names.raw[:used]:
                return
            if used + len(line) > len(self._names):
                self._dropped.value += 1
                return
            self._names[used : used + len(line)] = line
            self._used.value = used + len(line)

    def count(self) -> int:
        """How many draws were skipped (a bad file drawn in two epochs counts twice)."""
        with self._names.get_lock():
            return int(self._count.value)

    def files(self) -> list[str]:
        """The distinct bad files, in the order they were first skipped."""
        with self._names.get_lock():
            raw, dropped = self._names.raw[: self._used.value], int(self._dropped.value)
        names = raw.decode("utf-8", "replace").splitlines()
        return names + ([f"... and {dropped} more, not kept"] if dropped else [])


class SkipBadSamples(Dataset):
    """Training samples whose files fail to read are replaced by the next index that reads.

    ``data.on_error=skip``. Only the project's :class:`~icg_lightning.data.io.StereoFileError`
    (what every reader raises for a missing, undecodable or implausible file) is caught; any
    other error still stops training. The replacement is deterministic (index + 1, + 2, ...,
    wrapping around), so two runs over the same files draw the same samples.

    Args:
        dataset: the training dataset.
        counter: where skips are counted.
        max_tries: give up (and raise) after this many consecutive bad samples: a data set in
            which almost nothing reads is a broken set, not a few bad files.
    """

    def __init__(self, dataset: Dataset, counter: SkipCounter, max_tries: int = 100) -> None:
        self.dataset, self.counter, self.max_tries = dataset, counter, int(max_tries)

    def __len__(self) -> int:
        return len(self.dataset)

    def __getitem__(self, index: int) -> Any:
        size = len(self.dataset)
        tries = min(self.max_tries, size)
        for attempt in range(tries):
            current = (index + attempt) % size
            try:
                return self.dataset[current]
            except StereoFileError as err:
                name = str(err.path) if err.path is not None else str(err)
                self.counter.add(name)
                log.warning(
                    "on_error=skip: training sample %d skipped, sample %d drawn instead: %s",
                    current, (current + 1) % size, err,
                )  # fmt: skip
                last = err
        raise StereoFileError(
            f"on_error=skip: {tries} consecutive training samples from index {index} failed to "
            f"read, the last with: {last}",
            last.path,
        ) from last


class _ReportAtEnd:
    """An iterator that calls ``report()`` once it has yielded its epoch's last batch.

    Lightning stops an epoch after ``len(loader)`` batches without asking for one more, so
    waiting for ``StopIteration`` would never report; when the last batch has arrived, every
    sample of the epoch has been read (workers deliver batches in order).
    """

    def __init__(self, iterator: Iterator, report: Callable[[], None]) -> None:
        self.iterator, self.report, self.reported = iterator, report, False

    def __iter__(self) -> _ReportAtEnd:
        return self

    def __next__(self) -> Any:
        try:
            batch = next(self.iterator)
        except StopIteration:
            self._report()
            raise
        # _num_yielded counts from the epoch's start, also in a resumed epoch.
        if getattr(self.iterator, "_num_yielded", 0) >= len(self.iterator):
            self._report()
        return batch

    def _report(self) -> None:
        if not self.reported:
            self.reported = True
            self.report()

    def __len__(self) -> int:
        return len(self.iterator)

    def __getattr__(self, name: str) -> Any:  # anything else is the loader's own iterator's
        return getattr(self.iterator, name)


class _SkipReportingLoader(StatefulDataLoader):
    """The training loader with ``on_error=skip``: reports the skips after every epoch.

    Only ``__iter__`` differs, and the iterator it wraps is the one StatefulDataLoader keeps,
    so the loader's ``state_dict`` (the resume position) is unchanged. ``report`` is set after
    construction; a copy that Lightning re-creates from the constructor arguments (a distributed
    sampler) has none and reports at teardown only.
    """

    report: Callable[[], None] | None = None

    def __iter__(self):
        iterator = super().__iter__()
        return iterator if self.report is None else _ReportAtEnd(iterator, self.report)


def _accepts(factory: Callable[..., object], name: str) -> bool:
    """Whether ``factory`` (a class or a partial) takes the keyword argument ``name``."""
    try:
        return name in inspect.signature(factory).parameters
    except (TypeError, ValueError):  # no signature to read (a builtin)
        return False


class StereoDataModule(pl.LightningDataModule):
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
            generator, as a plain DataLoader does. With a seed and worker processes
            (``num_workers > 0``, as every data config has), the training data stream
            depends on nothing else: two runs whose models consume different amounts of
            randomness (with and without ICG heads) still see the same batches in the same
            order with the same crops, which is what makes a paired study paired. With
            ``num_workers=0`` (the ``debug`` configs, the bench) the order still comes from
            this generator, but the augmentations draw from the main process's global
            generator, which the model shares.
            ``python -m icg_lightning.train`` passes the run's ``seed``.
        verify: check every file's header at :meth:`setup` and report all bad files in one
            error: ``True``, ``False``, or ``"auto"`` = datasets with fewer than
            :data:`~icg_lightning.data.verify.AUTO_VERIFY_MAX_FILES` (10,000) files. Missing
            files are reported at set-up in every case (module docstring).
        on_error: ``"raise"`` or ``"skip"``: what a bad file found when a TRAINING sample is
            drawn does (:class:`SkipBadSamples`); evaluation loaders always raise.
        progress: show the verification's tqdm bar; None = only when stderr is a terminal.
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
        verify: bool | str = "auto",
        on_error: str = "raise",
        progress: bool | None = None,
    ) -> None:
        super().__init__()
        if isinstance(verify, str) and verify.lower() in ("true", "false"):
            verify = verify.lower() == "true"  # e.g. an environment variable's value
        if verify not in (True, False, "auto"):
            raise ValueError(f"data.verify must be true, false or auto, got {verify!r}")
        if on_error not in ("raise", "skip"):
            raise ValueError(f"data.on_error must be raise or skip, got {on_error!r}")
        self.verify, self.on_error, self.progress = verify, on_error, progress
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
        # Files whose headers were found good, with their sizes: val and test often share them.
        self._verified: dict[Path, tuple[int, int] | None] = {}
        self._deferred: dict[tuple[str, str], bool] = {}  # (split, name) -> built check_files=False
        self._skips: SkipCounter | None = None
        self._skips_reported = 0
        self._teacher_cache: tuple[Any, int] | None = None
        self._train_loader_state: dict[str, Any] | None = None
        self._train_loader_epoch = 0  # under DDP: the sampler's epoch of the next loader

    # ----------------------------------------------------------------- resuming
    # Lightning gives the training loader its saved state back only in a run resumed inside an
    # epoch. A run resumed from a checkpoint written at an epoch's end (LastCheckpoint writes
    # one there, after the epoch's validation) gets a fresh loader: its generator, seeded
    # again, repeats the first epoch's order, and its new workers draw other crops. The data
    # module's own state, which Lightning saves with every checkpoint and gives back on every
    # resume, therefore holds the loader's state too, and the next training loader starts from
    # it.
    #
    # Under DDP every rank has a loader of its own (its shard, its workers' random states), but
    # Lightning saves rank 0's objects only: every rank resumed from rank 0's loader state, so
    # rank 1 drew rank 0's crops and batches from the wrong place. The state saved here is
    # therefore gathered from every rank (``train_loader_per_rank``), and each rank takes its
    # own back, here and in the copy Lightning restores inside an epoch
    # (:func:`use_rank_loader_state`, from ``StereoLitModule.on_load_checkpoint``). The
    # training loader under DDP also brings its own ``DistributedSampler`` (``seed``), so that
    # an epoch's order is a function of (seed, epoch); Lightning would otherwise wrap the
    # loader's random sampler, whose generator a rebuilt loader does not continue.
    def _rank(self) -> tuple[int, int]:
        """``(global rank, world size)`` of the trainer, ``(0, 1)`` without one."""
        trainer = getattr(self, "trainer", None)
        if trainer is None:
            return 0, 1
        return int(trainer.global_rank), int(trainer.world_size)

    def state_dict(self) -> dict[str, Any]:
        """The training loader's state (``StatefulDataLoader``), or nothing outside training.

        ``train_loader`` is rank 0's (this process's without DDP); under DDP
        ``train_loader_per_rank`` lists every rank's, gathered here (Lightning saves a
        checkpoint's states on every rank at once, then writes rank 0's).
        """
        trainer = getattr(self, "trainer", None)
        fitting = trainer is not None and trainer.state.fn == "fit"  # the best one: validating
        loader = trainer.train_dataloader if fitting else None
        if loader is None or not hasattr(loader, "state_dict"):
            return {}
        raw = loader.state_dict()
        finished = bool(trainer.fit_loop.epoch_loop.batch_progress.is_last_batch)
        # every batch of the epoch was drawn: the next iterator starts the next epoch (a loader
        # given this state unmarked would first finish the finished epoch, empty). Only this
        # copy is marked: Lightning's own copy, which it loads into a run restored inside an
        # epoch (a best checkpoint, saved at a validation's end), is the raw state.
        state = {**raw, "_iterator_finished": True} if finished else raw
        rank, world = self._rank()
        if world == 1 or not torch.distributed.is_initialized():
            return {"train_loader": state}
        states: list[Any] = [None] * world
        torch.distributed.all_gather_object(states, raw)
        # the epoch whose order the loader draws, or after an epoch's last batch the next one
        epoch = int(trainer.fit_loop.epoch_progress.current.processed)
        return {
            "train_loader": state if rank == 0 else None,
            "train_loader_per_rank": states,
            "iterator_finished": finished,
            "epoch": epoch,
        }

    def load_state_dict(self, state_dict: dict[str, Any]) -> None:
        """Keep this rank's saved training loader state for the next :meth:`train_dataloader`."""
        rank, world = self._rank()
        self._train_loader_state = rank_loader_state(state_dict, rank, world)
        self._train_loader_epoch = int(state_dict.get("epoch", 0))

    def use_teacher_cache(self, cache: Any, max_keypoints: int) -> None:
        """Give every training sample the cached teacher output (``sample["teacher"]``).

        Args:
            cache: a filled :class:`~icg_lightning.teacher_cache.TeacherCache`.
            max_keypoints: the training ``K`` (the teacher's ``max_keypoints``).
        """
        self._teacher_cache = (cache, int(max_keypoints))

    def prepare_data(self) -> None:
        if self.prepare is not None:
            self.prepare(root=self.root)

    def setup(self, stage: str | None = None) -> None:
        """Build the datasets the stage needs (all configured ones for ``stage=None``).

        Then check their files (``verify``, module docstring): every bad file of every dataset
        built here is reported at once.

        Raises:
            ValueError: a dataset is empty.
            VerificationError: bad or missing files (a ``StereoFileError`` listing each one);
                the datasets of this call are dropped, so a later call checks them again.
        """
        wanted = {
            "fit": ("train", "val"),
            "validate": ("val",),
            "test": ("test",),
            "predict": ("test",),
        }.get(stage, ("train", "val", "test"))
        built: list[str] = []
        try:
            for split in wanted:
                factory = self.factories[split]
                if factory is None or split in self.datasets:
                    continue
                self.datasets[split] = self._build(split, factory)
                built.append(split)
            self._check_files(built)
        except BaseException:
            # Dropped, so that the next call builds and checks them again.
            for split in built:
                self.datasets.pop(split, None)
            raise

    def _build(self, split: str, factory) -> dict[str, Dataset]:
        """The datasets of one split, name -> dataset."""
        named = factory if isinstance(factory, Mapping) else {split: factory}
        datasets = {}
        for name, make in named.items():
            # A dataset that can leaves its "every pair is complete" check to _check_files,
            # which lists every missing file at once instead of stopping at the first.
            kwargs = {"check_files": False} if _accepts(make, "check_files") else {}
            datasets[name] = dataset = make(root=self.root, **kwargs)
            self._deferred[split, name] = bool(kwargs)
            if len(dataset) == 0:
                raise ValueError(f"{split} dataset {name!r} under {self.root} is empty")
            log.info("%s split: %s has %d samples", split, name, len(dataset))
        return datasets

    def _check_files(self, splits: list[str]) -> None:
        """Verify the datasets of ``splits``; raise once for all their bad files.

        A bad file that several splits list (val and test often read the same pairs) is
        listed once, with every split that reads it; the headline counts distinct files.
        """
        problems: dict[tuple[Path, str], FileProblem] = {}
        checked: set[Path] = set()
        for split in splits:
            for name, dataset in self.datasets[split].items():
                report = verify_dataset(
                    dataset,
                    where=f"{split}/{name}",
                    verify=self.verify,
                    require_existing=self._deferred[split, name],
                    known=self._verified,
                    progress=self.progress,
                )
                for problem in report.problems:
                    key = (problem.path, problem.problem)
                    if key in problems:
                        first = problems[key]
                        problems[key] = dataclasses.replace(
                            first, where=f"{first.where}, {problem.where}"
                        )
                    else:
                        problems[key] = problem
                self._verified.update(report.good)
                checked |= report.paths
        if problems:
            for problem in problems.values():  # the error lists the first MAX_LISTED, the log all
                log.error("bad data file [%s] %s", problem.where, problem)
            raise VerificationError(list(problems.values()), len(checked))

    def _get(self, split: str) -> dict[str, Dataset]:
        if self.factories[split] is None:
            # a user's choice, not a bug: a ValueError, which the entry points print in one line
            if split != "test" and self.factories["train"] is None and self.factories["test"]:
                raise ValueError(
                    f"no {split} dataset configured: this data option is for testing only (as "
                    f"data=motorcycle): give it in test_benchmarks=[...] or to eval, train on "
                    f"another, or set data.{split}_dataset"
                )
            raise ValueError(
                f"no {split} dataset configured: set data.{split}_dataset in the data config "
                f"(root={self.root})"
            )
        if split not in self.datasets:
            self.setup({"train": "fit", "val": "validate", "test": "test"}[split])
        return self.datasets[split]

    def _loader(self, dataset: Dataset, batch_size: int, train: bool) -> DataLoader:
        if not train:
            loader_class = DataLoader  # never skips: a metric over a changed set would lie
        else:
            # A resumed run continues the stream where it stopped: StatefulDataLoader saves the
            # sampler's position in the checkpoint (Lightning stores any loader's state_dict),
            # and RandomStateDataset its workers' random state (the crops).
            loader_class = StatefulDataLoader
            if self._teacher_cache is not None:  # innermost: the index names the pair
                from icg_lightning.teacher_cache import CachedTeacherDataset

                dataset = CachedTeacherDataset(dataset, *self._teacher_cache)
            if self.on_error == "skip":
                loader_class = _SkipReportingLoader
                dataset = SkipBadSamples(dataset, self._skip_counter())
            dataset = RandomStateDataset(dataset)
        generator = None
        if train and self.seed is not None:
            generator = torch.Generator().manual_seed(self.seed)
        rank, world = self._rank()
        sampler = None
        if train and world > 1:
            sampler = DistributedSampler(
                dataset, num_replicas=world, rank=rank, shuffle=True, seed=self.seed or 0
            )
            # Lightning sets the epoch when an epoch starts, but a resumed run makes its first
            # iterator before that, and before its loop's progress is back (the order would be
            # epoch 0's): the saved state names the epoch it continues.
            sampler.set_epoch(self._train_loader_epoch)
            self._train_loader_epoch = 0
            if self.num_workers == 0:
                # The augmentations then draw from this process's generators, which
                # `seed_everything` set alike on every rank: every rank drew the same crops.
                _seed_process((self.seed if self.seed is not None else 0) + rank)
        loader = loader_class(
            dataset,
            batch_size=batch_size,
            shuffle=train and sampler is None,
            sampler=sampler,
            drop_last=train,  # GwcNet drops the last partial training batch
            num_workers=self.num_workers,
            pin_memory=self.pin_memory,
            persistent_workers=self.persistent_workers and self.num_workers > 0,
            generator=generator,
        )
        if isinstance(loader, _SkipReportingLoader):
            loader.report = self.log_skipped
        if train and self._train_loader_state is not None:
            # the same state Lightning loads into a run resumed inside an epoch: loading it
            # twice is loading it once (it takes effect when the loader's iterator is made)
            loader.load_state_dict(self._train_loader_state)
            self._train_loader_state = None
        return loader

    def _skip_counter(self) -> SkipCounter:
        if self._skips is None:  # made on demand: shared memory only where skip is used
            self._skips = SkipCounter()
        return self._skips

    def skipped(self) -> dict[str, Any]:
        """The training samples skipped so far (``on_error=skip``), in all epochs.

        Returns:
            ``{"count": int, "files": list[str]}``: how many draws were replaced, and the
            distinct bad files (the error's message where it named no file), first seen first.
        """
        if self._skips is None:
            return {"count": 0, "files": []}
        return {"count": self._skips.count(), "files": self._skips.files()}

    def log_skipped(self) -> dict[str, Any]:
        """Log :meth:`skipped` as a warning if anything was skipped since the last call.

        Called at the end of every training epoch and at teardown. Returns :meth:`skipped`.
        """
        skipped = self.skipped()
        new = skipped["count"] - self._skips_reported
        if new > 0:
            self._skips_reported = skipped["count"]
            log.warning(
                "on_error=skip: training samples skipped: %d since the last report, %d in all; "
                "bad files (%d): %s",
                new, skipped["count"], len(skipped["files"]), ", ".join(skipped["files"]),
            )  # fmt: skip
        return skipped

    def teardown(self, stage: str) -> None:
        self.log_skipped()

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
