"""StereoDataModule from the real data configs: batches follow the contract, clear errors."""

import functools
import logging
from pathlib import Path

import pytest
import torch
from hydra.utils import instantiate
from omegaconf import OmegaConf

from icg_lightning.data.datamodule import StereoDataModule
from icg_lightning.data.motorcycle import MotorcycleDataset
from icg_lightning.data.sceneflow import SceneFlowDataset
from icg_lightning.data.synthetic import ensure_synthetic
from icg_lightning.data.transforms import BottomRightCrop, CenterCrop, Compose, PadTo, RandomCrop
from icg_lightning.utils import data_option_config

CONF = Path(__file__).resolve().parents[1] / "conf" / "data"


def data_cfg(name, data_dir, **overrides):
    cfg = OmegaConf.create({"paths": {"data_dir": str(data_dir)}, "data": data_option_config(name)})
    for key, value in overrides.items():
        OmegaConf.update(cfg, f"data.{key}", value)
    return cfg.data


def check_batch(batch, size, batch_size, with_occ=True):
    keys = {"left", "right", "disp", "valid", "meta"} | (
        {"disp_right", "occ"} if with_occ else set()
    )
    assert keys <= set(batch)
    for key, dtype, channels in [("left", torch.float32, 3), ("right", torch.float32, 3),
                                 ("disp", torch.float32, 1), ("valid", torch.bool, 1)]:  # fmt: skip
        assert batch[key].shape == (batch_size, channels, *size) and batch[key].dtype == dtype
    assert batch["left"].min() >= 0 and batch["left"].max() <= 1
    assert torch.isfinite(batch["disp"]).all()
    assert batch["meta"]["size"].shape == (batch_size, 2) and len(batch["meta"]["id"]) == batch_size


def test_synthetic_config_end_to_end(tmp_path):
    cfg = data_cfg(
        "synthetic", tmp_path, num_workers=0, batch_size=2,
        **{"prepare.num_train": 4, "prepare.num_test": 2, "prepare.height": 48,
           "prepare.width": 96, "prepare.max_disp": 16, "prepare.progress": False,
           "train_dataset.transform.height": 32, "train_dataset.transform.width": 64},
    )  # fmt: skip
    assert cfg.root == f"{tmp_path}/synthetic"
    dm = instantiate(cfg)
    assert isinstance(dm, StereoDataModule)
    dm.prepare_data()
    assert (
        tmp_path / "synthetic/FlyingThings3D/frames_finalpass/TEST/A/0000/left/0007.png"
    ).is_file()
    dm.setup("fit")
    assert len(dm.datasets["train"]["train"]) == 4 and len(dm.datasets["val"]["val"]) == 2
    batch = next(iter(dm.train_dataloader()))
    check_batch(batch, (32, 64), 2)
    assert batch["meta"]["dataset"] == ["synthetic", "synthetic"]
    assert batch["meta"]["crop"].shape == (2, 2)
    assert len(dm.train_dataloader()) == 2
    val = next(iter(dm.val_dataloader()))
    check_batch(val, (48, 96), 1)
    dm.setup("test")
    check_batch(next(iter(dm.test_dataloader())), (48, 96), 1)


def test_motorcycle_config_is_test_only(tmp_path):
    dm = instantiate(data_cfg("motorcycle", tmp_path))
    assert dm.root is None
    dm.prepare_data()
    dm.setup("test")
    check_batch(next(iter(dm.test_dataloader())), (500, 741), 1, with_occ=False)
    # a ValueError: `train data=motorcycle` ends in one line, not two tracebacks
    with pytest.raises(ValueError, match="no train dataset configured: this data option is for "):
        dm.train_dataloader()
    with pytest.raises(ValueError, match="no val dataset configured: .* test_benchmarks=.*eval"):
        dm.val_dataloader()


def test_sceneflow_config_builds_and_fails_clearly_without_data(tmp_path):
    (tmp_path / "sceneflow").mkdir()
    dm = instantiate(data_cfg("sceneflow", tmp_path, num_workers=0))
    assert dm.batch_size == 16 and dm.root == f"{tmp_path}/sceneflow"
    assert dm.factories["train"].keywords["transform"].height == 256
    with pytest.raises(FileNotFoundError, match="no SceneFlow train pairs under .*sceneflow"):
        dm.setup("fit")


def test_named_eval_sets_and_padding(tmp_path):
    ensure_synthetic(
        tmp_path, num_train=1, num_test=2, height=40, width=80, max_disp=16, progress=False
    )
    synthetic = functools.partial(SceneFlowDataset, split="test", transform=PadTo(48, 96))
    motorcycle = functools.partial(MotorcycleDataset, transform=CenterCrop(48, 96))
    dm = StereoDataModule(
        tmp_path, test_dataset={"synthetic": synthetic, "motorcycle": motorcycle},
        eval_batch_size=2, num_workers=0,
    )  # fmt: skip
    dm.setup("test")
    loaders = dm.test_dataloader()
    assert dm.test_names == ["synthetic", "motorcycle"] and len(loaders) == 2
    batch = next(iter(loaders[0]))
    check_batch(batch, (48, 96), 2)
    # padded on the top and right: no ground truth there, images replicate the edge
    assert not batch["valid"][:, :, :8].any() and not batch["valid"][:, :, :, 80:].any()
    assert batch["valid"][:, :, 8:, :80].all()
    assert torch.equal(batch["left"][:, :, 0], batch["left"][:, :, 8])
    assert batch["meta"]["pad"].tolist() == [[0, 16, 8, 0]] * 2
    assert next(iter(loaders[1]))["meta"]["crop"].tolist() == [[226, 322]]
    with pytest.raises(ValueError, match="larger than 32x32"):
        PadTo(32, 32)(SceneFlowDataset(tmp_path, split="test")[0])


def test_bottom_right_crop_keeps_the_last_rows_and_columns():
    sample = {"left": torch.rand(3, 10, 12), "right": torch.rand(3, 10, 12),
              "disp": torch.rand(1, 10, 12), "valid": torch.rand(1, 10, 12) > 0.5,
              "meta": {"size": torch.tensor([10, 12])}}  # fmt: skip
    out = BottomRightCrop(7, 9)(sample)
    for key in ("left", "right", "disp", "valid"):
        assert torch.equal(out[key], sample[key][:, 3:, 3:]), key
    assert out["meta"]["crop"].tolist() == [3, 3]
    with pytest.raises(ValueError, match="BottomRightCrop: sample 10x12 is smaller than the crop"):
        BottomRightCrop(11, 9)(sample)


def test_compose_and_random_crop_are_seeded():
    sample = {"left": torch.rand(3, 10, 12), "right": torch.rand(3, 10, 12),
              "disp": torch.rand(1, 10, 12), "valid": torch.ones(1, 10, 12, dtype=torch.bool),
              "meta": {"size": torch.tensor([10, 12])}}  # fmt: skip
    transform = Compose([RandomCrop(8, 8), CenterCrop(4, 6)])
    torch.manual_seed(0)
    a = transform(sample)
    torch.manual_seed(0)
    b = transform(sample)
    assert torch.equal(a["left"], b["left"]) and a["left"].shape == (3, 4, 6)
    top, left = a["meta"]["crop"].tolist()  # offsets add up into the original frame
    assert torch.equal(a["disp"], sample["disp"][:, top : top + 4, left : left + 6])
    assert a["meta"]["size"].tolist() == [10, 12]


def test_each_rank_takes_its_own_loader_state_back(caplog):
    from icg_lightning.data.datamodule import rank_loader_state, use_rank_loader_state

    saved = {"train_loader": {"r": 0}, "train_loader_per_rank": [{"r": 0}, {"r": 1}], "epoch": 1}
    assert [rank_loader_state(saved, r, 2) for r in (0, 1)] == [{"r": 0}, {"r": 1}]
    # saved at an epoch's last batch: the data module's copy is marked, Lightning's stays raw
    finished = {**saved, "iterator_finished": True}
    assert rank_loader_state(finished, 1, 2) == {"r": 1, "_iterator_finished": True}
    assert rank_loader_state(finished, 1, 2, marked=False) == {"r": 1}
    assert rank_loader_state(finished, 0, 1) == {"r": 0, "_iterator_finished": True}  # 1 process
    single = {"train_loader": {"r": "only"}}
    assert rank_loader_state(single, 0, 1) == {"r": "only"}
    with caplog.at_level(logging.WARNING):  # a random sampler's state fits no distributed one
        assert [rank_loader_state(single, r, 2) for r in (0, 1)] == [None, None]
    assert "not of 2 ranks: every rank starts its loader afresh" in caplog.text
    # Lightning's own copy, loaded into a run restored inside an epoch, becomes this rank's raw one
    checkpoint = {
        "StereoDataModule": finished,
        "loops": {"fit_loop": {"state_dict": {"combined_loader": [{"r": 0}]}}},
    }
    use_rank_loader_state(checkpoint, 1, 2)
    assert checkpoint["loops"]["fit_loop"]["state_dict"]["combined_loader"] == [{"r": 1}]
    use_rank_loader_state(checkpoint, 0, 1)  # one process: left as Lightning saved it
    assert checkpoint["loops"]["fit_loop"]["state_dict"]["combined_loader"] == [{"r": 1}]
