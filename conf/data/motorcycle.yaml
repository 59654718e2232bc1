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

batch_size: 1
eval_batch_size: 1
num_workers: 0
pin_memory: false
