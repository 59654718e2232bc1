# CPU-sized IGEV-Stereo for tests and the embedded default: the same class with fewer GRU
# iterations, 64-channel GRUs and a 96 px volume (synthetic pairs at 128x256 stay below it).
# Same feature network, so timm MobileNetV2 weights load here too. 8,449,378 parameters; one
# training step at batch 2, 128x256 took 3.5-5.2 s on 1 thread of a shared 2-core CPU.
_target_: icg_lightning.models.igev.IGEVStereo
max_disp: 96
train_iters: 4
valid_iters: 8
corr_levels: 2
corr_radius: 4
n_gru_layers: 3
hidden_dims: [64, 64, 64]
backbone_weights: null
freeze_bn: true
# torch.compile features()/decode() when training (the same as fast.compile; eval and export stay plain)
compile: false
