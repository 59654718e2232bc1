# Ablation "intra only" (paper table 4, row 2): L_disp + 100 L_intra; no cross-view decoder is built.
# Everything else is icg=full's, so `icg.lambda_cross_soft=0.5` re-enables a term from the command line.
defaults:
  - full
lambda_cross_soft: 0.0
lambda_cross_hard: 0.0
