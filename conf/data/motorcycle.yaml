# The real Middlebury 2014 Motorcycle pair shipped with scikit-image (500x741, offline).
# Test only: it has no train or val split (its loaders raise a clear error).
_target_: icg_lightning.data.datamodule.StereoDataModule
root: null    # not needed: the pair comes from the scikit-image package
prepare: null
train_dataset: null
val_dataset: null

test_dataset:
  _target_: icg_lightning.data.motorcycle.MotorcycleDataset
  _partial_: true

# Bad files. verify (true|false|auto): at set-up, open every file once and check its header
# (PNG signature/size/end, PFM header against the file's length, KITTI disparities 16-bit gray)
# and report ALL bad files in one error; auto = datasets with fewer than 10,000 files.
# (nothing to verify here: the pair comes from the scikit-image package)
# Missing files are reported at set-up whatever verify says.
verify: auto
# on_error (raise|skip): a file that fails when a TRAINING sample is drawn stops training
# (raise) or is replaced by the next sample (skip: a warning names the file, the count is logged
# after each epoch). Validation and test always raise: metrics over a changed set would lie.
on_error: raise

batch_size: 1
eval_batch_size: 1
num_workers: 0
pin_memory: false
