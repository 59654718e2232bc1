# @package _global_
# Baseline training without a teacher (use with icg=none).
teacher: null
