# KITTI 2012 + 2015 mixed, the paper's fine-tuning set for its benchmark submissions (GwcNet and
# IGEV-Stereo, 1000 epochs). root holds kitti12/ and kitti15/, each in the layout of kitti12.yaml
# / kitti15.yaml, so `data.root=/path/to/kitti` moves both.
#
# Protocol: the KITTI servers score the testing/ folders (2012: 2-noc / 2-all / 3-noc / 3-all %,
# 2015: D1-bg / D1-fg / D1-all % on all and noc pixels). Locally: train = both training folders
# minus GwcNet's validation frames (2012: 180-193, 2015: 20 frames), val and test = those held-out
# frames, one loader per year (EPE and >3px / D1 logged per loader). A submission model trains on
# all 394 pairs: data.train_dataset.split=all (val_ids is then unused; val and test still read the
# held-out frames, which training has now seen).
# Augmentation: GwcNet's random 256x512 crop, batch 16 (per device with DDP); IGEV-Stereo's
# recipe is data=kitti_mix_igev.
defaults:
  # the training augmentation: an option of data/transform (random_crop, igev_dense, igev_sparse)
  - transform@train_dataset.transform: random_crop
  - _self_

_target_: icg_lightning.data.datamodule.StereoDataModule
root: ${paths.data_dir}
prepare: null

train_dataset:
  _target_: icg_lightning.data.kitti.KittiMixDataset
  _partial_: true
  split: train
  kitti12_dir: kitti12
  kitti15_dir: kitti15
  val_ids: gwcnet

val_dataset:
  kitti12:
    _target_: icg_lightning.data.kitti.KittiDataset
    _partial_: true
    subdir: kitti12
    year: 2012
    split: val
    val_ids: gwcnet
  kitti15:
    _target_: icg_lightning.data.kitti.KittiDataset
    _partial_: true
    subdir: kitti15
    year: 2015
    split: val
    val_ids: gwcnet

test_dataset: ${.val_dataset}

# Bad files. verify (true|false|auto): at set-up, open every file once and check its header
# (PNG signature/size/end, PFM header against the file's length, KITTI disparities 16-bit gray)
# and report ALL bad files in one error; auto = datasets with fewer than 10,000 files.
# (auto: on here, about 1,450 training files)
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
