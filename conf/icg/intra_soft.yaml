# Ablation "intra + soft" (paper table 4, row 3): L_disp + 100 L_intra + 0.5 L_cross_soft.
# Ground-truth matches are still computed, for the logged match statistics only.
defaults:
  - full
lambda_cross_hard: 0.0
