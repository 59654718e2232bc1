"""Predict disparities with the bare network: one pair, or a data config's test split.

    python -m icg_lightning.predict ckpt_path=PATH left=im0.png right=im1.png
    python -m icg_lightning.predict ckpt_path=PATH data=kitti15 kitti_format=true

For each pair: ``<id>.pfm`` (float32 disparity), ``<id>.png`` (colour) and, with
``kitti_format=true``, ``<id>_kitti.png`` (uint16 ``round(d*256)``, the submission format).
"""

from __future__ import annotations

import logging
from pathlib import Path

import hydra
import torch
from omegaconf import DictConfig

from icg_lightning.checkpoints import build_network, load_checkpoint
from icg_lightning.data.io import read_image, write_image, write_kitti_disparity, write_pfm
from icg_lightning.module import StereoLitModule
from icg_lightning.utils import entry_point, flush_denormals
from icg_lightning.viz import disparity_image

log = logging.getLogger(__name__)


def _write(disp: torch.Tensor, out_dir: Path, name: str, kitti_format: bool) -> None:
    d = disp.squeeze().float().cpu().numpy()
    write_pfm(out_dir / f"{name}.pfm", d)
    write_image(out_dir / f"{name}.png", disparity_image(d))
    if kitti_format:
        write_kitti_disparity(out_dir / f"{name}_kitti.png", d)


@hydra.main(version_base="1.3", config_path="../../conf", config_name="predict")
@entry_point
def main(cfg: DictConfig) -> None:
    flush_denormals()
    net = build_network(load_checkpoint(cfg.ckpt_path), cfg.get("model"))
    module = StereoLitModule(net, eval_pad_multiple=cfg.eval_pad_multiple).eval()
    out_dir = Path(cfg.output_dir)
    if cfg.get("left") and cfg.get("right"):
        left = torch.from_numpy(read_image(cfg.left)).permute(2, 0, 1)[None]
        right = torch.from_numpy(read_image(cfg.right)).permute(2, 0, 1)[None]
        _write(
            module.predict_disparity(left, right), out_dir, Path(cfg.left).stem, cfg.kitti_format
        )
    elif cfg.get("data"):
        datamodule = hydra.utils.instantiate(cfg.data)
        datamodule.prepare_data()
        datamodule.setup("test")
        for batch in datamodule.test_dataloader():
            disp = module.predict_disparity(batch["left"], batch["right"])
            for i, sample_id in enumerate(batch["meta"]["id"]):
                h, w = (int(v) for v in batch["meta"]["size"][i])
                name = str(sample_id).replace("/", "_")
                _write(disp[i, :, :h, :w], out_dir, name, cfg.kitti_format)
    else:
        raise ValueError("give left=PATH right=PATH, or data=NAME")
    log.info("predictions written to %s", out_dir)


if __name__ == "__main__":
    main()
