"""Shared fixtures: composing the real configs, a tiny synthetic set for end-to-end tests."""

from __future__ import annotations

from pathlib import Path

import pytest
import torch
from hydra import compose, initialize_config_dir
from hydra.core.global_hydra import GlobalHydra
from omegaconf import DictConfig

from icg_lightning.utils import CONF_DIR

# Small enough to train in seconds; the same generator and reader as the embedded default.
TINY_SYNTHETIC = [
    "data.prepare.num_train=6",
    "data.prepare.num_test=2",
    "data.prepare.height=64",
    "data.prepare.width=128",
    "data.prepare.max_disp=24",
    "data.train_dataset.transform.height=64",
    "data.train_dataset.transform.width=128",
    "data.batch_size=2",
    "data.num_workers=0",
]

torch.set_num_threads(min(2, torch.get_num_threads()))


def compose_config(
    config_name: str, overrides: list[str], root: Path, data_dir: Path | None = None
) -> DictConfig:
    """Compose ``conf/<config_name>.yaml`` as the command line would, writing under ``root``."""
    GlobalHydra.instance().clear()
    paths = [f"paths.root_dir={root}", f"paths.output_dir={root / 'out'}"]
    if data_dir is not None:
        paths.append(f"paths.data_dir={data_dir}")
    with initialize_config_dir(config_dir=str(CONF_DIR), version_base="1.3"):
        return compose(config_name=config_name, overrides=paths + list(overrides))


@pytest.fixture(scope="session")
def data_dir(tmp_path_factory) -> Path:
    """One data folder for the session, so the tiny synthetic set is generated once."""
    return tmp_path_factory.mktemp("data")
