# Real SceneFlow (FlyingThings3D + Monkaa + Driving finalpass, 35,454 train / 4,370 test pairs)
# as the archives unpack: root/{FlyingThings3D,Monkaa,Driving}/{frames_finalpass,disparity}/...
# Training, GwcNet's recipe: random 256x512 crops, batch size 16 in total (the default of GwcNet's
# main.py, which its sceneflow.sh keeps; split it over devices: with DDP batch_size is per device,
# e.g. 2 per GPU on 8 GPUs).
# Test, IGEV-Stereo's evaluate_stereo.py protocol: full 540x960 frames, padded to a multiple of 32
# (protocol.pad_multiple) and cropped back; metrics on pixels with 0 < gt < 192 (max_disp_valid),
# per image, averaged over every image (one without such a pixel, if any, is skipped). GwcNet's own
# test differs: it crops each pair to its bottom-right 960x512 (the top 28 rows dropped) and skips
# an image whose 0 < gt < 192 pixels are under 10 % of its gt > 0 pixels (utils/metrics.py);
# experiment/sceneflow_gwcnet.yaml (and the GwcNet ablations, built on it) test that way.
defaults:
  # the training augmentation: an option of data/transform (random_crop, igev_dense, igev_sparse)
  - transform@train_dataset.transform: random_crop
  - _self_

_target_: icg_lightning.data.datamodule.StereoDataModule
root: ${paths.data_dir}/sceneflow
prepare: null

train_dataset:
  _target_: icg_lightning.data.sceneflow.SceneFlowDataset
  _partial_: true
  split: train
  subsets: [FlyingThings3D, Monkaa, Driving]
  render_pass: finalpass
  max_disp_valid: 192

val_dataset:
  _target_: icg_lightning.data.sceneflow.SceneFlowDataset
  _partial_: true
  split: test
  subsets: [FlyingThings3D]
  render_pass: finalpass
  max_disp_valid: 192

test_dataset: ${.val_dataset}

# Bad files. verify (true|false|auto): at set-up, open every file once and check its header
# (PNG signature/size/end, PFM header against the file's length, KITTI disparities 16-bit gray)
# and report ALL bad files in one error; auto = datasets with fewer than 10,000 files.
# (auto: off here, 141,816 train / 17,480 test files; true reads them all, minutes)
# Missing files are reported at set-up whatever verify says.
verify: auto
# on_error (raise|skip): a file that fails when a TRAINING sample is drawn stops training
# (raise) or is replaced by the next sample (skip: a warning names the file, the count is logged
# after each epoch). Validation and test always raise: metrics over a changed set would lie.
on_error: raise

batch_size: 16
eval_batch_size: 1
num_workers: 2
pin_memory: true
