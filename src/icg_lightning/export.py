"""Export the bare network of a training checkpoint (ICG heads dropped).

    python -m icg_lightning.export ckpt_path=logs/train/runs/.../checkpoints/last.ckpt

The written file holds ``state_dict`` (the baseline's own keys) and ``model_config``; it loads with
``strict=True`` into the network built from that config, which has the baseline's parameter count.
"""

from __future__ import annotations

import logging
from pathlib import Path

import hydra
import torch
from omegaconf import DictConfig

from icg_lightning.checkpoints import build_network, load_checkpoint
from icg_lightning.utils import entry_point

log = logging.getLogger(__name__)

__all__ = ["export_network"]


def export_network(ckpt_path: str | Path, output: str | Path) -> Path:
    """Write the bare network of ``ckpt_path`` to ``output``; returns the path."""
    ckpt = load_checkpoint(ckpt_path)
    net = build_network(ckpt)
    output = Path(output)
    output.parent.mkdir(parents=True, exist_ok=True)
    torch.save({"state_dict": net.state_dict(), "model_config": ckpt["model_config"]}, output)
    n_params = sum(p.numel() for p in net.parameters())
    log.info("exported %s (%d parameters) to %s", type(net).__name__, n_params, output)
    return output


@hydra.main(version_base="1.3", config_path="../../conf", config_name="export")
@entry_point
def main(cfg: DictConfig) -> None:
    export_network(cfg.ckpt_path, cfg.output)


if __name__ == "__main__":
    main()
