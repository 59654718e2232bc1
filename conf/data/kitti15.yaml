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

# Bad files. verify (true|false|auto): at set-up, open every file once and check its header
# (PNG signature/size/end, PFM header against the file's length, KITTI disparities 16-bit gray)
# and report ALL bad files in one error; auto = datasets with fewer than 10,000 files.
# (auto: on here, under 800 files per split)
# Missing files are reported at set-up whatever verify says.
verify: auto
# on_error (raise|skip): a file that fails when a TRAINING sample is drawn stops training
# (raise) or is replaced by the next sample (skip: a warning names the file, the count is logged
# after each epoch). Validation and test always raise: metrics over a changed set would lie.
on_error: raise

batch_size: 16
eval_batch_size: 1
num_workers: 4
pin_memory: true
