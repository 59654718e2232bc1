# GwcNet-gc (Guo et al., CVPR 2019): group-wise correlation (40 groups) plus a 12-channel-per-view
# concatenation volume, maxdisp 192. 6,909,728 parameters, the official xy-guo/GwcNet network.
# The paper uses it for SceneFlow, KITTI 2012 and the cross-domain tests.
#   python -m icg_lightning.train model=gwcnet_gc ...
_target_: icg_lightning.models.gwcnet.GwcNet
max_disp: 192
use_concat_volume: true
num_groups: 40
concat_channels: 12
stem_channels: 32
layer_channels: [32, 64, 128, 128]
layer_blocks: [3, 16, 3, 3]
lastconv_channels: 128
volume_channels: 32
# torch.compile features()/decode() when training (the same as fast.compile; eval and export stay plain)
compile: false
