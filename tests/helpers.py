"""Helpers shared by the test files: config composition, the tiny data set, fixed batches.

Fixtures live in ``conftest.py``; everything a test imports by name lives here.
"""

from __future__ import annotations

from pathlib import Path

import torch
from hydra import compose, initialize_config_dir
from hydra.core.global_hydra import GlobalHydra
from omegaconf import DictConfig
from skimage import data as skdata

from icg_lightning.utils import CONF_DIR

__all__ = ["CONF_DIR", "TEST_THREADS", "TINY_SYNTHETIC", "compose_config", "make_motorcycle_batch"]

# torch threads of every test (conftest's autouse fixture sets them before each one). The
# pinned study losses were recorded with 2: reductions sum in an order that depends on it.
TEST_THREADS = 2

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


def compose_config(
    config_name: str,
    overrides: list[str],
    root: Path,
    data_dir: Path | None = None,
    return_hydra_config: bool = False,
) -> DictConfig:
    """Compose ``conf/<config_name>.yaml`` as the command line would, writing under ``root``;
    with ``return_hydra_config`` the result has ``hydra`` too (its launcher, the group choices),
    and ``hydra/...`` groups can be overridden."""
    GlobalHydra.instance().clear()
    paths = [f"paths.root_dir={root}", f"paths.output_dir={root / 'out'}"]
    if data_dir is not None:
        paths.append(f"paths.data_dir={data_dir}")
    with initialize_config_dir(config_dir=str(CONF_DIR), version_base="1.3"):
        return compose(
            config_name=config_name,
            overrides=paths + list(overrides),
            return_hydra_config=return_hydra_config,
        )


def make_motorcycle_batch() -> dict[str, torch.Tensor]:
    """Two 128x256 crops of the real Motorcycle pair with its ground truth (no augmentation)."""
    left, right, disp = skdata.stereo_motorcycle()

    def planes(image):
        return torch.from_numpy(image).permute(2, 0, 1).float() / 255

    disp = torch.from_numpy(disp.astype("float32"))[None]
    crops = [(100, 300), (250, 420)]
    batch = {
        "left": torch.stack([planes(left)[:, t : t + 128, x : x + 256] for t, x in crops]),
        "right": torch.stack([planes(right)[:, t : t + 128, x : x + 256] for t, x in crops]),
        "disp": torch.stack([disp[:, t : t + 128, x : x + 256] for t, x in crops]),
    }
    batch["disp"] = torch.nan_to_num(batch["disp"], nan=0.0, posinf=0.0)
    batch["valid"] = (batch["disp"] > 0) & (batch["disp"] < 192)
    return batch
