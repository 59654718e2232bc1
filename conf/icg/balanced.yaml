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
defaults:
  - full
lambda_intra: 660.0
