# @package _global_
# Baseline training: no ICG heads, no ICG losses (and, with nothing needing it, no teacher run).
icg: null
