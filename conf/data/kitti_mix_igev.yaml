# KITTI 2012 + 2015 with IGEV-Stereo's fine-tuning recipe (the data option of
# +experiment=kitti_igev): kitti_mix.yaml with IGEV's sparse augmentor (crop 320x736) and batch 8.
# A submission model trains on all 394 pairs: data.train_dataset.split=all (see kitti_mix.yaml).
defaults:
  - kitti_mix
  - override transform@train_dataset.transform: igev_sparse
  - _self_

batch_size: 8
