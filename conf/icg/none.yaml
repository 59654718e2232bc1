# @package _global_
# Baseline training: no ICG heads, no ICG losses, and no teacher: nothing needs it, so it is not
# built (its weight files need not exist) and never runs. This is the one place that decides it.
icg: null
module:
  teacher: null
