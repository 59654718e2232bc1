"""Every config option composes and instantiates; the names other code relies on exist."""

from __future__ import annotations

import logging

import hydra
import pytest
import torch
from omegaconf import OmegaConf

from helpers import CONF_DIR, compose_config
from icg_lightning.module import StereoLitModule
from icg_lightning.train import check_required_options
from icg_lightning.utils import benchmark_config, benchmark_names


def options(group: str) -> list[str]:
    return sorted(p.stem for p in (CONF_DIR / group).glob("*.yaml"))


def test_train_yaml_leaves_experiment_out_of_defaults():
    defaults = OmegaConf.load(CONF_DIR / "train.yaml").defaults
    assert not any("experiment" in (d if isinstance(d, str) else next(iter(d))) for d in defaults)


@pytest.mark.parametrize("name", options("model"))
def test_model_options_build_networks(tmp_path, name):
    cfg = compose_config("train", [f"model={name}", "teacher=none", "icg=none"], tmp_path)
    net = hydra.utils.instantiate(cfg.model)
    assert isinstance(net, torch.nn.Module)
    assert net.feature_stride == 4 and net.feature_channels > 0 and net.max_disp > 0
    for method in ("features", "decode", "disparity_loss"):
        assert callable(getattr(net, method))


def test_paper_variants_are_at_maxdisp_192(tmp_path):
    for name in ("gwcnet_g", "gwcnet_gc", "igev_stereo"):
        cfg = compose_config("train", [f"model={name}"], tmp_path)
        assert cfg.model.max_disp == 192


@pytest.mark.parametrize("name", [o for o in options("data")])
def test_data_options_build_datamodules(tmp_path, name):
    cfg = compose_config("train", [f"data={name}", "data.root=/nonexistent/root"], tmp_path)
    datamodule = hydra.utils.instantiate(cfg.data)
    assert datamodule.batch_size == cfg.data.batch_size
    assert datamodule.factories["test"] is not None  # every option can be evaluated
    if cfg.data.root is not None:
        assert str(datamodule.root) == "/nonexistent/root"


def test_missing_dataset_root_fails_at_setup_with_the_path(tmp_path):
    cfg = compose_config("train", ["data=kitti15", f"data.root={tmp_path / 'nowhere'}"], tmp_path)
    datamodule = hydra.utils.instantiate(cfg.data)
    with pytest.raises(Exception, match="nowhere"):
        datamodule.setup("test")


@pytest.mark.parametrize("name", options("icg"))
def test_icg_options(tmp_path, name):
    cfg = compose_config("train", [f"icg={name}"], tmp_path)
    expected = {
        "none": None,
        "intra": {"intra"},
        "intra_soft": {"intra", "cross_soft"},
        "full": {"intra", "cross_soft", "cross_hard"},
        "balanced": {"intra", "cross_soft", "cross_hard"},
    }[name]
    if expected is None:
        assert cfg.icg is None
        return
    icg = hydra.utils.instantiate(cfg.icg)(feature_channels=32, feature_stride=4)
    assert set(icg.weights) == expected and icg.needs_teacher
    assert icg.intra_target == "interest" and icg.focal_normalize == "pixels"
    if name == "balanced":  # conf/icg/balanced.yaml: fixed once from the gradient diagnostics
        assert icg.weights == {"intra": 660.0, "cross_soft": 0.5, "cross_hard": 0.5}
    if name == "full":
        assert icg.weights == {"intra": 100.0, "cross_soft": 0.5, "cross_hard": 0.5}


def test_icg_weight_zero_removes_the_term(tmp_path):
    cfg = compose_config("train", ["icg=full", "icg.lambda_cross_hard=0"], tmp_path)
    icg = hydra.utils.instantiate(cfg.icg)(feature_channels=32, feature_stride=4)
    assert set(icg.weights) == {"intra", "cross_soft"}


@pytest.mark.parametrize("name", options("optim"))
def test_optim_options(tmp_path, name):
    cfg = compose_config("train", [f"optim={name}"], tmp_path)
    params = [torch.nn.Parameter(torch.zeros(2))]
    optimizer = hydra.utils.instantiate(cfg.optim.optimizer)(params=params)
    scheduler = hydra.utils.instantiate(cfg.optim.scheduler)
    kwargs = {"total_steps": 1000} if "OneCycle" in cfg.optim.scheduler._target_ else {}
    scheduler(optimizer, **kwargs)
    assert cfg.optim.interval in ("epoch", "step")


def test_one_learning_rate_drives_optimizer_and_one_cycle(tmp_path):
    import functools

    from icg_lightning.module import StereoLitModule

    cfg = compose_config("train", ["optim.lr=1e-5"], tmp_path)
    assert cfg.optim.optimizer.lr == cfg.optim.scheduler.max_lr == 1e-5
    params = [torch.nn.Parameter(torch.zeros(2))]
    optimizer = hydra.utils.instantiate(cfg.optim.optimizer)(params=params)
    hydra.utils.instantiate(cfg.optim.scheduler)(optimizer, total_steps=100)
    assert optimizer.param_groups[0]["lr"] == pytest.approx(1e-5 / 25)  # one-cycle's start

    def module(lr, max_lr):
        return StereoLitModule(
            torch.nn.Linear(2, 2),
            optimizer=functools.partial(torch.optim.Adam, lr=lr),
            scheduler=functools.partial(
                torch.optim.lr_scheduler.OneCycleLR, max_lr=max_lr, total_steps=10
            ),
            scheduler_interval="step",
        )

    assert module(1e-3, 1e-3).configure_optimizers()["optimizer"].param_groups[0]["lr"] > 0
    with pytest.raises(ValueError, match=r"max_lr=0.001 disagrees with optim.optimizer.lr=1e-05"):
        module(1e-5, 1e-3).configure_optimizers()
    with pytest.raises(ValueError, match=r"must be > 0, got 0.0 \(optim.lr\)"):
        module(0.0, 0.0).configure_optimizers()
    with pytest.raises(
        ValueError, match="max_lr=-0.001 disagrees"
    ):  # a negative peak no longer trains
        module(1e-3, -1e-3).configure_optimizers()
    with pytest.raises(ValueError, match="Invalid learning rate"):  # torch refuses a negative lr
        module(-1e-3, -1e-3).configure_optimizers()


def test_paper_recipes(tmp_path):
    gwc = compose_config("train", ["optim=gwcnet"], tmp_path).optim
    assert gwc.optimizer.lr == 1e-3 and list(gwc.scheduler.milestones) == [20, 32, 40, 48, 56]
    kitti = compose_config("train", ["optim=gwcnet_kitti"], tmp_path).optim
    assert list(kitti.scheduler.milestones) == [200, 400, 600, 700, 800]
    igev = compose_config("train", ["optim=igev"], tmp_path).optim
    assert igev.optimizer.lr == 2e-4 and igev.scheduler.pct_start == 0.01


@pytest.mark.parametrize("group", ["trainer", "logger", "callbacks", "debug"])
def test_remaining_groups_compose(tmp_path, group):
    for name in options(group):
        cfg = compose_config("train", [f"{group}={name}"], tmp_path)
        if group == "debug":
            assert (
                cfg.trainer.fast_dev_run is True
                if name == "fdr"
                else "fast_dev_run" not in cfg.trainer
            )
        if group == "trainer":
            assert cfg.trainer._target_ == "lightning.pytorch.Trainer"
            assert cfg.trainer.get("strategy") == ("ddp" if name.startswith("ddp") else None)
        if group == "trainer" and name in ("default", "cpu"):
            trainer = hydra.utils.instantiate(cfg.trainer, logger=False, enable_checkpointing=False)
            assert trainer.max_epochs == cfg.trainer.max_epochs
        if group in ("logger", "callbacks") and cfg.get(group):
            for key, node in cfg[group].items():
                made = hydra.utils.instantiate(node)
                assert type(made).__name__ == node._target_.rsplit(".", 1)[1], key


@pytest.mark.parametrize("name", options("experiment"))
def test_experiments_compose(tmp_path, name):
    cfg = compose_config("train", [f"+experiment={name}"], tmp_path)
    assert cfg.task_name == name
    if name.startswith("ablation_"):
        row = name[len("ablation_") :]
        assert (cfg.icg is None) == (row == "baseline")
    if name == "decoder_cross":
        assert cfg.icg.cross_layers == 4


@pytest.mark.parametrize("name", ["kitti_gwcnet", "kitti_igev"])
def test_kitti_fine_tuning_needs_init_from(tmp_path, name):
    """The paper fine-tunes a SceneFlow model: no silent start from scratch."""
    cfg = compose_config("train", [f"+experiment={name}"], tmp_path)
    assert list(cfg.required_options) == ["init_from"] and cfg.init_from is None
    with pytest.raises(ValueError, match="^init_from must be given"):
        check_required_options(cfg)
    if name == "kitti_igev":  # the backbone comes with the SceneFlow checkpoint
        assert cfg.model.backbone_weights is None
    check_required_options(
        compose_config("train", [f"+experiment={name}", "init_from=sf.ckpt"], tmp_path)
    )
    check_required_options(
        compose_config("train", [f"+experiment={name}", "required_options=[]"], tmp_path)
    )


def test_igev_paper_recipe_needs_the_imagenet_backbone(tmp_path):
    """The official IGEV-Stereo starts from timm's ImageNet MobileNetV2; the model option alone
    keeps random initialisation."""
    alone = compose_config("train", ["model=igev_stereo"], tmp_path)
    assert alone.model.backbone_weights is None and list(alone.required_options) == []
    check_required_options(alone)
    cfg = compose_config("train", ["+experiment=sceneflow_igev"], tmp_path)
    with pytest.raises(ValueError, match="^model.backbone_weights must be given"):
        check_required_options(cfg)
    given = ["+experiment=sceneflow_igev", "model.backbone_weights=/w/mobilenetv2_100.pth"]
    check_required_options(compose_config("train", given, tmp_path))


@pytest.mark.parametrize(
    ("experiment", "precision"),
    [("sceneflow_gwcnet", "32-true"), ("ablation_intra", "32-true"), ("decoder_cross", "32-true"),
     ("kitti_gwcnet", "32-true"), ("sceneflow_igev", "bf16-mixed"), ("kitti_igev", "bf16-mixed")],
)  # fmt: skip
def test_each_baseline_trains_at_its_official_precision(tmp_path, experiment, precision):
    """GwcNet's main.py trains in float32, IGEV-Stereo's train_stereo.py under autocast; the
    experiment's precision holds under trainer=ddp too."""
    assert (
        compose_config("train", [f"+experiment={experiment}"], tmp_path).trainer.precision
        == precision
    )
    ddp = compose_config("train", [f"+experiment={experiment}", "trainer=ddp"], tmp_path)
    assert ddp.trainer.precision == precision and ddp.trainer.strategy == "ddp"


@pytest.mark.parametrize(
    ("experiment", "reduction"),
    [("sceneflow_igev", "outliers_pooled"), ("kitti_igev", "outliers_pooled"),
     ("sceneflow_gwcnet", "per_image"), ("kitti_gwcnet", "per_image")],
)  # fmt: skip
def test_each_baseline_is_scored_as_its_official_evaluation(tmp_path, experiment, reduction):
    """IGEV-Stereo's evaluate_stereo.py pools the outliers; GwcNet averages every metric per image."""
    cfg = compose_config("train", [f"+experiment={experiment}"], tmp_path)
    assert cfg.module.eval_reduction == reduction
    module = hydra.utils.instantiate(cfg.module, net=torch.nn.Identity(), teacher=None, icg=None)
    assert module._metric(module.test_metrics, "0").reduction == reduction


@pytest.mark.parametrize("experiment", ["sceneflow_gwcnet", "ablation_intra", "decoder_cross"])
def test_gwcnet_sceneflow_experiments_test_as_gwcnet_does(tmp_path, experiment):
    """Bottom-right 512x960 crops, 0 < gt < 192, images under 10 % of such pixels skipped."""
    cfg = compose_config("train", [f"+experiment={experiment}"], tmp_path)
    for split in ("val_dataset", "test_dataset"):
        node = cfg.data[split]
        assert node.max_disp_valid is None and node.transform.height == 512
        transform = hydra.utils.instantiate(node.transform)
        assert repr(transform) == "BottomRightCrop(512, 960)"
    assert cfg.module.eval_max_disp == 192
    module = hydra.utils.instantiate(cfg.module, net=torch.nn.Identity(), teacher=None, icg=None)
    assert module._metric(module.test_metrics, "0").min_valid_share == 0.1
    igev = compose_config("train", ["+experiment=sceneflow_igev"], tmp_path)  # IGEV's: whole frames
    assert igev.data.test_dataset.get("transform") is None and igev.module.eval_min_valid_share == 0


def test_slurm_launcher_composes(tmp_path):
    overrides = ["hydra/launcher=slurm", "trainer=ddp"]
    cfg = compose_config("train", overrides, tmp_path, return_hydra_config=True)
    assert "submitit" in cfg.hydra.launcher._target_
    assert cfg.hydra.launcher.tasks_per_node == cfg.trainer.devices == 4
    # a job at its time limit is requeued (and resumes from its last.ckpt), not dropped
    assert cfg.hydra.launcher.max_num_timeout == 3


def test_module_wires_net_teacher_and_heads(tmp_path):
    cfg = compose_config("train", [], tmp_path)
    module = hydra.utils.instantiate(cfg.module)
    assert isinstance(module, StereoLitModule)
    assert type(module.net).__name__ == "GwcNet" and module.icg is not None
    assert module.teacher is not None
    teacher_params = {id(p) for p in module.teacher.parameters()}
    assert teacher_params and not teacher_params & {id(p) for p in module.parameters()}
    assert not any(k.startswith("teacher") for k in module.state_dict())
    assert all(not p.requires_grad for p in module.teacher.parameters())


def test_baseline_never_runs_the_teacher(tmp_path):
    class ExplodingTeacher(torch.nn.Module):
        def forward(self, left, right):  # pragma: no cover - must not run
            raise AssertionError("the teacher ran in baseline training")

    cfg = compose_config("train", ["icg=none", "model=gwcnet_cpu"], tmp_path)
    assert cfg.module.teacher is None  # icg=none decides: the teacher is not even built
    net = hydra.utils.instantiate(cfg.model)
    module = StereoLitModule(net, teacher=ExplodingTeacher(), icg=None)
    batch = {
        "left": torch.rand(1, 3, 64, 128),
        "right": torch.rand(1, 3, 64, 128),
        "disp": torch.full((1, 1, 64, 128), 5.0),
        "valid": torch.ones(1, 1, 64, 128, dtype=torch.bool),
    }
    losses, stats, _ = module.compute_losses(batch)
    assert set(losses) == {"disp", "total"} and stats == {}
    assert torch.equal(losses["total"], losses["disp"])


def test_icg_without_teacher_is_a_clear_error(tmp_path):
    cfg = compose_config("train", ["teacher=none", "icg=full"], tmp_path)
    with pytest.raises(Exception, match="need a teacher"):
        hydra.utils.instantiate(cfg.module)


def _composed(tmp_path, group: str, name: str) -> dict:
    cfg = compose_config("train", [f"{group}={name}"], tmp_path)
    return OmegaConf.to_container(cfg[group], resolve=True)


@pytest.mark.parametrize(
    ("group", "name", "base", "changes"),
    [
        ("icg", "intra", "full", {"lambda_cross_soft": 0.0, "lambda_cross_hard": 0.0}),
        ("icg", "intra_soft", "full", {"lambda_cross_hard": 0.0}),
        ("icg", "balanced", "full", {"lambda_intra": 660.0}),
    ],
)
def test_icg_variants_are_full_plus_their_diff(tmp_path, group, name, base, changes):
    assert _composed(tmp_path, group, name) == {**_composed(tmp_path, group, base), **changes}


@pytest.mark.parametrize(
    ("name", "base", "transform"),
    [
        ("sceneflow_igev", "sceneflow", "icg_lightning.data.augment.IGEVAugment"),
        ("kitti_mix_igev", "kitti_mix", "icg_lightning.data.augment.IGEVSparseAugment"),
    ],
)
def test_igev_data_recipes_are_their_base_plus_the_augmentor(tmp_path, name, base, transform):
    variant, plain = _composed(tmp_path, "data", name), _composed(tmp_path, "data", base)
    assert plain["train_dataset"]["transform"] == {
        "_target_": "icg_lightning.data.transforms.RandomCrop",
        "height": 256,
        "width": 512,
    }
    assert variant["train_dataset"].pop("transform") == {
        "_target_": transform,
        "crop_size": [320, 736],
    }
    plain["train_dataset"].pop("transform")
    if name == "sceneflow_igev":  # IGEV's |d| < 512 when reading; its loss masks < 192
        assert variant["train_dataset"].pop("max_disp_valid") == 512
        assert plain["train_dataset"].pop("max_disp_valid") == 192
    assert variant == {**plain, "batch_size": 8}
    assert plain["batch_size"] == 16


@pytest.mark.parametrize("name", ["sceneflow_igev", "kitti_mix_igev"])
def test_benchmark_config_composes_options_that_are_diffs(tmp_path, name):
    """`test_benchmarks=[sceneflow_igev]` reads the option through Hydra, defaults applied."""
    cfg = compose_config("train", [], tmp_path)
    data = benchmark_config(cfg, name)
    assert "defaults" not in data and data.batch_size == 8
    assert data.train_dataset.transform.crop_size == [320, 736]
    assert data.root.startswith(str(tmp_path))  # ${paths.data_dir} resolved against the run


def test_default_optimizer_is_fused_adam_and_steps_as_the_plain_loop(tmp_path):
    """The embedded default's Adam is the fused kernel, and it moves parameters as the
    per-tensor loop does (same hyperparameters, same gradients, 5 steps)."""
    cfg = compose_config("train", [], tmp_path)
    torch.manual_seed(0)
    shapes = [(64, 32, 3, 3), (64,), (128, 64), (1,)]
    start = [torch.randn(s) for s in shapes]
    grads = [[torch.randn(s) for s in shapes] for _ in range(5)]

    def run(factory):
        params = [torch.nn.Parameter(p.clone()) for p in start]
        opt = factory(params=params)
        for step in grads:
            for p, g in zip(params, step):
                p.grad = g.clone()
            opt.step()
        return opt, params

    fused_opt, fused = run(hydra.utils.instantiate(cfg.optim.optimizer))
    assert isinstance(fused_opt, torch.optim.Adam) and fused_opt.param_groups[0]["fused"] is True
    loop_opt, loop = run(
        lambda params: torch.optim.Adam(params, lr=cfg.optim.lr, betas=(0.9, 0.999), foreach=False)
    )
    for a, b, p0 in zip(fused, loop, start):
        assert not torch.equal(a, p0)  # the steps moved the parameters
        torch.testing.assert_close(a, b, rtol=0, atol=1e-6)


@pytest.mark.parametrize(
    ("name", "total"),
    [
        ("sceneflow_gwcnet", 16),
        ("ablation_full", 16),
        ("decoder_cross", 16),
        ("sceneflow_igev", 8),
        ("kitti_gwcnet", 16),
        ("kitti_igev", 8),
    ],
)
def test_ddp_runs_are_told_the_recipe_s_total_batch(tmp_path, name, total):
    """data.batch_size is per device: trainer=ddp alone on 4 GPUs trained on 4x the recipe's
    pairs per step (a review found the README's SLURM command doing so)."""
    from icg_lightning.train import batch_total_check

    cfg = compose_config("train", [f"+experiment={name}"], tmp_path)
    assert cfg.recipe_batch_size == total == cfg.data.batch_size
    assert batch_total_check(cfg, 1) is None
    warning = batch_total_check(cfg, 4)
    assert f"trains on {4 * total} pairs per step" in warning
    assert f"give data.batch_size={total // 4}" in warning
    cfg.data.batch_size = total // 4
    assert batch_total_check(cfg, 4) is None
    cfg.data.batch_size = 1
    assert "8 pairs do not split over 3 devices" in batch_total_check(
        OmegaConf.merge(cfg, {"recipe_batch_size": 8}), 3
    )
    assert batch_total_check(compose_config("train", [], tmp_path), 8) is None  # no recipe


@pytest.mark.parametrize(
    "task", ["train", "eval", "predict", "teacher_cache", "export", "speed", "fast_check"]
)
def test_every_entry_point_takes_the_cpu_settings_plainly(task, tmp_path):
    """``keep_freed_memory=false`` / ``flush_denormals=false`` on every command (eval, predict,
    teacher_cache and export refused the plain form, a review found; export ignored both)."""
    cfg = compose_config(task, ["keep_freed_memory=false", "flush_denormals=false"], tmp_path)
    assert cfg.keep_freed_memory is False and cfg.flush_denormals is False
    assert compose_config(task, [], tmp_path).keep_freed_memory is True


def test_export_applies_the_cpu_settings(tmp_path, monkeypatch):
    import icg_lightning.export as export_module

    seen = []
    monkeypatch.setattr(export_module, "tune_cpu", lambda cfg: seen.append(cfg.keep_freed_memory))
    cfg = compose_config(
        "export", ["ckpt_path=x", "format=tflite", "keep_freed_memory=false"], tmp_path
    )
    with pytest.raises(export_module.ExportError, match="unknown export format"):
        export_module.export_from_config(cfg)
    assert seen == [False]


def test_unknown_test_benchmarks_stop_the_run_before_training(tmp_path):
    """A misspelt benchmark used to fail after the whole training run, with no results; a name
    without brackets was read letter by letter ("unknown data option 'm'")."""
    cfg = compose_config("train", ["test_benchmarks=[motorcyle]"], tmp_path)
    with pytest.raises(
        ValueError, match=r"^test_benchmarks: unknown data option\(s\) \['motorcyle'\]"
    ):
        check_required_options(cfg)
    check_required_options(compose_config("train", ["test=false", "test_benchmarks=[x]"], tmp_path))
    plain = compose_config("train", ["test_benchmarks=motorcycle"], tmp_path)
    assert benchmark_names(plain) == ["motorcycle"]
    check_required_options(plain)


def test_a_resume_limited_by_both_epochs_and_steps_at_an_epoch_end_is_warned(tmp_path, caplog):
    """Lightning counts the finished epoch again: such a resume may stop having trained nothing."""
    from icg_lightning.train import warn_if_resume_ends_early

    def checkpoint(last):
        progress = {"is_last_batch": last, "total": {}, "current": {}}
        return {"loops": {"fit_loop": {"epoch_loop.batch_progress": progress}}}

    both = compose_config("train", ["trainer.max_epochs=2", "trainer.max_steps=12"], tmp_path)
    with caplog.at_level(logging.WARNING):
        assert warn_if_resume_ends_early(both, checkpoint(True))
    assert "counts that epoch again" in caplog.text
    assert not warn_if_resume_ends_early(both, checkpoint(False))  # inside an epoch: exact
    one = compose_config("train", ["trainer.max_epochs=2", "trainer.max_steps=-1"], tmp_path)
    assert not warn_if_resume_ends_early(one, checkpoint(True))
