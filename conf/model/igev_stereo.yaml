# IGEV-Stereo (Xu et al., CVPR 2023) at the official settings: 12,598,114 parameters.
# backbone_weights: a local timm mobilenetv2_100 checkpoint (ImageNet), e.g.
#   model.backbone_weights=/path/to/mobilenetv2_100.pth ; null = random init (lower accuracy).
# Training crops must be multiples of 32 (320x736 in the official recipe); eval pads itself.
_target_: icg_lightning.models.igev.IGEVStereo
max_disp: 192
train_iters: 22
valid_iters: 32
corr_levels: 2
corr_radius: 4
n_gru_layers: 3
hidden_dims: [128, 128, 128]
backbone_weights: null
freeze_bn: true
# torch.compile features()/decode() when training (the same as fast.compile; eval and export stay plain)
compile: false
