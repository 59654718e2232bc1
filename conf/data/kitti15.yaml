# KITTI 2015 (200 training / 200 testing pairs, 1242x375, sparse LiDAR ground truth).
# root holds training/{image_2,image_3,disp_occ_0,disp_noc_0} and testing/{image_2,image_3}.
#
# Protocols in the paper:
#   * cross-domain (table "Cross-domain generalization"): a SceneFlow model tested on EVERY
#     training pair (test_dataset: split all, full size, batch 1), EPE (px) and >3px (%) over
#     all ground-truth pixels (disp_occ_0); IGEV-Stereo + ICG: 1.16 px / 5.96 %.
#   * fine-tuning (KITTI benchmark and ablation tables): the KITTI server scores testing/ with
#     D1-bg / D1-fg / D1-all (%) on all and on noc pixels (D1 = error > 3 px and > 5 %); the
#     paper uses GwcNet-g for this set. Locally: train = training minus GwcNet's 20 validation
#     frames (val_ids: gwcnet), val = those 20 frames.
# GwcNet's fine-tuning recipe: random 256x512 crops, batch 16 (its main.py default); with DDP
# batch_size is per device.
# IGEV-Stereo's recipe instead (its sparse augmentor, see data/augment.py):
#   '~data.train_dataset.transform' \
#   '+data.train_dataset.transform={_target_: icg_lightning.data.augment.IGEVSparseAugment,
#   crop_size: [320, 736]}'   (one argument; or set the whole node in an experiment file)
_target_: icg_lightning.data.datamodule.StereoDataModule
root: ${paths.data_dir}/kitti15
prepare: null

train_dataset:
  _target_: icg_lightning.data.kitti.KittiDataset
  _partial_: true
  year: 2015
  split: train
  val_ids: gwcnet
  transform:
    _target_: icg_lightning.data.transforms.RandomCrop
    height: 256
    width: 512

val_dataset:
  _target_: icg_lightning.data.kitti.KittiDataset
  _partial_: true
  year: 2015
  split: val
  val_ids: gwcnet

test_dataset:
  _target_: icg_lightning.data.kitti.KittiDataset
  _partial_: true
  year: 2015
  split: all # every training pair, unpadded and uncropped (the module pads to a multiple)

batch_size: 16
eval_batch_size: 1
num_workers: 4
pin_memory: true
