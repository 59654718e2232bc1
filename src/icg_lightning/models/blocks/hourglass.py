"""The stacked 3D hourglass of PSMNet / GwcNet for cost-volume aggregation."""

from __future__ import annotations

import torch.nn.functional as F
from torch import Tensor, nn

from .conv import conv_bn_3d

__all__ = ["Hourglass3d"]


class Hourglass3d(nn.Module):
    """Encoder-decoder over a 4D cost volume, two stride-2 levels down and back up.

    ``conv1``/``conv2`` halve ``D,H,W`` and double the channels, ``conv3``/``conv4`` halve again and
    double again, ``conv5``/``conv6`` are transposed convolutions back up; ``redir1``/``redir2``
    are 1x1x1 skip projections added before the ReLUs. Module names follow GwcNet's ``hourglass``
    so that its checkpoints load by name.

    Args:
        in_channels: ``C``, channels in and out.

    Shapes:
        ``[B,C,D,H,W]`` -> ``[B,C,D,H,W]``; ``D``, ``H`` and ``W`` must be multiples of 4 (the
        transposed convs produce exactly twice their input size).
    """

    def __init__(self, in_channels: int) -> None:
        super().__init__()
        c = in_channels
        self.conv1 = nn.Sequential(conv_bn_3d(c, 2 * c, 3, 2, 1), nn.ReLU(inplace=True))
        self.conv2 = nn.Sequential(conv_bn_3d(2 * c, 2 * c, 3, 1, 1), nn.ReLU(inplace=True))
        self.conv3 = nn.Sequential(conv_bn_3d(2 * c, 4 * c, 3, 2, 1), nn.ReLU(inplace=True))
        self.conv4 = nn.Sequential(conv_bn_3d(4 * c, 4 * c, 3, 1, 1), nn.ReLU(inplace=True))
        self.conv5 = nn.Sequential(
            nn.ConvTranspose3d(4 * c, 2 * c, 3, stride=2, padding=1, output_padding=1, bias=False),
            nn.BatchNorm3d(2 * c),
        )
        self.conv6 = nn.Sequential(
            nn.ConvTranspose3d(2 * c, c, 3, stride=2, padding=1, output_padding=1, bias=False),
            nn.BatchNorm3d(c),
        )
        self.redir1 = conv_bn_3d(c, c, kernel_size=1, stride=1, pad=0)
        self.redir2 = conv_bn_3d(2 * c, 2 * c, kernel_size=1, stride=1, pad=0)

    def forward(self, x: Tensor) -> Tensor:
        if any(s % 4 for s in x.shape[2:]):
            raise ValueError(
                f"Hourglass3d needs D, H, W divisible by 4, got volume shape {tuple(x.shape)}"
            )
        conv2 = self.conv2(self.conv1(x))
        conv4 = self.conv4(self.conv3(conv2))
        conv5 = F.relu(self.conv5(conv4) + self.redir2(conv2), inplace=True)
        return F.relu(self.conv6(conv5) + self.redir1(x), inplace=True)
