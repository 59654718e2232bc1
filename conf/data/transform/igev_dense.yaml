# IGEV-Stereo's dense augmentor (crop 320x736, scale/stretch, colour jitter, right-image eraser,
# y jitter): for data with dense ground truth (SceneFlow).
_target_: icg_lightning.data.augment.IGEVAugment
crop_size: [320, 736]
