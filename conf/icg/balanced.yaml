# The balanced recipe: the paper's heads and losses, with each weight set so that the term's
# gradient on the unary features is 0.1-0.3 of L_disp's (train/grad_ratio_<term>).
# Chosen ONCE, before any run of the study, by experiments/balance.py on
# experiments/results/diagnostics/paper_weights_interest.csv (the embedded default, icg=full,
# the study's schedule, ratios every 10 steps; median over steps 30-100):
#   intra      0.0305 at weight 100 -> outside [0.1, 0.3]: 100 * 0.2 / 0.0305 = 656 -> 660
#   cross_soft 0.175  at weight 0.5 -> inside: kept
#   cross_hard 0.226  at weight 0.5 -> inside: kept
# Focal loss stays the per-pixel mean: normalised by positives (focal_normalize=positives) its
# ratio at weight 100 was 3.5 in median but 16 and 43 on single batches (few positives in a
# crop divide a large sum), a noisier signal for the same direction. Do not tune on the study.
_target_: icg_lightning.icg.ICG
_partial_: true # the LightningModule passes feature_channels / feature_stride from the network
intra_layers: 2
cross_layers: 4
lambda_intra: 660.0
lambda_cross_soft: 0.5
lambda_cross_hard: 0.5
descriptor_dim: 128
num_heads: 4
sinkhorn_iters: 20
use_scores: true
match_tol: 2.0
unmatched_tol: 5.0
dense_gt: null
focal_alpha: 0.25
focal_gamma: 2.0
intra_target: interest
focal_normalize: pixels
