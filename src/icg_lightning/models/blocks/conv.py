"""Convolution + BatchNorm helpers, the 2D residual block, and the GwcNet/PSMNet weight init.

The helpers return ``nn.Sequential(conv, bn)`` so that parameter names come out as ``0.weight``
(conv) and ``1.weight`` / ``1.bias`` (BN), the layout the PSMNet / GwcNet family of checkpoints
uses; networks built from them load those checkpoints by name.
"""

from __future__ import annotations

import math

from torch import Tensor, nn

__all__ = ["conv_bn_2d", "conv_bn_3d", "BasicBlock", "make_res_layer", "gwcnet_init_"]


def conv_bn_2d(
    in_channels: int, out_channels: int, kernel_size: int, stride: int, pad: int, dilation: int = 1
) -> nn.Sequential:
    """A bias-free ``Conv2d`` followed by ``BatchNorm2d`` (no activation).

    Args:
        in_channels: input channels ``C_in``.
        out_channels: output channels ``C_out``.
        kernel_size: square kernel size.
        stride: convolution stride.
        pad: zero padding when ``dilation == 1``; a dilated conv pads by ``dilation`` instead, so
            that a 3x3 dilated conv keeps the spatial size (the PSMNet convention).
        dilation: convolution dilation.

    Returns:
        A module mapping ``[B,C_in,H,W]`` to ``[B,C_out,H',W']``.
    """
    padding = dilation if dilation > 1 else pad
    conv = nn.Conv2d(
        in_channels, out_channels, kernel_size, stride=stride, padding=padding,
        dilation=dilation, bias=False,
    )  # fmt: skip
    return nn.Sequential(conv, nn.BatchNorm2d(out_channels))


def conv_bn_3d(
    in_channels: int, out_channels: int, kernel_size: int, stride: int, pad: int
) -> nn.Sequential:
    """A bias-free ``Conv3d`` followed by ``BatchNorm3d``: ``[B,C_in,D,H,W]`` -> ``[B,C_out,D',H',W']``."""
    conv = nn.Conv3d(in_channels, out_channels, kernel_size, stride=stride, padding=pad, bias=False)
    return nn.Sequential(conv, nn.BatchNorm3d(out_channels))


class BasicBlock(nn.Module):
    """The residual block of PSMNet / GwcNet feature extraction.

    ``out = bn(conv(relu(bn(conv(x))))) + shortcut(x)``. Unlike torchvision's ResNet block there
    is no ReLU after the sum; the official GwcNet code omits it and its weights expect that.

    Args:
        in_channels: input channels.
        channels: output channels.
        stride: stride of the first conv (and of the projection shortcut).
        downsample: projection for the shortcut when shape changes, else ``None`` (identity).
        pad: padding of the 3x3 convs (ignored when dilated, see :func:`conv_bn_2d`).
        dilation: dilation of both 3x3 convs.

    Shapes:
        ``[B,in_channels,H,W]`` -> ``[B,channels,ceil(H/stride),ceil(W/stride)]``.
    """

    def __init__(
        self,
        in_channels: int,
        channels: int,
        stride: int = 1,
        downsample: nn.Module | None = None,
        pad: int = 1,
        dilation: int = 1,
    ) -> None:
        super().__init__()
        self.conv1 = nn.Sequential(
            conv_bn_2d(in_channels, channels, 3, stride, pad, dilation), nn.ReLU(inplace=True)
        )
        self.conv2 = conv_bn_2d(channels, channels, 3, 1, pad, dilation)
        self.downsample = downsample

    def forward(self, x: Tensor) -> Tensor:
        out = self.conv2(self.conv1(x))
        shortcut = x if self.downsample is None else self.downsample(x)
        return out + shortcut


def make_res_layer(
    in_channels: int, channels: int, blocks: int, stride: int, pad: int = 1, dilation: int = 1
) -> nn.Sequential:
    """``blocks`` :class:`BasicBlock` s; the first one changes width / stride.

    The shortcut of the first block is a 1x1 conv + BN whenever the stride or the width changes
    (names ``downsample.0`` / ``downsample.1`` as in the official code).

    Shapes:
        ``[B,in_channels,H,W]`` -> ``[B,channels,ceil(H/stride),ceil(W/stride)]``.
    """
    if blocks < 1:
        raise ValueError(f"a residual layer needs at least one block, got blocks={blocks}")
    downsample = None
    if stride != 1 or in_channels != channels:
        downsample = nn.Sequential(
            nn.Conv2d(in_channels, channels, kernel_size=1, stride=stride, bias=False),
            nn.BatchNorm2d(channels),
        )
    layers = [BasicBlock(in_channels, channels, stride, downsample, pad, dilation)]
    layers += [BasicBlock(channels, channels, 1, None, pad, dilation) for _ in range(blocks - 1)]
    return nn.Sequential(*layers)


def gwcnet_init_(module: nn.Module) -> nn.Module:
    """Initialise weights in place the way GwcNet (and PSMNet before it) does.

    * ``Conv2d`` / ``Conv3d`` weights ~ ``N(0, 2 / n)`` with ``n = prod(kernel_size) * out_channels``
      (He init on fan-out).
    * ``BatchNorm2d`` / ``BatchNorm3d``: weight 1, bias 0.
    * ``Linear``: bias 0.

    ``ConvTranspose3d`` is *not* an ``nn.Conv3d`` subclass, so the official loop leaves the
    hourglass up-convolutions at PyTorch's default init; this function does the same on purpose.

    Returns:
        ``module``, for chaining.
    """
    for m in module.modules():
        if isinstance(m, (nn.Conv2d, nn.Conv3d)):
            fan_out = math.prod(m.kernel_size) * m.out_channels
            nn.init.normal_(m.weight, 0.0, math.sqrt(2.0 / fan_out))
        elif isinstance(m, (nn.BatchNorm2d, nn.BatchNorm3d)):
            nn.init.ones_(m.weight)
            nn.init.zeros_(m.bias)
        elif isinstance(m, nn.Linear) and m.bias is not None:
            nn.init.zeros_(m.bias)
    return module
