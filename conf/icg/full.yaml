# ICGNet's full recipe (paper eq. 4): L_disp + 100 L_intra + 0.5 L_cross_soft + 0.5 L_cross_hard.
# Every key is a command-line override, e.g. `icg.cross_layers=6 icg.lambda_intra=0`.
# A weight of 0 removes its head and term entirely; `icg=none` removes all of them.
_target_: icg_lightning.icg.ICGHeads
_partial_: true # the LightningModule passes feature_channels / feature_stride from the network
intra_layers: 2 # bottleneck blocks of D_intra (paper ablation: 1, 2, 4)
cross_layers: 4 # self+cross attention layer pairs of D_cross (paper ablation: 0, 4, 6)
lambda_intra: 100.0
lambda_cross_soft: 0.5
lambda_cross_hard: 0.5
descriptor_dim: 128 # width of D_cross
num_heads: 4
# the student's Sinkhorn: 20, the default of SuperGlue's match_pairs.py (its model's own
# default, 100, is what the SuperGlue teacher keeps); see AttentionDecoder's docstring
sinkhorn_iters: 20
use_scores: true # teacher keypoint scores enter the keypoint encoder
match_tol: 2.0 # px: a GT match is the mutual nearest right keypoint within this distance
unmatched_tol: 5.0 # px: no right keypoint within this distance proves a keypoint unmatched
dense_gt: null # null: decided per image from the valid fraction (sparse GT never labels right points unmatched)
focal_alpha: 0.25
focal_gamma: 2.0
intra_target: interest # the teacher map before NMS (paper 3.1); `keypoints`: the post-NMS keypoints only
focal_normalize: pixels # the mean focal loss; `positives`: each image's sum over its positives (RetinaNet)
