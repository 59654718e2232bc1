# TinyStereo, the example network of docs/own_network.md: a small 2-D CNN to stride-4 unary
# features, a group-wise correlation volume, two 3-D aggregation stages, soft-argmin at 1/4
# resolution and a bilinear upsample. 219,264 parameters at these settings (the docstring of
# icg_lightning/models/tiny_example.py counts them layer by layer).
#   python -m icg_lightning.train model=tiny_example icg=none   # or icg=full
_target_: icg_lightning.models.tiny_example.TinyStereo
# disparity range in input pixels, a multiple of 4 (the synthetic set's disparities lie in [1, 64])
max_disp: 64
# channels of the stride-4 unary features, the tensor the ICG heads read; a multiple of num_groups
feature_channels: 64
# width of the three stride-2 / stride-1 convolutions before the features' resolution
stem_channels: 32
# residual blocks at stride 4
num_blocks: 2
# correlation groups of the cost volume (64 channels / 16 groups = 4 channels per group)
num_groups: 16
# width of the 3-D aggregation and of its two cost heads
volume_channels: 16
# torch.compile features()/decode() when training (the same as fast.compile; eval and export stay plain)
compile: false
