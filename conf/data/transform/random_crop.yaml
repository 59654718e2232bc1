# GwcNet's training augmentation: a random 256x512 crop, nothing else.
_target_: icg_lightning.data.transforms.RandomCrop
height: 256
width: 512
