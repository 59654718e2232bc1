# IGEV-Stereo's sparse augmentor (crop 320x736; the sparse ground truth is resampled without
# interpolating across holes): for KITTI.
_target_: icg_lightning.data.augment.IGEVSparseAugment
crop_size: [320, 736]
