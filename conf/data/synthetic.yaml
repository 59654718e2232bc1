# The embedded default: a seeded synthetic stereo set, generated once into `root` in the
# FlyingThings3D finalpass layout (so SceneFlowDataset reads it) and reused while the settings in
# `prepare` stay the same. 400 + 40 pairs at 160x320 take about 30-40 s on one core.
_target_: icg_lightning.data.datamodule.StereoDataModule
root: ${paths.data_dir}/synthetic

prepare:
  _target_: icg_lightning.data.synthetic.ensure_synthetic
  _partial_: true
  num_train: 400
  num_test: 40
  height: 160
  width: 320
  max_disp: 64    # every generated disparity lies in [1, 64]
  seed: 0

train_dataset:
  _target_: icg_lightning.data.sceneflow.SceneFlowDataset
  _partial_: true
  split: train
  subsets: [FlyingThings3D]
  name: synthetic
  transform:
    _target_: icg_lightning.data.transforms.RandomCrop
    height: 128
    width: 256

val_dataset:
  _target_: icg_lightning.data.sceneflow.SceneFlowDataset
  _partial_: true
  split: test
  subsets: [FlyingThings3D]
  name: synthetic

test_dataset: ${.val_dataset}

# Bad files. verify (true|false|auto): at set-up, open every file once and check its header
# (PNG signature/size/end, PFM header against the file's length, KITTI disparities 16-bit gray)
# and report ALL bad files in one error; auto = datasets with fewer than 10,000 files.
# (auto: on here: 1,600 train and 160 val/test files at the default size)
# Missing files are reported at set-up whatever verify says.
verify: auto
# on_error (raise|skip): a file that fails when a TRAINING sample is drawn stops training
# (raise) or is replaced by the next sample (skip: a warning names the file, the count is logged
# after each epoch). Validation and test always raise: metrics over a changed set would lie.
on_error: raise

batch_size: 4
eval_batch_size: 1
num_workers: 2
pin_memory: false
