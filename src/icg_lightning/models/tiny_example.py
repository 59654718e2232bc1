"""TinyStereo: a small, complete stereo network written as the example of ``docs/own_network.md``.

It is a real, trainable network (not a stub), small enough to read in one sitting and to train on
two CPU cores, and it follows the model contract of ``docs/contracts.md`` exactly as
:class:`~icg_lightning.models.gwcnet.GwcNet` does:

1. **features** (``features()``): a 2-D CNN, two stride-2 convolutions then residual blocks, gives
   the unary features ``[B,C,H/4,W/4]`` of each view. This is the tensor the ICG heads read, so it
   is returned as it is (no dict needed: ``decode`` needs nothing else).
2. **cost volume** (``decode()``): a group-wise correlation (GwcNet's) over ``max_disp / 4``
   candidate disparities at 1/4 resolution, ``[B,G,D,H/4,W/4]``.
3. **aggregation**: a few 3-D convolutions over (disparity, y, x), with a residual stage; a 3-D
   head after each stage turns the volume into one cost per candidate, ``[B,D,H/4,W/4]``.
4. **regression**: soft-argmin (softmax over the candidates, expected candidate) at 1/4
   resolution, times 4 to input pixels, bilinearly upsampled to ``[B,1,H,W]``.
5. **loss** (``disparity_loss()``): smooth-L1 on each supervised prediction (coarse 0.5, final
   1.0) on the pixels with ``valid & 0 < gt < max_disp``.

Parameter count at the defaults of ``conf/model/tiny_example.yaml`` (``max_disp=64``,
``feature_channels=64``, ``stem_channels=32``, ``num_blocks=2``, ``num_groups=16``,
``volume_channels=16``): **219,264**, counted by hand per layer (a 3x3 conv ``cin -> cout``
without bias has ``9 * cin * cout`` weights, a 3x3x3 one ``27 * cin * cout``, a BatchNorm
``2 * c``):

=====================================  ===========================================  ========
part                                   layers                                       params
=====================================  ===========================================  ========
stem                                   3->32 s2, 32->32, 32->64 s2 (+ 3 BN)         28,768
residual blocks (2)                    2 x (64->64, 64->64, + 2 BN)                 147,968
``agg0``                               3-D 16->16, 16->16 (+ 2 BN)                  13,888
``agg1`` (residual)                    3-D 16->16, 16->16 (+ 2 BN)                  13,888
``head0``, ``head1``                   2 x (3-D 16->16 + BN, 3-D 16->1)             14,752
total                                                                               **219,264**
=====================================  ===========================================  ========

(The table above is re-derived in ``tests/test_tiny_example.py``, which asserts the total.)

Why these choices:

- The cost volume is built with ``F.pad`` + a crop instead of slicing by ``d`` up to ``W``: the
  same values (zero where ``x < d``, the left pixel has no partner), but no Python loop whose
  length depends on the image width, so a traced or ONNX-exported graph is valid at any size.
- Soft-argmin at 1/4 resolution, then a bilinear upsample of the disparity, costs 16x less memory
  than GwcNet's trilinear upsampling of the whole volume; it blurs depth edges a little, which a
  guide network can afford.
- The input is normalised inside the network (ImageNet statistics), as the contract requires:
  the loaders give ``[0,1]`` RGB.
"""

from __future__ import annotations

from collections.abc import Mapping

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from .blocks import weighted_smooth_l1

__all__ = ["TinyStereo", "group_correlation_volume"]

IMAGENET_MEAN = (0.485, 0.456, 0.406)
IMAGENET_STD = (0.229, 0.224, 0.225)


def _conv_bn_relu(cin: int, cout: int, stride: int = 1) -> nn.Sequential:
    """3x3 conv (no bias: the BatchNorm has one) -> BatchNorm -> ReLU; ``[B,cin,H,W]`` ->
    ``[B,cout,ceil(H/stride),ceil(W/stride)]``."""
    return nn.Sequential(
        nn.Conv2d(cin, cout, 3, stride=stride, padding=1, bias=False),
        nn.BatchNorm2d(cout),
        nn.ReLU(inplace=True),
    )


def _conv3d_bn(cin: int, cout: int) -> nn.Sequential:
    """3x3x3 conv (no bias) -> BatchNorm3d; ``[B,cin,D,h,w]`` -> ``[B,cout,D,h,w]``."""
    return nn.Sequential(nn.Conv3d(cin, cout, 3, padding=1, bias=False), nn.BatchNorm3d(cout))


class ResBlock(nn.Module):
    """``x + bn(conv(relu(bn(conv(x)))))`` at constant width ``C``: ``[B,C,h,w]`` -> same.

    No ReLU after the sum (as GwcNet's blocks): the unary features stay signed, which a
    correlation volume reads better than rectified features (a product of two non-negative
    vectors cannot be negative evidence).
    """

    def __init__(self, channels: int) -> None:
        super().__init__()
        self.body = nn.Sequential(
            _conv_bn_relu(channels, channels),
            nn.Conv2d(channels, channels, 3, padding=1, bias=False),
            nn.BatchNorm2d(channels),
        )

    def forward(self, x: Tensor) -> Tensor:
        return x + self.body(x)


def group_correlation_volume(left: Tensor, right: Tensor, num_disp: int, num_groups: int) -> Tensor:
    """Group-wise correlation volume over the candidates ``d = 0 .. num_disp - 1``.

    Slice ``d`` compares left pixel ``x`` with right pixel ``x - d`` (``x_right = x_left - d``):
    the right map is shifted ``d`` pixels to the right, zeros entering on the left, so the left
    pixels with ``x < d`` (no partner in the right view) get a zero cost.

    Args:
        left: ``[B,C,h,w]`` left unary features.
        right: ``[B,C,h,w]`` right unary features.
        num_disp: ``D``, candidates at the features' resolution.
        num_groups: ``G``, must divide ``C``; each group's correlation is the mean product of its
            ``C / G`` channels.

    Returns:
        ``[B,G,D,h,w]``.
    """
    b, c, h, w = left.shape
    slices = []
    for d in range(num_disp):
        # pad d columns on the left, crop back to w: column x now holds right[..., x - d]
        shifted = F.pad(right, (d, 0))[..., :w]
        slices.append((left * shifted).view(b, num_groups, c // num_groups, h, w).mean(dim=2))
    return torch.stack(slices, dim=2)


class TinyStereo(nn.Module):
    """A ~220k-parameter group-correlation stereo network with the ``features``/``decode`` split.

    Args:
        max_disp: disparity range at input resolution; a positive multiple of 4 (the volume has
            ``max_disp // 4`` candidates at stride 4, 0, 4, ..., ``max_disp - 4`` input pixels, so
            the soft-argmin reaches at most ``max_disp - 4``: the simplest form, kept for the
            guide; GwcNet upsamples its volume to ``max_disp`` candidates instead).
        feature_channels: ``C``, channels of the stride-4 unary features (what the ICG heads
            read); a multiple of ``num_groups``.
        stem_channels: width of the stride-2 convolutions before the features' resolution.
        num_blocks: residual blocks at stride 4.
        num_groups: ``G``, correlation groups of the cost volume.
        volume_channels: width of the 3-D aggregation.
        compile: ``torch.compile`` this network's ``features`` and ``decode`` for training
            (``model.compile=true``; ``train.apply_fast_paths`` does it, as for
            ``fast.compile``). Only recorded here (``compile_requested``): the constructed network
            is the plain one, and evaluation and export build it plain.

    Attributes:
        max_disp, feature_channels, feature_stride (4): the contract's attributes.
        loss_weights: ``(coarse, final)`` weights of :meth:`disparity_loss`.

    Inputs are ``[B,3,H,W]`` RGB in ``[0,1]`` with ``H`` and ``W`` multiples of 4 (evaluation
    pads to 32 anyway: ``icg_lightning.padding.pad_to_multiple``).
    """

    feature_stride = 4
    loss_weights = (0.5, 1.0)

    def __init__(
        self,
        max_disp: int = 64,
        feature_channels: int = 64,
        stem_channels: int = 32,
        num_blocks: int = 2,
        num_groups: int = 16,
        volume_channels: int = 16,
        compile: bool = False,
    ) -> None:
        super().__init__()
        self.compile_requested = bool(compile)
        if max_disp <= 0 or max_disp % 4:
            raise ValueError(f"max_disp must be a positive multiple of 4, got {max_disp}")
        if feature_channels % num_groups:
            raise ValueError(
                f"feature_channels ({feature_channels}) must be divisible by "
                f"num_groups ({num_groups})"
            )
        self.max_disp = int(max_disp)
        self.feature_channels = int(feature_channels)
        self.num_groups = int(num_groups)
        s, c, v = stem_channels, feature_channels, volume_channels
        # 2-D feature tower: H -> H/2 -> H/4, then residual blocks at 1/4
        self.stem = nn.Sequential(
            _conv_bn_relu(3, s, stride=2), _conv_bn_relu(s, s), _conv_bn_relu(s, c, stride=2)
        )
        self.blocks = nn.Sequential(*[ResBlock(c) for _ in range(num_blocks)])
        # 3-D aggregation over (disparity, y, x): G group correlations -> v channels
        self.agg0 = nn.Sequential(
            _conv3d_bn(num_groups, v),
            nn.ReLU(inplace=True),
            _conv3d_bn(v, v),
            nn.ReLU(inplace=True),
        )
        self.agg1 = nn.Sequential(_conv3d_bn(v, v), nn.ReLU(inplace=True), _conv3d_bn(v, v))
        # one cost per candidate after each stage; head0 is supervised in training only
        self.head0, self.head1 = self._head(v), self._head(v)
        self.register_buffer("rgb_mean", torch.tensor(IMAGENET_MEAN).view(1, 3, 1, 1), False)
        self.register_buffer("rgb_std", torch.tensor(IMAGENET_STD).view(1, 3, 1, 1), False)

    @staticmethod
    def _head(channels: int) -> nn.Sequential:
        """``[B,v,D,h,w]`` -> ``[B,1,D,h,w]`` cost (higher = more likely)."""
        return nn.Sequential(
            _conv3d_bn(channels, channels),
            nn.ReLU(inplace=True),
            nn.Conv3d(channels, 1, 3, padding=1, bias=False),
        )

    def features(self, left: Tensor, right: Tensor) -> tuple[Tensor, Tensor]:
        """Unary features of both views.

        Args:
            left: ``[B,3,H,W]`` RGB in ``[0,1]``.
            right: ``[B,3,H,W]`` RGB in ``[0,1]``.

        Returns:
            ``(unary_l, unary_r)``, each ``[B,feature_channels,H/4,W/4]``.
        """
        if left.dim() != 4 or left.shape[1] != 3 or left.shape != right.shape:
            raise ValueError(
                f"expected left and right of equal shape [B,3,H,W], got {tuple(left.shape)} and "
                f"{tuple(right.shape)}"
            )
        if left.shape[-2] % 4 or left.shape[-1] % 4:
            raise ValueError(
                f"TinyStereo needs H and W divisible by 4, got {left.shape[-2]}x{left.shape[-1]}; "
                "pad with icg_lightning.padding.pad_to_multiple(x, 4) first"
            )
        # One pass per view, as GwcNet: BatchNorm's training statistics are then per view.
        unary_l = self.blocks(self.stem((left - self.rgb_mean) / self.rgb_std))
        unary_r = self.blocks(self.stem((right - self.rgb_mean) / self.rgb_std))
        return unary_l, unary_r

    def decode(
        self, feats_l: Tensor, feats_r: Tensor, left: Tensor, right: Tensor
    ) -> dict[str, Tensor | list[Tensor]]:
        """Cost volume, 3-D aggregation, soft-argmin, upsampling.

        Args:
            feats_l: ``[B,C,H/4,W/4]`` from :meth:`features`.
            feats_r: ``[B,C,H/4,W/4]``.
            left: ``[B,3,H,W]``, only its size is used (the output resolution).
            right: unused (kept for the common contract).

        Returns:
            ``{"disp": [B,1,H,W], "disp_preds": list}``: in training mode ``disp_preds`` holds the
            coarse (after ``agg0``) and the final prediction, in eval mode the final one alone
            (``head0`` does not run); ``disp`` is the final one.
        """
        del right
        volume = group_correlation_volume(feats_l, feats_r, self.max_disp // 4, self.num_groups)
        cost0 = self.agg0(volume)
        cost1 = self.agg1(cost0) + cost0
        size = (left.shape[-2], left.shape[-1])
        final = self._regress(self.head1(cost1), size)
        preds = [self._regress(self.head0(cost0), size), final] if self.training else [final]
        return {"disp": final, "disp_preds": preds}

    @staticmethod
    def _regress(cost: Tensor, size: tuple[int, int]) -> Tensor:
        """``[B,1,D,h,w]`` cost -> ``[B,1,H,W]`` disparity in input pixels (soft-argmin, upsample).

        The expectation ``sum_d d * softmax(cost)_d`` is in 1/4-resolution pixels: times 4 gives
        input pixels (``W = 4 w``), before the bilinear resize to the input size.
        """
        prob = F.softmax(cost.squeeze(1), dim=1)
        candidates = torch.arange(prob.shape[1], dtype=prob.dtype, device=prob.device)
        disp = (prob * candidates.view(1, -1, 1, 1)).sum(dim=1, keepdim=True) * 4.0
        return F.interpolate(disp, size=size, mode="bilinear", align_corners=False)

    def forward(self, left: Tensor, right: Tensor) -> dict[str, Tensor | list[Tensor]]:
        """``decode(*features(left, right), left, right)``."""
        feats_l, feats_r = self.features(left, right)
        return self.decode(feats_l, feats_r, left, right)

    def disparity_loss(self, out: Mapping, disp_gt: Tensor, valid: Tensor) -> Tensor:
        """GwcNet's weighted smooth-L1 (:func:`~icg_lightning.models.blocks.weighted_smooth_l1`)
        on ``valid & 0 < gt < max_disp``: with one prediction (eval mode) its weight is 1.0.

        Args:
            out: the dict from :meth:`decode`.
            disp_gt: ``[B,1,H,W]`` ground-truth disparity.
            valid: ``[B,1,H,W]`` bool.

        Returns:
            Scalar loss.
        """
        return weighted_smooth_l1(
            out["disp_preds"], disp_gt, valid, self.max_disp, self.loss_weights
        )
