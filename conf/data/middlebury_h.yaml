# Middlebury 2014 (MiddEval3) training set at half resolution: 15 scenes, about 1500x1000.
# root is the MiddEval3 folder: trainingH/<scene>/{im0.png,im1.png,disp0GT.pfm,mask0nocc.png,
# calib.txt} (calib.txt there is already for H: its ndisp goes to meta["ndisp"]).
#
# Protocol (table "Cross-domain generalization"): a SceneFlow model tested on all 15 training
# pairs at H, full size, batch 1: EPE (px) and >2px (%); IGEV-Stereo + ICG: 0.82 px / 6.73 %.
# The paper does not say which pixels count; IGEV-Stereo's evaluation script uses the
# non-occluded ones (mask0nocc == 255, here `noc_valid`) with gt < 192. H disparities reach about
# 380 px (ndisp), so the module's eval_max_disp decides how much of the scene is scored.
# Test only: no train or val split.
_target_: icg_lightning.data.datamodule.StereoDataModule
root: ${paths.data_dir}/MiddEval3
prepare: null
train_dataset: null
val_dataset: null

test_dataset:
  _target_: icg_lightning.data.middlebury.MiddleburyDataset
  _partial_: true
  resolution: H
  split: training

# Bad files. verify (true|false|auto): at set-up, open every file once and check its header
# (PNG signature/size/end, PFM header against the file's length, KITTI disparities 16-bit gray)
# and report ALL bad files in one error; auto = datasets with fewer than 10,000 files.
# (auto: on here, under 100 files)
# Missing files are reported at set-up whatever verify says.
verify: auto
# on_error (raise|skip): a file that fails when a TRAINING sample is drawn stops training
# (raise) or is replaced by the next sample (skip: a warning names the file, the count is logged
# after each epoch). Validation and test always raise: metrics over a changed set would lie.
on_error: raise

batch_size: 1
eval_batch_size: 1
num_workers: 2
pin_memory: true
