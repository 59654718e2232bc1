# CPU-sized GwcNet-gc, the embedded default's network: the same architecture as gwcnet_gc with
# narrower and shallower layers and a 64 px range (the synthetic set's disparities lie in [1, 64]).
# 1,074,096 parameters; 128-channel stride-4 features (16 groups of 8); 3D width 16.
# One training step (forward + backward + AdamW) at batch 2, 128x256 takes ~0.5 s on 2 threads.
#   python -m icg_lightning.train model=gwcnet_cpu
_target_: icg_lightning.models.gwcnet.GwcNet
max_disp: 64
use_concat_volume: true
num_groups: 16
concat_channels: 6
stem_channels: 16
layer_channels: [16, 32, 48, 48]
layer_blocks: [1, 3, 1, 1]
lastconv_channels: 32
volume_channels: 16
# torch.compile features()/decode() when training (the same as fast.compile; eval and export stay plain)
compile: false
