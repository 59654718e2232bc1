"""IGEV-Stereo context network and multi-level ConvGRU update operator.

The RAFT-Stereo style pieces of IGEV-Stereo: ``MultiBasicEncoder`` (context + initial hidden
states at 1/4, 1/8, 1/16) and ``BasicMultiUpdateBlock`` (three coupled ConvGRUs that read the
CGEV lookup and emit a disparity residual plus the features of the convex upsampler). Attribute
names follow the official code, so its checkpoints map key for key.
"""

from __future__ import annotations

from collections.abc import Sequence

import torch
import torch.nn.functional as F
from torch import Tensor, nn

__all__ = ["BasicMultiUpdateBlock", "ConvGRU", "MultiBasicEncoder", "ResidualBlock"]


class ResidualBlock(nn.Module):
    """Two 3x3 convs (with bias) + BatchNorm + ReLU, 1x1 projection when the shape changes."""

    def __init__(self, in_planes: int, planes: int, stride: int = 1) -> None:
        super().__init__()
        self.conv1 = nn.Conv2d(in_planes, planes, 3, padding=1, stride=stride)
        self.conv2 = nn.Conv2d(planes, planes, 3, padding=1)
        self.norm1 = nn.BatchNorm2d(planes)
        self.norm2 = nn.BatchNorm2d(planes)
        self.downsample = None
        if stride != 1 or in_planes != planes:
            # The official block registers this BN twice (as norm3 and inside downsample); one
            # registration keeps the parameter count and the downsample.* checkpoint keys.
            self.downsample = nn.Sequential(
                nn.Conv2d(in_planes, planes, 1, stride=stride), nn.BatchNorm2d(planes)
            )

    def forward(self, x: Tensor) -> Tensor:
        # In-place ReLUs on fresh BN outputs: same autograd graph, less memory traffic at full res.
        y = F.relu_(self.norm1(self.conv1(x)))
        y = F.relu_(self.norm2(self.conv2(y)))
        if self.downsample is not None:
            x = self.downsample(x)
        return F.relu_(x + y)


class MultiBasicEncoder(nn.Module):
    """Context network: a ResNet trunk to 1/4, two more stride-2 stages, one head per output/level.

    Args:
        output_dims: one channel triple per output (hidden state, context), each listed as
            ``(1/16, 1/8, 1/4)`` channels as the official ``hidden_dims`` are.

    ``forward(x, num_layers)`` returns ``num_layers`` levels (1/4 first), each a list with one
    ``[B,C,H/s,W/s]`` tensor per output.
    """

    def __init__(self, output_dims: Sequence[Sequence[int]]) -> None:
        super().__init__()
        self.conv1 = nn.Conv2d(3, 64, 7, stride=1, padding=3)
        self.norm1 = nn.BatchNorm2d(64)
        self.layer1 = self._layer(64, 64, 1)
        self.layer2 = self._layer(64, 96, 2)
        self.layer3 = self._layer(96, 128, 2)
        self.layer4 = self._layer(128, 128, 2)
        self.layer5 = self._layer(128, 128, 2)
        self.outputs04 = nn.ModuleList(
            nn.Sequential(ResidualBlock(128, 128), nn.Conv2d(128, dims[2], 3, padding=1))
            for dims in output_dims
        )
        self.outputs08 = nn.ModuleList(
            nn.Sequential(ResidualBlock(128, 128), nn.Conv2d(128, dims[1], 3, padding=1))
            for dims in output_dims
        )
        self.outputs16 = nn.ModuleList(
            nn.Conv2d(128, dims[0], 3, padding=1) for dims in output_dims
        )
        for m in self.modules():
            if isinstance(m, nn.Conv2d):
                nn.init.kaiming_normal_(m.weight, mode="fan_out", nonlinearity="relu")
            elif isinstance(m, nn.BatchNorm2d):
                nn.init.ones_(m.weight)
                nn.init.zeros_(m.bias)

    @staticmethod
    def _layer(in_planes: int, planes: int, stride: int) -> nn.Sequential:
        return nn.Sequential(
            ResidualBlock(in_planes, planes, stride), ResidualBlock(planes, planes)
        )

    def forward(self, x: Tensor, num_layers: int = 3) -> list[list[Tensor]]:
        """``x [B,3,H,W]`` normalised image -> levels 1/4, 1/8, 1/16 (first ``num_layers``)."""
        x = F.relu_(self.norm1(self.conv1(x)))
        x = self.layer3(self.layer2(self.layer1(x)))
        levels = [[head(x) for head in self.outputs04]]
        if num_layers > 1:
            x = self.layer4(x)
            levels.append([head(x) for head in self.outputs08])
        if num_layers > 2:
            x = self.layer5(x)
            levels.append([head(x) for head in self.outputs16])
        return levels


class ConvGRU(nn.Module):
    """Convolutional GRU whose gates also receive precomputed context terms ``cz, cr, cq``."""

    def __init__(self, hidden_dim: int, input_dim: int, kernel_size: int = 3) -> None:
        super().__init__()
        channels, pad = hidden_dim + input_dim, kernel_size // 2
        self.convz = nn.Conv2d(channels, hidden_dim, kernel_size, padding=pad)
        self.convr = nn.Conv2d(channels, hidden_dim, kernel_size, padding=pad)
        self.convq = nn.Conv2d(channels, hidden_dim, kernel_size, padding=pad)

    def forward(self, h: Tensor, cz: Tensor, cr: Tensor, cq: Tensor, *inputs: Tensor) -> Tensor:
        """``h [B,Ch,H,W]``, context ``[B,Ch,H,W]`` x3, inputs concatenated to ``input_dim``."""
        x = torch.cat(inputs, dim=1)
        hx = torch.cat((h, x), dim=1)
        z = torch.sigmoid(self.convz(hx) + cz)
        r = torch.sigmoid(self.convr(hx) + cr)
        q = torch.tanh(self.convq(torch.cat((r * h, x), dim=1)) + cq)
        return (1 - z) * h + z * q


class BasicMotionEncoder(nn.Module):
    """Encodes the CGEV lookup and the current disparity into 128 channels (127 + disp)."""

    def __init__(self, geo_planes: int) -> None:
        super().__init__()
        self.convc1 = nn.Conv2d(geo_planes, 64, 1)
        self.convc2 = nn.Conv2d(64, 64, 3, padding=1)
        self.convd1 = nn.Conv2d(1, 64, 7, padding=3)
        self.convd2 = nn.Conv2d(64, 64, 3, padding=1)
        self.conv = nn.Conv2d(128, 127, 3, padding=1)

    def forward(self, disp: Tensor, geo: Tensor) -> Tensor:
        cor = F.relu(self.convc2(F.relu(self.convc1(geo))))
        dsp = F.relu(self.convd2(F.relu(self.convd1(disp))))
        out = F.relu(self.conv(torch.cat((cor, dsp), dim=1)))
        return torch.cat((out, disp.to(out.dtype)), dim=1)


class DispHead(nn.Module):
    """Two 3x3 convs: hidden state -> disparity residual ``[B,1,H,W]``."""

    def __init__(self, input_dim: int, hidden_dim: int = 256) -> None:
        super().__init__()
        self.conv1 = nn.Conv2d(input_dim, hidden_dim, 3, padding=1)
        self.conv2 = nn.Conv2d(hidden_dim, 1, 3, padding=1)

    def forward(self, x: Tensor) -> Tensor:
        return self.conv2(F.relu(self.conv1(x)))


def _pool2x(x: Tensor) -> Tensor:
    return F.avg_pool2d(x, 3, stride=2, padding=1)


def _resize_like(x: Tensor, dest: Tensor) -> Tensor:
    # float32 interpolation, as the official code forces, then back to the working dtype.
    out = F.interpolate(x.float(), dest.shape[2:], mode="bilinear", align_corners=True)
    return out.to(x.dtype)


class BasicMultiUpdateBlock(nn.Module):
    """Three ConvGRUs at 1/16, 1/8, 1/4 updated coarse to fine, then the disparity head.

    Args:
        hidden_dims: ``(1/16, 1/8, 1/4)`` hidden channels.
        n_gru_layers: 1, 2 or 3 levels.
        geo_planes: channels of the CGEV lookup, ``levels * (2r+1) * (8+1)``.
    """

    def __init__(self, hidden_dims: Sequence[int], n_gru_layers: int, geo_planes: int) -> None:
        super().__init__()
        self.n_gru_layers = n_gru_layers
        self.encoder = BasicMotionEncoder(geo_planes)
        self.gru04 = ConvGRU(hidden_dims[2], 128 + hidden_dims[1] * (n_gru_layers > 1))
        self.gru08 = ConvGRU(hidden_dims[1], hidden_dims[0] * (n_gru_layers == 3) + hidden_dims[2])
        self.gru16 = ConvGRU(hidden_dims[0], hidden_dims[1])
        self.disp_head = DispHead(hidden_dims[2], hidden_dim=256)
        self.mask_feat_4 = nn.Sequential(nn.Conv2d(hidden_dims[2], 32, 3, padding=1), nn.ReLU())

    def forward(
        self, net: list[Tensor], inp: list[list[Tensor]], geo: Tensor, disp: Tensor
    ) -> tuple[list[Tensor], Tensor, Tensor]:
        """One update.

        Args:
            net: hidden states, 1/4 first, ``[B,Ch,H/s,W/s]``.
            inp: per level the context gate terms ``(cz, cr, cq)``.
            geo: CGEV lookup ``[B,geo_planes,H/4,W/4]``.
            disp: current disparity ``[B,1,H/4,W/4]`` in 1/4-resolution pixels.

        Returns:
            ``(net, mask_feat [B,32,H/4,W/4], delta_disp [B,1,H/4,W/4])``.
        """
        net = list(net)
        n = self.n_gru_layers
        if n == 3:
            net[2] = self.gru16(net[2], *inp[2], _pool2x(net[1]))
        if n >= 2:
            extra = [_resize_like(net[2], net[1])] if n == 3 else []
            net[1] = self.gru08(net[1], *inp[1], _pool2x(net[0]), *extra)
        motion = self.encoder(disp, geo)
        extra = [_resize_like(net[1], net[0])] if n > 1 else []
        net[0] = self.gru04(net[0], *inp[0], motion, *extra)
        return net, self.mask_feat_4(net[0]), self.disp_head(net[0])
