"""Official IGEV-Stereo checkpoints (``gangweiX/IGEV``) -> this package's parameter names."""

from __future__ import annotations

import re
from collections.abc import Mapping

from torch import Tensor

__all__ = ["convert_official_state_dict"]

# Official ``feature.block<k>.<i>`` (slices of timm's stage list) -> timm stage index.
_OFFICIAL_STAGE = {(0, 0): 0, (1, 0): 1, (2, 0): 2, (3, 0): 3, (3, 1): 4, (4, 0): 5}
_OFFICIAL_BLOCK = re.compile(r"^feature\.block(\d)\.(\d)\.")


def convert_official_state_dict(state_dict: Mapping[str, Tensor]) -> dict[str, Tensor]:
    """Rename an official IGEV-Stereo checkpoint (e.g. ``sceneflow.pth``) to this module's keys.

    Strips DataParallel's ``module.``; maps ``feature.conv_stem/bn1`` and ``feature.block<k>.<i>``
    to ``feature.backbone.*`` (timm layout); drops ``*.norm3.*``, which the official
    ``ResidualBlock`` stores twice (it is also ``downsample.1``). Everything else keeps its name.
    """
    out = {}
    for key, value in state_dict.items():
        key = key.removeprefix("module.")
        if ".norm3." in key:
            continue
        for part in ("conv_stem.", "bn1."):
            if key.startswith("feature." + part):
                key = "feature.backbone." + key.removeprefix("feature.")
        match = _OFFICIAL_BLOCK.match(key)
        if match:
            stage = _OFFICIAL_STAGE[(int(match[1]), int(match[2]))]
            key = f"feature.backbone.blocks.{stage}." + key[match.end() :]
        out[key] = value
    return out
