"""MobileNetV2-100 feature extractor with timm's ``mobilenetv2_100`` parameter names.

IGEV-Stereo builds its feature network on the first six stages of timm's ``mobilenetv2_100``.
timm cannot be imported on this project's machines (it pulls torchvision), so the network is written
here with exactly timm's module names and shapes (``conv_stem``, ``bn1``, ``blocks.<stage>.<i>.
{conv_pw,bn1,conv_dw,bn2,conv_pwl,bn3}``): a checkpoint that timm wrote (``model.state_dict()`` of
``timm.create_model("mobilenetv2_100")``) loads with ``strict=True`` after
:func:`select_feature_keys` drops the layers IGEV never runs (stage 6, ``conv_head``, ``bn2``,
``classifier``).

Nothing is downloaded: weights come from a local file only (:func:`load_timm_weights`).
"""

from __future__ import annotations

import re
from collections.abc import Mapping
from pathlib import Path

import torch
import torch.nn.functional as F
from torch import Tensor, nn

__all__ = [
    "IGEV_STAGES",
    "MOBILENETV2_STAGES",
    "DepthwiseSeparable",
    "InvertedResidual",
    "MobileNetV2Features",
    "load_timm_weights",
    "select_feature_keys",
]

# (expansion, out_channels, repeats, first stride) of timm's arch_def for mobilenetv2_100; stage 0
# is the depthwise-separable block. IGEV uses stages 0..5 (its pyramid stops at stride 32 with 160
# channels); stage 6 (320 channels) exists only to mirror timm's ``features_only`` model.
MOBILENETV2_STAGES: tuple[tuple[int, int, int, int], ...] = (
    (1, 16, 1, 1),
    (6, 24, 2, 2),
    (6, 32, 3, 2),
    (6, 64, 4, 2),
    (6, 96, 3, 1),
    (6, 160, 3, 2),
    (6, 320, 1, 1),
)
STEM_CHANNELS = 32
IGEV_STAGES = 6

# The classifier part of a full timm checkpoint, never built here.
_HEAD_KEY = re.compile(r"^(conv_head\.|bn2\.|classifier\.)")
_STAGE_KEY = re.compile(r"^blocks\.(\d+)\.")


class DepthwiseSeparable(nn.Module):
    """timm's ``DepthwiseSeparableConv`` (block type ``ds``): dw 3x3 -> BN+ReLU6 -> pw 1x1 -> BN.

    No activation after the point-wise conv (``ds``, not ``dsa``) and a skip only when the shape is
    kept, as timm builds it.
    """

    def __init__(self, in_channels: int, out_channels: int, stride: int = 1) -> None:
        super().__init__()
        self.has_skip = stride == 1 and in_channels == out_channels
        self.conv_dw = nn.Conv2d(
            in_channels, in_channels, 3, stride, 1, groups=in_channels, bias=False
        )
        self.bn1 = nn.BatchNorm2d(in_channels)
        self.conv_pw = nn.Conv2d(in_channels, out_channels, 1, bias=False)
        self.bn2 = nn.BatchNorm2d(out_channels)

    def forward(self, x: Tensor) -> Tensor:
        """``[B,Cin,H,W]`` -> ``[B,Cout,H/s,W/s]``."""
        y = self.bn2(self.conv_pw(F.relu6(self.bn1(self.conv_dw(x)))))
        return y + x if self.has_skip else y


class InvertedResidual(nn.Module):
    """timm's ``InvertedResidual`` (block type ``ir``): pw expand -> dw 3x3 -> pw linear.

    BN+ReLU6 after the first two convs, BN alone after the linear projection; identity skip when
    stride 1 and the channel count is kept.
    """

    def __init__(self, in_channels: int, out_channels: int, stride: int, expansion: int) -> None:
        super().__init__()
        mid = in_channels * expansion
        self.has_skip = stride == 1 and in_channels == out_channels
        self.conv_pw = nn.Conv2d(in_channels, mid, 1, bias=False)
        self.bn1 = nn.BatchNorm2d(mid)
        self.conv_dw = nn.Conv2d(mid, mid, 3, stride, 1, groups=mid, bias=False)
        self.bn2 = nn.BatchNorm2d(mid)
        self.conv_pwl = nn.Conv2d(mid, out_channels, 1, bias=False)
        self.bn3 = nn.BatchNorm2d(out_channels)

    def forward(self, x: Tensor) -> Tensor:
        """``[B,Cin,H,W]`` -> ``[B,Cout,H/s,W/s]``."""
        y = F.relu6(self.bn1(self.conv_pw(x)))
        y = F.relu6(self.bn2(self.conv_dw(y)))
        y = self.bn3(self.conv_pwl(y))
        return y + x if self.has_skip else y


class MobileNetV2Features(nn.Module):
    """Stem + stages of MobileNetV2-100, returning the stride-2/4/8/16/32 maps IGEV taps.

    The taps are those of the official IGEV ``Feature`` (``layers = [1, 2, 3, 5, 6]``): after stage
    0 (16 ch, 1/2), 1 (24 ch, 1/4), 2 (32 ch, 1/8), 4 (96 ch, 1/16) and 5 (160 ch, 1/32).

    Args:
        num_stages: 6 (default) builds what IGEV runs, 1,337,792 parameters; 7 adds the 320-channel
            stage 6 and is then exactly timm's ``features_only`` model, 1,811,712 parameters (its
            stage-6 output is not returned).

    Example:
        >>> net = MobileNetV2Features()
        >>> [f.shape[1] for f in net(torch.zeros(1, 3, 64, 64))]
        [16, 24, 32, 96, 160]
    """

    out_channels: tuple[int, ...] = (16, 24, 32, 96, 160)

    def __init__(self, num_stages: int = IGEV_STAGES) -> None:
        super().__init__()
        if num_stages not in (IGEV_STAGES, len(MOBILENETV2_STAGES)):
            raise ValueError(f"num_stages must be 6 or 7, got {num_stages}")
        self.conv_stem = nn.Conv2d(3, STEM_CHANNELS, 3, 2, 1, bias=False)
        self.bn1 = nn.BatchNorm2d(STEM_CHANNELS)
        stages = []
        in_ch = STEM_CHANNELS
        for expansion, out_ch, repeats, stride in MOBILENETV2_STAGES[:num_stages]:
            blocks = []
            for i in range(repeats):
                s = stride if i == 0 else 1
                if expansion == 1:
                    blocks.append(DepthwiseSeparable(in_ch, out_ch, s))
                else:
                    blocks.append(InvertedResidual(in_ch, out_ch, s, expansion))
                in_ch = out_ch
            stages.append(nn.Sequential(*blocks))
        self.blocks = nn.Sequential(*stages)

    def forward(self, x: Tensor) -> list[Tensor]:
        """Args: x ``[B,3,H,W]`` (IGEV feeds ``2*img-1``). Returns five maps, strides 2..32."""
        x = F.relu6(self.bn1(self.conv_stem(x)))
        x2 = self.blocks[0](x)
        x4 = self.blocks[1](x2)
        x8 = self.blocks[2](x4)
        x16 = self.blocks[4](self.blocks[3](x8))
        x32 = self.blocks[5](x16)
        return [x2, x4, x8, x16, x32]


def select_feature_keys(
    state_dict: Mapping[str, Tensor], num_stages: int = IGEV_STAGES
) -> dict[str, Tensor]:
    """Reduce a timm ``mobilenetv2_100`` state dict to the keys :class:`MobileNetV2Features` has.

    This is the one place where checkpoint keys are changed: a ``module.`` prefix (DataParallel)
    is stripped, and ``blocks.<s>`` for ``s >= num_stages``, ``conv_head``, ``bn2`` and
    ``classifier`` (the ImageNet classifier) are dropped. Every other key is kept, so a checkpoint
    with a different layout still fails the strict load instead of loading silently.

    Args:
        state_dict: a timm state dict (full classifier or ``features_only``).
        num_stages: stages the target module has.

    Returns:
        A new dict with the kept keys.
    """
    out = {}
    for key, value in state_dict.items():
        key = key.removeprefix("module.")
        stage = _STAGE_KEY.match(key)
        if _HEAD_KEY.match(key) or (stage and int(stage.group(1)) >= num_stages):
            continue
        out[key] = value
    return out


def _read_checkpoint(path: Path) -> Mapping[str, Tensor]:
    if path.suffix == ".safetensors":
        try:
            from safetensors.torch import load_file
        except ImportError as err:  # pragma: no cover - depends on the environment
            raise ImportError(
                f"{path} is a safetensors file: `pip install safetensors`, or save it with "
                "torch.save(model.state_dict(), 'mobilenetv2_100.pth')"
            ) from err
        return load_file(str(path))
    checkpoint = torch.load(path, map_location="cpu", weights_only=True)
    for wrapper in ("state_dict", "model"):
        if isinstance(checkpoint, Mapping) and wrapper in checkpoint:
            checkpoint = checkpoint[wrapper]
    if not isinstance(checkpoint, Mapping):
        raise TypeError(f"{path} does not hold a state dict (got {type(checkpoint).__name__})")
    return checkpoint


def load_timm_weights(module: MobileNetV2Features, path: str | Path) -> None:
    """Load a local timm ``mobilenetv2_100`` checkpoint into ``module`` with ``strict=True``.

    Args:
        module: the backbone to fill.
        path: a ``.pth``/``.bin`` (plain state dict, or one under ``"state_dict"`` / ``"model"``)
            or ``.safetensors`` file, e.g. timm's ``mobilenetv2_100.ra_in1k`` weights.

    Raises:
        FileNotFoundError: the file does not exist.
        RuntimeError: the keys or shapes do not match (``load_state_dict`` names them).
    """
    path = Path(path).expanduser()
    if not path.is_file():
        raise FileNotFoundError(
            f"MobileNetV2 weights not found at {path}: save timm's ImageNet weights there with "
            "`torch.save(timm.create_model('mobilenetv2_100', pretrained=True).state_dict(), PATH)` "
            "on a machine that has timm, or set model.backbone_weights=null"
        )
    state = select_feature_keys(_read_checkpoint(path), num_stages=len(module.blocks))
    module.load_state_dict(state, strict=True)
