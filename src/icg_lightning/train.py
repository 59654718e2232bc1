"""Train a stereo network (optionally with ICG) and evaluate it.

    python -m icg_lightning.train                              # the embedded default
    python -m icg_lightning.train +experiment=ablation_intra   # a paper experiment
    python -m icg_lightning.train -m icg=none,intra,intra_soft,full   # a sweep

Steps: seed; build data module, LightningModule (network + teacher + ICG heads), callbacks,
loggers and trainer from the config; fit; test the final weights (``test_weights=best``: the
best validated checkpoint) on the data's test split and on each of ``test_benchmarks``; write
``results.json`` / ``results.md`` and a disparity picture per benchmark into the run folder.
Returns the value of ``optimized_metric`` for Hydra sweepers.
"""

from __future__ import annotations

import json
import logging
import os
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import hydra
import lightning.pytorch as pl
import torch
import torch._functorch.config  # compile_network turns off donated buffers
from lightning.pytorch.utilities import rank_zero_only
from omegaconf import DictConfig, OmegaConf
from torch import nn

from icg_lightning.callbacks import LAST_NAME, find_last_checkpoint
from icg_lightning.checkpoints import (
    INIT_ONLY_OPTIONS,
    CheckpointError,
    heads_state_dict,
    instantiate_for_weights,
    load_checkpoint,
    load_network_weights,
)
from icg_lightning.data.verify import dataset_files
from icg_lightning.provenance import keep_earlier_sitting, write_run_info
from icg_lightning.teacher_cache import fill_for_training, teacher_settings
from icg_lightning.utils import (
    benchmark_names,
    entry_point,
    eval_trainer_kwargs,
    instantiate_list,
    run_benchmarks,
    save_prediction_picture,
    task_wrapper,
    tune_cpu,
    write_results,
)

log = logging.getLogger(__name__)


def channels_last_(module: nn.Module) -> nn.Module:
    """Store the weight of every 2-D convolution of ``module`` in channels_last (NHWC) layout.

    In place; returns ``module``. cuDNN and oneDNN give a channels_last output when either the
    input or the weight is channels_last, so the 2-D layers run NHWC from the first convolution
    on without touching the inputs (on the CPU the tests see the unary features come out NHWC);
    later ops accept either layout. That holds for GwcNet; in IGEV-Stereo about a quarter of the
    2-D convolution calls (the GRUs' and motion encoder's, after concatenations and resampling
    that give NCHW tensors) still get NCHW inputs, and each pays a layout conversion (counted on
    the CPU by a review, 74 of 307 calls of `igev_cpu`; not measured on a GPU). 3-D convolutions (5-D
    weights, the cost-volume aggregation) are left as they are: only the 2-D parts change.
    Values are the same up to the reduction order of the convolution kernels.

    Checked on the CPU only (oneDNN's NHWC kernels, ``tests/test_fast_paths.py``): cuDNN's
    channels_last kernels have never run in this project, for lack of a GPU, and neither their
    values nor their speed are known; ``python -m icg_lightning.fast_check device=cuda``
    measures both where a GPU is.
    """
    for layer in module.modules():
        if isinstance(layer, (nn.Conv2d, nn.ConvTranspose2d)):
            layer.to(memory_format=torch.channels_last)
    return module


def compile_network(net: nn.Module, **options: Any) -> nn.Module:
    """``torch.compile`` the network's ``features`` and ``decode`` in place; returns ``net``.

    The LightningModule calls these two methods in training and ``net(...)``, their
    composition, in evaluation, so compiling the methods covers both; compiling the module
    would only cover ``forward``. The parameters stay the module's own: the state dict keeps its
    keys (no ``_orig_mod.`` prefix), so checkpoints and exported weights load into the plain
    network. Compilation happens at the first call of each input shape and mode (train/eval).
    A second call leaves a compiled network as it is.

    Args:
        net: a network of the model contract (``docs/contracts.md``).
        **options: passed to ``torch.compile`` (``mode``, ``backend``, ...).

    Checked on the CPU only (``aot_eager`` and inductor's generated C++,
    ``tests/test_fast_paths.py``): inductor's Triton code for a GPU has never run in this
    project, for lack of a GPU; ``python -m icg_lightning.fast_check device=cuda`` compares it
    with the eager network and times its first and second call.

    AOT autograd's donated buffers are turned off (``torch._functorch.config.donated_buffer``,
    process-wide): a compiled backward that donates its saved buffers refuses
    ``retain_graph=True``, and the module's gradient ratios take ``torch.autograd.grad`` with
    the graph kept before Lightning's backward. With them on, the aot_eager training test
    failed ("compiled with non-empty donated buffers") when run after ``test_fast_check``'s
    compilations, and passed alone. The cost is memory the backward could have reused.
    """
    if getattr(net, "compiled_methods", False):
        return net
    torch._functorch.config.donated_buffer = False
    net.features = torch.compile(net.features, **options)
    net.decode = torch.compile(net.decode, **options)
    net.compiled_methods = True
    return net


def apply_fast_paths(module: pl.LightningModule, fast: Mapping[str, Any] | None) -> None:
    """Apply the ``fast`` config node to a :class:`~icg_lightning.module.StereoLitModule`.

    ``fast.channels_last``: :func:`channels_last_` on the network and the ICG heads;
    ``fast.compile`` or ``model.compile`` (the network's ``compile_requested``):
    :func:`compile_network` on the network (not the heads, whose keypoint counts change every
    batch). Mixed precision is Lightning's own ``trainer.precision``. Both
    off (the default) leaves the module untouched; ``tests/test_fast_paths.py`` compares each
    path with the plain one.
    """
    fast = fast or {}
    if fast.get("channels_last"):
        channels_last_(module.net)
        if module.icg is not None:
            channels_last_(module.icg)
    if fast.get("compile") or getattr(module.net, "compile_requested", False):
        compile_network(module.net)


def build(cfg: DictConfig) -> tuple[pl.LightningDataModule, pl.LightningModule]:
    """The data module and the LightningModule of a run, built so that runs can be paired.

    Two runs with the same ``seed`` that differ only in their losses (``icg=none`` against
    ``icg=full``, say) get the same network initialisation and the same training batches:

    * the network is built first, right after seeding, before the teacher or the ICG heads
      draw any random numbers;
    * the global generator is seeded again once everything is built, so what runs later does
      not depend on how many numbers the heads consumed;
    * the training loader shuffles and seeds its workers from its own generator, seeded by
      ``seed`` (``StereoDataModule(seed=...)``), never from the global one. Without workers
      (``data.num_workers=0``) the augmentations draw from the global generator instead.

    ``tests/test_study.py`` asserts both equalities.
    """
    seed = cfg.get("seed")
    if seed is not None:
        pl.seed_everything(seed, workers=True)
    log.info("model: %s", cfg.model._target_)
    net = hydra.utils.instantiate(cfg.model)
    log.info("data: %s", cfg.data._target_)
    data_kwargs = {"seed": seed} if seed is not None and cfg.data.get("seed") is None else {}
    datamodule: pl.LightningDataModule = hydra.utils.instantiate(cfg.data, **data_kwargs)
    log.info(
        "module: teacher=%s icg=%s",
        cfg.teacher._target_ if cfg.get("teacher") else None,
        cfg.icg._target_ if cfg.get("icg") else None,
    )
    module: pl.LightningModule = hydra.utils.instantiate(cfg.module, net=net)
    module.model_config = OmegaConf.to_container(cfg.model, resolve=True)
    if module.icg is not None and module.teacher is not None:
        # so that `eval` can rebuild the heads and the teacher to draw what the heads learned
        module.icg_config = OmegaConf.to_container(cfg.icg, resolve=True)
        module.teacher_config = teacher_settings(cfg.teacher)
    if cfg.get("init_from"):
        load_network_weights(module.net, load_checkpoint(cfg.init_from))
        log.info("network initialised from %s", cfg.init_from)
    apply_fast_paths(module, cfg.get("fast"))  # draws no random numbers
    if seed is not None:
        pl.seed_everything(seed, workers=True)
    return datamodule, module


#: ``test_weights``: what ``test`` evaluates after training (``conf/train.yaml``).
TEST_WEIGHTS = ("final", "best")


def check_required_options(cfg: DictConfig) -> None:
    """Fail before anything is built when an option of ``required_options`` is null (what an
    experiment needs and only its user has: KITTI's ``init_from``, the IGEV recipe's ImageNet
    ``model.backbone_weights``), when ``test_weights`` is not one of :data:`TEST_WEIGHTS`, or
    when ``ckpt_path`` is given with ``train=false`` (it resumes training: it was ignored, and a
    randomly initialised network was tested), or when ``test_benchmarks`` names an unknown data
    option (it used to fail after training, with no results written).

    A list rather than ``???`` values: OmegaConf keeps an earlier value when a later config
    merges ``???`` onto it, so an experiment cannot make ``conf/train.yaml``'s ``init_from:
    null`` mandatory that way.
    """
    missing = [
        name for name in cfg.get("required_options") or () if OmegaConf.select(cfg, name) is None
    ]
    if missing:
        raise ValueError(
            f"{', '.join(missing)} must be given (KEY=VALUE on the command line): this "
            "experiment needs it, and its config's comment says what it expects "
            "(required_options=[] runs without it on purpose)"
        )
    if cfg.get("test", True):
        benchmark_names(cfg)  # a misspelt benchmark stops the run now, not after training
    if cfg.get("test_weights", "final") not in TEST_WEIGHTS:
        raise ValueError(f"test_weights={cfg.test_weights}: expected one of {TEST_WEIGHTS}")
    if cfg.get("ckpt_path") and not cfg.get("train", True):
        raise ValueError(
            f"ckpt_path={cfg.ckpt_path} resumes training, but train=false: to test a "
            f"checkpoint's weights give init_from={cfg.ckpt_path} train=false, or run "
            f"python -m icg_lightning.eval ckpt_path={cfg.ckpt_path}"
        )


def checkpoint_to_resume(
    cfg: DictConfig, out_dir: Path, environ: Mapping[str, str] = os.environ
) -> str | None:
    """The checkpoint ``fit`` resumes from, or None for a fresh start.

    ``ckpt_path=last``: the newest ``last.ckpt`` under the run folder. ``ckpt_path=PATH``: that
    file, read once here so that a missing or corrupt one ends with one line naming it (the
    ``CheckpointError`` of :func:`~icg_lightning.checkpoints.load_checkpoint`), not with
    Lightning's traceback. ``ckpt_path`` unset in a job that SLURM requeued
    (``SLURM_RESTART_COUNT`` > 0: Hydra's submitit launcher requeues a preempted or timed-out
    job with the same command line and the same run folder) resumes from the folder's
    ``checkpoints/last.ckpt`` when there is one; otherwise the requeued job would start again
    from step 0 and overwrite the first sitting's checkpoints.
    """
    ckpt_path = cfg.get("ckpt_path")
    if ckpt_path == "last":
        return str(find_last_checkpoint(out_dir))
    if ckpt_path:
        load_checkpoint(ckpt_path)
        return str(ckpt_path)
    restarts = environ.get("SLURM_RESTART_COUNT", "")
    if restarts.isdigit() and int(restarts) > 0:
        folder = OmegaConf.select(cfg, "callbacks.last_checkpoint.dirpath")
        last = Path(folder or out_dir / "checkpoints") / LAST_NAME
        if last.is_file():
            log.info("SLURM requeued this job (restart %s): resuming from %s", restarts, last)
            return str(last)
        log.info("SLURM requeued this job (restart %s) before its first last.ckpt", restarts)
    return None


def warn_if_resume_ends_early(cfg: DictConfig, ckpt: dict) -> bool:
    """Warn (and return True) when a run limited by both ``trainer.max_epochs`` and
    ``trainer.max_steps`` resumes from a checkpoint written at an epoch's end.

    Lightning then enters the finished epoch again, counts it a second time and may stop at
    ``max_epochs`` having trained nothing, with exit status 0 (a review's run: ``max_epochs=2
    max_steps=12`` resumed after epoch 1 trained no step). Limited by one of them (the other
    -1, as every experiment is), the resume is exact. Only warned: a requeued job cannot be
    given other options, and its log then says why it ended.
    """
    trainer = cfg.get("trainer") or {}
    epochs, steps = trainer.get("max_epochs"), trainer.get("max_steps", -1)
    if epochs in (None, -1) or steps in (None, -1):
        return False
    batch = ckpt.get("loops", {}).get("fit_loop", {}).get("epoch_loop.batch_progress", {})
    if not batch.get("is_last_batch"):
        return False
    log.warning(
        "resuming from a checkpoint written at an epoch's end with both trainer.max_epochs=%s "
        "and trainer.max_steps=%s: Lightning counts that epoch again and may stop at max_epochs "
        "before max_steps; limit the run by one of them (the other -1)",
        epochs,
        steps,
    )
    return True


def check_resume_fits(cfg: DictConfig, ckpt_path: str | Path, out_dir: Path) -> None:
    """Refuse, before anything is written, a resume whose network or heads differ from the
    checkpoint's: the command line is not read back from the run folder, so resuming a run
    trained with ``model=tiny_example`` by ``hydra.run.dir=<run> ckpt_path=last`` alone built
    the default GwcNet, renamed the run's records as an earlier sitting's, and ended in
    Lightning's traceback. The error names the killed sitting's overrides (its
    ``run_info.json``) to give again.

    Raises:
        CheckpointError: in one line, with what differs and the overrides to repeat.
    """
    ckpt = load_checkpoint(ckpt_path)
    warn_if_resume_ends_early(cfg, ckpt)
    differ = []
    stored = ckpt.get("model_config")
    if stored is not None and cfg.get("model") is not None:
        ignore = {*INIT_ONLY_OPTIONS, "compile"}  # neither changes the weights' layout
        differ += _options_that_differ("model", stored, cfg.model, ignore)
    has_heads = any(str(k).startswith("icg.") for k in ckpt["state_dict"])
    if has_heads != (cfg.get("icg") is not None):
        differ.append("ICG heads " + ("there, none here" if has_heads else "here, none there"))
    elif has_heads and not differ and not _heads_fit(cfg, ckpt):
        options = _options_that_differ("icg", ckpt.get("icg_config") or {}, cfg.icg)
        differ.append("; ".join(["ICG heads of another layout", *options]))
    if not differ:
        return
    hint = ""
    info = Path(out_dir) / "run_info.json"
    if info.is_file():
        record = json.loads(info.read_text())
        # the job's own overrides (a sweep job's argv is the whole sweep's command line)
        given = record.get("overrides")
        given = (record.get("argv") or [])[1:] if given is None else given
        given = [o for o in given if not str(o).startswith("ckpt_path=")]
        hint = f" ({' '.join(given) or 'no overrides'}, from {info})"
    raise CheckpointError(
        f"{ckpt_path} was trained with another network or heads than this run builds: "
        f"{'; '.join(differ)}. Resume with the overrides the run was trained with{hint}, "
        f"plus ckpt_path=last"
    )


def _options_that_differ(
    group: str, stored: Mapping, current: DictConfig, ignore: set[str] = frozenset()
) -> list[str]:
    """``"<group>.<key>: <stored> there, <current> here"`` for each option that differs."""
    here = OmegaConf.to_container(current, resolve=True)
    keys = sorted(k for k in {*stored, *here} - set(ignore) if stored.get(k) != here.get(k))
    return [f"{group}.{k}: {stored.get(k)!r} there, {here.get(k)!r} here" for k in keys]


def _heads_fit(cfg: DictConfig, ckpt: dict[str, Any]) -> bool:
    """Whether the heads ``cfg`` builds have the checkpoint's tensors (names and shapes).

    Built from the config (a cheap network, no teacher): a loss weight set to 0 drops its
    head, the decoder depths change its blocks, and other options (loss weights, tolerances)
    leave the layout as it is, so a resume may change them.
    """
    net = instantiate_for_weights(cfg.model)
    heads = hydra.utils.instantiate(cfg.icg)
    if not isinstance(heads, nn.Module):  # a partial waiting for the network's feature shape
        heads = heads(feature_channels=net.feature_channels, feature_stride=net.feature_stride)
    here = {k: tuple(v.shape) for k, v in heads.state_dict().items()}
    there = {k: tuple(v.shape) for k, v in heads_state_dict(ckpt["state_dict"]).items()}
    return here == there


def weights_to_test(cfg: DictConfig, trainer: pl.Trainer) -> str | None:
    """The checkpoint whose weights ``test`` loads, or None: the weights training ended with.

    ``test_weights=final`` is the default because every data config here validates on its test
    split (SceneFlow has no validation split, and the synthetic set follows it): the best
    validated checkpoint would be chosen on the very set it is then reported on. IGEV-Stereo's
    ``train_stereo.py`` keeps no best checkpoint either: its model is the weights it ends with.
    ``best`` (the lowest ``optimized_metric``) is
    for a data config whose validation set is held out from its test set.
    """
    if cfg.get("test_weights", "final") != "best" or not cfg.get("train", True):
        return None
    best = trainer.checkpoint_callback.best_model_path if trainer.checkpoint_callback else ""
    if not best:
        log.warning(
            "test_weights=best, but no best checkpoint (no validation ran?): "
            "testing the final weights"
        )
    return best or None


def pairs_trained_on(datamodule: pl.LightningDataModule) -> dict[str, int]:
    """How many pairs of each test set the training set holds too (by the left image's file).

    ``data=kitti15`` / ``kitti12`` test on every training pair (``split: all``: the
    cross-domain protocol of a SceneFlow model), so a network trained on them is tested
    partly on its training pairs; ``train`` warns with these counts. Only a
    :class:`~icg_lightning.data.datamodule.StereoDataModule` with train and test sets is
    looked at, and only datasets that name their files are counted.
    """
    factories = getattr(datamodule, "factories", None)
    if not factories or factories.get("train") is None or factories.get("test") is None:
        return {}

    def lefts(dataset) -> set[Path]:
        files = dataset_files(dataset) or []
        return {Path(f["left"]).resolve() for f in files if "left" in f}

    trained = lefts(datamodule._get("train")["train"])
    overlap = {name: len(lefts(ds) & trained) for name, ds in datamodule._get("test").items()}
    return {name: count for name, count in overlap.items() if count}


def batch_total_check(cfg: DictConfig, world_size: int) -> str | None:
    """The warning for a run whose pairs per optimizer step, ``data.batch_size`` (per device)
    x ``world_size``, differ from its experiment's ``recipe_batch_size``; ``None`` when they
    agree or no recipe size is set. ``trainer=ddp`` alone on 4 GPUs gives 4x the recipe's
    batch, with the recipe's learning rate."""
    recipe = cfg.get("recipe_batch_size")
    per_device = OmegaConf.select(cfg, "data.batch_size")
    if recipe is None or per_device is None or int(per_device) * world_size == int(recipe):
        return None
    total = int(per_device) * world_size
    fix = (
        f"give data.batch_size={int(recipe) // world_size}"
        if int(recipe) % world_size == 0
        else f"{recipe} pairs do not split over {world_size} devices"
    )
    return (
        f"this run trains on {total} pairs per step (data.batch_size={per_device} on "
        f"{world_size} devices); its experiment's recipe on {recipe}: {fix}, or "
        f"recipe_batch_size=null to train so on purpose"
    )


@task_wrapper
def train(cfg: DictConfig) -> dict[str, Any]:
    """Fit and test according to ``cfg``; returns the collected metrics."""
    check_required_options(cfg)
    tune_cpu(cfg)
    out_dir = Path(cfg.paths.output_dir)
    resume = checkpoint_to_resume(cfg, out_dir) if cfg.get("train", True) else None
    if resume is not None:
        check_resume_fits(cfg, resume, out_dir)  # before the run's records are moved aside
        if rank_zero_only.rank == 0:  # as write_run_info: the process of global rank 0
            keep_earlier_sitting(out_dir)  # Lightning's CSV logger would overwrite its log
    write_run_info(cfg, out_dir)
    datamodule, module = build(cfg)
    n_net = sum(p.numel() for p in module.net.parameters())
    n_icg = sum(p.numel() for p in module.icg.parameters()) if module.icg is not None else 0
    log.info("parameters: network %d, ICG heads %d (dropped at inference)", n_net, n_icg)

    callbacks = instantiate_list(cfg.get("callbacks"))
    loggers = instantiate_list(cfg.get("logger"))
    trainer: pl.Trainer = hydra.utils.instantiate(
        cfg.trainer, callbacks=callbacks, logger=loggers or False
    )
    if cfg.get("train", True) and (warning := batch_total_check(cfg, trainer.world_size)):
        log.warning(warning)

    metrics: dict[str, Any] = {}
    if cfg.get("train", True) and module.icg is not None and module.icg.needs_teacher:
        # teacher.cache: fill what is missing, then the loader reads the teacher's outputs
        cache = fill_for_training(
            cfg.teacher,
            datamodule,
            trainer.strategy.root_device,
            rank=trainer.global_rank,
            world_size=trainer.world_size,
        )
        if cache is not None:
            datamodule.use_teacher_cache(cache, int(cfg.teacher.max_keypoints))
    if cfg.get("train", True):
        trainer.fit(module, datamodule=datamodule, ckpt_path=resume)
        metrics.update({k: float(v) for k, v in trainer.callback_metrics.items()})
        if module.stream_record and trainer.is_global_zero:
            out_dir.mkdir(parents=True, exist_ok=True)
            (out_dir / "data_stream.json").write_text(json.dumps(module.stream_record))

    if cfg.get("test", True):
        best = weights_to_test(cfg, trainer)
        if best:
            log.info("testing the best checkpoint: %s", best)
            state = torch.load(best, map_location="cpu", weights_only=False)["state_dict"]
            module.load_state_dict(state)
        elif cfg.get("train", True):
            log.info("testing the final weights of training")
        if cfg.get("train", True):
            for name, count in pairs_trained_on(datamodule).items():
                log.warning(
                    "the test set %s holds %d pairs the network trained on: its figures are not "
                    "of held-out pairs (KITTI: data.test_dataset.split=val "
                    "+data.test_dataset.val_ids=gwcnet tests the frames training holds out; "
                    "the fine-tuning experiments use data=kitti_mix)",
                    name,
                    count,
                )
        # the data module just trained on is tested first, not built again
        # every process tests, each on the device it trained on; rank 0 writes
        test_kwargs = eval_trainer_kwargs(cfg, device=trainer.strategy.root_device)
        results, datamodules = run_benchmarks(module, cfg, datamodule, test_kwargs)
        if trainer.is_global_zero:
            write_results(results, out_dir)  # first: a picture that fails loses no figure
            if not cfg.trainer.get("fast_dev_run"):
                for name, bench_dm in datamodules.items():
                    picture = out_dir / "predictions" / f"{name}.png"
                    save_prediction_picture(module, bench_dm, picture)
        for name, r in results.items():
            log.info(
                "%s: EPE %.3f px, bad-2 %.2f %%",
                name,
                r.get("test/epe", float("nan")),
                r.get("test/bad2", float("nan")),
            )
        metrics["test"] = results
    return metrics


@hydra.main(version_base="1.3", config_path="../../conf", config_name="train")
@entry_point
def main(cfg: DictConfig) -> float | None:
    metrics = train(cfg)
    value = metrics.get(cfg.get("optimized_metric") or "")
    return float(value) if value is not None else None


if __name__ == "__main__":
    main()
