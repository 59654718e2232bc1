# KITTI 2012 (194 training / 195 testing pairs, 1226x370, sparse LiDAR ground truth).
# root holds training/{colored_0,colored_1,disp_occ,disp_noc} and testing/{colored_0,colored_1}.
#
# Protocols in the paper:
#   * cross-domain (table "Cross-domain generalization"): a SceneFlow model tested on EVERY
#     training pair (test_dataset: split all, full size, batch 1), EPE (px) and >3px (%) over
#     all ground-truth pixels (disp_occ); IGEV-Stereo + ICG: 0.99 px / 4.87 %.
#   * fine-tuning (KITTI benchmark and ablation tables): the KITTI server scores testing/ with
#     2-noc / 2-all / 3-noc / 3-all (%) (error > 2 / 3 px on non-occluded / all pixels);
#     GwcNet-gc for this set. Locally: train = frames 0-179, val = GwcNet's frames 180-193.
# GwcNet's fine-tuning recipe: random 256x512 crops, batch 16 (its main.py default); with DDP
# batch_size is per device.
# IGEV-Stereo's recipe instead (its sparse augmentor, see data/augment.py):
#   '~data.train_dataset.transform' \
#   '+data.train_dataset.transform={_target_: icg_lightning.data.augment.IGEVSparseAugment,
#   crop_size: [320, 736]}'   (one argument; or set the whole node in an experiment file)
_target_: icg_lightning.data.datamodule.StereoDataModule
root: ${paths.data_dir}/kitti12
prepare: null

train_dataset:
  _target_: icg_lightning.data.kitti.KittiDataset
  _partial_: true
  year: 2012
  split: train
  val_ids: gwcnet
  transform:
    _target_: icg_lightning.data.transforms.RandomCrop
    height: 256
    width: 512

val_dataset:
  _target_: icg_lightning.data.kitti.KittiDataset
  _partial_: true
  year: 2012
  split: val
  val_ids: gwcnet

test_dataset:
  _target_: icg_lightning.data.kitti.KittiDataset
  _partial_: true
  year: 2012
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
