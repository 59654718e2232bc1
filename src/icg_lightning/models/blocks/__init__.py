"""Shared building pieces of the cost-volume stereo networks (GwcNet, IGEV-Stereo)."""

from .conv import BasicBlock, conv_bn_2d, conv_bn_3d, gwcnet_init_, make_res_layer
from .cost_volume import build_concat_volume, build_gwc_volume, groupwise_correlation
from .hourglass import Hourglass3d
from .losses import weighted_smooth_l1
from .regression import disparity_regression, upsample_volume

__all__ = [
    "BasicBlock",
    "Hourglass3d",
    "build_concat_volume",
    "build_gwc_volume",
    "conv_bn_2d",
    "conv_bn_3d",
    "disparity_regression",
    "groupwise_correlation",
    "gwcnet_init_",
    "make_res_layer",
    "upsample_volume",
    "weighted_smooth_l1",
]
