# GwcNet-g (Guo et al., CVPR 2019): group-wise correlation volume only (40 groups over the
# 320-channel stride-4 features), maxdisp 192, 3 stacked hourglasses, 4 supervised outputs.
# 6,518,560 parameters, the official xy-guo/GwcNet network. The paper uses it for KITTI 2015.
#   python -m icg_lightning.train model=gwcnet_g ...
_target_: icg_lightning.models.gwcnet.GwcNet
max_disp: 192
use_concat_volume: false
num_groups: 40
concat_channels: 12 # unused without the concat volume
stem_channels: 32
layer_channels: [32, 64, 128, 128]
layer_blocks: [3, 16, 3, 3]
lastconv_channels: 128
volume_channels: 32
# torch.compile features()/decode() when training (the same as fast.compile; eval and export stay plain)
compile: false
